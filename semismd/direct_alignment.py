"""Direct alignment of the rig's ego motion: Gauss-Newton on the photometric error of every camera.

Given the target frame's depth, the ego motion ``T_src_tgt`` that best explains the source frames
is found by minimising, over the six numbers of ONE ego motion, the robust (Huber) grey-level
difference between each target pixel and the source image at its reprojection, summed over all
cameras (each camera's motion is ``P_n = E_n^-1 · T_src_tgt · E_n``, paper §III-C) — the classic
direct visual odometry (LSD-SLAM, DSO; BA-Net and DeepV2D unroll the same step inside a network),
here for a rig.  Coarse to fine (``levels`` image pyramids, 1/8 … 1 at the default 4), ``iters``
damped Gauss-Newton steps per level, from each of several starting motions; the result with the
lowest full-resolution photometric residual wins, per pair.

Used by ``ModelConfig.pose_refine='direct'`` (an OPTION THAT CHANGES THE METHOD): the pose net's
motion is one of the starts and the model's motion is the aligned one.  Why: every pose net of the
paper's form collapsed to one motion for every pair (docs/benchmarks.md), while this alignment,
given the exact depth, recovers the synthetic world's motion to ~1 cm per frame against the 46 cm of
always predicting the mean (and scales with the depth: a depth 1.3x too far gives a translation
1.3x too long, which is what makes the depth's metric scale — from the LiDAR loss — the motion's).

Everything here runs without gradient and in float64 (6x6 normal equations of thousands of rows).

Conventions: ``T_src_tgt`` maps points in the target ego frame to the source ego frame; E = T_ego_cam;
images [B,N,3,H,W] RGB in [0,1]; depth [B,N,H,W] metres; K [B,N,3,3] pixels (pixel centres at
integer coordinates, as ``semismd.geometry``).
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F

from .geometry import axis_angle_to_matrix, backproject, invert_se3, skew, transform_points

__all__ = ["align_ego_motion", "ego_to_camera_jacobian", "forward_starts", "photometric_residual"]

_DT = torch.float64


def forward_starts(B: int, forward: Sequence[float], device=None) -> list[torch.Tensor]:
    """Starting motions for :func:`align_ego_motion`: one [B,4,4] float64 per value, straight along the
    ego's x axis (forward) by that many metres."""
    out = []
    for x in forward:
        T = torch.eye(4, dtype=_DT, device=device).repeat(B, 1, 1)
        T[:, 0, 3] = float(x)
        out.append(T)
    return out


def ego_to_camera_jacobian(E: torch.Tensor) -> torch.Tensor:
    """E [..., 4, 4] = T_ego_cam -> J [..., 6, 6] with ``(w_c, t_c) = J (w, t)`` to first order:
    a small ego motion ``(w, t)`` (rotation vector, translation; ego frame) moves camera n by
    ``w_c = R^T w``, ``t_c = R^T (t + w x p)`` (R, p the camera's rotation and position in the ego)."""
    R, p = E[..., :3, :3], E[..., :3, 3]
    Rt = R.transpose(-1, -2)
    J = torch.zeros(*E.shape[:-2], 6, 6, dtype=E.dtype, device=E.device)
    J[..., :3, :3] = Rt
    J[..., 3:, :3] = -Rt @ skew(p)
    J[..., 3:, 3:] = Rt
    return J


def _gray(img: torch.Tensor) -> torch.Tensor:
    """[M,3,H,W] -> [M,1,H,W] luma (ITU-R 601)."""
    return 0.299 * img[:, 0:1] + 0.587 * img[:, 1:2] + 0.114 * img[:, 2:3]


def _gradients(g: torch.Tensor) -> torch.Tensor:
    """[M,1,h,w] -> [M,2,h,w]: central differences along u (columns) and v (rows), per pixel."""
    gx = F.pad(g[..., :, 2:] - g[..., :, :-2], (1, 1, 0, 0), mode="replicate") * 0.5
    gy = F.pad(g[..., 2:, :] - g[..., :-2, :], (0, 0, 1, 1), mode="replicate") * 0.5
    return torch.cat([gx, gy], 1)


def _eroded(valid: torch.Tensor) -> torch.Tensor:
    """[M,1,h,w] {0,1} -> 1 where the pixel and its 8 neighbours are valid (the gradient's stencil and the
    bilinear sample's four). An all-valid mask comes back all ones (the pool pads with -inf), so no
    shortcut is needed, and none is taken: testing for one would sync the host once per level on a GPU."""
    return 1.0 - F.max_pool2d(1.0 - valid, 3, stride=1, padding=1)


