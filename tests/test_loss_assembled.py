"""The assembled Semi-SMD loss (semismd.losses.SemiSMDLoss), checked against independent truth.

References: the synthetic world's exact dense depth and ego motion (warping the source with them
reproduces the target), a reprojection term written out here with numpy projection, kornia's
``warp_frame_depth`` and scipy's box-filter SSIM, the curvature term written out in numpy, and the
paper's constants typed in this file (lambda_l1 = 0.2 on L1, balance weights 0.5 / 0.5 / 3 / 3,
curvature steps t = 1..3, K = 3 downsampled levels).  Each test names the bugs it exists to catch.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.ndimage import uniform_filter

from semismd import geometry as geo
from semismd import losses as L
from semismd.model import TinySemanticEncoder

torch.set_num_threads(1)

H, W = 64, 96
LEVELS = 4  # the paper: a full-size map and K = 3 downsampled levels


@pytest.fixture(scope="module")
def world():
    """One synthetic frame pair with its exact dense depth (inf sky -> 80 m) and exact camera motion."""
    from pipeline.sources.synthetic import SyntheticSpec, SyntheticWorld

    w = SyntheticWorld(1, 4, H, W, seed=3, split="val", lidar_beams=32, lidar_azimuth_steps=1024)
    r = w.render(SyntheticSpec(0, 2))
    p = r.pair
    f = lambda a, dt=torch.float32: torch.from_numpy(np.ascontiguousarray(a)).to(dt)[None]  # noqa: E731
    batch = {
        "images": f(p.images).permute(0, 1, 2, 5, 3, 4) / 255.0, "K": f(p.K), "E": f(p.E),
        "T_world_ego": f(p.T_world_ego, torch.float64), "depth": f(p.depth)[:, :, :, None],
        "prior": f(p.prior)[:, :, :, None], "sky": f(p.sky)[:, :, :, None], "occ": torch.zeros(1, 6, 1, H, W),
        "has_depth": torch.ones(1, dtype=torch.bool), "has_prior": torch.ones(1, dtype=torch.bool),
        "has_sky": torch.ones(1, dtype=torch.bool), "has_occ": torch.zeros(1, dtype=torch.bool),
        "depth_range": torch.tensor([[0.1, 80.0]]),
    }
    dense = torch.from_numpy(np.where(np.isfinite(r.depth), r.depth, 80.0)).float().clamp(0.1, 80.0)[None, :, :, None]
    T_src_tgt = geo.invert_se3(batch["T_world_ego"][:, 1]) @ batch["T_world_ego"][:, 0]
    T_cam = geo.camera_motion_from_ego(T_src_tgt, batch["E"].double()).float()
    return batch, dense, T_src_tgt.float(), T_cam


def _rep_only(**kw):
    return L.SemiSMDLoss(L.LossConfig(use_depth=False, use_curvature=False, use_semantic=False, **kw))


def _camera_motion(batch, P):
    return geo.camera_motion_from_ego(P.double(), batch["E"].double()).float()


# --------------------------------------------------------------------------------- reprojection

@pytest.mark.parametrize("levels,factor_inverse,factor_pose", [(1, 2.2, 1.4), (LEVELS, 1.8, 1.15)])
def test_exact_depth_and_motion_reproject_far_better_than_the_usual_wiring_bugs(world, levels, factor_inverse,
                                                                                   factor_pose):
    """The assembled reprojection term on exact geometry against the bugs that would still 'train': the
    inverse camera motion and a plausible pose error (30 cm, 1 degree of yaw).  Measured ratios to the
    exact value: full size 3.0, 1.7, 1.7; summed over the four levels 2.4, 1.35, 1.24 (pixels without a
    correspondence add a constant; the coarse levels have a floor: a warped block-mean image is not the
    block mean of the warped image).  The target
    depth warps, never the source's: garbage in the source frame's depth changes nothing, garbage in
    the target's does (consecutive frames' depths are too alike to tell apart by the loss's value)."""
    batch, dense, T_src_tgt, T_cam = world
    loss = _rep_only(num_scales=levels)
    exact = float(loss({"depth": [dense], "T_cam": T_cam}, batch)[1]["reprojection"])
    garbage_src = dense.clone()
    garbage_src[:, 1] = 3.0
    assert float(loss({"depth": [garbage_src], "T_cam": T_cam}, batch)[1]["reprojection"]) == exact
    garbage_tgt = dense.clone()
    garbage_tgt[:, 0] = 3.0
    assert float(loss({"depth": [garbage_tgt], "T_cam": T_cam}, batch)[1]["reprojection"]) > factor_inverse * exact
    inverse = float(loss({"depth": [dense], "T_cam": geo.invert_se3(T_cam)}, batch)[1]["reprojection"])
    assert inverse > factor_inverse * exact, (inverse, exact)
    for daa, dt in (([0.0, 0.0, 0.0], [0.3, 0.0, 0.0]), ([0.0, 0.0, math.radians(1.0)], [0.0, 0.0, 0.0])):
        P = geo.pose_vec_to_mat(torch.tensor([daa]), torch.tensor([dt])) @ T_src_tgt
        bad = float(loss({"depth": [dense], "T_cam": _camera_motion(batch, P)}, batch)[1]["reprojection"])
        assert bad > factor_pose * exact, (daa, dt, bad, exact)


