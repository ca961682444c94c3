"""Evaluation: exact depth and pose metrics over a shard split.

The one code path of the training loop's in-loop evaluation and of ``jobs/evaluate.py``:
``evaluate(model, loader, accelerator, spec)`` computes, ``publish(result, stem, tracker)``
writes and logs.  So a checkpoint evaluated by the job gives the numbers the loop logged at
that step (tested).

* Metrics (``semismd.metrics``, DESIGN.md §7): frame f0 (target) at full resolution against its
  LiDAR depth, valid where ``min_depth < gt < cap``, prediction clamped to ``[min_depth, cap]``,
  metric (no median scaling); per camera, and "all" = the mean of the camera means.  Every cap
  of ``EvalSpec.max_depths`` is computed in the same pass: the first is logged under ``val/``,
  each other under ``val_<cap>m/`` (``val_80m/all/abs_rel``); no caps = each sample's own D_max
  (its shard ``depth_range``) under ``val/``.  Pose: predicted ``T_src_tgt`` against odometry
  ``inv(T_world_ego[:,1]) @ T_world_ego[:,0]``, logged once under the first prefix.
* Dense truth: where the shards carry the exact dense depth (the synthetic world's optional
  ``dense`` member, on by default for its validation worlds), the same metrics against it, over
  every non-sky pixel of f0, under ``val_dense/`` (``val_dense_<cap>m/``) beside the LiDAR ones.
  LiDAR at low resolution is a few beams on nearly fixed rows: a model can fit those rows and be
  poor everywhere else (issue 18), which only the dense metrics show.
* Across ranks: each rank runs the un-wrapped model (no DDP collectives in the forward: ranks
  may hold different numbers of batches) over its share (the loader's evaluation mode reads
  every sample exactly once across ranks), accumulates integer fixed-point sums locally and
  all-reduces once at the end, so the result equals a one-process evaluation bit for bit.
* Fewer samples than the manifests list (a missing or damaged shard, ``max_batches``) is a
  *partial* evaluation: its metrics are named ``val_partial/...`` instead of ``val/...`` so
  they can never be mistaken for the split's numbers, the MLflow run gets the tag
  ``semismd.partial_evaluation``, and ``check_complete`` raises unless partial evaluation
  was allowed (issue 13.7).
* Flip post-processing (``EvalSpec.flip``, SurroundDepth's protocol): a second forward pass
  on the horizontally mirrored images; the two inverse depths are blended by
  ``flip_post_process`` (docs/evaluation.md "Evaluation protocol").
* Pictures: rank 0 renders the six-camera mosaic (``pipeline.vis.depth_mosaic``) of the same
  fixed samples at every evaluation: the first ``num_vis`` keys, in manifest order, of the
  shards rank 0 reads (chosen by key, not by "the first batches seen").
"""
from __future__ import annotations

import contextlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import torch

from pipeline.loader import batch_to_device
from pipeline.fileio import write_atomic
from pipeline.vis import depth_mosaic, write_png
from semismd.geometry import odometry_motion
from semismd.metrics import DEPTH_METRICS, POSE_METRICS, POSE_SPREADS, DepthMetricAccumulator

PREFIX = "val"
PARTIAL_PREFIX = "val_partial"
#: Metrics against the exact dense depth (synthetic shards' ``dense`` member) go under this prefix.
DENSE_PREFIX = "val_dense"
PARTIAL_TAG = "semismd.partial_evaluation"
EVAL_FORMAT = "semismd-eval"
EVAL_FORMAT_VERSION = 1
METRIC_TITLES = {"abs_rel": "AbsRel", "sq_rel": "SqRel", "rmse": "RMSE", "rmse_log": "RMSE log",
                 "a1": "δ<1.25", "a2": "δ<1.25²", "a3": "δ<1.25³"}


class PartialEvaluationError(RuntimeError):
    """The final evaluation saw fewer samples than the manifests list and partial evaluation was not allowed."""