def _scaled_K(K: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """Intrinsics of an image resized by (sx, sy) (area resampling: pixel centres at (u + 0.5) s - 0.5)."""
    Ks = K.clone()
    Ks[:, 0, 0] *= sx
    Ks[:, 1, 1] *= sy
    Ks[:, 0, 2] = (K[:, 0, 2] + 0.5) * sx - 0.5
    Ks[:, 1, 2] = (K[:, 1, 2] + 0.5) * sy - 0.5
    return Ks


def _reproject(P: torch.Tensor, T_cam: torch.Tensor, K_src: torch.Tensor):
    """Target-camera points P [M,3,n] through T_cam [M,4,4] into the source camera: (points [M,3,n],
    u [M,n], v [M,n])."""
    Ps = transform_points(T_cam, P)
    Z = Ps[:, 2].clamp_min(1e-3)
    u = K_src[:, 0, 0, None] * Ps[:, 0] / Z + K_src[:, 0, 2, None]
    v = K_src[:, 1, 1, None] * Ps[:, 1] / Z + K_src[:, 1, 2, None]
    return Ps, u, v


def _sample(img: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """img [M,C,h,w] at pixel coords u, v [M,n] (bilinear) -> ([M,C,n], inside [M,n] bool)."""
    h, w = img.shape[-2:]
    grid = torch.stack([2 * u / (w - 1) - 1, 2 * v / (h - 1) - 1], -1)[:, None]
    out = F.grid_sample(img, grid, align_corners=True, padding_mode="border")[:, :, 0]
    return out, (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)


def _residual(gray_t, gray_s, depth, K_tgt, K_src, E, valid, T_src_tgt) -> torch.Tensor:
    """:func:`photometric_residual` on inputs already grey, float64 and flattened to [B·N, ...]."""
    BN, _, H, W = gray_t.shape
    B = T_src_tgt.shape[0]
    T_cam = (invert_se3(E) @ T_src_tgt[:, None] @ E).reshape(BN, 4, 4)
    Ps, u, v = _reproject(backproject(depth, K_tgt), T_cam, K_src)
    s, inside = _sample(torch.cat([gray_s, valid], 1), u, v)
    ok = (inside & (Ps[:, 2] > 1e-3) & (valid.reshape(BN, -1) > 0.5) & (s[:, 1] > 1 - 1e-6)).to(_DT)
    r = (s[:, 0] - gray_t.reshape(BN, -1)).abs()
    return ((r * ok).sum(-1) / ok.sum(-1).clamp_min(1)).reshape(B, -1).mean(1)


def _flatten(target, source, depth, K_tgt, K_src, E, valid):
    """The inputs of :func:`align_ego_motion` grey, float64 and flattened to [B·N, ...] (E stays
    [B,N,4,4]); ``valid`` None -> every pixel."""
    B, N, _, H, W = target.shape
    valid = torch.ones(B * N, 1, H, W, dtype=_DT, device=target.device) if valid is None else \
        (valid.reshape(B * N, 1, H, W) > 0.5).to(_DT)
    return (_gray(target.reshape(B * N, 3, H, W).to(_DT)), _gray(source.reshape(B * N, 3, H, W).to(_DT)),
            depth.reshape(B * N, 1, H, W).to(_DT), K_tgt.reshape(B * N, 3, 3).to(_DT),
            K_src.reshape(B * N, 3, 3).to(_DT), E.to(_DT), valid)


def photometric_residual(target: torch.Tensor, source: torch.Tensor, depth: torch.Tensor, K_tgt: torch.Tensor,
                         K_src: torch.Tensor, E: torch.Tensor, T_src_tgt: torch.Tensor,
                         valid: torch.Tensor | None = None) -> torch.Tensor:
    """[B]: the mean absolute grey-level difference between the target pixels and the source at
    their reprojection under ``T_src_tgt`` [B,4,4], over the pixels that land inside the source and
    in front of it (and, with ``valid``, that are valid in both frames), averaged over the cameras."""
    with torch.no_grad():
        return _residual(*_flatten(target, source, depth, K_tgt, K_src, E, valid), T_src_tgt.to(_DT))


def _pyramid(gray_t, gray_s, depth, K_tgt, K_src, valid, levels: int) -> list[tuple]:
    """The coarse-to-fine levels of the flattened inputs, built once for every start: per level
    (source intrinsics, the source's grey level / gradient / clean-validity stack, the target's
    points [BN,3,hw], the target's grey level [BN,hw] and validity [BN,hw] bool)."""
    BN, _, H, W = gray_t.shape
    out = []
    for level in reversed(range(levels)):
        s = 2 ** level
        h, w = max(H // s, 2), max(W // s, 2)
        gt = F.interpolate(gray_t, size=(h, w), mode="area") if s > 1 else gray_t
        gs = F.interpolate(gray_s, size=(h, w), mode="area") if s > 1 else gray_s
        d = F.interpolate(depth, size=(h, w), mode="area") if s > 1 else depth
        # a coarse pixel is valid where all of its fine pixels are (the ego body's edge stays out)
        val = (F.interpolate(valid, size=(h, w), mode="area") > 1 - 1e-6).to(_DT) if s > 1 else valid
        Kt, Ks = _scaled_K(K_tgt, w / W, h / H), _scaled_K(K_src, w / W, h / H)
        # grey level, its gradient and where both are clean of invalid pixels (eroded by the gradient's
        # stencil), sampled together; a sample is used only if all four of its neighbours are clean
        src = torch.cat([gs, _gradients(gs), _eroded(val)], 1)
        out.append((Ks, src, backproject(d, Kt), gt.reshape(BN, -1), val.reshape(BN, -1) > 0.5))
    return out


def _align_from(pyramid: list[tuple], E, T0, iters: int, huber: float) -> torch.Tensor:
    """One coarse-to-fine Gauss-Newton run from T0 [B,4,4] over :func:`_pyramid`'s levels."""
    B, N = E.shape[:2]
    BN = B * N
    J_ego = ego_to_camera_jacobian(E)  # [B,N,6,6]
    J_t = J_ego.transpose(-1, -2)
    Einv = invert_se3(E)
    eye6 = torch.eye(6, dtype=_DT, device=T0.device)
    T = T0
    for Ks, src, P, gt, val_t in pyramid:
        for _ in range(iters):
            T_cam = (Einv @ T[:, None] @ E).reshape(BN, 4, 4)
            Ps, u, v = _reproject(P, T_cam, Ks)
            samp, inside = _sample(src, u, v)
            ok = inside & (Ps[:, 2] > 1e-3) & val_t & (samp[:, 3] > 1 - 1e-6)  # valid in the target and at the source
            r = samp[:, 0] - gt  # [BN,n]
            X, Y, Z = Ps[:, 0], Ps[:, 1], Ps[:, 2].clamp_min(1e-3)
            fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]
            gx, gy = samp[:, 1], samp[:, 2]
            # dI/dP through the projection, then dP/d(w_c, t_c) = [-[P]x, I]: dI.(w x P) = w.(P x dI)
            ix, iy = gx * fx / Z, gy * fy / Z
            iz = -(ix * X + iy * Y) / Z
            # d r / d (w_c, t_c) of the camera [BN,n,6]: (P x dI, dI)
            Jc = torch.stack([Y * iz - Z * iy, Z * ix - X * iz, X * iy - Y * ix, ix, iy, iz], -1)
            a = r.abs()
            wgt = ok.to(_DT) * torch.where(a < huber, torch.ones_like(a), huber / a.clamp_min(1e-12))
            # each camera's normal equations [BN,6,6] / [BN,6], then through (w_c, t_c) = J (w, t) into
            # the ego's, summed over the cameras: J^T (Jc^T W Jc) J, the same sum as over the pixels'
            # ego-frame rows (Jc J) but with the 6x6 product once per camera instead of once per pixel
            JcW = Jc * wgt[..., None]
            A_c = (JcW.transpose(1, 2) @ Jc).reshape(B, N, 6, 6)
            g_c = (JcW.transpose(1, 2) @ r[..., None]).reshape(B, N, 6, 1)
            A = (J_t @ A_c @ J_ego).sum(1)  # [B,6,6]
            g = (J_t @ g_c).sum(1)[..., 0]  # [B,6]
            n = wgt.reshape(B, -1).sum(-1).clamp_min(1.0)
            A, g = A / n[:, None, None], g / n[:, None]
            damp = 1e-3 * torch.diagonal(A, dim1=-2, dim2=-1).mean(-1) + 1e-9
            delta = -torch.linalg.solve(A + damp[:, None, None] * eye6, g)
            step = torch.eye(4, dtype=_DT, device=T.device).repeat(B, 1, 1)
            step[:, :3, :3] = axis_angle_to_matrix(delta[:, :3])
            step[:, :3, 3] = delta[:, 3:]
            T = step @ T  # delta acts in the source ego frame: T_cam' = E^-1 exp(delta) T_src_tgt E
    return T


# Eager inside a compiled model (train.compile): under no_grad, a loop of starts x levels x steps with a
# choice per pair; torch.compile would unroll it into one long graph, minutes to build for no gain.
@torch.compiler.disable
def align_ego_motion(target: torch.Tensor, source: torch.Tensor, depth: torch.Tensor, K_tgt: torch.Tensor,
                     K_src: torch.Tensor, E: torch.Tensor, starts: Sequence[torch.Tensor], levels: int = 4,
                     iters: int = 5, huber: float = 0.05, valid: torch.Tensor | None = None,
                     batch_pixels: int = 1 << 18) -> tuple[torch.Tensor, torch.Tensor]:
    """The ego motion T_src_tgt [B,4,4] (float64) that aligns the source frames to the target's.

    target, source [B,N,3,H,W] RGB in [0,1]; depth [B,N,H,W] the target's, metres (sky: any large
    value); K_tgt, K_src [B,N,3,3]; E [B,N,4,4] = T_ego_cam; starts: motions [B,4,4] to start from
    (at least one).  ``levels`` pyramid levels (1/2^(levels-1) ... 1 of the size), ``iters`` Gauss-
    Newton steps each; ``huber`` the robust threshold in grey levels (0..1).  ``valid`` [B,N,H,W]
    (optional; > 0.5 = valid): the pixels that show the scene, the same in both frames (0 on the ego
    vehicle's own body, the ``occ`` mask, which moves with the rig and so pulls the motion towards
    none): a target pixel is read only where it is valid and lands on a valid source pixel.

    Returns (T_src_tgt [B,4,4] float64, its photometric residual [B]): per pair the start whose
    alignment has the lowest ``photometric_residual``.  ``batch_pixels``: how many target pixels
    (B·N·H·W per start) one batched pass may hold: the starts that fit run together (the results are
    the same; at 64x96, 6 cameras, 4 starts, B=1 on a CPU, measured 1.6x faster than one start after
    another); where one start alone is over it (384x640: 1.5 M) they run one at a time, since batching
    them there costs S times the memory (2.2 GiB against 0.7 at 4 starts) and was no faster on a CPU.
    """
    if not starts:
        raise ValueError("align_ego_motion: give at least one start")
    if levels < 1 or iters < 1:
        raise ValueError(f"align_ego_motion: levels and iters must be >= 1, got {levels}, {iters}")
    with torch.no_grad(), torch.autocast(device_type=target.device.type, enabled=False):
        flat = _flatten(target, source, depth, K_tgt, K_src, E, valid)
        # the starts batched, as S·B pairs (start-major: pair s·B + b is start s of pair b), as many at
        # once as fit in ``batch_pixels``: one pass of each operation instead of one per start where
        # the images are small (there the calls' overhead dominates); one at a time where they are not
        S, B = len(starts), E.shape[0]
        per_start = flat[0].numel()  # B·N·H·W
        chunk = max(1, min(S, batch_pixels // max(per_start, 1)))
        pyramid = _pyramid(*flat[:5], flat[6], levels)  # once for every start (its levels repeated below)

        def rep(x: torch.Tensor, k: int) -> torch.Tensor:
            return x if k == 1 else x.repeat(k, *([1] * (x.dim() - 1)))

        Ts, rs = [], []
        for i in range(0, S, chunk):
            k = min(chunk, S - i)
            T0 = torch.cat([T.to(device=target.device, dtype=_DT) for T in starts[i:i + k]])
            T = _align_from([tuple(rep(x, k) for x in level) for level in pyramid], rep(flat[5], k), T0, iters, huber)
            Ts.append(T)
            rs.append(_residual(*(rep(x, k) for x in flat), T))
        T, r = torch.cat(Ts), torch.cat(rs)
        r = torch.where(torch.isfinite(r) & torch.isfinite(T).all(-1).all(-1), r, torch.full_like(r, float("inf")))
        # per pair the lowest residual; on a tie (or when none is finite) the earliest start
        pick = r.reshape(S, B).argmin(0)
        idx = pick * B + torch.arange(B, device=target.device)
        return T[idx], r[idx]
