"""The synthetic world: determinism, rig, ego motion, exact geometry (warping oracle), sky, prior."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy import stats

from pipeline import schema
from pipeline.sources.synthetic import RIG, SyntheticSpec, SyntheticWorld, rig_extrinsics, rig_intrinsics

H, W = 96, 160


@pytest.fixture(scope="module")
def world():
    return SyntheticWorld(scenes=2, frames_per_scene=3, height=H, width=W, seed=1)


@pytest.fixture(scope="module")
def render(world):
    return world.render(SyntheticSpec(0, 2))


# ----------------------------------------------------------------------------- determinism, specs


def test_same_seed_gives_identical_bytes_and_other_seeds_other_worlds():
    a = SyntheticWorld(scenes=1, frames_per_scene=2, height=32, width=48, seed=5)
    b = SyntheticWorld(scenes=1, frames_per_scene=2, height=32, width=48, seed=5)
    spec = SyntheticSpec(0, 1)
    enc_a, enc_b = schema.encode_sample(a.build(spec)), schema.encode_sample(b.build(spec))
    assert enc_a == enc_b
    other_seed = SyntheticWorld(scenes=1, frames_per_scene=2, height=32, width=48, seed=6)
    other_split = SyntheticWorld(scenes=1, frames_per_scene=2, height=32, width=48, seed=5, split="val")
    for other in (other_seed, other_split):
        pa, po = a.build(spec), other.build(spec)
        assert po.key != pa.key
        assert np.abs(po.images.astype(int) - pa.images.astype(int)).mean() > 5
        assert not np.allclose(po.T_world_ego, pa.T_world_ego)
        assert a.scene(0).box_centre.shape != other.scene(0).box_centre.shape or not np.allclose(
            a.scene(0).box_centre, other.scene(0).box_centre)


def test_specs_and_frame_pair_rule(world):
    specs = world.specs()
    assert specs == [SyntheticSpec(s, f) for s in range(2) for f in range(3)]
    p0 = world.render(SyntheticSpec(1, 0)).pair
    assert p0.timestamps == (0, 100_000)  # t = 0 pairs with the next frame
    p2 = world.render(SyntheticSpec(1, 2)).pair
    assert p2.timestamps == (200_000, 100_000)
    assert "." not in p2.key and p2.key.startswith("synthetic-")
    np.testing.assert_array_equal(p2.T_world_ego[1], world.scene(1).T_world_ego(1.0))
    schema.validate(p2)
    with pytest.raises(ValueError, match="scene index 2"):
        world.build(SyntheticSpec(2, 0))
    with pytest.raises(ValueError, match="frames_per_scene"):
        SyntheticWorld(scenes=1, frames_per_scene=1, height=H, width=W)


# ----------------------------------------------------------------------------- rig


def test_rig_is_a_clockwise_ring_with_overlapping_views():
    E = rig_extrinsics()
    schema.check_ring(E)
    K = rig_intrinsics(H, W)
    fov = [math.degrees(2 * math.atan((W / 2) / K[n, 0, 0])) for n in range(6)]
    np.testing.assert_allclose(fov, [r[3] for r in RIG])
    # Adjacent horizontal fields of view overlap by >= 10 deg, and a point in the middle of the
    # overlap projects into both images.
    yaw = schema.optical_axis_yaw(E)
    for n in range(6):
        m = (n + 1) % 6
        step = (yaw[m] - yaw[n] + math.pi) % (2 * math.pi) - math.pi
        a, b = math.radians(fov[n]) / 2, math.radians(fov[m]) / 2
        lo, hi = abs(step) - b, a  # overlap, as angles from camera n's axis towards camera m
        assert hi - lo >= math.radians(10), f"cameras {n} and {m} overlap by {math.degrees(hi - lo):.1f} deg"
        mid = yaw[n] + math.copysign((lo + hi) / 2, step)
        p_ego = np.array([math.cos(mid) * 20, math.sin(mid) * 20, 1.55, 1.0])
        for c in (n, m):
            pc = np.linalg.inv(E[c]) @ p_ego
            u = K[c, 0, 0] * pc[0] / pc[2] + K[c, 0, 2]
            assert pc[2] > 0 and 0 <= u <= W - 1, f"cameras {n} and {m} do not overlap"
    for R in E[:, :3, :3]:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


# ----------------------------------------------------------------------------- world layout and motion


def test_ego_motion_boxes_and_clearance():
    world = SyntheticWorld(scenes=12, frames_per_scene=30, height=H, width=W, seed=11)
    E = world.E
    counts = []
    for s in range(12):
        sc = world.scene(s)
        counts.append(len(sc.box_centre))
        poses = [sc.T_world_ego(float(t)) for t in range(30)]
        for a, b in zip(poses[:-1], poses[1:]):
            rel = np.linalg.inv(a) @ b
            step = np.linalg.norm(rel[:3, 3])
            dyaw = math.degrees(abs(math.atan2(rel[1, 0], rel[0, 0])))
            assert 0.5 <= step <= 2.0, f"scene {s}: ego moved {step:.2f} m in one frame"
            assert dyaw <= 5.0, f"scene {s}: ego turned {dyaw:.2f} deg in one frame"
        # No camera (or the LiDAR) is ever inside a box: that would render garbage.
        mounts = [T @ E[n] for T in poses for n in range(6)] + [T @ world.T_ego_lidar for T in poses]
        for M in mounts:
            o = M[:3, 3] - sc.box_centre
            lx = sc.box_cos * o[:, 0] + sc.box_sin * o[:, 1]
            ly = -sc.box_sin * o[:, 0] + sc.box_cos * o[:, 1]
            inside = (np.abs(lx) < sc.box_half[:, 0] + 0.3) & (np.abs(ly) < sc.box_half[:, 1] + 0.3) & (
                np.abs(o[:, 2]) < sc.box_half[:, 2])
            assert not inside.any(), f"scene {s}: a sensor is inside box {np.flatnonzero(inside)}"
    assert min(counts) >= 10 and max(counts) <= 40
    kinds = np.concatenate([world.scene(s).box_kind for s in range(12)])
    assert set(kinds.tolist()) == {0, 1, 2, 3}  # cars, trucks, buildings, poles all occur


# ----------------------------------------------------------------------------- exact geometry


def test_dense_depth_back_projects_onto_the_ground_or_a_box_face(world, render):
    r, p = render, render.pair
    sc = world.scene(0)
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    on_surface, total = 0, 0
    for n in range(6):
        z = r.depth[0, n].astype(float)
        ok = np.isfinite(z)
        K = p.K[0, n]
        X = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)[ok]
        T = p.T_world_ego[0] @ p.E[n]
        Xw = X @ T[:3, :3].T + T[:3, 3]
        ground = np.abs(Xw[:, 2]) < 1e-3 * np.maximum(z[ok], 1)
        o = Xw[:, None, :] - sc.box_centre[None]
        lx = sc.box_cos * o[..., 0] + sc.box_sin * o[..., 1]
        ly = -sc.box_sin * o[..., 0] + sc.box_cos * o[..., 1]
        rel = np.maximum.reduce([np.abs(lx) / sc.box_half[:, 0], np.abs(ly) / sc.box_half[:, 1],
                                 np.abs(o[..., 2]) / sc.box_half[:, 2]])
        face = (np.abs(rel - 1.0) < 1e-3).any(axis=1)
        on_surface += np.count_nonzero(ground | face)
        total += X.shape[0]
        # Sky exactly where the ray misses everything, and only above the horizon.
        ray_z = (T[:3, :3] @ np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)]).reshape(3, -1))[2]
        assert not np.any(p.sky[0, n].reshape(-1) & (ray_z < 0))
        np.testing.assert_array_equal(p.sky[0, n], ~np.isfinite(r.depth[0, n]))
    assert on_surface / total > 0.999
    assert 0.05 < p.sky.mean() < 0.6


def _warp_errors(pair, dense, T_perturb=np.eye(4)):
    """Per camera: mean |I_tgt - warp(I_src)| in [0,1] over co-visible pixels, and their share.

    Reference inverse warp: back-project target pixels with the exact depth, move them by
    T_srccam_tgtcam = inv(E) inv(T_world_ego[1]) T_world_ego[0] E (optionally perturbed), project
    with K, sample the source bilinearly (cv2.remap).  Co-visible: lands inside the source image
    and the source's exact depth there agrees within 3% (not occluded).  Pixels are chosen with
    the exact pose so that exact and perturbed errors are averaged over the same set.
    """
    E, T = pair.E, pair.T_world_ego
    h, w = pair.image_size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    errs, shares = [], []
    for n in range(6):
        K, Ks = pair.K[0, n], pair.K[1, n]
        z = dense[0, n].astype(np.float64)
        finite = np.isfinite(z)
        z = np.where(finite, z, 1.0)
        X = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)

        def project(T_sc):
            Xs = X @ T_sc[:3, :3].T + T_sc[:3, 3]
            zs = np.maximum(Xs[..., 2], 1e-6)
            us = Ks[0, 0] * Xs[..., 0] / zs + Ks[0, 2]
            vs = Ks[1, 1] * Xs[..., 1] / zs + Ks[1, 2]
            inside = (Xs[..., 2] > 0.1) & (us >= 0) & (us <= w - 1) & (vs >= 0) & (vs <= h - 1)
            return us.astype(np.float32), vs.astype(np.float32), Xs[..., 2], inside

        T_exact = np.linalg.inv(E[n]) @ np.linalg.inv(T[1]) @ T[0] @ E[n]
        us, vs, zs, inside = project(T_exact)
        d_src = cv2.remap(dense[1, n], us, vs, cv2.INTER_NEAREST)
        covis = finite & inside & (np.abs(d_src - zs) < 0.03 * zs)
        up, vp, _, inside_p = project(np.linalg.inv(E[n]) @ T_perturb @ np.linalg.inv(T[1]) @ T[0] @ E[n])
        m = covis & inside_p
        warped = cv2.remap(pair.images[1, n].astype(np.float32) / 255, up, vp, cv2.INTER_LINEAR)
        err = np.abs(warped - pair.images[0, n].astype(np.float32) / 255).mean(-1)
        errs.append(float(err[m].mean()))
        shares.append(float(m.mean()))
    return np.array(errs), np.array(shares)


def _pose(t=(0.0, 0.0, 0.0), yaw_deg=0.0):
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def test_geometry_oracle_exact_warp_reproduces_the_target(render):
    p = render.pair
    exact, share = _warp_errors(p, render.depth)
    perturbed, _ = _warp_errors(p, render.depth, _pose((0.0, 0.2, 0.0), 0.5))
    assert share.min() > 0.15, f"too few co-visible pixels: {share}"
    # Remaining error: texture resampling at low resolution (forward motion magnifies the source).
    assert exact.mean() < 0.015, exact
    assert exact.mean() < 0.35 * perturbed.mean(), (exact, perturbed)
    assert np.all(exact < 0.7 * perturbed), (exact, perturbed)
    # Sensitive to centimetres: 5 cm of forward motion already shows.
    slightly_off, _ = _warp_errors(p, render.depth, _pose((0.05, 0.0, 0.0)))
    assert exact.mean() < 0.85 * slightly_off.mean(), (exact, slightly_off)


def test_images_are_textured_not_flat(render):
    img = render.pair.images[0].astype(np.float32)
    non_sky = ~render.pair.sky[0]
    grad = np.abs(np.diff(img, axis=2)).mean(-1)  # [N,H,W-1] horizontal gradient, grey levels per pixel
    # On surfaces: flat colours would give ~0 away from edges.
    surface = non_sky[:, :, 1:] & non_sky[:, :, :-1]
    assert np.median(grad[surface]) > 1.0
    assert grad[surface].mean() > 2.0


# ----------------------------------------------------------------------------- prior


def test_prior_is_scale_ambiguous_inverse_depth(render):
    p = render.pair
    assert p.prior.dtype == np.float32 and p.prior.shape == (2, 6, H, W)
    for g in range(2):
        for n in range(6):
            pr = p.prior[g, n]
            assert pr.min() == pytest.approx(0.0, abs=1e-6) and pr.max() == pytest.approx(1.0, abs=1e-6)
            depth = render.depth[g, n]
            inv = np.where(np.isfinite(depth), 1.0 / depth, 0.0)
            rho = stats.spearmanr(pr.ravel(), inv.ravel()).statistic
            assert rho > 0.85, f"frame {g} camera {n}: prior does not follow inverse depth (rho {rho:.3f})"
            # ... but it is not the exact inverse depth under one affine map (blur and noise).
            A = np.stack([inv.ravel(), np.ones(inv.size)], 1)
            resid = pr.ravel() - A @ np.linalg.lstsq(A, pr.ravel(), rcond=None)[0]
            assert np.abs(resid).mean() > 1e-3


def _cross_camera_errors(pair, dense, E):
    """Per adjacent pair (n, n+1) in frame 0: mean |I_n - warp(I_{n+1})| over pixels both see, and their count.

    Same reference warp as above with T_{cam n+1, cam n} = inv(E[n+1]) E[n]: this tests the extrinsics
    directly, which the temporal warp barely sees (they only conjugate the ego motion).
    """
    h, w = pair.image_size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    errs, counts = [], []
    for n in range(6):
        m = (n + 1) % 6
        K, Km = pair.K[0, n], pair.K[0, m]
        z = dense[0, n].astype(np.float64)
        finite = np.isfinite(z)
        z = np.where(finite, z, 1.0)
        X = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
        T = np.linalg.inv(E[m]) @ E[n]
        Xm = X @ T[:3, :3].T + T[:3, 3]
        zm = np.maximum(Xm[..., 2], 1e-6)
        um = (Km[0, 0] * Xm[..., 0] / zm + Km[0, 2]).astype(np.float32)
        vm = (Km[1, 1] * Xm[..., 1] / zm + Km[1, 2]).astype(np.float32)
        inside = finite & (Xm[..., 2] > 0.1) & (um >= 0) & (um <= w - 1) & (vm >= 0) & (vm <= h - 1)
        covis = inside & (np.abs(cv2.remap(dense[0, m], um, vm, cv2.INTER_NEAREST) - Xm[..., 2]) < 0.03 * Xm[..., 2])
        warped = cv2.remap(pair.images[0, m].astype(np.float32) / 255, um, vm, cv2.INTER_LINEAR)
        err = np.abs(warped - pair.images[0, n].astype(np.float32) / 255).mean(-1)
        errs.append(float(err[covis].mean()) if covis.any() else np.inf)
        counts.append(int(covis.sum()))
    return np.array(errs), np.array(counts)


def test_geometry_oracle_adjacent_cameras_agree_on_their_overlap(render):
    p = render.pair
    exact, counts = _cross_camera_errors(p, render.depth, p.E)
    assert counts.min() >= 300, counts  # every adjacent pair shares a view
    assert exact.max() < 0.02, exact
    E_bad = p.E.copy()
    E_bad[2] = _pose(yaw_deg=1.0) @ E_bad[2]  # one camera's mount off by 1 degree
    bad, _ = _cross_camera_errors(p, render.depth, E_bad)
    assert bad[1] > 2 * exact[1] and bad[2] > 2 * exact[2], (exact, bad)


@pytest.mark.parametrize("h,w", [(64, 96), (96, 160), (448, 800)])
def test_default_lidar_is_as_sparse_relative_to_the_pixels_at_any_image_size(h, w):
    """The default LiDAR scales with the image (beams with the height, firings with the width): returns on
    about 1 % of the pixels at every size, as nuScenes' 32-beam LiDAR at 800x448.  Catches the full
    32 x 1024 LiDAR on a small image (36 % of a 64x96 image's pixels: dense supervision)."""
    from pipeline.sources.synthetic import default_lidar

    world = SyntheticWorld(1, 2, h, w, seed=1, split="val")
    assert (world.lidar_beams, world.lidar_azimuth_steps) == default_lidar(h, w)
    density = float((world.build(SyntheticSpec(0, 1)).depth[0] > 0).mean())
    assert 0.006 < density < 0.02, density
