"""semismd.metrics: hand-computed values, a numpy reference, exact cross-rank reduction."""
import math
import os

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from semismd import geometry as geo
from semismd.metrics import DEPTH_METRICS, DepthMetricAccumulator, depth_errors, pose_errors

torch.set_num_threads(1)
CAMS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK"]


def _monodepth2_errors(gt, pred):
    """Monodepth2's compute_errors in numpy (evaluate_depth.py), on already-masked, clamped arrays."""
    thresh = np.maximum(gt / pred, pred / gt)
    return {
        "abs_rel": np.mean(np.abs(gt - pred) / gt), "sq_rel": np.mean((gt - pred) ** 2 / gt),
        "rmse": np.sqrt(np.mean((gt - pred) ** 2)), "rmse_log": np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2)),
        "a1": (thresh < 1.25).mean(), "a2": (thresh < 1.25**2).mean(), "a3": (thresh < 1.25**3).mean(),
    }


def test_depth_errors_hand_computed():
    gt = torch.tensor([[2.0, 4.0], [0.0, 100.0]])     # 0 = no LiDAR, 100 beyond the 80 m cap
    pred = torch.tensor([[1.0, 5.0], [9.0, 9.0]])
    e = depth_errors(pred, gt, 0.1, 80.0)
    assert e["abs_rel"].item() == pytest.approx((0.5 + 0.25) / 2)
    assert e["sq_rel"].item() == pytest.approx((1 / 2 + 1 / 4) / 2)
    assert e["rmse"].item() == pytest.approx(1.0)
    assert e["rmse_log"].item() == pytest.approx(math.sqrt((math.log(2) ** 2 + math.log(1.25) ** 2) / 2))
    # ratios 2 and 1.25: strict thresholds
    assert (e["a1"].item(), e["a2"].item(), e["a3"].item()) == (0.0, 0.5, 0.5)


def test_depth_errors_clamp_cap_and_median_variant():
    gt = torch.tensor([79.0, 10.0, 0.05])            # 0.05 below min_depth: invalid
    pred = torch.tensor([500.0, 0.01, 3.0])          # clamped to 80 and 0.1
    e = depth_errors(pred, gt, 0.1, 80.0)
    assert e["abs_rel"].item() == pytest.approx((1 / 79 + 9.9 / 10) / 2)
    # median scaling: a prediction off by a global factor is perfect once scaled, not in metric terms
    g = torch.tensor([5.0, 10.0, 20.0, 40.0])
    assert depth_errors(2 * g, g, 0.1, 80.0)["abs_rel"].item() == pytest.approx(1.0)
    em = depth_errors(2 * g, g, 0.1, 80.0, median_scale=True)
    assert em["abs_rel"].item() == pytest.approx(0.0, abs=1e-12) and em["a1"].item() == 1.0
    with pytest.raises(ValueError, match="no ground-truth pixel"):
        depth_errors(pred, torch.zeros(3), 0.1, 80.0)
    with pytest.raises(ValueError, match="differ"):
        depth_errors(pred, gt[:2], 0.1, 80.0)


def test_depth_errors_match_numpy_reference():
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.5, 120.0, size=(20, 30)) * (rng.random((20, 30)) < 0.3)
    pred = gt * rng.uniform(0.7, 1.4, size=gt.shape) + rng.normal(0, 1, gt.shape)
    e = depth_errors(torch.from_numpy(pred), torch.from_numpy(gt), 0.1, 80.0)
    m = (gt > 0.1) & (gt < 80.0)
    ref = _monodepth2_errors(gt[m], np.clip(pred[m], 0.1, 80.0))
    for k in DEPTH_METRICS:
        assert e[k].item() == pytest.approx(ref[k], rel=1e-12), k


def _random_eval_batches(seed=0, batches=4, B=2, H=6, W=8):
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(batches):
        gt = 1 + 60 * torch.rand(B, len(CAMS), 1, H, W, generator=g, dtype=torch.float64)
        gt = gt * (torch.rand(gt.shape, generator=g, dtype=torch.float64) < 0.5)
        if i == 1:
            gt[0, 2] = 0.0  # one image without any LiDAR: skipped, not counted
        pred = gt.clamp_min(1) * (0.8 + 0.5 * torch.rand(gt.shape, generator=g, dtype=torch.float64))
        out.append((pred, gt))
    return out