@dataclass(frozen=True)
class EvalSpec:
    """What one evaluation pass computes.

    cameras        camera names in the batch's N order (the dataset's ring)
    max_depths     caps D_max in metres, all in one pass (first -> ``val/``, others ->
                   ``val_<cap>m/``); () = each sample's own D_max
    min_depth      metres; ground truth at or below it is not evaluated
    flip           SurroundDepth's flip post-processing
    max_batches    stop after this many batches per rank (0 = all; >0 makes the evaluation partial)
    num_vis        samples rendered as mosaics by rank 0; vis_error_max: metres, error colour range
    """

    cameras: tuple[str, ...]
    max_depths: tuple[float, ...] = ()
    min_depth: float = 0.1
    flip: bool = False
    max_batches: int = 0
    num_vis: int = 0
    vis_error_max: float = 5.0

    def __post_init__(self):
        if self.min_depth <= 0:
            raise ValueError(f"EvalSpec.min_depth must be > 0, got {self.min_depth}")
        for d in self.max_depths:
            if not d > self.min_depth:
                raise ValueError(f"EvalSpec.max_depths: cap {d} m must exceed min_depth {self.min_depth} m")
        if len({f"{d:g}" for d in self.max_depths}) != len(self.max_depths):
            raise ValueError(f"EvalSpec.max_depths must be distinct, got {self.max_depths}")

    @classmethod
    def from_config(cls, cfg) -> "EvalSpec":
        """From a ``TrainConfig``: its ``eval`` section and the ring of ``data.dataset``."""
        from pipeline.schema import CAMERA_RINGS

        e = cfg.eval
        return cls(cameras=tuple(CAMERA_RINGS[cfg.data.dataset]), max_depths=tuple(float(d) for d in e.max_depths),
                   min_depth=float(e.min_depth), flip=bool(e.flip), max_batches=int(e.max_batches),
                   num_vis=int(e.num_vis), vis_error_max=float(e.vis_error_max))

    @property
    def caps(self) -> tuple[float | None, ...]:
        """The caps as evaluated: None = each sample's D_max."""
        return self.max_depths or (None,)


def cap_prefix(index: int, cap: float | None, complete: bool = True, dense: bool = False) -> str:
    """Metric prefix of the ``index``-th cap: ``val``, ``val_80m``; ``val_partial``... when not complete;
    ``val_dense``, ``val_dense_80m`` (``val_partial_dense``...) for the metrics against the dense truth."""
    base = PREFIX if complete else PARTIAL_PREFIX
    if dense:
        base = DENSE_PREFIX if complete else f"{PARTIAL_PREFIX}_dense"
    return base if index == 0 else f"{base}_{cap:g}m"  # MLflow metric names may not hold "@"


@dataclass
class CapResult:
    """The depth metrics at one cap.  depth: ``DepthMetricAccumulator.compute()`` ({camera or "all":
    {metric: mean, "count": images}}); table: its fixed-width table; skipped_images: images without a
    single valid LiDAR pixel in (min_depth, cap)."""

    max_depth: float | None
    depth: dict[str, dict[str, float]]
    table: str
    skipped_images: int


