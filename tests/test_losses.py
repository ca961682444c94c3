"""semismd.losses against closed forms, scipy, kornia and exact synthetic geometry."""
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from scipy.ndimage import uniform_filter

from semismd import geometry as geo
from semismd import losses as L

torch.set_num_threads(1)


# ----------------------------------------------------------------------------------------- SSIM
def _ssim_scipy(x, y):
    """Monodepth2 SSIM with scipy: 3x3 mean filter, 'mirror' = torch reflection padding (no edge repeat)."""
    f = lambda a: uniform_filter(a, size=(1, 1, 3, 3), mode="mirror")
    mx, my = f(x), f(y)
    sx, sy, sxy = f(x * x) - mx * mx, f(y * y) - my * my, f(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    return ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sx + sy + c2))


def test_ssim_box_matches_scipy_reference_everywhere():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, 16, 21, generator=g, dtype=torch.float64)
    y = (x + 0.2 * torch.rand(2, 3, 16, 21, generator=g, dtype=torch.float64)).clamp(0, 1)
    ref = _ssim_scipy(x.numpy(), y.numpy())
    np.testing.assert_allclose(L.ssim(x, y).numpy(), ref, atol=1e-10)  # borders included
    np.testing.assert_allclose(L.dssim(x, y).numpy(), np.clip((1 - ref) / 2, 0, 1), atol=1e-10)
    assert L.dssim(x, x).abs().max() < 1e-12


def test_ssim_gaussian_window_matches_kornia():
    import kornia
    g = torch.Generator().manual_seed(1)
    x = torch.rand(2, 3, 16, 21, generator=g)
    y = (x * 0.7 + 0.3 * torch.rand(2, 3, 16, 21, generator=g))
    ref = kornia.metrics.ssim(x, y, 3, eps=0.0)
    # same reflect padding, same window: the whole map, float32 rounding tolerance
    assert (L.ssim(x, y, window="gaussian") - ref).abs().max() < 1e-5
    # the box (Monodepth2) window differs from kornia's Gaussian: they must not be confused
    assert (L.ssim(x, y, window="box") - ref).abs().max() > 1e-3


def test_photometric_error_weights_l1_by_lambda():
    x = torch.rand(1, 3, 8, 8, generator=torch.Generator().manual_seed(2))
    y = torch.rand(1, 3, 8, 8, generator=torch.Generator().manual_seed(3))
    l1 = (x - y).abs().mean(1, keepdim=True)
    d = L.dssim(x, y).mean(1, keepdim=True)
    assert torch.allclose(L.photometric_error(x, y, 0.2), 0.2 * l1 + 0.8 * d, atol=1e-7)
    assert torch.allclose(L.photometric_error(x, y, 1.0), l1, atol=1e-7)