def _feed_and_reference(acc, batches, reference) -> dict[str, list]:
    """Feed every batch to ``acc``; per camera, ``reference(pred [H,W], gt [H,W])`` of each image that
    has a valid pixel (0.1 < gt < 80), in feeding order."""
    per_cam = {c: [] for c in CAMS}
    for pred, gt in batches:
        acc.update(pred, gt)
        for b in range(pred.shape[0]):
            for n, c in enumerate(CAMS):
                if ((gt[b, n] > 0.1) & (gt[b, n] < 80)).any():
                    per_cam[c].append(reference(pred[b, n, 0], gt[b, n, 0]))
    return per_cam


def test_accumulator_means_per_camera_and_all_is_mean_of_camera_means():
    acc = DepthMetricAccumulator(CAMS, 0.1, 80.0, median_scaled=True)
    batches = _random_eval_batches()
    per_cam = _feed_and_reference(acc, batches, lambda p, g: depth_errors(p, g, 0.1, 80.0))
    res = acc.compute()
    assert res["CAM_BACK"]["count"] == len(batches) * 2 - 1 and int(acc.skipped_images) == 1
    cam_means = {}
    for c in CAMS:
        cam_means[c] = {k: float(np.mean([e[k].item() for e in per_cam[c]])) for k in DEPTH_METRICS}
        for k in DEPTH_METRICS:
            assert res[c][k] == pytest.approx(cam_means[c][k], abs=1e-7), (c, k)   # fixed point: 2^-24
    for k in DEPTH_METRICS:
        assert res["all"][k] == pytest.approx(np.mean([cam_means[c][k] for c in CAMS]), abs=1e-7)
    # the pooled mean over images differs (unequal counts): "all" is not that
    pooled = np.mean([e["abs_rel"].item() for c in CAMS for e in per_cam[c]])
    assert abs(res["all"]["abs_rel"] - pooled) > 1e-6
    assert acc.compute(median_scaled=True)["all"]["abs_rel"] < res["all"]["abs_rel"] + 1.0
    table = acc.format_table()
    lines = table.splitlines()
    assert len({len(l) for l in lines}) == 1 and all(c in table for c in CAMS + ["all"])
    assert "median-scaled" in acc.format_table(median_scaled=True)


def test_accumulator_respects_has_depth_and_per_sample_range():
    pred = torch.full((2, 1, 1, 2, 2), 50.0, dtype=torch.float64)
    gt = torch.full((2, 1, 1, 2, 2), 100.0, dtype=torch.float64)
    acc = DepthMetricAccumulator(["CAM_FRONT"], 0.1, None)
    # sample 0: D_max 200 -> gt 100 valid, pred 50 -> abs_rel 0.5; sample 1 has no LiDAR: ignored
    acc.update(pred, gt, depth_range=torch.tensor([[0.1, 200.0], [0.1, 200.0]]), has_depth=torch.tensor([True, False]))
    r = acc.compute()
    assert r["CAM_FRONT"]["count"] == 1 and r["CAM_FRONT"]["abs_rel"] == pytest.approx(0.5)
    # with an 80 m range the same gt is invalid everywhere
    acc80 = DepthMetricAccumulator(["CAM_FRONT"], 0.1, 80.0)
    acc80.update(pred, gt)
    assert acc80.compute()["CAM_FRONT"]["count"] == 0 and int(acc80.skipped_images) == 2
    with pytest.raises(ValueError, match="cameras"):
        acc.update(torch.ones(1, 2, 1, 2, 2), torch.ones(1, 2, 1, 2, 2))


def _fill(acc, batches, poses):
    for (pred, gt), (Tp, Tg) in zip(batches, poses):
        acc.update(pred, gt)
        acc.update_pose(Tp, Tg)