@dataclass
class EvalResult:
    """One evaluation over all ranks (identical on every rank except ``vis``, rank 0's files).

    samples: samples evaluated; expected_samples: samples the manifests list; loader_stats:
    the loader's error counters summed over ranks; image_size: (H, W); sample_max_depth:
    the D_max of the samples' depth range when they all share one (else None).
    """

    step: int
    spec: EvalSpec
    caps: list[CapResult]
    pose: dict[str, float]
    samples: int
    expected_samples: int
    loader_stats: dict[str, int] = field(default_factory=dict)
    image_size: tuple[int, int] | None = None
    sample_max_depth: float | None = None
    vis: list[Path] = field(default_factory=list)
    vis_missing: list[str] = field(default_factory=list)  # fixed samples rank 0 did not get to render
    dense: list[CapResult] = field(default_factory=list)
    """The same caps against the exact dense depth (every non-sky pixel), when the shards carry it
    (the synthetic world's ``dense`` member); empty otherwise.  The LiDAR rows (``caps``) are what a
    real dataset can measure; at low resolution they are a few beams on nearly fixed rows."""

    @property
    def complete(self) -> bool:
        return self.samples == self.expected_samples

    def prefix(self, i: int) -> str:
        return cap_prefix(i, self.caps[i].max_depth, self.complete)

    def dense_prefix(self, i: int) -> str:
        return cap_prefix(i, self.dense[i].max_depth, self.complete, dense=True)

    def cap_value(self, i: int) -> float | None:
        """The cap of entry i in metres (the samples' shared D_max for a None cap)."""
        cap = self.caps[i].max_depth
        return cap if cap is not None else self.sample_max_depth

    @property
    def metrics(self) -> dict[str, float]:
        """Flat: ``{"val/CAM_FRONT/abs_rel", "val/CAM_FRONT/images", "val/all/...", "val_80m/all/...",
        "val/pose/trans_err_m", "val/pose/samples", "val/samples", "val/expected_samples",
        "val/max_depth_m", ...}`` (``val_partial...`` when not complete)."""
        out: dict[str, float] = {}
        sections = [(self.prefix(i), c) for i, c in enumerate(self.caps)]
        sections += [(self.dense_prefix(i), c) for i, c in enumerate(self.dense)]
        for p, c in sections:
            for cam, vals in c.depth.items():
                for k in DEPTH_METRICS:
                    out[f"{p}/{cam}/{k}"] = float(vals[k])
                out[f"{p}/{cam}/images"] = float(vals["count"])
        for i in range(len(self.caps)):
            if self.cap_value(i) is not None:
                out[f"{self.prefix(i)}/max_depth_m"] = float(self.cap_value(i))
        p0 = self.prefix(0)
        for k in POSE_METRICS + POSE_SPREADS:
            out[f"{p0}/pose/{k}"] = float(self.pose[k])
        out[f"{p0}/pose/samples"] = float(self.pose["count"])
        out[f"{p0}/samples"] = float(self.samples)
        out[f"{p0}/expected_samples"] = float(self.expected_samples)
        return out

    def partial_message(self) -> str:
        stats = ", ".join(f"{k} {v}" for k, v in self.loader_stats.items() if v and k != "samples")
        why = []
        if self.spec.max_batches:
            why.append(f"eval.max_batches={self.spec.max_batches}")
        if stats:
            why.append(f"loader: {stats}; its warnings name the shards")
        return (f"evaluation at step {self.step} covered {self.samples} of the {self.expected_samples} samples "
                f"the manifests list" + (f" ({'; '.join(why)})" if why else "")
                + f"; metrics logged as {PARTIAL_PREFIX}/..., not {PREFIX}/...")

    def summary(self) -> str:
        """The console text: counts, then one table per cap, then the pose errors."""
        head = (f"evaluation at step {self.step}: {self.samples} samples (manifests: {self.expected_samples})"
                + (", flip post-processing" if self.spec.flip else ""))
        lines = [head]
        if not self.complete:
            lines.append(f"WARNING: PARTIAL EVALUATION: {self.partial_message()}")
        for i, c in enumerate(self.caps):
            lines.append(f"[{self.prefix(i)}] {self._cap_label(i)}, against LiDAR")
            lines.append(c.table)
        for i, c in enumerate(self.dense):
            lines.append(f"[{self.dense_prefix(i)}] {self._cap_label(i)}, against the exact dense depth")
            lines.append(c.table)
        lines.append(f"pose vs odometry ({self.pose['count']} samples): translation {self.pose['trans_err_m']:.4f} m, "
                     f"rotation {self.pose['rot_err_deg']:.4f} deg, spread predicted {self.pose['pred_spread_m']:.4f} m "
                     f"/ true {self.pose['true_spread_m']:.4f} m")
        if self.vis_missing:
            lines.append(f"WARNING: no mosaic for the fixed sample(s) {self.vis_missing}: not read in this evaluation")
        return "\n".join(lines)

    def _cap_label(self, i: int) -> str:
        cap = self.caps[i].max_depth
        if cap is not None:
            return f"depth cap {cap:g} m"
        return (f"each sample's D_max ({self.sample_max_depth:g} m)" if self.sample_max_depth is not None
                else "each sample's D_max")

    def to_json(self) -> dict:
        """The evaluation as a JSON-able dict (NaN -> null); ``metrics`` is what MLflow gets."""
        def cap_json(i: int, c: CapResult, prefix: str) -> dict:
            cams = {cam: {**{k: _num(v[k]) for k in DEPTH_METRICS}, "images": int(v["count"])}
                    for cam, v in c.depth.items()}
            return {"prefix": prefix, "max_depth": self.cap_value(i), "per_sample_cap": c.max_depth is None,
                    "cameras": {k: v for k, v in cams.items() if k != "all"}, "all": cams["all"],
                    "skipped_images": c.skipped_images, "table": c.table}

        caps = [cap_json(i, c, self.prefix(i)) for i, c in enumerate(self.caps)]
        dense = [cap_json(i, c, self.dense_prefix(i)) for i, c in enumerate(self.dense)]
        return {
            "format": EVAL_FORMAT, "version": EVAL_FORMAT_VERSION, "step": self.step,
            "complete": self.complete, "samples": self.samples, "expected_samples": self.expected_samples,
            "loader_stats": dict(self.loader_stats), "image_size": list(self.image_size) if self.image_size else None,
            "min_depth": self.spec.min_depth, "flip": self.spec.flip, "cameras": list(self.spec.cameras),
            "caps": caps, "dense_caps": dense,
            "pose": {**{k: _num(self.pose[k]) for k in POSE_METRICS + POSE_SPREADS}, "samples": int(self.pose["count"])},
            "metrics": {k: _num(v) for k, v in self.metrics.items()},
        }

    def to_markdown(self, title: str = "") -> str:
        lines = [f"# {title or f'Evaluation at step {self.step}'}", ""]
        if not self.complete:
            lines += [f"**PARTIAL EVALUATION**: {self.partial_message()}", ""]
        size = f"{self.image_size[0]}×{self.image_size[1]}" if self.image_size else "?"
        lines += [f"{self.samples} samples (manifests: {self.expected_samples}), images {size}, "
                  f"min depth {self.spec.min_depth:g} m, metric (no median scaling)"
                  + (", flip post-processing" if self.spec.flip else ""), ""]
        sections = [(self.prefix(i), c, "against LiDAR") for i, c in enumerate(self.caps)]
        sections += [(self.dense_prefix(i), c, "against the exact dense depth") for i, c in enumerate(self.dense)]
        for j, (prefix, c, what) in enumerate(sections):
            i = j % len(self.caps)
            lines += [f"## `{prefix}/`: {self._cap_label(i)}, {what}", "",
                      "| camera | " + " | ".join(METRIC_TITLES[k] for k in DEPTH_METRICS) + " | images |",
                      "|---|" + "---:|" * (len(DEPTH_METRICS) + 1)]
            for cam in list(self.spec.cameras) + ["all"]:
                v = c.depth[cam]
                lines.append(f"| {cam} | " + " | ".join(_fmt(v[k]) for k in DEPTH_METRICS) + f" | {v['count']} |")
            lines.append("")
        lines += [f"Pose against odometry ({self.pose['count']} samples): translation error "
                  f"{_fmt(self.pose['trans_err_m'])} m, rotation error {_fmt(self.pose['rot_err_deg'])}°; "
                  f"spread of the translations over the samples: predicted {_fmt(self.pose['pred_spread_m'])} m, "
                  f"true {_fmt(self.pose['true_spread_m'])} m (a net that predicts one motion for all scores 0)", ""]
        return "\n".join(lines)


