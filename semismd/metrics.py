"""Depth and ego-motion metrics of Semi-SMD (DESIGN.md §7).

Depth, per image: valid pixels are ``min_depth < gt < max_depth`` (LiDAR, 0 = none);
the prediction is clamped to ``[min_depth, max_depth]``; no median scaling (metric
depth) unless ``median_scale=True``, a labelled variant (Monodepth2's ratio
``median(gt) / median(pred)`` over valid pixels, applied before clamping).
Means are over images per camera; "all" is the mean of the camera means
(SurroundDepth's order of averaging).

Cross-rank exactness: the accumulator keeps per-image metrics as integer sums in
fixed point (units of 2^-24, about 6e-8) in an int64 state tensor.  Integer addition
is associative, so an all-reduce of the states of any number of ranks equals the
single-process state bit for bit, whatever the order; float sums would not.
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import torch

from semismd.geometry import matrix_to_axis_angle

__all__ = ["DEPTH_METRICS", "POSE_METRICS", "POSE_SPREADS", "depth_errors", "pose_errors", "DepthMetricAccumulator"]

DEPTH_METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
POSE_METRICS = ("trans_err_m", "rot_err_deg")
#: How much the predicted and the true translations vary over the samples (metres, the RMS distance
#: from their own mean): a pose net that predicts one motion for every input scores 0, whatever its
#: error (measured: a trained net whose error equalled the constant-mean predictor's predicted the
#: same 0.92 m for every held-out pair).
POSE_SPREADS = ("pred_spread_m", "true_spread_m")

_FIXED_POINT = 2**24
_INT64_SAFE = 2**62


def depth_errors(pred: torch.Tensor, gt: torch.Tensor, min_depth: float, max_depth: float,
                 median_scale: bool = False) -> dict[str, torch.Tensor]:
    """Standard depth errors of one image.

    Args:
        pred: [H,W] or [1,H,W] predicted depth, metres.  gt: same shape, LiDAR depth, metres, 0 = none.
        min_depth, max_depth: evaluation range, metres (0.1 and 80 nuScenes / 200 DDAD).
        median_scale: multiply pred by median(gt)/median(pred) over valid pixels first (labelled variant).
    Returns:
        {abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3}: 0-dim float64 tensors.
    Raises:
        ValueError if shapes differ or no gt pixel lies in (min_depth, max_depth).
    """
    if pred.shape != gt.shape:
        raise ValueError(f"depth_errors: pred {tuple(pred.shape)} and gt {tuple(gt.shape)} differ")
    if not (0 < min_depth < max_depth):
        raise ValueError(f"depth_errors: need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    g = gt.detach().double()
    p = pred.detach().double()
    valid = (g > min_depth) & (g < max_depth)
    if not bool(valid.any()):
        raise ValueError(f"depth_errors: no ground-truth pixel in ({min_depth}, {max_depth}) m")
    g = g[valid]
    p = p[valid]
    if median_scale:
        # numpy's median (the mean of the two middle values for an even count), as Monodepth2's
        # np.median(gt) / np.median(pred); torch's median() would take the lower one
        p = p * (torch.quantile(g, 0.5) / torch.quantile(p, 0.5).clamp_min(1e-12))
    p = p.clamp(min_depth, max_depth)
    thresh = torch.maximum(g / p, p / g)
    return {
        "abs_rel": ((g - p).abs() / g).mean(),
        "sq_rel": ((g - p) ** 2 / g).mean(),
        "rmse": ((g - p) ** 2).mean().sqrt(),
        "rmse_log": ((g.log() - p.log()) ** 2).mean().sqrt(),
        "a1": (thresh < 1.25).double().mean(),
        "a2": (thresh < 1.25**2).double().mean(),
        "a3": (thresh < 1.25**3).double().mean(),
    }


def pose_errors(T_pred: torch.Tensor, T_gt: torch.Tensor) -> dict[str, torch.Tensor]:
    """Ego-motion errors per sample: T_pred, T_gt [B,4,4] (e.g. T_src_tgt) ->
    {"trans_err_m": [B] ``|t_pred - t_gt|`` metres, "rot_err_deg": [B] angle of ``R_pred^T R_gt`` degrees}
    (float64)."""
    if T_pred.shape != T_gt.shape or T_pred.shape[-2:] != (4, 4) or T_pred.dim() != 3:
        raise ValueError(f"pose_errors: T_pred {tuple(T_pred.shape)} and T_gt {tuple(T_gt.shape)} must be [B,4,4]")
    Tp = T_pred.detach().double()
    Tg = T_gt.detach().double()
    trans = (Tp[:, :3, 3] - Tg[:, :3, 3]).norm(dim=-1)
    R_err = Tp[:, :3, :3].transpose(-1, -2) @ Tg[:, :3, :3]
    rot = matrix_to_axis_angle(R_err).norm(dim=-1) * (180.0 / math.pi)
    return {"trans_err_m": trans, "rot_err_deg": rot}


def _to_fixed(v: torch.Tensor) -> torch.Tensor:
    return torch.round(v.double() * _FIXED_POINT).to(torch.int64)


class DepthMetricAccumulator:
    """Per-camera sums and counts of per-image depth errors, plus pose errors.

    ``cameras``: names in the order of the batch's N axis.  ``min_depth``: evaluation
    minimum (0.1 m).  ``max_depth``: evaluation cap; if None, each update must pass
    ``depth_range`` and its D_max (column 1) is used per sample.  ``median_scaled``: also
    accumulate the labelled median-scaled variant.

    Distributed use: ``acc.reduce(lambda t: accelerator.reduce(t, "sum"))`` (or any
    function that sums an int64 tensor over ranks) and then ``compute()``.  The state is
    one int64 tensor (``state_tensor()`` / ``load_state_tensor()``), exact under summation.
    """

    def __init__(self, cameras: Sequence[str], min_depth: float = 0.1, max_depth: float | None = None,
                 median_scaled: bool = False):
        cameras = list(cameras)
        if not cameras or len(set(cameras)) != len(cameras):
            raise ValueError(f"DepthMetricAccumulator: cameras must be non-empty and unique, got {cameras}")
        if max_depth is not None and not (0 < min_depth < max_depth):
            raise ValueError(f"DepthMetricAccumulator: need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
        self.cameras = cameras
        self.min_depth = float(min_depth)
        self.max_depth = None if max_depth is None else float(max_depth)
        self.median_scaled = bool(median_scaled)
        n, m = len(cameras), len(DEPTH_METRICS)
        self.sums = torch.zeros(n, m, dtype=torch.int64)          # fixed-point sums of per-image metrics
        self.counts = torch.zeros(n, dtype=torch.int64)           # images per camera
        self.sums_med = torch.zeros(n, m, dtype=torch.int64)      # median-scaled variant
        self.pose_sums = torch.zeros(len(POSE_METRICS), dtype=torch.int64)
        self.pose_count = torch.zeros(1, dtype=torch.int64)
        # sum of t and of |t|^2 of the predicted (0:4) and the true (4:8) translations, fixed point
        self.pose_moments = torch.zeros(8, dtype=torch.int64)
        self.skipped_images = torch.zeros(1, dtype=torch.int64)   # images with no valid LiDAR pixel

    # -- accumulation --------------------------------------------------------------------------------
    def update(self, pred: torch.Tensor, gt: torch.Tensor, depth_range: torch.Tensor | None = None,
               has_depth: torch.Tensor | None = None) -> None:
        """pred, gt [B,N,1,H,W] metres (gt 0 = none); depth_range [B,2] (used for D_max when the
        accumulator has none); has_depth [B] bool (samples without LiDAR are ignored).  Images with
        no valid pixel are counted in ``skipped_images``, not in the means."""
        if pred.shape != gt.shape or pred.dim() != 5 or pred.shape[2] != 1:
            raise ValueError(f"DepthMetricAccumulator.update: pred {tuple(pred.shape)} and gt "
                             f"{tuple(gt.shape)} must both be [B,N,1,H,W]")
        B, N = pred.shape[:2]
        if N != len(self.cameras):
            raise ValueError(f"DepthMetricAccumulator.update: N={N} images per sample but "
                             f"{len(self.cameras)} cameras {self.cameras}")
        if self.max_depth is None and depth_range is None:
            raise ValueError("DepthMetricAccumulator.update: no max_depth set and no depth_range given")
        if depth_range is not None and tuple(depth_range.shape) != (B, 2):
            raise ValueError(f"DepthMetricAccumulator.update: depth_range must be [B={B},2], "
                             f"got {tuple(depth_range.shape)}")
        for b in range(B):
            if has_depth is not None and not bool(has_depth[b]):
                continue
            dmax = self.max_depth if self.max_depth is not None else float(depth_range[b, 1])
            for n in range(N):
                g = gt[b, n, 0]
                if not bool(((g > self.min_depth) & (g < dmax)).any()):
                    self.skipped_images += 1
                    continue
                e = depth_errors(pred[b, n, 0], g, self.min_depth, dmax)
                self.sums[n] += _to_fixed(torch.stack([e[k] for k in DEPTH_METRICS]))
                if self.median_scaled:
                    em = depth_errors(pred[b, n, 0], g, self.min_depth, dmax, median_scale=True)
                    self.sums_med[n] += _to_fixed(torch.stack([em[k] for k in DEPTH_METRICS]))
                self.counts[n] += 1
        self._check_overflow()

    def update_pose(self, T_pred: torch.Tensor, T_gt: torch.Tensor) -> None:
        """Add the pose errors of T_pred vs T_gt [B,4,4] (see :func:`pose_errors`), and the moments of
        both translations (for :data:`POSE_SPREADS`)."""
        e = pose_errors(T_pred, T_gt)
        self.pose_sums += _to_fixed(torch.stack([e[k].sum() for k in POSE_METRICS]).cpu())
        moments = [torch.cat([t.sum(0), (t * t).sum().reshape(1)])
                   for t in (T_pred.detach().double()[:, :3, 3], T_gt.detach().double()[:, :3, 3])]
        self.pose_moments += _to_fixed(torch.cat(moments).cpu())
        self.pose_count += T_pred.shape[0]
        self._check_overflow()

    def _check_overflow(self) -> None:
        for name, t in (("depth sums", self.sums), ("median-scaled sums", self.sums_med),
                        ("pose sums", self.pose_sums), ("pose moments", self.pose_moments)):
            if bool((t.abs() > _INT64_SAFE).any()):
                raise OverflowError(f"DepthMetricAccumulator: {name} exceed the fixed-point range "
                                    f"(per-image errors are absurdly large)")

    # -- distributed state ---------------------------------------------------------------------------
    def _parts(self) -> list[torch.Tensor]:
        return [self.sums, self.counts, self.sums_med, self.pose_sums, self.pose_count, self.pose_moments,
                self.skipped_images]

    def state_tensor(self) -> torch.Tensor:
        """All sums and counts as one flat int64 tensor (sum it over ranks, then load it)."""
        return torch.cat([p.reshape(-1) for p in self._parts()])

    def load_state_tensor(self, state: torch.Tensor) -> None:
        """Replace the state by a (reduced) tensor from :meth:`state_tensor` of the same configuration."""
        state = state.detach().to("cpu")
        expected = sum(p.numel() for p in self._parts())
        if state.dtype != torch.int64 or state.shape != (expected,):
            raise ValueError(f"DepthMetricAccumulator.load_state_tensor: expected int64 [{expected}], "
                             f"got {state.dtype} {tuple(state.shape)}")
        off = 0
        for p in self._parts():
            p.copy_(state[off: off + p.numel()].reshape(p.shape))
            off += p.numel()

    def reduce(self, reducer: Callable[[torch.Tensor], torch.Tensor] | None = None,
               device: torch.device | str | None = None) -> None:
        """Sum the state over ranks in place.  ``reducer(t) -> summed t`` (e.g.
        ``lambda t: accelerator.reduce(t, "sum")``); if None, ``torch.distributed.all_reduce``
        on the default group (the state is moved to ``device`` first: NCCL needs the GPU)."""
        state = self.state_tensor()
        if device is not None:
            state = state.to(device)
        if reducer is None:
            import torch.distributed as dist
            if not (dist.is_available() and dist.is_initialized()):
                raise RuntimeError("DepthMetricAccumulator.reduce: no reducer given and torch.distributed "
                                   "is not initialised")
            dist.all_reduce(state, op=dist.ReduceOp.SUM)
        else:
            state = reducer(state)
        self.load_state_tensor(state)

    # -- results -------------------------------------------------------------------------------------
    def compute(self, median_scaled: bool = False) -> dict[str, dict[str, float]]:
        """{camera: {metric: mean over its images, "count": images}, "all": {metric: mean of the
        camera means over cameras with images, "count": total images}}.  ``median_scaled=True``
        gives the labelled median-scaled variant (needs ``median_scaled=True`` at construction)."""
        if median_scaled and not self.median_scaled:
            raise ValueError("DepthMetricAccumulator.compute: median-scaled metrics were not accumulated "
                             "(construct with median_scaled=True)")
        sums = self.sums_med if median_scaled else self.sums
        out: dict[str, dict[str, float]] = {}
        cam_means = []
        for i, cam in enumerate(self.cameras):
            c = int(self.counts[i])
            if c == 0:
                out[cam] = {k: float("nan") for k in DEPTH_METRICS} | {"count": 0}
                continue
            means = {k: int(sums[i, j]) / _FIXED_POINT / c for j, k in enumerate(DEPTH_METRICS)}
            cam_means.append(means)
            out[cam] = means | {"count": c}
        if cam_means:
            out["all"] = {k: sum(m[k] for m in cam_means) / len(cam_means) for k in DEPTH_METRICS}
        else:
            out["all"] = {k: float("nan") for k in DEPTH_METRICS}
        out["all"]["count"] = int(self.counts.sum())
        return out

    def compute_pose(self) -> dict[str, float]:
        """{"trans_err_m", "rot_err_deg": mean over samples; "pred_spread_m", "true_spread_m": the RMS
        distance of the predicted / true translations from their own mean over the samples, metres
        (``sqrt(E|t|^2 - |E t|^2)``); "count": samples}."""
        c = int(self.pose_count)
        res = {k: (int(self.pose_sums[j]) / _FIXED_POINT / c if c else float("nan"))
               for j, k in enumerate(POSE_METRICS)}
        for k, m in zip(POSE_SPREADS, self.pose_moments.reshape(2, 4)):
            if not c:
                res[k] = float("nan")
                continue
            mean = [int(v) / _FIXED_POINT / c for v in m[:3]]
            res[k] = math.sqrt(max(int(m[3]) / _FIXED_POINT / c - sum(v * v for v in mean), 0.0))
        res["count"] = c
        return res

    def format_table(self, median_scaled: bool = False) -> str:
        """Fixed-width table, one row per camera and "all" (labelled when median-scaled)."""
        res = self.compute(median_scaled)
        name_w = max(8, max(len(c) for c in self.cameras))
        header = f"{'camera':<{name_w}} " + " ".join(f"{k:>9}" for k in DEPTH_METRICS) + f" {'images':>7}"
        lines = []
        if median_scaled:
            lines.append("(median-scaled, not metric)")
        lines += [header, "-" * len(header)]
        for cam in self.cameras + ["all"]:
            r = res[cam]
            lines.append(f"{cam:<{name_w}} " + " ".join(f"{r[k]:>9.4f}" for k in DEPTH_METRICS)
                         + f" {r['count']:>7d}")
        return "\n".join(lines)