def _random_poses(n, seed=1):
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        Tg = geo.pose_vec_to_mat(0.05 * torch.randn(2, 3, generator=g, dtype=torch.float64),
                                 torch.randn(2, 3, generator=g, dtype=torch.float64))
        Tp = geo.pose_vec_to_mat(0.05 * torch.randn(2, 3, generator=g, dtype=torch.float64),
                                 torch.randn(2, 3, generator=g, dtype=torch.float64))
        out.append((Tp, Tg))
    return out


def test_two_rank_reduction_equals_single_process_exactly_simulated():
    batches, poses = _random_eval_batches(batches=6), _random_poses(6)
    single = DepthMetricAccumulator(CAMS, 0.1, 80.0, median_scaled=True)
    _fill(single, batches, poses)
    ranks = [DepthMetricAccumulator(CAMS, 0.1, 80.0, median_scaled=True) for _ in range(2)]
    for r in range(2):   # interleaved split, as a distributed sampler would give
        _fill(ranks[r], batches[r::2], poses[r::2])
    summed = ranks[0].state_tensor() + ranks[1].state_tensor()
    for r in range(2):
        ranks[r].reduce(lambda t: summed)
        assert torch.equal(ranks[r].state_tensor(), single.state_tensor())
        assert ranks[r].compute() == single.compute()
        assert ranks[r].compute_pose() == single.compute_pose()


def _gloo_worker(rank, world, init_file, out_dir):
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        torch.set_num_threads(1)
        batches, poses = _random_eval_batches(batches=6), _random_poses(6)
        acc = DepthMetricAccumulator(CAMS, 0.1, 80.0)
        _fill(acc, batches[rank::world], poses[rank::world])
        acc.reduce()   # torch.distributed.all_reduce on the default group
        torch.save(acc.state_tensor(), os.path.join(out_dir, f"state{rank}.pt"))
    finally:
        dist.destroy_process_group()


def test_two_rank_gloo_all_reduce_equals_single_process(tmp_path):
    mp.spawn(_gloo_worker, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True)
    single = DepthMetricAccumulator(CAMS, 0.1, 80.0)
    _fill(single, _random_eval_batches(batches=6), _random_poses(6))
    for r in range(2):
        state = torch.load(tmp_path / f"state{r}.pt")
        assert torch.equal(state, single.state_tensor()), r


def test_pose_errors_hand_computed():
    Tg = torch.eye(4, dtype=torch.float64)[None].repeat(2, 1, 1)
    Tp = geo.pose_vec_to_mat(torch.tensor([[0, 0, math.radians(10.0)], [0.0, 0, 0]], dtype=torch.float64),
                             torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64))
    e = pose_errors(Tp, Tg)
    assert e["trans_err_m"].tolist() == pytest.approx([5.0, 0.0])
    assert e["rot_err_deg"].tolist() == pytest.approx([10.0, 0.0], abs=1e-9)
    # relative error: rotations about different axes compose: angle between R(x, 30deg) and R(y, 40deg)
    R1 = geo.pose_vec_to_mat(torch.tensor([[math.radians(30), 0, 0]], dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64))
    R2 = geo.pose_vec_to_mat(torch.tensor([[0, math.radians(40), 0]], dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64))
    # closed form: cos(theta) = (trace(R1^T R2) - 1) / 2, trace = cos30 + cos40 + cos30 cos40
    c30, c40 = math.cos(math.radians(30)), math.cos(math.radians(40))
    expected = math.degrees(math.acos((c30 + c40 + c30 * c40 - 1) / 2))
    assert pose_errors(R1, R2)["rot_err_deg"].item() == pytest.approx(expected, rel=1e-10)
    acc = DepthMetricAccumulator(CAMS, 0.1, 80.0)
    acc.update_pose(Tp, Tg)
    p = acc.compute_pose()
    assert p["count"] == 2 and p["trans_err_m"] == pytest.approx(2.5, abs=1e-7)
    assert p["rot_err_deg"] == pytest.approx(5.0, abs=1e-7)