def _num(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _fmt(v: float) -> str:
    return f"{v:.4f}" if math.isfinite(float(v)) else "–"


# ----------------------------------------------------------------------------- the forward pass


def flip_intrinsics(K: torch.Tensor, width: int) -> torch.Tensor:
    """K [...,3,3] of an image mirrored left-right: u' = (W-1) - u, so fx' = -fx would mirror the
    points; we keep fx and move the principal point, cx' = (W-1) - cx (the mirrored image seen by
    a camera of the same focal length)."""
    K = K.clone()
    K[..., 0, 2] = (width - 1) - K[..., 0, 2]
    return K


def flip_post_process(inv: torch.Tensor, inv_flipped_back: torch.Tensor) -> torch.Tensor:
    """SurroundDepth's (after Monodepth2 and PackNet) blend of an inverse depth with the
    inverse depth of the mirrored image mirrored back: [...,H,W] -> [...,H,W].

    The mean of the two, except in the outer 5-10 % of the width at each side, where a ramp
    takes the mirrored pass's value at the left edge and the direct pass's at the right
    edge (the borders each pass sees without context)."""
    w = inv.shape[-1]
    xs = torch.linspace(0.0, 1.0, w, device=inv.device, dtype=inv.dtype)
    mask = 1.0 - torch.clamp(20.0 * (xs - 0.05), 0.0, 1.0)
    mask_hat = mask.flip(-1)
    mean = 0.5 * (inv + inv_flipped_back)
    return mask_hat * inv + mask * inv_flipped_back + (1.0 - mask - mask_hat) * mean


def predict(model: torch.nn.Module, batch: dict, *, flip: bool = False,
            autocast=contextlib.nullcontext) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (depth [B,N,1,H,W] metres of the target frame at full resolution, fp32; T_src_tgt [B,4,4]).

    With ``flip`` the depth is ``flip_post_process`` of the direct pass and of a pass on the
    mirrored images (both frames, every camera, same ring order and extrinsics, as SurroundDepth
    does; the network reads K only for fx/W, unchanged by a mirror, and E only for the pose, which
    is taken from the direct pass)."""
    with autocast():
        out = model(batch["images"], batch["K"], batch["E"], ego_body=batch.get("occ"))
    depth = out["depth"][0][:, 0].float()
    if flip:
        w = batch["images"].shape[-1]
        with autocast():
            out_f = model(batch["images"].flip(-1), flip_intrinsics(batch["K"], w), batch["E"], with_pose=False)
        back = out_f["depth"][0][:, 0].float().flip(-1)
        depth = 1.0 / flip_post_process(1.0 / depth, 1.0 / back)
    return depth, out["T_src_tgt"]


# ----------------------------------------------------------------------------- the pass


def fixed_vis_keys(loader, num_vis: int) -> list[str] | None:
    """The sample keys rank 0 renders: the first ``num_vis`` keys, in manifest order, of the shards
    rank 0 reads (the same at every evaluation, whatever the worker interleaving).  None when the
    loader is not a ``StreamingLoader`` over a shard folder (then: the first samples seen)."""
    if num_vis <= 0:
        return []
    from pipeline.loader import split_by_rank
    from pipeline.writer import read_manifest

    src = getattr(getattr(loader, "cfg", None), "shards", None)
    if not isinstance(src, (str, os.PathLike)) or not hasattr(loader, "shards"):
        return None
    keys_of = {e["name"]: e["keys"] for e in read_manifest(src)["shards"]}
    keys: list[str] = []
    for s in split_by_rank(loader.shards, 0, getattr(loader, "world_size", 1)):
        keys += keys_of.get(Path(s.path).name, [])
        if len(keys) >= num_vis:
            break
    return keys[:num_vis]


def _progress(enabled: bool, total: int, desc: str):
    if not enabled:
        return None
    import sys

    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="batch", dynamic_ncols=True, file=sys.stderr, mininterval=1.0,
                disable=not sys.stderr.isatty())


@torch.no_grad()
def evaluate(model: torch.nn.Module, loader, accelerator, spec: EvalSpec, *, step: int = 0,
             vis_dir: str | os.PathLike | None = None, autocast=contextlib.nullcontext,
             progress: bool = False) -> EvalResult:
    """Evaluate ``model`` (un-wrapped) on this rank's batches of ``loader`` (evaluation mode);
    collective: every rank calls it, one all-reduce (two with several ranks) at the end.

    model(images [B,2,N,3,H,W], K, E, with_pose=True, ego_body=occ [B,N,1,H,W] or None)
    -> {"depth": [[B,2,N,1,H,W], ...], "T_src_tgt": [B,4,4]} (with_pose=False: the mirrored pass, whose
    motion is not read).
    Rank 0 writes the mosaics of the fixed samples to ``vis_dir/step-<step>/<key>.png``.
    """
    device = accelerator.device
    main = accelerator.is_main_process
    was_training = model.training
    model.eval()
    accs = [DepthMetricAccumulator(spec.cameras, min_depth=spec.min_depth, max_depth=cap) for cap in spec.caps]
    dense_accs = [DepthMetricAccumulator(spec.cameras, min_depth=spec.min_depth, max_depth=cap) for cap in spec.caps]
    dense_seen = 0
    pose = DepthMetricAccumulator(spec.cameras, min_depth=spec.min_depth, max_depth=None)  # its pose part only
    seen = 0
    dmax_hi, dmax_lo, size = -math.inf, math.inf, (0, 0)
    want = fixed_vis_keys(loader, spec.num_vis) if (main and vis_dir is not None) else []
    vis_paths: list[Path] = []
    bar = _progress(progress and main, len(loader), f"evaluate step {step}")
    try:
        for i, batch in enumerate(loader):
            if spec.max_batches and i >= spec.max_batches:
                break
            batch = batch_to_device(batch, device)
            pred, T_pred = predict(model, batch, flip=spec.flip, autocast=autocast)  # [B,N,1,H,W]
            pred_c, gt_c = pred.cpu(), batch["depth"][:, 0].float().cpu()
            dr, has = batch["depth_range"].cpu(), batch["has_depth"].cpu()
            for acc in accs:
                acc.update(pred_c, gt_c, depth_range=dr, has_depth=has)
            has_dense = batch.get("has_dense")
            if has_dense is not None and bool(has_dense.any()):
                dense_c, has_dense = batch["dense"][:, 0].float().cpu(), has_dense.cpu()
                for acc in dense_accs:
                    acc.update(pred_c, dense_c, depth_range=dr, has_depth=has_dense)
                dense_seen += int(has_dense.sum())
            pose.update_pose(T_pred.double().cpu(), odometry_motion(batch["T_world_ego"]).cpu())
            seen += pred.shape[0]
            dmax_hi, dmax_lo = max(dmax_hi, float(dr[:, 1].max())), min(dmax_lo, float(dr[:, 1].min()))
            size = tuple(pred.shape[-2:])
            if want is not None and len(vis_paths) < len(want) or (want is None and len(vis_paths) < spec.num_vis):
                vis_paths += _render(batch, pred_c, gt_c, want, spec, Path(vis_dir), step, len(vis_paths))
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        if was_training:
            model.train()

    # One sum-reduce of every integer state and count, one max-reduce of the depth range and size.
    stat_keys = sorted(getattr(loader, "stats", {}) or {})
    counts = torch.tensor([seen, int(loader.num_samples), dense_seen] + [int(loader.stats[k]) for k in stat_keys],
                          dtype=torch.int64)
    parts = [a.state_tensor() for a in accs + dense_accs] + [pose.state_tensor(), counts]
    state = torch.cat(parts).to(device)
    extent = torch.tensor([dmax_hi, -dmax_lo, float(size[0]), float(size[1])], dtype=torch.float64, device=device)
    if accelerator.num_processes > 1:
        import torch.distributed as dist

        state = accelerator.reduce(state, reduction="sum")
        dist.all_reduce(extent, op=dist.ReduceOp.MAX)
    state, extent = state.cpu(), extent.cpu()
    off = 0
    for a in accs + dense_accs + [pose]:
        n = a.state_tensor().numel()
        a.load_state_tensor(state[off:off + n])
        off += n
    counts = state[off:]
    samples, expected, dense_samples = int(counts[0]), int(counts[1]), int(counts[2])
    hi, lo = float(extent[0]), -float(extent[1])
    caps = [CapResult(max_depth=cap, depth=a.compute(), table=a.format_table(), skipped_images=int(a.skipped_images))
            for cap, a in zip(spec.caps, accs)]
    dense = [CapResult(max_depth=cap, depth=a.compute(), table=a.format_table(), skipped_images=int(a.skipped_images))
             for cap, a in zip(spec.caps, dense_accs)] if dense_samples else []
    return EvalResult(step=step, spec=spec, caps=caps, pose=pose.compute_pose(), samples=samples,
                      expected_samples=expected,
                      loader_stats={k: int(v) for k, v in zip(stat_keys, counts[3:].tolist())},
                      image_size=(int(extent[2]), int(extent[3])) if samples else None,
                      sample_max_depth=hi if (samples and hi == lo) else None, vis=vis_paths,
                      vis_missing=[k for k in (want or []) if not any(p.stem == k for p in vis_paths)], dense=dense)


def _render(batch: dict, pred: torch.Tensor, gt: torch.Tensor, want: list[str] | None, spec: EvalSpec,
            vis_dir: Path, step: int, have: int) -> list[Path]:
    """Mosaics of this batch's samples whose key is in ``want`` (or the first ones when want is None)."""
    out = []
    for b, key in enumerate(batch["key"]):
        if want is not None and key not in want:
            continue
        if want is None and have + len(out) >= spec.num_vis:
            break
        d_min, d_max = (float(v) for v in batch["depth_range"][b])
        mosaic = depth_mosaic(batch["images"][b, 0].float().cpu().numpy(), pred[b, :, 0].numpy(),
                              gt[b, :, 0].numpy() if bool(batch["has_depth"][b]) else None,
                              d_min=max(d_min, spec.min_depth), d_max=d_max, err_max=spec.vis_error_max,
                              cameras=list(spec.cameras))
        path = vis_dir / f"step-{step:08d}" / f"{key}.png"
        write_png(path, mosaic)
        out.append(path)
    return out


# ----------------------------------------------------------------------------- reporting


def check_complete(result: EvalResult, allow_partial: bool) -> None:
    """Raise ``PartialEvaluationError`` when ``result`` is partial and that was not allowed."""
    if not result.complete and not allow_partial:
        raise PartialEvaluationError(
            f"{result.partial_message()}. Rebuild or restore the missing shards (python jobs/build_shards.py "
            f"verify DIR names damaged ones), or allow a partial evaluation with eval.allow_partial=true "
            f"(jobs/evaluate.py: --allow-partial)")


def publish(result: EvalResult, stem: str | os.PathLike, tracker=None, *, extra: dict | None = None,
            title: str = "") -> tuple[Path, Path]:
    """Rank 0: write ``<stem>.json`` and ``<stem>.md`` atomically and, with a tracker, log the
    metrics at ``result.step``, the tag ``semismd.partial_evaluation`` when partial, the mosaics
    (``vis/step-<step>/``) and the reports (``eval/step-<step>.{txt,md,json}``).

    ``extra``: more top-level fields for the JSON (provenance).  Returns (json path, md path)."""
    stem = Path(stem)
    doc = result.to_json() | (extra or {})
    text = json.dumps(doc, indent=1)
    md = result.to_markdown(title)
    json_path, md_path = stem.with_name(stem.name + ".json"), stem.with_name(stem.name + ".md")
    write_atomic(json_path, text)
    write_atomic(md_path, md)
    if tracker is not None:
        tracker.log_metrics(result.metrics, result.step)
        tags = {}
        if result.image_size:
            tags["semismd.image_size"] = f"{result.image_size[0]}x{result.image_size[1]}"
        if not result.complete:
            tags[PARTIAL_TAG] = result.partial_message()
        tracker.set_tags(tags)
        name = f"step-{result.step:08d}"
        for p in result.vis:
            tracker.log_artifact(p, f"vis/{name}")
        tracker.log_text(result.summary(), f"eval/{name}.txt")
        tracker.log_text(md, f"eval/{name}.md")
        tracker.log_text(text, f"eval/{name}.json")
    return json_path, md_path


# ----------------------------------------------------------------------------- inputs of the evaluation and inference jobs


class ShardMismatchError(ValueError):
    """Shards that cannot be evaluated with this model (or are not shards); names the path and field."""


def split_dir(shards: str | os.PathLike, split: str) -> Path:
    """``shards`` itself when it is a shard set (holds manifest.json), else ``shards/<split>``."""
    root = Path(shards)
    if (root / "manifest.json").is_file():
        return root
    if (root / split / "manifest.json").is_file():
        return root / split
    raise ShardMismatchError(f"no shard set at {str(root)!r} or {str(root / split)!r} (no manifest.json); "
                             f"build one with jobs/build_shards.py ... --split {split}")


def first_sample_meta(shard_dir: Path, manifest: dict) -> dict:
    """The JSON metadata of the first readable sample of the set (the image size, ring and depth
    range are per sample; one is read to check them before any work)."""
    import pipeline.writer as writer

    problems = []
    for entry in manifest["shards"]:
        if entry["samples"] == 0:
            continue
        try:
            raw = next(writer.iter_shard_samples(shard_dir / entry["name"]))
            return json.loads(raw["json"])
        except (OSError, writer.ShardReadError, StopIteration, KeyError, ValueError) as e:
            problems.append(f"{entry['name']}: {type(e).__name__}: {e}")
    raise ShardMismatchError(f"{str(shard_dir)!r}: no readable sample in any shard ({'; '.join(problems)[:500]})")


def check_shards(cfg, shard_dir: Path, split: str | None) -> dict:
    """Refuse shards this model cannot be evaluated on, naming what differs: not a complete shard set,
    another dataset (manifest ``source.name`` vs the run's ``data.dataset``), another split
    (manifest ``build_args.split``), another camera ring or count, another depth range (sample
    ``depth_range`` vs ``model.max_depth``), an image size the network refuses.  Returns the
    manifest.  Reads the manifest and one sample; writes nothing."""
    from pipeline.schema import CAMERA_RINGS
    from pipeline.writer import ManifestError, read_manifest

    try:
        manifest = read_manifest(shard_dir)
    except ManifestError as e:
        raise ShardMismatchError(str(e)) from None
    where = f"shards {str(shard_dir)!r}"
    if not manifest["complete"]:
        raise ShardMismatchError(f"{where}: incomplete build ({len(manifest['shards'])} of "
                                 f"{manifest['shards_expected']} shards); finish it with jobs/build_shards.py")
    dataset = cfg.data.dataset
    if manifest["source"]["name"] != dataset:
        raise ShardMismatchError(f"{where} hold dataset {manifest['source']['name']!r} (manifest source.name) but the "
                                 f"model was trained on {dataset!r} (config data.dataset)")
    built = manifest["build_args"].get("split")
    if split is not None and built is not None and built != split:
        raise ShardMismatchError(f"{where} were built for split {built!r} (manifest build_args.split), not {split!r}: "
                                 f"pass the {split} shard set or --split {built}")
    meta = first_sample_meta(shard_dir, manifest)
    ring = list(CAMERA_RINGS[dataset])
    if list(meta.get("cameras", [])) != ring:
        raise ShardMismatchError(f"{where}: sample {meta.get('key')!r} has cameras {meta.get('cameras')} but the model's "
                                 f"dataset {dataset!r} has the ring {ring}")
    if len(ring) != cfg.model.num_cameras:
        raise ShardMismatchError(f"{where}: {len(ring)} cameras per sample, the model is built for "
                                 f"model.num_cameras={cfg.model.num_cameras}")
    d_max = float(meta.get("depth_range", [0, 0])[1])
    if abs(d_max - cfg.model.max_depth) > 1e-6:
        raise ShardMismatchError(f"{where}: samples have depth range D_max {d_max:g} m (sample {meta.get('key')!r} "
                                 f"depth_range) but the model outputs up to model.max_depth={cfg.model.max_depth:g} m")
    from semismd.model import image_size_problem

    h, w = meta.get("image_size", [0, 0])
    problem = image_size_problem(h, w)
    if problem:
        raise ShardMismatchError(f"{where}: sample {meta.get('key')!r} has an {problem}: rebuild the shards with "
                                 f"--height/--width")
    return manifest


# ----------------------------------------------------------------------------- linking evaluation runs to their training run

TAG_KIND = "semismd.kind"  # "evaluation" (jobs/evaluate.py) or "comparison" (jobs/compare_runs.py); absent: training
TAG_EVALUATES = "semismd.evaluates"  # on an evaluation run: the training run's id
TAG_EVALUATIONS = "semismd.evaluations"  # on a training run: its evaluation runs' ids, comma-separated
EVALUATIONS_ARTIFACTS = "evaluations"  # on a training run: one <evaluation run id>.json per evaluation


def link_evaluation(client, train_run_id: str, eval_run_id: str, summary: dict) -> None:
    """Record on the training run that ``eval_run_id`` evaluated it: the id appended to its tag
    ``semismd.evaluations`` and ``evaluations/<eval_run_id>.json`` (``summary``) among its artifacts.
    (The evaluation run itself carries ``semismd.evaluates`` and ``mlflow.parentRunId``.)"""
    run = client.get_run(train_run_id)
    ids = [i for i in run.data.tags.get(TAG_EVALUATIONS, "").split(",") if i]
    if eval_run_id not in ids:
        ids.append(eval_run_id)
    client.set_tag(train_run_id, TAG_EVALUATIONS, ",".join(ids))
    client.log_text(train_run_id, json.dumps(summary, indent=1), f"{EVALUATIONS_ARTIFACTS}/{eval_run_id}.json")


def find_evaluations(client, experiment_ids: list[str], train_run_id: str) -> list:
    """The evaluation runs of a training run, newest first (by the tag on each evaluation run)."""
    return client.search_runs(experiment_ids, filter_string=f"tags.`{TAG_EVALUATES}` = '{train_run_id}'",
                              order_by=["attributes.start_time DESC"])
