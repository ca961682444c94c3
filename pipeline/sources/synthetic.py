"""The embedded synthetic surround-view world (DESIGN.md §4), rendered by ray casting in numpy.

A world is a ground plane (z = 0) with a winding two-lane road and lane
markings, 10 to 40 boxes beside it (cars, trucks, buildings, poles) and sky.
The ego vehicle drives in the right lane along the road.  Six cameras in the
clockwise ring of ``schema.CAMERA_RINGS['synthetic']`` with nuScenes-like
placement and fields of view, and a 32-beam spinning LiDAR at its own mount
point, observe it.

Exactness is the point of this source: images are rendered from the same
geometry that yields the dense depth, the poses are the ones used for
rendering, and the shading is view-independent (Lambertian, fixed sun), so
warping a source image with the true depth and pose reproduces the target
image up to occlusions, borders and texture filtering.

Conventions
-----------
* World: z up, ground at z = 0.  Ego frame: x forward, y left, z up, origin on
  the ground.  Camera frame: OpenCV (x right, y down, z forward).
* All six cameras expose at the frame time (global shutter, synchronised), so
  one ``T_world_ego`` per frame describes them; the LiDAR sweep happens
  ``LIDAR_TIME_OFFSET`` frames later (the ego has moved by then), so its points
  need the motion-compensated projection of ``pipeline.lidar``.
* Frame times: frame ``k`` is at ``k * FRAME_PERIOD_US`` microseconds.
* Frame pairs: target ``t``, source ``t - 1`` (``t + 1`` for ``t = 0``).
* Dense depth (``render``): metres along each camera's z axis, ``inf`` for sky.
  It never goes into a shard; shards carry only what a real dataset has.
* Determinism: the layout of scene ``i`` comes from
  ``np.random.default_rng([seed, split_id, i])`` and per-frame noise from
  ``[seed, split_id, i, frame, ...]``, so a spec renders byte-identically in any
  process.  Splits ("train", "val", "test") are disjoint worlds for one seed.
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline import schema
from pipeline.lidar import project_lidar_to_cameras

GENERATOR_VERSION = "synthetic-world-2"  # bump when rendering changes (recorded in manifests)
SPLITS = {"train": 0, "val": 1, "test": 2}
FRAME_PERIOD_US = 100_000  # 10 Hz
LIDAR_TIME_OFFSET = 0.25  # frames after the camera exposure
DEPTH_RANGE = (0.1, 80.0)
LANE_WIDTH = 3.5  # metres; the road is two lanes, the ego keeps to the right lane
EGO_LATERAL = -LANE_WIDTH / 2
SUN = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])
AMBIENT = 0.35
TILE = 256  # texture tile size in texels

# name, optical-axis yaw (deg, CCW from ego x), mount position in ego (m), horizontal FOV (deg).
# Placement after nuScenes; the ring is clockwise seen from above (yaw strictly decreasing).
RIG = (
    ("CAM_FRONT", 0.0, (1.70, 0.00, 1.55), 70.0),
    ("CAM_FRONT_RIGHT", -55.0, (1.55, -0.49, 1.55), 70.0),
    ("CAM_BACK_RIGHT", -110.0, (1.03, -0.48, 1.56), 70.0),
    ("CAM_BACK", 180.0, (0.03, 0.00, 1.57), 110.0),
    ("CAM_BACK_LEFT", 110.0, (1.05, 0.48, 1.56), 70.0),
    ("CAM_FRONT_LEFT", 55.0, (1.52, 0.49, 1.51), 70.0),
)
assert tuple(r[0] for r in RIG) == schema.CAMERA_RINGS["synthetic"]

# LiDAR: roof mount, its x axis turned to the ego's right (as nuScenes' LIDAR_TOP).
LIDAR_POSITION = (0.94, 0.0, 1.84)
LIDAR_YAW_DEG = -90.0
LIDAR_ELEVATION_DEG = (-30.67, 10.67)
LIDAR_MAX_RANGE = 100.0
# The LiDAR's own resolution at the paper's image size: 32 beams, 1024 firings per turn, which leaves returns
# on about 1 % of an 800x448 image's pixels (as nuScenes' 32-beam LIDAR_TOP does).  A smaller image gets a
# proportionally coarser LiDAR by default (beams with the height, firings with the width), so its returns
# stay as sparse relative to the pixels: 32 x 1024 on a 96x64 image would cover 36 % of its pixels (measured)
# and turn the sparse depth loss into dense supervision, leaving the self-supervised terms nothing to do.
LIDAR_REFERENCE = {"height": 448, "width": 800, "beams": 32, "azimuth_steps": 1024}


def default_lidar(height: int, width: int) -> tuple[int, int]:
    """(beams, firings per turn) of the synthetic LiDAR for an image of height x width (see LIDAR_REFERENCE)."""
    r = LIDAR_REFERENCE
    beams = max(4, round(r["beams"] * height / r["height"]))
    steps = max(64, round(r["azimuth_steps"] * width / r["width"]))
    return beams, steps

# Texture octaves: world size of one tile (m) and amplitude.  A tile's features
# are about 1/32 of its size, so these span ~1.3 m down to ~2 cm.
OCTAVES = ((40.0, 1.0), (14.0, 0.9), (5.0, 0.8), (1.8, 0.7), (0.65, 0.6))
FEATURE_PER_TILE = 1.0 / 32.0

# kind: probability, full size ranges (length, width, height) in m, lateral offset from the road centre (m)
BOX_KINDS = {
    "car": (0.40, ((4.0, 5.0), (1.7, 1.95), (1.4, 1.7)), (4.7, 7.0)),
    "truck": (0.10, ((8.0, 12.0), (2.4, 2.6), (3.0, 4.0)), (5.6, 8.5)),
    "building": (0.30, ((8.0, 25.0), (8.0, 20.0), (6.0, 25.0)), (12.0, 30.0)),
    "pole": (0.20, ((0.2, 0.3), (0.2, 0.3), (4.0, 7.0)), (4.2, 5.0)),
}


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# camera axes in ego for a camera looking along ego +x: cam x -> ego -y, cam y -> ego -z, cam z -> ego x
_R_EGO_CAM_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def rig_extrinsics() -> np.ndarray:
    """E = T_ego_cam [N,4,4] of the synthetic rig."""
    E = np.tile(np.eye(4), (len(RIG), 1, 1))
    for n, (_, yaw, pos, _) in enumerate(RIG):
        E[n, :3, :3] = _rot_z(math.radians(yaw)) @ _R_EGO_CAM_FORWARD
        E[n, :3, 3] = pos
    return E


def rig_intrinsics(height: int, width: int) -> np.ndarray:
    """K [N,3,3] for an image of (height, width); square pixels, centred principal point."""
    K = np.tile(np.eye(3), (len(RIG), 1, 1))
    for n, (_, _, _, fov) in enumerate(RIG):
        f = (width / 2.0) / math.tan(math.radians(fov) / 2.0)
        K[n, 0, 0] = K[n, 1, 1] = f
        K[n, 0, 2] = (width - 1) / 2.0
        K[n, 1, 2] = (height - 1) / 2.0
    return K


def lidar_extrinsic() -> np.ndarray:
    """T_ego_lidar [4,4]."""
    T = np.eye(4)
    T[:3, :3] = _rot_z(math.radians(LIDAR_YAW_DEG))
    T[:3, 3] = LIDAR_POSITION
    return T


@dataclass(frozen=True)
class SyntheticSpec:
    """One frame pair: scene index and target frame index (the source frame follows the pair rule)."""

    scene: int
    frame: int


@dataclass
class SyntheticRender:
    """Everything ``render`` knows about one frame pair.

    pair              the FramePair that goes into a shard
    depth             float32 [G,N,H,W] exact dense z-depth, metres, inf = sky
    lidar_points      list of G float64 [P_g,3] LiDAR points in the LiDAR frame, metres
    T_world_egolidar  float64 [G,4,4] ego pose at each frame's LiDAR sweep time
    T_ego_lidar       float64 [4,4]
    """

    pair: schema.FramePair
    depth: np.ndarray
    lidar_points: list
    T_world_egolidar: np.ndarray
    T_ego_lidar: np.ndarray


def _sample_tile(tile: np.ndarray, mu: np.ndarray, mv: np.ndarray) -> np.ndarray:
    """Bilinear, wrapping lookup of tile [T,T,C] at texel coordinates mu, mv [M] -> [M,C] float32.

    cv2.remap wants 2-D maps under 32767 per side, so the M lookups are laid out in rows of 1024.
    """
    m = mu.size
    rows = -(-m // 1024)
    pad = rows * 1024 - m
    mu = np.pad(mu.astype(np.float32), (0, pad)).reshape(rows, 1024)
    mv = np.pad(mv.astype(np.float32), (0, pad)).reshape(rows, 1024)
    out = cv2.remap(tile, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.reshape(rows * 1024, tile.shape[2])[:m]


class _Scene:
    """Layout of one scene: road, ego path, boxes, texture tile, colours."""

    def __init__(self, rng: np.random.Generator, frames: int):
        # Road centre line y = A1 sin(k1 x + p1) + A2 sin(k2 x + p2); slopes A*k and curvatures
        # A*k^2 bounded so the ego turns by at most ~3.5 deg per frame.
        lam1, lam2 = rng.uniform(80.0, 200.0), rng.uniform(40.0, 80.0)
        self.k = np.array([2 * math.pi / lam1, 2 * math.pi / lam2])
        slope = np.array([rng.uniform(0.0, 0.2), rng.uniform(0.0, 0.1)])
        self.A = slope / self.k
        self.phase = rng.uniform(0.0, 2 * math.pi, 2)
        # Ego speed along x (m/frame): v0 + v1 sin(w t + pv), within [0.5, 1.8]; with slope <= 0.3 the
        # travelled arc per frame stays within 0.5..1.9 m.
        self.v0 = rng.uniform(0.8, 1.4)
        self.v1 = rng.uniform(0.0, min(self.v0 - 0.5, 1.8 - self.v0))
        self.w = 2 * math.pi / rng.uniform(10.0, 30.0)
        self.pv = rng.uniform(0.0, 2 * math.pi)

        # Boxes along the stretch the cameras can see.
        x_end = float(self.ego_x(frames + 1.0))
        kinds = list(BOX_KINDS)
        probs = np.array([BOX_KINDS[k][0] for k in kinds])
        n_boxes = int(rng.integers(10, 41))
        centre, half, yaw, color, kind_idx = [], [], [], [], []
        for _ in range(n_boxes):
            ki = int(rng.choice(len(kinds), p=probs / probs.sum()))
            _, size, (lat_lo, lat_hi) = BOX_KINDS[kinds[ki]]
            dims = np.array([rng.uniform(*size[0]), rng.uniform(*size[1]), rng.uniform(*size[2])])
            x = rng.uniform(-30.0, x_end + 60.0)
            side = 1.0 if rng.random() < 0.5 else -1.0
            lat = rng.uniform(lat_lo, lat_hi)
            if kinds[ki] == "building":
                lat += dims[1] / 2
            elif kinds[ki] == "car" and side > 0 and rng.random() < 0.3:
                lat = LANE_WIDTH / 2  # standing in the oncoming lane, clear of the ego lane
            jitter = {"car": 0.08, "truck": 0.05, "building": 0.3, "pole": 0.8}[kinds[ki]]
            centre.append([x, self.road_y(x) + side * lat, dims[2] / 2])
            half.append(dims / 2)
            yaw.append(math.atan(self.road_slope(x)) + rng.uniform(-jitter, jitter))
            color.append(rng.uniform(0.15, 0.95, 3))
            kind_idx.append(ki)
        self.box_centre = np.array(centre)
        self.box_half = np.array(half)
        self.box_yaw = np.array(yaw)
        self.box_cos, self.box_sin = np.cos(self.box_yaw), np.sin(self.box_yaw)
        self.box_color = np.array(color)
        self.box_kind = np.array(kind_idx)
        self.box_tex_offset = rng.uniform(0.0, TILE, (n_boxes, 6, 2))  # per face, so faces differ
        self.box_corners = self._corners()

        self.asphalt = np.array([0.42, 0.42, 0.44]) * rng.uniform(0.85, 1.15)
        self.verge = np.array([0.33, 0.40, 0.22]) * rng.uniform(0.8, 1.2, 3)
        self.octave_rot = rng.uniform(0.0, 2 * math.pi, len(OCTAVES))
        self.octave_off = rng.uniform(0.0, TILE, (len(OCTAVES), 2))
        self.tile = self._make_tile(rng)

    # --- road and ego path (closed form in continuous time, so any instant has an exact pose)
    def road_y(self, x):
        return self.A[0] * np.sin(self.k[0] * x + self.phase[0]) + self.A[1] * np.sin(self.k[1] * x + self.phase[1])

    def road_slope(self, x):
        return (self.A[0] * self.k[0] * np.cos(self.k[0] * x + self.phase[0])
                + self.A[1] * self.k[1] * np.cos(self.k[1] * x + self.phase[1]))

    def ego_x(self, t):
        return self.v0 * t - (self.v1 / self.w) * (np.cos(self.w * t + self.pv) - math.cos(self.pv))

    def T_world_ego(self, t: float) -> np.ndarray:
        """Ego pose at time t (frames) [4,4]."""
        x = float(self.ego_x(t))
        T = np.eye(4)
        T[:3, :3] = _rot_z(math.atan(float(self.road_slope(x))))
        T[:3, 3] = (x, float(self.road_y(x)) + EGO_LATERAL, 0.0)
        return T

    def _corners(self) -> np.ndarray:
        """[B,8,3] world corners of every box."""
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
        local = signs[None] * self.box_half[:, None, :]
        c, s = self.box_cos[:, None], self.box_sin[:, None]
        x = c * local[..., 0] - s * local[..., 1]
        y = s * local[..., 0] + c * local[..., 1]
        return np.stack([x, y, local[..., 2]], -1) + self.box_centre[:, None, :]

    @staticmethod
    def _make_tile(rng: np.random.Generator) -> np.ndarray:
        """A periodic band-limited noise tile [TILE,TILE,3] float32 around 0.5 (luminance + slight chroma)."""
        noise = rng.standard_normal((TILE, TILE, 4))
        f = np.fft.fftfreq(TILE)
        gauss = np.exp(-(f[:, None] ** 2 + f[None, :] ** 2) * (2 * math.pi * 2.0) ** 2 / 2)  # sigma 2 texels
        smooth = np.real(np.fft.ifft2(np.fft.fft2(noise, axes=(0, 1)) * gauss[..., None], axes=(0, 1)))
        smooth /= smooth.std(axis=(0, 1), keepdims=True)
        tile = 0.5 + 0.22 * smooth[..., :1] + 0.06 * smooth[..., 1:]
        return np.clip(tile, 0.0, 1.0).astype(np.float32)

    # --- ray casting
    def intersect(self, origin: np.ndarray, d: np.ndarray, rects: list | None) -> tuple[np.ndarray, np.ndarray]:
        """Cast rays from one origin.

        origin [3] world metres; d [3,H,W] world ray directions (any length);
        rects: per box (v0, v1, u0, u1) pixel window the box can occupy, or None to test everywhere;
        a box whose window is empty is skipped.
        Returns t [H,W] of d's dtype (hit = origin + t*d, inf = no hit) and surface id [H,W] int32
        (-1 nothing/sky, 0 ground, 1 + b box b).
        """
        shape = d.shape[1:]
        t_best = np.full(shape, np.inf, dtype=d.dtype)
        hit = np.full(shape, -1, dtype=np.int32)
        with np.errstate(divide="ignore", invalid="ignore"):
            down = d[2] < 0
            t_ground = np.where(down, -origin[2] / np.where(down, d[2], -1.0), np.inf)
            ground = down & (t_ground > 0)
            t_best[ground] = t_ground[ground]
            hit[ground] = 0
            for b in range(len(self.box_centre)):
                if rects is None:
                    win = (slice(None), slice(None))
                else:
                    if rects[b] is None:
                        continue
                    v0, v1, u0, u1 = rects[b]
                    win = (slice(v0, v1), slice(u0, u1))
                dx, dy, dz = d[0][win], d[1][win], d[2][win]
                c, s = self.box_cos[b], self.box_sin[b]
                o = origin - self.box_centre[b]
                ox, oy, oz = c * o[0] + s * o[1], -s * o[0] + c * o[1], o[2]
                lx, ly = c * dx + s * dy, -s * dx + c * dy
                hx, hy, hz = self.box_half[b]
                t1, t2 = (-hx - ox) / lx, (hx - ox) / lx
                tn, tf = np.minimum(t1, t2), np.maximum(t1, t2)
                t1, t2 = (-hy - oy) / ly, (hy - oy) / ly
                tn, tf = np.maximum(tn, np.minimum(t1, t2)), np.minimum(tf, np.maximum(t1, t2))
                t1, t2 = (-hz - oz) / dz, (hz - oz) / dz
                tn, tf = np.maximum(tn, np.minimum(t1, t2)), np.minimum(tf, np.maximum(t1, t2))
                tb = t_best[win]
                closer = (tn <= tf) & (tn > 1e-6) & (tn < tb)
                tb[closer] = tn[closer]
                hit[win][closer] = 1 + b
        return t_best, hit

    def box_windows(self, T_cam_world: np.ndarray, K: np.ndarray, h: int, w: int, near: float = 0.05) -> list:
        """Per box the pixel window (v0, v1, u0, u1) it can cover in this camera, None if not visible."""
        pc = self.box_corners @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]  # [B,8,3]
        out = []
        for b in range(len(pc)):
            z = pc[b, :, 2]
            if np.all(z <= near):
                out.append(None)
                continue
            if np.any(z <= near):  # straddles the camera plane: the projection is unbounded
                out.append((0, h, 0, w))
                continue
            uv = pc[b] @ K.T
            u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
            u0, u1 = max(int(math.floor(u.min())) - 1, 0), min(int(math.ceil(u.max())) + 2, w)
            v0, v1 = max(int(math.floor(v.min())) - 1, 0), min(int(math.ceil(v.max())) + 2, h)
            out.append((v0, v1, u0, u1) if (u0 < u1 and v0 < v1) else None)
        return out

    # --- shading
    def texture(self, a: np.ndarray, b: np.ndarray, offset: np.ndarray | None, footprint: np.ndarray,
                face_rot: float = 0.0) -> np.ndarray:
        """World-anchored multi-octave texture of surface coordinates (a, b) in metres -> [M,3] around 1.

        Octaves finer than the pixel footprint (metres per pixel on the surface) fade to their mean,
        a cheap stand-in for mip-mapping that keeps distant surfaces from aliasing; pixels where an
        octave has faded out entirely skip its lookup.
        """
        acc = np.zeros((a.size, 3), dtype=np.float32)
        gain = 2.2 / sum(amp for _, amp in OCTAVES)
        inv_fp = (1.0 / (2.0 * footprint)).astype(np.float32)
        for i, (size, amp) in enumerate(OCTAVES):
            fade = np.clip(inv_fp * np.float32(size * FEATURE_PER_TILE) - 1.0, 0.0, 1.0)
            sel = np.flatnonzero(fade > 0)
            if sel.size == 0:
                continue
            if sel.size == a.size:  # coarse octaves: everywhere, so skip the gathers
                sel = slice(None)
            rot = self.octave_rot[i] + face_rot
            c, s = math.cos(rot) * TILE / size, math.sin(rot) * TILE / size
            aa, bb = a[sel], b[sel]
            mu = c * aa - s * bb + self.octave_off[i, 0]
            mv = s * aa + c * bb + self.octave_off[i, 1]
            if offset is not None:
                mu += offset[sel, 0]
                mv += offset[sel, 1]
            val = _sample_tile(self.tile, np.mod(mu, TILE), np.mod(mv, TILE))
            val -= 0.5
            val *= (gain * amp) * fade[sel, None]
            acc[sel] += val
        return 1.0 + acc

    def shade(self, origin: np.ndarray, d: np.ndarray, t: np.ndarray, hit: np.ndarray, f_pix: float) -> np.ndarray:
        """Colours [H,W,3] float32 in [0,1] for rays d [3,H,W] from ``origin`` with hits (t, hit) of
        ``intersect``; f_pix = focal length in pixels (sets the texture footprint)."""
        h, w = hit.shape
        hit = hit.reshape(-1)
        t = t.reshape(-1)
        d = d.reshape(3, -1)
        rgb = np.zeros((h * w, 3), dtype=np.float32)

        # Sky: a function of the ray direction only (masked out of every loss anyway).
        i = np.flatnonzero(hit < 0)
        if i.size:
            di = d[:, i]
            elev = np.sqrt(np.clip(di[2] / np.sqrt((di * di).sum(0)), 0.0, 1.0))[:, None]
            rgb[i] = (1 - elev) * np.array([0.78, 0.84, 0.92]) + elev * np.array([0.32, 0.52, 0.85])

        i = np.flatnonzero(hit == 0)
        if i.size:
            ti, di = t[i], d[:, i]
            dn = np.sqrt((di * di).sum(0))
            px, py = origin[0] + ti * di[0], origin[1] + ti * di[1]
            fp = ti * dn / f_pix / np.maximum(-di[2] / dn, 0.05)
            inv_fp = 1.0 / fp
            lat = py - self.road_y(px)
            alat = np.abs(lat)
            on_road = np.clip((LANE_WIDTH + 0.3 - alat) * inv_fp + 0.5, 0.0, 1.0)[:, None]
            col = (on_road * self.asphalt + (1 - on_road) * self.verge) * self.texture(px, py, None, fp)
            # Lane markings with analytic pixel coverage (box filter of the footprint).
            edge = np.clip((0.08 - np.abs(alat - LANE_WIDTH + 0.1)) * inv_fp + 0.5, 0.0, 1.0)
            dash = np.clip((1.5 - np.abs(np.mod(px, 6.0) - 1.5)) * inv_fp + 0.5, 0.0, 1.0)
            centre = np.clip((0.07 - alat) * inv_fp + 0.5, 0.0, 1.0) * dash
            paint = np.maximum(edge, centre)[:, None]
            col = (1 - paint) * col + paint * np.array([0.92, 0.92, 0.88])
            rgb[i] = col * (AMBIENT + (1 - AMBIENT) * SUN[2])

        i = np.flatnonzero(hit > 0)
        if i.size:
            bid = hit[i] - 1
            ti, di = t[i], d[:, i]
            dn = np.sqrt((di * di).sum(0))
            p = origin[:, None] + ti * di - self.box_centre[bid].T  # [3,M] relative to the box centre
            c, s = self.box_cos[bid], self.box_sin[bid]
            lx, ly, lz = c * p[0] + s * p[1], -s * p[0] + c * p[1], p[2]
            hh = self.box_half[bid]
            # The face hit is the one whose bound the hit point lies on.
            axis = np.argmax(np.stack([np.abs(lx) / hh[:, 0], np.abs(ly) / hh[:, 1], np.abs(lz) / hh[:, 2]]), axis=0)
            on_x, on_y, on_z = axis == 0, axis == 1, axis == 2
            coord = np.where(on_x, lx, np.where(on_y, ly, lz))
            positive = coord >= 0
            face = axis * 2 + positive
            fa = np.where(on_x, ly, lx)  # surface coordinates on the face (metres)
            fb = np.where(on_z, ly, lz)
            sgn = np.where(positive, 1.0, -1.0)
            nlx, nly, nz = on_x * sgn, on_y * sgn, on_z * sgn
            nx, ny = c * nlx - s * nly, s * nlx + c * nly
            fp = ti * dn / f_pix / np.maximum(np.abs(nx * di[0] + ny * di[1] + nz * di[2]) / dn, 0.05)
            col = self.box_color[bid] * self.texture(fa, fb, self.box_tex_offset[bid, face], fp)
            lam = AMBIENT + (1 - AMBIENT) * np.maximum(nx * SUN[0] + ny * SUN[1] + nz * SUN[2], 0.0)
            rgb[i] = col * lam[:, None]
        return np.clip(rgb, 0.0, 1.0).reshape(h, w, 3)


class SyntheticWorld:
    """The synthetic world as a ShardSource (see ``pipeline/sources/base.py``).

    scenes            number of scenes (independent layouts)
    frames_per_scene  frames per scene (>= 2); one frame pair per frame
    height, width     image size in pixels (any)
    seed              world seed; with ``split`` it fixes every byte
    split             "train", "val" or "test": disjoint scene layouts for one seed
    lidar_beams       LiDAR beams (elevation channels); None: scaled to the image (``default_lidar``)
    lidar_azimuth_steps  LiDAR firings per revolution; None: scaled to the image (``default_lidar``)
    dense_depth       carry the exact dense depth as the optional ``dense`` member (evaluation truth;
                      training never reads it); None: on for the val and test splits, off for train
    """

    name = "synthetic"
    version = GENERATOR_VERSION

    def __init__(self, scenes: int, frames_per_scene: int, height: int, width: int, seed: int = 0,
                 split: str = "train", lidar_beams: int | None = None, lidar_azimuth_steps: int | None = None,
                 dense_depth: bool | None = None):
        if scenes < 1:
            raise ValueError(f"SyntheticWorld: scenes must be >= 1, got {scenes}")
        if frames_per_scene < 2:
            raise ValueError(f"SyntheticWorld: frames_per_scene must be >= 2 (a frame pair needs two), got {frames_per_scene}")
        if height < 8 or width < 8:
            raise ValueError(f"SyntheticWorld: image size must be at least 8x8, got {height}x{width}")
        if split not in SPLITS:
            raise ValueError(f"SyntheticWorld: split must be one of {sorted(SPLITS)}, got {split!r}")
        self.scenes = int(scenes)
        self.frames_per_scene = int(frames_per_scene)
        self.height = int(height)
        self.width = int(width)
        self.seed = int(seed)
        self.split = split
        beams, steps = default_lidar(self.height, self.width)
        self.lidar_beams = int(beams if lidar_beams is None else lidar_beams)
        self.lidar_azimuth_steps = int(steps if lidar_azimuth_steps is None else lidar_azimuth_steps)
        self.dense_depth = bool(split != "train" if dense_depth is None else dense_depth)
        self.E = rig_extrinsics()
        self.K = rig_intrinsics(self.height, self.width)
        self.T_ego_lidar = lidar_extrinsic()
        self._scene_cache: dict[int, _Scene] = {}
        self._frame_cache: OrderedDict = OrderedDict()

    @property
    def config(self) -> dict:
        """The arguments that determine every byte of the output (recorded as build arguments)."""
        return {"scenes": self.scenes, "frames_per_scene": self.frames_per_scene, "height": self.height,
                "width": self.width, "seed": self.seed, "split": self.split, "lidar_beams": self.lidar_beams,
                "lidar_azimuth_steps": self.lidar_azimuth_steps, "dense_depth": self.dense_depth}

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_scene_cache"] = {}
        state["_frame_cache"] = OrderedDict()
        return state

    # --- ShardSource
    def specs(self) -> list[SyntheticSpec]:
        return [SyntheticSpec(s, f) for s in range(self.scenes) for f in range(self.frames_per_scene)]

    def build(self, spec: SyntheticSpec) -> schema.FramePair:
        return self.render(spec).pair

    # --- world
    def scene_name(self, scene: int) -> str:
        return f"{self.split}_seed{self.seed}_{scene:04d}"

    def scene(self, scene: int) -> _Scene:
        if not (0 <= scene < self.scenes):
            raise ValueError(f"SyntheticWorld: scene index {scene} outside 0..{self.scenes - 1}")
        if scene not in self._scene_cache:
            rng = np.random.default_rng([self.seed, SPLITS[self.split], scene])
            self._scene_cache[scene] = _Scene(rng, self.frames_per_scene)
        return self._scene_cache[scene]

    def source_frame(self, frame: int) -> int:
        return frame - 1 if frame > 0 else 1

    def render(self, spec: SyntheticSpec) -> SyntheticRender:
        """Render one frame pair with its exact ground truth (see SyntheticRender)."""
        if not isinstance(spec, SyntheticSpec):
            raise TypeError(f"SyntheticWorld.render: expected a SyntheticSpec, got {type(spec).__name__}")
        if not (0 <= spec.frame < self.frames_per_scene):
            raise ValueError(f"SyntheticWorld: frame index {spec.frame} outside 0..{self.frames_per_scene - 1}")
        frames = [self._frame(spec.scene, spec.frame), self._frame(spec.scene, self.source_frame(spec.frame))]
        ts = (spec.frame * FRAME_PERIOD_US, self.source_frame(spec.frame) * FRAME_PERIOD_US)
        name = self.scene_name(spec.scene)
        pair = schema.FramePair(
            key=schema.make_key(self.name, name, ts[0]), dataset=self.name, scene=name, timestamps=ts,
            cameras=schema.CAMERA_RINGS["synthetic"], images=np.stack([f["images"] for f in frames]),
            K=np.stack([self.K, self.K]), E=self.E.copy(), T_world_ego=np.stack([f["T_world_ego"] for f in frames]),
            depth_range=DEPTH_RANGE, depth=np.stack([f["lidar_depth"] for f in frames]),
            prior=np.stack([f["prior"] for f in frames]), sky=np.stack([f["sky"] for f in frames]),
            dense=np.stack([np.where(np.isfinite(f["depth"]), f["depth"], 0.0).astype(np.float32) for f in frames])
            if self.dense_depth else None,
            extra={"generator": GENERATOR_VERSION, "seed": self.seed, "split": self.split, "scene_index": spec.scene},
        )
        return SyntheticRender(pair=pair, depth=np.stack([f["depth"] for f in frames]),
                               lidar_points=[f["lidar_points"].copy() for f in frames],
                               T_world_egolidar=np.stack([f["T_world_egolidar"] for f in frames]),
                               T_ego_lidar=self.T_ego_lidar.copy())

    def _frame(self, scene: int, frame: int) -> dict:
        """All per-frame data, cached for the few most recent frames (pairs share frames)."""
        key = (scene, frame)
        if key in self._frame_cache:
            self._frame_cache.move_to_end(key)
            return self._frame_cache[key]
        sc = self.scene(scene)
        T_world_ego = sc.T_world_ego(float(frame))
        h, w = self.height, self.width
        images = np.zeros((len(RIG), h, w, 3), np.uint8)
        depth = np.zeros((len(RIG), h, w), np.float32)
        for n in range(len(RIG)):
            T_world_cam = T_world_ego @ self.E[n]
            rgb, depth[n] = self.render_camera(sc, T_world_cam, self.K[n])
            images[n] = np.round(rgb * 255.0).astype(np.uint8)
        T_world_egolidar = sc.T_world_ego(frame + LIDAR_TIME_OFFSET)
        points = self.lidar_sweep(sc, T_world_egolidar)
        lidar_depth = project_lidar_to_cameras(points, self.T_ego_lidar, T_world_egolidar,
                                               np.stack([T_world_ego] * len(RIG)), self.E, self.K, (h, w))
        rng = np.random.default_rng([self.seed, SPLITS[self.split], scene, frame, 1])
        prior = np.stack([self.prior_from_depth(depth[n], rng) for n in range(len(RIG))])
        out = {"images": images, "depth": depth, "sky": ~np.isfinite(depth), "lidar_depth": lidar_depth,
               "prior": prior, "lidar_points": points, "T_world_ego": T_world_ego,
               "T_world_egolidar": T_world_egolidar}
        self._frame_cache[key] = out
        while len(self._frame_cache) > 4:
            self._frame_cache.popitem(last=False)
        return out

    def render_camera(self, sc: _Scene, T_world_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One image: rgb float32 [H,W,3] in [0,1] and z-depth float32 [H,W] metres (inf = sky)."""
        h, w = self.height, self.width
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        Kinv = np.linalg.inv(K)
        d_cam = np.stack([Kinv[0, 0] * u + Kinv[0, 1] * v + Kinv[0, 2], Kinv[1, 1] * v + Kinv[1, 2], np.ones_like(u)])
        # float32 rays: depth is stored in float32 anyway, and it halves the memory traffic.
        d = np.einsum("ij,jhw->ihw", T_world_cam[:3, :3], d_cam).astype(np.float32)  # camera z = 1: t is z-depth
        origin = T_world_cam[:3, 3]
        rects = sc.box_windows(np.linalg.inv(T_world_cam), K, h, w)
        t, hit = sc.intersect(origin, d, rects)
        rgb = sc.shade(origin, d, t, hit, K[0, 0])
        return rgb, t.astype(np.float32)

    def lidar_sweep(self, sc: _Scene, T_world_egolidar: np.ndarray) -> np.ndarray:
        """Points [P,3] in the LiDAR frame (metres) of one instantaneous sweep; misses and far hits dropped."""
        el = np.radians(np.linspace(LIDAR_ELEVATION_DEG[0], LIDAR_ELEVATION_DEG[1], self.lidar_beams))
        az = np.arange(self.lidar_azimuth_steps) * (2 * math.pi / self.lidar_azimuth_steps)
        d_l = np.stack([np.cos(el)[:, None] * np.cos(az)[None], np.cos(el)[:, None] * np.sin(az)[None],
                        np.broadcast_to(np.sin(el)[:, None], (el.size, az.size))])  # unit, [3,beams,az]
        T_world_lidar = T_world_egolidar @ self.T_ego_lidar
        d_w = np.einsum("ij,jhw->ihw", T_world_lidar[:3, :3], d_l)
        r, _ = sc.intersect(T_world_lidar[:3, 3], d_w, None)
        keep = np.isfinite(r) & (r <= LIDAR_MAX_RANGE)
        return (d_l[:, keep] * r[keep]).T.copy()

    def prior_from_depth(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The "depth world model" stand-in: relative inverse depth in [0,1] [H,W] float32.

        True inverse depth (sky 0) under a random affine map, plus noise (3% of its spread),
        Gaussian blur (sigma ~0.4% of the width), then normalised to [0,1] per image (min-max).  The normalisation removes the
        affine's scale and shift again, which is the point: like Depth Anything's output, the
        prior is only known up to an affine map of inverse depth.
        """
        inv = np.where(np.isfinite(depth), 1.0 / np.maximum(depth, DEPTH_RANGE[0]), 0.0)
        p = rng.uniform(0.5, 2.0) * inv + rng.uniform(0.0, 0.2) * float(inv.max())
        # Noise before the blur: a world model errs smoothly rather than per pixel.
        p = p + rng.normal(0.0, 0.03 * float(p.std()) + 1e-12, p.shape)
        p = cv2.GaussianBlur(p, (0, 0), max(0.5, 0.004 * self.width))
        lo, hi = float(p.min()), float(p.max())
        return ((p - lo) / max(hi - lo, 1e-12)).astype(np.float32)