def test_pose_spreads_against_numpy_and_zero_for_a_constant_prediction():
    """``pred_spread_m`` / ``true_spread_m``: the RMS distance of the translations from their own mean
    (numpy on the same vectors), accumulated over two updates and summed over two "ranks" by the
    state tensor.  Catches the mean not subtracted (a constant 1 m prediction would score 1 m, not
    0), the true and predicted moments swapped, a spread taken per update instead of over all."""
    rng = np.random.default_rng(3)
    t_true = rng.normal([1.0, 0.0, 0.0], [0.5, 0.1, 0.02], (7, 3))
    t_pred = rng.normal([0.9, 0.1, 0.0], [0.2, 0.05, 0.01], (7, 3))
    mats = [geo.pose_vec_to_mat(torch.zeros(len(t), 3, dtype=torch.float64), torch.from_numpy(t)) for t in (t_pred, t_true)]
    ranks = [DepthMetricAccumulator(CAMS, 0.1, 80.0) for _ in range(2)]
    for acc, sl in ((ranks[0], slice(0, 3)), (ranks[1], slice(3, 5)), (ranks[1], slice(5, 7))):
        acc.update_pose(mats[0][sl], mats[1][sl])
    acc = DepthMetricAccumulator(CAMS, 0.1, 80.0)
    acc.load_state_tensor(ranks[0].state_tensor() + ranks[1].state_tensor())
    p = acc.compute_pose()

    def rms(t):
        return float(np.sqrt(np.mean(np.sum((t - t.mean(0)) ** 2, axis=1))))

    assert p["count"] == 7
    assert p["pred_spread_m"] == pytest.approx(rms(t_pred), abs=1e-6)
    assert p["true_spread_m"] == pytest.approx(rms(t_true), abs=1e-6)
    const = DepthMetricAccumulator(CAMS, 0.1, 80.0)
    const.update_pose(geo.pose_vec_to_mat(torch.zeros(7, 3, dtype=torch.float64),
                                          torch.tensor([[0.92, 0.0, 0.0]], dtype=torch.float64).repeat(7, 1)), mats[1])
    assert const.compute_pose()["pred_spread_m"] == pytest.approx(0.0, abs=1e-3)
    assert math.isnan(DepthMetricAccumulator(CAMS, 0.1, 80.0).compute_pose()["pred_spread_m"])


def test_load_state_tensor_rejects_mismatch():
    acc = DepthMetricAccumulator(CAMS, 0.1, 80.0)
    with pytest.raises(ValueError, match="int64"):
        acc.load_state_tensor(torch.zeros(3, dtype=torch.int64))
    with pytest.raises(ValueError, match="unique"):
        DepthMetricAccumulator(["A", "A"])


def test_median_scaled_accumulator_is_the_mean_of_per_image_median_scaled_errors_in_numpy():
    """The labelled median-scaled variant: per image, pred x np.median(gt) / np.median(pred) over the
    valid pixels (Monodepth2's ratio), then clamped and scored; per camera the mean over images.
    Written out in numpy; catches a ratio inverted, a median over all pixels instead of the valid ones,
    torch's lower median for even counts, the scale applied after clamping."""
    def median_scaled(pred, gt):
        g, p = gt.double().numpy(), pred.double().numpy()
        m = (g > 0.1) & (g < 80)
        g, p = g[m], p[m]
        p = np.clip(p * np.median(g) / np.median(p), 0.1, 80.0)
        th = np.maximum(g / p, p / g)
        return [np.mean(np.abs(g - p) / g), np.mean((g - p) ** 2 / g), np.sqrt(np.mean((g - p) ** 2)),
                np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2)), np.mean(th < 1.25),
                np.mean(th < 1.25**2), np.mean(th < 1.25**3)]

    acc = DepthMetricAccumulator(CAMS, 0.1, 80.0, median_scaled=True)
    per_cam = _feed_and_reference(acc, _random_eval_batches(), median_scaled)
    res = acc.compute(median_scaled=True)
    for c in CAMS:
        ref = np.mean(per_cam[c], axis=0)
        np.testing.assert_allclose([res[c][k] for k in DEPTH_METRICS], ref, atol=2e-7, err_msg=c)
    assert res["all"]["abs_rel"] != acc.compute()["all"]["abs_rel"]  # the variant is not the metric table