# ------------------------------------------------------------------------------- reprojection
def _plane_pair(H=48, W=72):
    """A textured plane seen by two cameras; target made from the source with OpenCV's homography warp."""
    K = torch.tensor([[60.0, 0, (W - 1) / 2], [0, 60.0, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64)[None]
    n = np.array([0.0, -0.15, 1.0])
    n /= np.linalg.norm(n)
    d = 6.0
    aa = np.array([0.0, 0.03, 0.0])
    t = np.array([0.3, 0.0, -0.2])
    R = cv2.Rodrigues(aa)[0]
    Kn = K[0].numpy()
    Hmat = Kn @ (R + np.outer(t, n) / d) @ np.linalg.inv(Kn)
    rng = np.random.default_rng(0)
    src = np.clip(cv2.resize(rng.random((H // 3, W // 3, 3)).astype(np.float32), (W, H),
                             interpolation=cv2.INTER_CUBIC), 0, 1)
    tgt = cv2.warpPerspective(src, Hmat, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)
    rays = np.linalg.inv(Kn) @ geo.pixel_grid(H, W, dtype=torch.float64).numpy()
    depth = torch.from_numpy((d / (n @ rays)).reshape(1, 1, H, W)).float()
    to_t = lambda a: torch.from_numpy(a).permute(2, 0, 1)[None].float()
    return to_t(tgt), to_t(src), depth, K.float(), torch.from_numpy(aa).float(), torch.from_numpy(t).float()


def test_reprojection_exact_plane_far_below_perturbed_pose():
    """On the valid pixels the exact warp matches (OpenCV's homography made the target); the 14 % of
    target pixels that leave the source count with the error of the unwarped source (a constant), so
    the exact loss is 0.054 and the perturbed ones 4.3x, 4.8x and 1.5x that (measured)."""
    tgt, src, depth, K, aa, t = _plane_pair()
    exact, per = L.reprojection_loss(tgt, src, [depth], K, K, geo.pose_vec_to_mat(aa[None], t[None]))
    valid = per[0]["valid"]
    on_valid = (L.photometric_error(tgt, per[0]["warped"]) * valid).sum() / valid.sum()
    assert on_valid < 5e-3  # where the warp has a correspondence it reproduces the target
    unexplained = L.photometric_error(tgt, src)
    assert float(exact) == pytest.approx(float((on_valid * valid.sum() + (unexplained * (1 - valid)).sum())
                                               / valid.numel()), rel=1e-5)
    for (daa, dt), factor in ((([0, 0.02, 0], [0, 0, 0]), 3.0), (([0, 0, 0], [0.15, 0, 0]), 3.0),
                              (([0.01, 0, 0.01], [0, 0.1, 0]), 1.3)):
        bad, _ = L.reprojection_loss(tgt, src, [depth], K, K,
                                     geo.pose_vec_to_mat((aa + torch.tensor(daa))[None], (t + torch.tensor(dt))[None]))
        assert bad > factor * exact, (float(bad), float(exact))


def _synthetic_batch(B=1, H=48, W=80, seed=0):
    from pipeline.sources.synthetic import SyntheticSpec, SyntheticWorld
    world = SyntheticWorld(1, B + 1, H, W, seed=seed, lidar_beams=16, lidar_azimuth_steps=256)
    renders = [world.render(SyntheticSpec(0, b + 1)) for b in range(B)]
    f = lambda a, dt=torch.float32: torch.from_numpy(np.ascontiguousarray(a)).to(dt)
    batch = {
        "images": torch.stack([f(r.pair.images).permute(0, 1, 4, 2, 3) / 255.0 for r in renders]),
        "K": torch.stack([f(r.pair.K) for r in renders]),
        "E": torch.stack([f(r.pair.E) for r in renders]),
        "T_world_ego": torch.stack([f(r.pair.T_world_ego, torch.float64) for r in renders]),
        "depth": torch.stack([f(r.pair.depth)[:, :, None] for r in renders]),
        "prior": torch.stack([f(r.pair.prior)[:, :, None] for r in renders]),
        "sky": torch.stack([f(r.pair.sky)[:, :, None] for r in renders]),
        "occ": torch.zeros(B, 6, 1, H, W),
        "has_depth": torch.ones(B, dtype=torch.bool), "has_prior": torch.ones(B, dtype=torch.bool),
        "has_sky": torch.ones(B, dtype=torch.bool), "has_occ": torch.zeros(B, dtype=torch.bool),
        "depth_range": torch.tensor([[0.1, 80.0]] * B),
    }
    dense = torch.stack([f(r.depth)[:, :, None] for r in renders])  # [B,G,N,1,H,W], inf = sky
    dense = torch.where(torch.isfinite(dense), dense, torch.full_like(dense, 80.0)).clamp(0.1, 80.0)
    T_src_tgt = geo.invert_se3(batch["T_world_ego"][:, 1]) @ batch["T_world_ego"][:, 0]
    T_cam = geo.camera_motion_from_ego(T_src_tgt, batch["E"].double()).float()
    return batch, dense, T_src_tgt.float(), T_cam


def _outputs(dense, T_cam, scales=4):
    B, G, N, _, H, W = dense.shape
    flat = dense.reshape(B * G * N, 1, H, W)
    depth = [torch.nn.functional.interpolate(flat, scale_factor=0.5**s, mode="area").reshape(
        B, G, N, 1, H >> s, W >> s) if s else dense for s in range(scales)]
    return {"depth": depth, "T_cam": T_cam}


def test_reprojection_synthetic_world_exact_depth_and_pose():
    batch, dense, T_src_tgt, T_cam = _synthetic_batch()
    B, G, N, _, H, W = batch["images"].shape
    tgt = batch["images"][:, 0].reshape(N, 3, H, W)
    src = batch["images"][:, 1].reshape(N, 3, H, W)
    K0, K1 = batch["K"][:, 0].reshape(N, 3, 3), batch["K"][:, 1].reshape(N, 3, 3)
    notsky = 1 - batch["sky"]
    depth0 = [dense[:, 0].reshape(N, 1, H, W)]
    args = dict(tgt_mask=notsky[:, 0].reshape(N, 1, H, W), src_mask=notsky[:, 1].reshape(N, 1, H, W))
    exact, per_scale = L.reprojection_loss(tgt, src, depth0, K0, K1, T_cam.reshape(N, 4, 4), **args)
    assert per_scale[0]["valid"].mean() > 0.3
    # perturb the ego motion by 0.3 m forward (a plausible pose-net error) and by 1 degree of yaw
    for daa, dt in (([0, 0, 0], [0.3, 0, 0]), ([0, 0, math.radians(1.0)], [0, 0, 0])):
        P = geo.pose_vec_to_mat(torch.tensor([daa]), torch.tensor([dt])) @ T_src_tgt
        Tb = geo.camera_motion_from_ego(P, batch["E"]).reshape(N, 4, 4)
        bad, _ = L.reprojection_loss(tgt, src, depth0, K0, K1, Tb, **args)
        assert bad > 1.35 * exact, (float(bad), float(exact))  # measured 1.76x and 1.52x


def test_odometry_motion_warps_with_the_batch_ego_motion_not_the_pose_net():
    """``loss.motion='odometry'``: the photometric terms warp with inv(E) @ inv(T_world_ego[1]) @
    T_world_ego[0] @ E, written here in numpy, whatever the pose net said; 'predicted' (the paper)
    warps with the pose net's T_cam.  Catches the frames swapped (inv(T0) @ T1), E on the wrong side,
    or the option not reaching the warp."""
    batch, dense, _, _ = _synthetic_batch(B=2)
    Tw, E = batch["T_world_ego"].numpy(), batch["E"].double().numpy()
    truth = np.stack([[np.linalg.inv(E[b, n]) @ np.linalg.inv(Tw[b, 1]) @ Tw[b, 0] @ E[b, n] for n in range(6)]
                      for b in range(2)])
    np.testing.assert_allclose(L.odometry_camera_motion(batch).double().numpy(), truth, atol=1e-5)
    wrong = geo.camera_motion_from_ego(  # 0.5 m off sideways: what a pose net gets wrong
        geo.pose_vec_to_mat(torch.zeros(2, 3), torch.tensor([[0.0, 0.5, 0.0]] * 2)), batch["E"])
    only = dict(use_depth=False, use_curvature=False, use_semantic=False, balance=False)
    odo = L.SemiSMDLoss(L.LossConfig(**only, motion="odometry"))
    pred = L.SemiSMDLoss(L.LossConfig(**only))
    at_truth = float(pred(_outputs(dense, torch.from_numpy(truth).float()), batch)[1]["reprojection"])
    at_wrong = float(pred(_outputs(dense, wrong), batch)[1]["reprojection"])
    assert at_wrong > 1.3 * at_truth
    assert float(odo(_outputs(dense, wrong), batch)[1]["reprojection"]) == pytest.approx(at_truth, rel=1e-5)
    with pytest.raises(KeyError, match="T_world_ego"):
        odo(_outputs(dense, wrong), {k: v for k, v in batch.items() if k != "T_world_ego"})
    with pytest.raises(ValueError, match="motion"):
        L.LossConfig(motion="gps")


# ---------------------------------------------------------------------------------- curvature
def test_curvature_operator_closed_form():
    # x(y,u) = (y+u)^2: along the diagonal s = y+u steps by 2t, so C_t = 2 (2t)^2 = 8 t^2 everywhere
    yy, uu = torch.meshgrid(torch.arange(12.0), torch.arange(15.0), indexing="ij")
    x = ((yy + uu) ** 2)[None, None]
    for t in (1, 2, 3):
        c = L.curvature(x, t)
        assert c.shape == (1, 1, 12 - 2 * t, 15 - 2 * t)
        assert torch.allclose(c, torch.full_like(c, 8.0 * t * t))


def _smooth_prior(H=40, W=56, seed=0):
    rng = np.random.default_rng(seed)
    p = cv2.resize(rng.random((6, 8)).astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC)
    p = (p - p.min()) / (p.max() - p.min())
    return torch.from_numpy(p)[None, None].repeat(2, 1, 1, 1) * torch.tensor([1.0, 0.8]).reshape(2, 1, 1, 1)


def test_curvature_loss_zero_for_affine_prior_and_positive_otherwise():
    prior = _smooth_prior()
    mask = torch.ones_like(prior)
    mask[:, :, :8] = 0  # "sky"
    inv_depth = 0.37 * prior + 0.05                    # a positive-scale affine map of the prior
    depth = 1.0 / inv_depth
    preds = [depth, torch.nn.functional.interpolate(depth, scale_factor=0.5, mode="area")]
    zero = L.curvature_loss(preds[:1], prior, mask)
    assert zero < 1e-4
    # invariance to an affine change of the prior itself
    assert L.curvature_loss(preds[:1], 5.0 * prior + 2.0, mask) < 1e-4
    # garbage under the mask does not matter
    junk = depth.clone()
    junk[:, :, :6] = torch.rand_like(junk[:, :, :6]) * 50 + 1
    assert L.curvature_loss([junk], prior, mask) < 1e-4
    # but a different shape (a bump) does, and so does garbage outside the mask
    bumped = prior + 0.3 * torch.exp(-((torch.arange(56.0) - 30) ** 2) / 20.0)
    assert L.curvature_loss([1.0 / (0.37 * bumped + 0.05)], prior, mask) > 1e-2
    assert L.curvature_loss([junk], prior, torch.ones_like(mask)) > 1e-2


def test_normalize_median_mad_closed_form():
    x = torch.tensor([1.0, 2.0, 3.0, 10.0, 100.0]).reshape(1, 1, 1, 5)
    m = torch.tensor([1.0, 1.0, 1.0, 1.0, 0.0]).reshape(1, 1, 1, 5)
    # masked values 1,2,3,10: torch's (lower) median = 2, MAD = (1+0+1+8)/4 = 2.5
    out = L.normalize_median_mad(x, m, eps=0.0)
    assert torch.allclose(out, torch.tensor([-0.4, 0.0, 0.4, 3.2, 0.0]).reshape(1, 1, 1, 5))


# ------------------------------------------------------------------------------- sparse depth
def test_sparse_depth_loss_hand_computed():
    gt = torch.zeros(2, 1, 4, 4)
    gt[0, 0, 0, 0] = 10.0
    gt[0, 0, 1, 1] = 20.0
    gt[1, 0, 2, 2] = 100.0   # beyond D_max of image 1 (80): ignored
    gt[1, 0, 3, 3] = 40.0
    pred = torch.full((2, 1, 4, 4), 30.0)
    rng = torch.tensor([[0.1, 50.0], [0.1, 80.0]])
    # valid: |10-30|/50, |20-30|/50, |40-30|/80 -> mean of (0.4, 0.2, 0.125)
    expected = (0.4 + 0.2 + 0.125) / 3
    assert L.sparse_depth_loss([pred], gt, rng).item() == pytest.approx(expected, rel=1e-6)
    # two scales: the half-res constant prediction upsamples to the same constant -> doubled
    assert L.sparse_depth_loss([pred, pred[..., ::2, ::2]], gt, rng).item() == pytest.approx(2 * expected, rel=1e-6)


# ---------------------------------------------------------------------------------- balancing
def test_balance_gradients_scale_with_depth_loss_and_sg_blocks():
    def run(scale_d):
        th_d = torch.tensor(2.0, requires_grad=True)
        th_c = torch.tensor(0.5, requires_grad=True)
        th_r = torch.tensor(-1.5, requires_grad=True)
        losses = {"depth": scale_d * th_d**2, "curvature": 3.0 * th_c**2, "reprojection": th_r**4}
        total, used = L.balance_losses(losses, {"depth": 0.5, "curvature": 0.5, "reprojection": 3.0})
        total.backward()
        return th_d.grad, th_c.grad, th_r.grad, used, total
    gd1, gc1, gr1, used1, tot1 = run(1.0)
    gd2, gc2, gr2, used2, tot2 = run(2.0)
    Ld, Lc, Lr = 4.0, 0.75, 1.5**4
    # closed forms: d/dth_c [0.5 * sg(Ld)/sg(Lc) * Lc] = 0.5 * Ld/Lc * 6 th_c
    assert gc1.item() == pytest.approx(0.5 * Ld / Lc * 6 * 0.5, rel=1e-6)
    assert gr1.item() == pytest.approx(3.0 * Ld / Lr * 4 * (-1.5) ** 3, rel=1e-6)
    # doubling L_d doubles every balanced term's gradient
    assert gc2.item() == pytest.approx(2 * gc1.item(), rel=1e-6)
    assert gr2.item() == pytest.approx(2 * gr1.item(), rel=1e-6)
    # the depth parameter gets only lambda_1 dL_d: nothing through the sg(|L_d|) factors
    assert gd1.item() == pytest.approx(0.5 * 2 * 2.0, rel=1e-6)
    assert gd2.item() == pytest.approx(0.5 * 2 * 2 * 2.0, rel=1e-6)
    # value: 0.5 Ld + 0.5 Ld + 3 Ld
    assert tot1.item() == pytest.approx(4.0 * Ld, rel=1e-6)
    assert used1["curvature"].item() == pytest.approx(0.5 * Ld / Lc, rel=1e-6)


def test_balance_anchor_is_one_without_depth():
    th = torch.tensor(3.0, requires_grad=True)
    total, used = L.balance_losses({"curvature": th**2}, {"curvature": 0.5})
    total.backward()
    assert total.item() == pytest.approx(0.5)
    assert th.grad.item() == pytest.approx(0.5 / 9.0 * 6.0)


def test_running_balance_divides_by_running_means_written_out_in_numpy():
    """balance_momentum m: the multiplier of term i at step k is lambda_i r_d / r_i with
    r <- m r + (1 - m) |L| (started at the first step's values), here recomputed in numpy over a
    sequence whose ratio swings 10x from step to step; m = 0 is the paper's per-batch ratio.  Catches
    the running means not updated, updated before use with the wrong weight, or the anchor left raw."""
    seq = [(0.2, 0.05), (0.05, 0.5), (0.3, 0.02), (0.1, 0.2), (0.02, 0.4)]  # (|L_d|, |L_rep|) per step
    for m in (0.0, 0.9):
        loss_fn = L.SemiSMDLoss(L.LossConfig(balance_momentum=m))
        r_d = r_r = None
        for d, rep in seq:
            mags = loss_fn._magnitudes({"depth": torch.tensor(d), "reprojection": torch.tensor(rep)})
            r_d = d if r_d is None else m * r_d + (1 - m) * d
            r_r = rep if r_r is None else m * r_r + (1 - m) * rep
            _, used = L.balance_losses({"depth": torch.tensor(d), "reprojection": torch.tensor(rep)},
                                       {"depth": 0.5, "reprojection": 3.0}, magnitudes=mags)
            expect = 3.0 * (d / rep if m == 0 else r_d / r_r)
            assert used["reprojection"].item() == pytest.approx(expect, rel=1e-5), (m, d, rep)
            assert used["depth"].item() == 0.5


def test_running_balance_state_survives_a_resume():
    """state_dict / load_state_dict: a loss object rebuilt from the saved state gives the next step the
    same multipliers as the one that went on (a resumed run must not restart its running means)."""
    steps = [(0.2, 0.05), (0.05, 0.5), (0.3, 0.02)]
    a = L.SemiSMDLoss(L.LossConfig(balance_momentum=0.95))
    for d, rep in steps[:2]:
        a._magnitudes({"depth": torch.tensor(d), "reprojection": torch.tensor(rep)})
    b = L.SemiSMDLoss(L.LossConfig(balance_momentum=0.95))
    b.load_state_dict(a.state_dict())
    assert set(b.state_dict()) == {"depth", "reprojection"}
    d, rep = steps[2]
    ma = a._magnitudes({"depth": torch.tensor(d), "reprojection": torch.tensor(rep)})
    mb = b._magnitudes({"depth": torch.tensor(d), "reprojection": torch.tensor(rep)})
    for k in ma:
        assert ma[k].item() == pytest.approx(mb[k].item(), rel=1e-6)
    with pytest.raises(ValueError, match="balance_momentum"):
        L.LossConfig(balance_momentum=1.0)


# ------------------------------------------------------------------------------ SemiSMDLoss
def test_semismd_loss_full_terms_gradients_and_semantic_frozen():
    torch.manual_seed(0)
    batch, dense, _, T_cam = _synthetic_batch(B=1)
    out = _outputs(dense * 1.1, T_cam)           # a slightly wrong depth so every loss is non-trivial
    for d in out["depth"]:
        d.requires_grad_(True)
    aa = torch.zeros(1, 6, 3, requires_grad=True)
    out["T_cam"] = geo.pose_vec_to_mat(aa, torch.zeros(1, 6, 3)) @ T_cam
    from semismd.model import TinySemanticEncoder

    enc = TinySemanticEncoder()  # the project's own small frozen encoder (MobileSAM's contract)
    loss_fn = L.SemiSMDLoss(L.LossConfig())
    total, terms = loss_fn(out, batch, sam_encoder=enc)
    for k in L.LOSS_NAMES:
        assert k in terms and f"weight/{k}" in terms and float(terms[k]) > 0
    assert terms["skipped"] == [] and terms["disabled"] == []
    # balanced total = (0.5 + 0.5 + 3 + 3) |L_d|
    assert total.item() == pytest.approx(7.0 * terms["depth"].item(), rel=1e-5)
    total.backward()
    assert all(d.grad is not None and d.grad.abs().sum() > 0 for d in out["depth"])
    assert aa.grad.abs().sum() > 0
    assert all(p.grad is None for p in enc.parameters())
    # semantic loss alone also reaches the pose through the warp
    aa.grad = None
    out2 = dict(out, T_cam=geo.pose_vec_to_mat(aa, torch.zeros(1, 6, 3)) @ T_cam)
    only_sem = L.SemiSMDLoss(L.LossConfig(use_depth=False, use_curvature=False, use_reprojection=False))
    t2, terms2 = only_sem(out2, batch, sam_encoder=enc)
    t2.backward()
    assert aa.grad.abs().sum() > 0
    assert terms2["disabled"] == ["depth", "curvature", "reprojection"]
    assert t2.item() == pytest.approx(3.0)   # anchor 1 when L_d is off: lambda_4 * 1
    # a trainable encoder is refused
    enc.patch.weight.requires_grad_(True)
    with pytest.raises(ValueError, match="frozen"):
        only_sem(out2, batch, sam_encoder=enc)
    with pytest.raises(ValueError, match="sam_encoder"):
        only_sem(out2, batch)


def test_semismd_loss_skips_absent_inputs_and_partial_batches():
    batch, dense, _, T_cam = _synthetic_batch(B=2)
    out = _outputs(dense * 0.9, T_cam)
    cfg = L.LossConfig(use_semantic=False, use_reprojection=False)
    # sample 1 without LiDAR or prior, but with junk in the tensors: must be ignored
    b = dict(batch)
    b["has_depth"] = torch.tensor([True, False])
    b["has_prior"] = torch.tensor([True, False])
    b["depth"] = batch["depth"].clone()
    b["depth"][1] = 5.0
    b["prior"] = batch["prior"].clone()
    b["prior"][1] = torch.rand_like(b["prior"][1])
    _, terms = L.SemiSMDLoss(cfg)(out, b)
    single = {k: (v[:1] if torch.is_tensor(v) else v) for k, v in batch.items()}
    out1 = {"depth": [d[:1] for d in out["depth"]], "T_cam": T_cam[:1]}
    _, terms1 = L.SemiSMDLoss(cfg)(out1, single)
    assert terms["depth"].item() == pytest.approx(terms1["depth"].item(), rel=1e-6)
    assert terms["curvature"].item() == pytest.approx(terms1["curvature"].item(), rel=1e-6)
    # all absent: reported as skipped, not zero; the total still backpropagates
    b["has_depth"] = torch.tensor([False, False])
    b["has_prior"] = torch.tensor([False, False])
    for d in out["depth"]:
        d.requires_grad_(True)
    total, terms = L.SemiSMDLoss(cfg)(out, b)
    assert terms["skipped"] == ["depth", "curvature"]
    assert "depth" not in terms and "curvature" not in terms
    total.backward()
    # switches: reprojection alone, with no depth -> anchor 1 and depth reported skipped
    cfg2 = L.LossConfig(use_semantic=False, use_curvature=False)
    total, terms = L.SemiSMDLoss(cfg2)(out, b)
    assert set(terms["skipped"]) == {"depth"} and terms["disabled"] == ["curvature", "semantic"]
    assert total.item() == pytest.approx(3.0, rel=1e-6) and terms["anchor"].item() == 1.0
    # a batch without the has_* flags is a broken batch, not an absent input
    del b["has_depth"]
    with pytest.raises(KeyError, match="has_depth"):
        L.SemiSMDLoss(cfg2)(out, b)


def test_semismd_loss_bf16_outputs_under_autocast_give_fp32():
    batch, dense, _, T_cam = _synthetic_batch(B=1)
    out = _outputs(dense.bfloat16(), T_cam.bfloat16())
    assert out["depth"][1].dtype == torch.bfloat16
    # reference: the same bf16 values, upcast before the loss, no autocast
    ref_out = {"depth": [d.float() for d in out["depth"]], "T_cam": out["T_cam"].float()}
    _, ref_terms = L.SemiSMDLoss(L.LossConfig(use_semantic=False))(ref_out, batch)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        total, terms = L.SemiSMDLoss(L.LossConfig(use_semantic=False))(out, batch)
    assert total.dtype == torch.float32 and torch.isfinite(total)
    # if any loss arithmetic ran in bf16 under autocast (e.g. the warp's matmuls) these would drift
    for k in ("depth", "curvature", "reprojection"):
        assert terms[k].dtype == torch.float32
        assert terms[k].item() == pytest.approx(ref_terms[k].item(), rel=1e-5), k


def test_loss_config_validation():
    with pytest.raises(ValueError, match="l1_weight"):
        L.LossConfig(l1_weight=1.5)
    with pytest.raises(ValueError, match="weight_semantic"):
        L.LossConfig(weight_semantic=-1)
    with pytest.raises(ValueError, match="switched off"):
        L.LossConfig(use_depth=False, use_curvature=False, use_reprojection=False, use_semantic=False)
    with pytest.raises(ValueError, match="num_scales"):
        L.LossConfig(num_scales=0)
    with pytest.raises(ValueError, match="use_depth"):
        L.LossConfig(use_depth="yes")


# ------------------------------------------------------------------- semantic loss (issue 14)
class _Counting:
    """A frozen SAM stand-in that counts the images it encodes."""

    def __init__(self, enc):
        self.enc, self.images = enc, 0

    def __call__(self, x):
        self.images += x.shape[0]
        return self.enc(x)


def _sam_outputs(enc, batch, dense, T_cam):
    B, G, N, _, H, W = batch["images"].shape
    out = _outputs(dense, T_cam, scales=1)  # the paper's one full-size map
    with torch.no_grad():  # as SemiSMD.forward computes them for the adapter
        f = enc(batch["images"].reshape(B * G * N, 3, H, W))
    out["sam"] = f.reshape(B, G, N, *f.shape[1:])
    return out


_ONLY_SEMANTIC = dict(use_depth=False, use_curvature=False, use_reprojection=False)


def test_semantic_loss_reuses_the_forward_target_features():
    """With outputs['sam'] the encoder runs once per camera (the warped source), not three times
    (target, unwarped source, warped source), and gives the value of computing the frames'
    features itself; the target's must be frame 0's."""
    from semismd.model.sam import TinySemanticEncoder

    batch, dense, _, T_cam = _synthetic_batch(B=1)
    enc = TinySemanticEncoder()
    out = _sam_outputs(enc, batch, dense * 1.1, T_cam)
    loss_fn = L.SemiSMDLoss(L.LossConfig(**_ONLY_SEMANTIC, balance=False))
    reuse = _Counting(enc)
    _, t_reuse = loss_fn(out, batch, reuse)
    fresh = _Counting(enc)
    _, t_fresh = loss_fn({k: v for k, v in out.items() if k != "sam"}, batch, fresh)
    assert reuse.images == 6 and fresh.images == 18
    assert float(t_reuse["semantic"]) > 0
    assert float(t_reuse["semantic"]) == pytest.approx(float(t_fresh["semantic"]), rel=1e-5)
    swapped = dict(out, sam=out["sam"][:, [1, 0]])  # the source frame's features in place of the target's
    _, t_swapped = loss_fn(swapped, batch, enc)
    assert abs(float(t_swapped["semantic"]) - float(t_reuse["semantic"])) > 0.05 * float(t_reuse["semantic"])
    with pytest.raises(ValueError, match=r"outputs\['sam'\]"):
        loss_fn(dict(out, sam=out["sam"][:, 0]), batch, enc)


def test_semantic_loss_mask_is_applied_to_the_features():
    """The stand-in has no context across cells, so: an invalid region whose warped pixels are
    wrong does not count through the warp (they are replaced by the target's, also inside partly
    valid cells) but with the unwarped source's features; with an unwarped source equal to the
    target it costs nothing, and the L1 is a mean over the usable cells (half of them unusable
    doubles it)."""
    from semismd.model.sam import TinySemanticEncoder

    enc = TinySemanticEncoder()
    g = torch.Generator().manual_seed(0)
    H, W = 48, 96  # resized 64 x 128 px: 4 x 8 content cells of 12 x 12 image px
    tgt = torch.rand(1, 3, H, W, generator=g)
    with torch.no_grad():
        f_tgt = enc(tgt)
    valid = torch.ones(1, 1, H, W)
    warped = tgt.clone()
    warped[..., :18, :30] = torch.rand(1, 3, 18, 30, generator=g)  # 1.5 x 2.5 cells of wrong pixels
    bad = valid.clone()
    bad[..., :18, :30] = 0
    assert float(L.semantic_loss(f_tgt, warped, valid, enc, tgt, f_src=f_tgt)) > 0.01
    assert float(L.semantic_loss(f_tgt, warped, bad, enc, tgt, f_src=f_tgt)) == 0.0
    # wrong pixels in the right half only; the left half (4 of the 8 cell columns) unusable
    warped = tgt.clone()
    warped[..., :, 72:] = torch.rand(1, 3, H, 24, generator=g)
    half = valid.clone()
    half[..., :, :48] = 0
    full_mean = float(L.semantic_loss(f_tgt, warped, valid, enc, tgt, f_src=f_tgt))
    half_mean = float(L.semantic_loss(f_tgt, warped, half, enc, tgt, f_src=f_tgt, usable=half))
    assert half_mean == pytest.approx(2.0 * full_mean, rel=1e-3)


def test_semantic_loss_counts_cells_without_correspondence_with_the_unwarped_source():
    """Issue 18: a motion that takes every pixel out of view used to score 0 (cells weighted by
    their valid fraction only), the minimum.  Now an empty view scores the unwarped comparison
    exactly, computed here on the stand-in's cells by hand (its 16-px cells do not overlap), and a
    half-empty view the area-weighted mix of the two."""
    from semismd.model.sam import TinySemanticEncoder, sam_content_grid

    enc = TinySemanticEncoder()
    g = torch.Generator().manual_seed(1)
    H, W = 48, 96
    tgt, src = torch.rand(1, 3, H, W, generator=g), torch.rand(1, 3, H, W, generator=g)
    warped = torch.rand(1, 3, H, W, generator=g)
    with torch.no_grad():
        f_tgt, f_src, f_warp = enc(tgt), enc(src), enc(warped)
    hg, wg = sam_content_grid(H, W, f_tgt.shape[-1])
    d_src = (f_tgt - f_src).abs().mean(1)[..., :hg, :wg]  # [1,hg,wg] per-cell unwarped error
    d_warp = (f_tgt - f_warp).abs().mean(1)[..., :hg, :wg]
    empty = torch.zeros(1, 1, H, W)
    got = float(L.semantic_loss(f_tgt, warped, empty, enc, tgt, f_src=f_src))
    assert got == pytest.approx(float(d_src.mean()), rel=1e-5) and got > 0.05
    left = torch.zeros(1, 1, H, W)
    left[..., :48] = 1  # cell columns 0-3 valid
    got = float(L.semantic_loss(f_tgt, warped, left, enc, tgt, f_src=f_src))
    # the valid half's cells see the warped pixels there and the target's elsewhere: with no
    # context between cells, exactly the warped image's features in columns 0-3
    expect = (d_warp[..., :4].sum() + d_src[..., 4:].sum()) / (hg * wg)
    assert got == pytest.approx(float(expect), rel=1e-2)  # 0.15 % off: the resize blurs the mask's edge
    # the same through the feature-space option: sampling at zero motion returns the source's
    # cells, so an out-of-view motion and the identity both score the unwarped comparison
    K = torch.tensor([[[48.0, 0, 47.5], [0, 48.0, 23.5], [0, 0, 1]]])
    depth = torch.full((1, 1, H, W), 10.0)
    far = torch.eye(4)[None].clone()
    far[0, 1, 3] = 1e3  # everything out of view
    ones = torch.ones(1, 1, H, W)
    out = float(L.semantic_feature_loss(f_tgt, f_src, depth, K, K, far, ones))
    assert out == pytest.approx(float(d_src.mean()), rel=1e-5)


def test_semantic_loss_is_smallest_at_the_true_pose_of_the_synthetic_world():
    """The synthetic world's exact depth and ego motion: perturbing the motion by 0.3 m or 1 degree
    of yaw raises the semantic loss well above its value at the truth."""
    from semismd.model.sam import TinySemanticEncoder

    batch, dense, T_src_tgt, T_cam = _synthetic_batch(B=1, H=96, W=160)
    enc = TinySemanticEncoder(input_size=256)  # 16 x 16 grid: cells of 10 image px
    loss_fn = L.SemiSMDLoss(L.LossConfig(**_ONLY_SEMANTIC, balance=False))
    out = _sam_outputs(enc, batch, dense, T_cam)
    exact = float(loss_fn(out, batch, enc)[1]["semantic"])
    for daa, dt in (([0, 0, 0], [0.3, 0, 0]), ([0, 0, math.radians(1.0)], [0, 0, 0])):
        P = geo.pose_vec_to_mat(torch.tensor([daa]), torch.tensor([dt])) @ T_src_tgt
        Tb = geo.camera_motion_from_ego(P, batch["E"])
        bad = float(loss_fn(dict(out, T_cam=Tb), batch, enc)[1]["semantic"])
        # measured 1.74x and 1.53x (2.7x and 2.3x before issue 18, when the truth's out-of-view border
        # cells carried no weight; now they count with the unwarped comparison, as in reprojection)
        assert bad > 1.35 * exact, (daa, dt, bad, exact)
    # taking most pixels out of view is no way out: cells without a valid pixel count with the
    # unwarped comparison, so a motion of 50 m (back, or sideways) scores well above the truth
    # (measured 2.44x and 2.75x; 1.5x and 11x before issue 18, when such cells carried no weight)
    for dt in ([0, 0, -50.0], [0, -50.0, 0]):
        P = geo.pose_vec_to_mat(torch.zeros(1, 3), torch.tensor([dt])) @ T_src_tgt
        bad = float(loss_fn(dict(out, T_cam=geo.camera_motion_from_ego(P, batch["E"])), batch, enc)[1]["semantic"])
        assert bad > 2.0 * exact, (dt, bad, exact)


def test_semantic_feature_warp_on_the_sam_grid_closed_form():
    """A fronto-parallel plane at 10 m seen after a sideways move: every pixel shifts by
    fx·tx/Z.  For a shift of exactly two SAM cells (24 image px at 96 px wide) the stand-in's
    source features are its target features moved by two cells, so warping them on the grid
    (cell intrinsics, cell depth) must give the target's exactly where they land inside; a
    tenth of a cell off, or the opposite direction, must not."""
    from semismd.model.sam import TinySemanticEncoder, sam_cell_fraction, sam_content_grid

    enc = TinySemanticEncoder()  # 128 px: 96 px wide -> 8 cells of 12 image px
    g = torch.Generator().manual_seed(0)
    H, W, Z, fx = 48, 96, 10.0, 100.0
    tgt = torch.rand(1, 3, H, W, generator=g)
    src = torch.rand(1, 3, H, W, generator=g)
    src[..., :, : W - 24] = tgt[..., :, 24:]  # target column u is source column u - 24
    with torch.no_grad():
        f_t, f_s = enc(tgt), enc(src)
    K = torch.tensor([[[fx, 0.0, (W - 1) / 2], [0.0, fx, (H - 1) / 2], [0.0, 0.0, 1.0]]])
    depth = torch.full((1, 1, H, W), Z)
    valid = torch.ones(1, 1, H, W)
    valid[..., 78:] = 0  # clear of the last cell column (the target's resize reads past its border there)

    def loss(shift_px):
        T = torch.eye(4)[None].clone()
        T[0, 0, 3] = -shift_px * Z / fx  # u_src = u_tgt + fx·tx/Z
        return float(L.semantic_feature_loss(f_t, f_s, depth, K, K, T, valid, usable=valid))

    # the two target cell columns that land left of the source grid count with the unwarped
    # comparison (issue 18); every other cell matches exactly.  Cells landing exactly on the grid's
    # first row or column sit on the edge of the warp's float32 in-view test and may go either way.
    hg, wg = sam_content_grid(H, W, f_t.shape[-1])
    w = sam_cell_fraction(valid, f_t.shape[-1])[0, 0, :hg, :wg]
    d_src = (f_t - f_s).abs().mean(1)[0, :hg, :wg]
    out_surely = torch.zeros(hg, wg, dtype=torch.bool)
    out_surely[:, :2] = True
    out_maybe = out_surely.clone()
    out_maybe[:, 2] = out_maybe[0] = True
    lo, hi = (float((d_src * w * o).sum() / w.sum()) for o in (out_surely, out_maybe))
    assert lo - 1e-5 <= loss(24.0) <= hi + 1e-5 and lo > 0.1
    at = loss(24.0)
    assert loss(24.0 + 1.2) > at + 0.02 and min(loss(-24.0), loss(0.0)) > at + 0.2  # measured +0.036, +0.37


def test_semantic_feature_option_runs_no_encoder_and_reaches_depth_and_pose():
    from semismd.model.sam import TinySemanticEncoder

    batch, dense, _, T_cam = _synthetic_batch(B=1)
    out = _sam_outputs(TinySemanticEncoder(), batch, dense * 1.1, T_cam)
    out["depth"][0].requires_grad_(True)
    aa = torch.zeros(1, 6, 3, requires_grad=True)
    out["T_cam"] = geo.pose_vec_to_mat(aa, torch.zeros(1, 6, 3)) @ T_cam

    def refuse(_):
        raise AssertionError("the features option must not run the SAM encoder")

    loss_fn = L.SemiSMDLoss(L.LossConfig(**_ONLY_SEMANTIC, semantic_source="features"))
    total, terms = loss_fn(out, batch, refuse)
    total.backward()
    assert float(terms["semantic"]) > 0
    assert out["depth"][0].grad.abs().sum() > 0 and aa.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="sam_encoder"):  # no features to reuse and no encoder
        loss_fn({k: v for k, v in out.items() if k != "sam"}, batch)


def test_semantic_loss_every_k_steps():
    from semismd.model.sam import TinySemanticEncoder

    batch, dense, _, T_cam = _synthetic_batch(B=1)
    enc = TinySemanticEncoder()
    out = _sam_outputs(enc, batch, dense * 1.1, T_cam)
    loss_fn = L.SemiSMDLoss(L.LossConfig(use_curvature=False, semantic_every=3))
    present = []
    for step in range(7):
        _, terms = loss_fn(out, batch, enc, step=step)
        present.append("semantic" in terms)
        assert terms["not_this_step"] == ([] if present[-1] else ["semantic"])
        assert "reprojection" in terms and "depth" in terms
    assert present == [True, False, False, True, False, False, True]
    with pytest.raises(ValueError, match="semantic_every=3 needs the training step"):
        loss_fn(out, batch, enc)


def test_semantic_options_are_validated_and_reach_the_training_config():
    from pipeline.train.config import ConfigError, load_config

    with pytest.raises(ValueError, match="semantic_source"):
        L.LossConfig(semantic_source="warped")
    for k in (0, 1.5, True):
        with pytest.raises(ValueError, match="semantic_every"):
            L.LossConfig(semantic_every=k)
    recipe = Path(__file__).resolve().parents[1] / "jobs" / "configs" / "synthetic.yaml"
    cfg = load_config(recipe, ["--set", "loss.semantic_source=features", "--set", "loss.semantic_every=4",
                               "--set", "model.sam_input_size=64"])
    assert (cfg.loss.semantic_source, cfg.loss.semantic_every, cfg.model.sam_input_size) == ("features", 4, 64)
    with pytest.raises(ConfigError, match="semantic_source"):
        load_config(recipe, ["--set", "loss.semantic_source=nope"])


def test_semantic_loss_against_its_form_before_issue_14():
    """Before: mean over all g x g cells of |SAM(tgt·m) - SAM(warped·m)| (the encoder run on the
    masked target too).  Now: the unmasked target's features, invalid warped pixels replaced by the
    target's, the mean over the valid cells.  The values differ by the share of valid content cells
    (1.8-4.5x here; the balancing divides each loss by its own magnitude, so the scale does not
    reach training) and the gradient into depth points the same way (cosine 0.86-0.99 measured
    with the stand-in on the synthetic world; MobileSAM's random weights give near-constant
    features, so its figures need its real weights)."""
    from semismd.model.sam import TinySemanticEncoder

    batch, dense, _, T_cam = _synthetic_batch(B=1, H=96, W=160)
    enc = TinySemanticEncoder()
    N = 6
    tgt, src = batch["images"][0, 0], batch["images"][0, 1]
    notsky = 1 - batch["sky"][0]
    d = (dense[0, 0] * 1.2).requires_grad_(True)
    _, per = L.reprojection_loss(tgt, src, [d], batch["K"][0, 0], batch["K"][0, 1], T_cam[0],
                                 tgt_mask=notsky[0], src_mask=notsky[1], mode="pyramid")
    warped, valid = per[0]["warped"], per[0]["valid"]
    for n in range(N):
        m = valid[n:n + 1].detach()
        with torch.no_grad():
            f_old = enc(tgt[n:n + 1] * m)
            f_new = enc(tgt[n:n + 1])
        old = (f_old - enc(warped[n:n + 1] * m)).abs().mean()
        new = L.semantic_loss(f_new, warped[n:n + 1], valid[n:n + 1], enc, tgt[n:n + 1], f_src=f_new)
        g_old, = torch.autograd.grad(old, d, retain_graph=True)
        g_new, = torch.autograd.grad(new, d, retain_graph=True)
        cos = torch.nn.functional.cosine_similarity(g_old.flatten(), g_new.flatten(), dim=0)
        ratio = float((new / old).detach())
        assert 1.2 < ratio < 6.0 and cos > 0.75, (n, ratio, float(cos))