def _ssim_box(x, y):
    """Monodepth2's SSIM with scipy: 3x3 box, 'mirror' = torch reflection padding.  x, y [C,H,W] float64."""
    f = lambda a: uniform_filter(a, size=(1, 3, 3), mode="mirror")  # noqa: E731
    mx, my = f(x), f(y)
    sx, sy, sxy = f(x * x) - mx * mx, f(y * y) - my * my, f(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    return ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sx + sy + c2))


def _reference_level(tgt, src, depth, K, T, tgt_ok, src_ok, l1_weight=0.2):
    """One camera at one level, independently: numpy back-projects every target pixel with the target
    depth, moves it by T (target camera -> source camera) and projects it; OpenCV's remap samples the
    source there (bilinear, replicated border: grid_sample's align_corners=True + border); a pixel is
    valid when the point is in front, lands inside the source between its first and last pixel centres,
    is usable in the target and lands on usable source pixels (the warped 'unusable' fraction < 0.5).
    The error is l1_weight * L1 + (1 - l1_weight) * clip((1 - SSIM) / 2) with scipy's SSIM, of the warped
    source where valid and of the unwarped source elsewhere, over the usable target pixels.
    Returns (sum, count)."""
    import cv2

    h, w = depth.shape[-2:]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    Kn = K.double().numpy()
    rays = np.linalg.inv(Kn) @ np.stack([u.ravel(), v.ravel(), np.ones(h * w)])
    pts = rays * depth.double().numpy().reshape(1, -1)
    Tn = T.double().numpy()
    cam = Tn[:3, :3] @ pts + Tn[:3, 3:]
    pix = Kn @ cam
    z = pix[2]
    us, vs = pix[0] / np.maximum(z, 1e-6), pix[1] / np.maximum(z, 1e-6)
    inside = (z > 1e-3) & (us >= 0) & (us <= w - 1) & (vs >= 0) & (vs <= h - 1)
    mu, mv = us.reshape(h, w).astype(np.float32), vs.reshape(h, w).astype(np.float32)
    remap = lambda img: cv2.remap(img.astype(np.float32), mu, mv, cv2.INTER_LINEAR,  # noqa: E731
                                  borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    s = src.double().numpy()
    warped = np.stack([remap(s[c]) for c in range(3)])
    src_bad = remap(1.0 - src_ok.double().numpy())
    usable = tgt_ok.numpy() > 0.5
    valid = inside.reshape(h, w) & usable & (src_bad < 0.5)
    t = tgt.double().numpy()

    def error(a, b):
        return l1_weight * np.abs(a - b).mean(0) + (1 - l1_weight) * np.clip((1 - _ssim_box(a, b)) / 2, 0, 1).mean(0)

    # pixels without a correspondence count with the error of the unwarped source
    err = np.where(valid, error(t, warped), error(t, s))
    return float(err[usable].sum()), int(usable.sum())


def _block_mean(x, f):
    """x [..., H, W] -> block means of f x f (an independent cv2-free INTER_AREA for integer factors)."""
    if f == 1:
        return x
    *lead, h, w = x.shape
    return x.reshape(*lead, h // f, f, w // f, f).mean(dim=(-1, -3))


def _scaled_K(K, f):
    """Intrinsics of an image of f x f block means: pixel centre u -> (u + 0.5) / f - 0.5."""
    K = K.clone()
    K[..., 0, :] /= f
    K[..., 1, :] /= f
    K[..., 0, 2] += 0.5 / f - 0.5
    K[..., 1, 2] += 0.5 / f - 0.5
    return K


@pytest.mark.parametrize("levels", [1, LEVELS])
def test_reprojection_term_equals_an_independent_computation_at_every_level(world, levels):
    """SemiSMDLoss's reprojection value = the sum over the pyramid's levels of the mean photometric error
    of the independent reference above, on block-mean images and inverse depth, scaled intrinsics and
    masks usable throughout each block.  Catches lambda_l1 applied to SSIM instead of L1, a mask (sky,
    out of view, landing on sky) not applied, the frames swapped, a level missing or at the wrong size."""
    batch, dense, _, _ = world
    # a slightly wrong depth and motion so that the error is not ~0 everywhere
    P = geo.pose_vec_to_mat(torch.tensor([[0.0, 0.01, 0.02]]), torch.tensor([[0.9, 0.1, 0.05]]))
    T_cam = _camera_motion(batch, P)
    depth = dense * (1.0 + 0.2 * torch.sin(torch.arange(W, dtype=torch.float32) / 7.0))
    got = _rep_only(num_scales=levels)({"depth": [depth], "T_cam": T_cam}, batch)[1]["reprojection"]
    ok = 1.0 - batch["sky"][0]  # [G,N,1,H,W]
    ref = 0.0
    for k in range(levels):
        f = 2**k
        total, count = 0.0, 0
        for n in range(6):
            inv = _block_mean(1.0 / depth[0, 0, n], f)
            tgt_ok = -F.max_pool2d(-ok[0, n][None], f)[0, 0] if f > 1 else ok[0, n, 0]
            src_ok = -F.max_pool2d(-ok[1, n][None], f)[0, 0] if f > 1 else ok[1, n, 0]
            s, c = _reference_level(_block_mean(batch["images"][0, 0, n], f), _block_mean(batch["images"][0, 1, n], f),
                                    1.0 / inv, _scaled_K(batch["K"][0, 0, n], f), T_cam[0, n], tgt_ok, src_ok)
            total, count = total + s, count + c
        ref += total / count
    # float32 geometry in the loss, float64 here: coarse levels' coordinates differ by ~1e-4 px
    assert float(got) == pytest.approx(ref, rel=1e-3)


def test_sky_and_ego_body_masks_remove_exactly_their_pixels(world):
    """With L1 alone (so a pixel's error is its own), scrambling the target under the sky mask or under an
    ego-body mask leaves the loss unchanged, while the same scramble without the mask changes it.
    Catches a mask dropped between the batch and the warp, or applied to the wrong frame."""
    batch, dense, _, T_cam = world
    loss = _rep_only(num_scales=1, l1_weight=1.0)
    out = {"depth": [dense], "T_cam": T_cam}
    base = float(loss(out, batch)[1]["reprojection"])
    g = torch.Generator().manual_seed(0)
    sky = batch["sky"][:, 0] > 0.5  # [1,N,1,H,W] target sky
    scrambled = batch["images"].clone()
    noise = torch.rand(scrambled[:, 0].shape, generator=g)
    scrambled[:, 0] = torch.where(sky.expand_as(noise), noise, scrambled[:, 0])
    assert sky.any()
    assert float(loss(out, dict(batch, images=scrambled))[1]["reprojection"]) == pytest.approx(base, rel=1e-6)
    no_sky = dict(batch, images=scrambled, sky=torch.zeros_like(batch["sky"]))
    assert float(loss(out, no_sky)[1]["reprojection"]) > 1.2 * float(loss(out, dict(batch, sky=no_sky["sky"]))[1]["reprojection"])
    # ego body: a block at the bottom of every camera (where a car's bonnet would be)
    occ = torch.zeros(1, 6, 1, H, W)
    occ[..., H - 12:, 20:70] = 1.0
    body = scrambled.clone()
    body[:, 0] = torch.where(occ.bool().expand_as(noise), noise, batch["images"][:, 0])
    masked = dict(batch, images=body, occ=occ, has_occ=torch.ones(1, dtype=torch.bool))
    ref_occ = float(loss(out, dict(batch, occ=occ, has_occ=torch.ones(1, dtype=torch.bool)))[1]["reprojection"])
    assert float(loss(out, masked)[1]["reprojection"]) == pytest.approx(ref_occ, rel=1e-6)
    assert float(loss(out, dict(batch, images=body))[1]["reprojection"]) > 1.05 * base


# -------------------------------------------------------------------------------- sparse depth

def test_depth_pyramid_levels_and_a_perfect_prediction_scores_zero_at_every_level(world):
    """The paper's form: one full-size map, losses on K + 1 levels at H/2^k.  A prediction equal to the
    LiDAR at every return scores zero at every level; one wrong by 10 % everywhere scores exactly
    levels x 0.1 x mean(gt)/D_max-weighted error, computed here from the subsampled LiDAR."""
    batch, dense, _, _ = world
    full = dense.reshape(12, 1, H, W)
    pyr = L.inverse_depth_pyramid(full, LEVELS)
    assert [tuple(p.shape[-2:]) for p in pyr] == [(H >> k, W >> k) for k in range(LEVELS)]
    torch.testing.assert_close(1 / pyr[2], _block_mean(1 / full, 4))
    gt = batch["depth"].reshape(12, 1, H, W)
    perfect = torch.where(gt > 0, gt, full)
    depth_only = L.SemiSMDLoss(L.LossConfig(use_curvature=False, use_reprojection=False, use_semantic=False,
                                            balance=False, weight_depth=1.0, num_scales=LEVELS))
    out = {"depth": [perfect.reshape(1, 2, 6, 1, H, W)]}
    assert float(depth_only(out, batch)[1]["depth"]) == 0.0
    out = {"depth": [(1.1 * perfect).reshape(1, 2, 6, 1, H, W)]}
    expect = 0.0
    for k in range(LEVELS):
        g = gt[..., :: 2**k, :: 2**k]
        v = (g > 0.1) & (g < 80.0)
        expect += float((0.1 * g[v]).mean() / 80.0)
    assert float(depth_only(out, batch)[1]["depth"]) == pytest.approx(expect, rel=1e-5)


def test_sparse_depth_loss_ignores_lidar_returns_on_the_ego_body(world):
    """A LiDAR return on the self-occlusion mask is not scene depth: however wrong the prediction is
    there, the depth term does not change (and it does without the mask)."""
    batch, dense, _, _ = world
    gt = batch["depth"]
    occ = torch.zeros(1, 6, 1, H, W)
    occ[..., H - 16:, :] = 1.0
    assert (gt[:, :, :, :, H - 16:] > 0).any()
    pred = torch.where(gt > 0, gt, dense)
    wrong = pred.clone()
    wrong[..., H - 16:, :] *= 3.0
    cfg = L.LossConfig(use_curvature=False, use_reprojection=False, use_semantic=False, num_scales=LEVELS)
    with_occ = dict(batch, occ=occ, has_occ=torch.ones(1, dtype=torch.bool))
    a = float(L.SemiSMDLoss(cfg)({"depth": [pred]}, with_occ)[1]["depth"])
    b = float(L.SemiSMDLoss(cfg)({"depth": [wrong]}, with_occ)[1]["depth"])
    c = float(L.SemiSMDLoss(cfg)({"depth": [wrong]}, batch)[1]["depth"])
    assert a == b == 0.0 and c > 0.01


# ----------------------------------------------------------------------------------- curvature

def _normalize(x, m):
    """numpy median / mean-absolute-deviation normalisation over the mask (torch's lower median)."""
    v = np.sort(x[m])
    med = v[(len(v) - 1) // 2]
    mad = np.abs(x[m] - med).mean()
    return np.where(m, (x - med) / (mad + 1e-6), 0.0)


def test_curvature_term_is_the_paper_sum_over_levels_and_steps_1_to_3(world):
    """The curvature term = sum over the K + 1 levels and t = 1, 2, 3 of the masked mean |C_t(pred) - C_t(prior)|
    on median/MAD-normalised inverse depth, C_t x = x(y,u) - 2 x(y+t,u+t) + x(y+2t,u+2t), written out in
    numpy.  Catches a changed step range, curvature on depth instead of inverse depth, the mask ignored."""
    batch, dense, _, _ = world
    depth = dense * (1.0 + 0.3 * torch.cos(torch.arange(H, dtype=torch.float32) / 5.0)[:, None])
    loss = L.SemiSMDLoss(L.LossConfig(use_depth=False, use_reprojection=False, use_semantic=False, num_scales=LEVELS))
    got = float(loss({"depth": [depth]}, batch)[1]["curvature"])
    ref = 0.0
    for k in range(LEVELS):
        f = 2**k
        per_level = []
        for g in range(2):
            for n in range(6):
                inv = _block_mean(1.0 / depth[0, g, n, 0], f).double().numpy()
                pr = _block_mean(batch["prior"][0, g, n, 0], f).double().numpy()
                ok = (-F.max_pool2d(-(1.0 - batch["sky"][0, g, n]), f)[0] if f > 1 else 1.0 - batch["sky"][0, g, n, 0])
                m = ok.numpy() > 0.5
                a, b = _normalize(inv, m), _normalize(pr, m)
                h, w = a.shape
                for t in (1, 2, 3):
                    if h <= 2 * t or w <= 2 * t:
                        continue
                    c = lambda x: x[:h - 2 * t, :w - 2 * t] - 2 * x[t:h - t, t:w - t] + x[2 * t:, 2 * t:]  # noqa: E731
                    mm = m[:h - 2 * t, :w - 2 * t] & m[t:h - t, t:w - t] & m[2 * t:, 2 * t:]
                    per_level.append((t, np.abs(c(a) - c(b))[mm].sum(), mm.sum()))
        for t in (1, 2, 3):
            s = sum(x[1] for x in per_level if x[0] == t)
            cnt = sum(x[2] for x in per_level if x[0] == t)
            if cnt:
                ref += s / cnt
    assert got == pytest.approx(ref, rel=1e-4)


# ------------------------------------------------------------------------------------ balance

def test_balanced_gradient_is_the_paper_formula_with_its_constants(world):
    """d L_all / d prediction = 0.5 dL_d + 0.5 |L_d|/|L_curv| dL_curv + 3 |L_d|/|L_rep| dL_rep + 3 |L_d|/|L_seg| dL_seg,
    with every term (and its gradient) computed on its own.  The value identity L_all = 7 |L_d| holds for
    any term values; the gradient does not: it catches a changed lambda, a magnitude not detached (sg), a
    term's gradient scaled twice, or the semantic term's encoder swapped (the project's own stand-in)."""
    batch, dense, _, T_cam = world
    sam = TinySemanticEncoder()

    def grad_of(cfg):
        d = (dense * 1.15).requires_grad_(True)
        total, terms = L.SemiSMDLoss(cfg)({"depth": [d], "T_cam": T_cam}, batch, sam_encoder=sam)
        total.backward()
        return d.grad.clone(), terms

    full, terms = grad_of(L.LossConfig(num_scales=LEVELS))
    parts = {}
    for name in L.LOSS_NAMES:
        on = {f"use_{n}": n == name for n in L.LOSS_NAMES}
        parts[name] = grad_of(L.LossConfig(**on, balance=False, num_scales=LEVELS,
                                           **{f"weight_{name}": 1.0}))
    Ld = float(parts["depth"][1]["depth"])
    expect = 0.5 * parts["depth"][0]
    for name, lam in (("curvature", 0.5), ("reprojection", 3.0), ("semantic", 3.0)):
        expect = expect + lam * Ld / float(parts[name][1][name]) * parts[name][0]
    torch.testing.assert_close(full, expect, rtol=1e-4, atol=1e-8)
    assert float(terms["total"]) == pytest.approx(7.0 * Ld, rel=1e-5)
