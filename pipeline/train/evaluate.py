"""Evaluation in the training loop: exact metrics over the validation split.

Each rank runs the un-wrapped model (no DDP collectives in the forward, since
ranks may hold different numbers of validation batches) over its share of the
validation shards (the loader's evaluation mode reads every sample exactly
once across ranks), accumulates per-camera sums locally in a
``DepthMetricAccumulator`` and all-reduces the integer state once at the end:
the result equals a single-process evaluation of the whole split.  Rank 0
prints the per-camera table and renders the depth mosaics of its first
``num_vis`` samples (the same samples every evaluation: evaluation order is
fixed).
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from pathlib import Path

import torch

from pipeline.loader import batch_to_device
from semismd.metrics import DEPTH_METRICS, DepthMetricAccumulator
from pipeline.train.tracking import depth_mosaic, write_png


@dataclass
class EvalResult:
    """metrics: flat ``{"val/CAM_FRONT/abs_rel": ..., "val/all/abs_rel": ..., "val/pose/trans_err_m": ...}``;
    table: the printed per-camera table; samples: validation samples evaluated over all ranks;
    expected_samples: samples the manifests promise; vis: paths of the mosaics written (rank 0)."""

    metrics: dict[str, float]
    table: str
    samples: int
    expected_samples: int
    vis: list[Path] = field(default_factory=list)


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}


def flat_metrics(acc: DepthMetricAccumulator) -> dict[str, float]:
    res = acc.compute()
    out = {}
    for cam, vals in res.items():
        for k in DEPTH_METRICS:
            out[f"val/{cam}/{k}"] = float(vals[k])
        out[f"val/{cam}/images"] = float(vals["count"])
    pose = acc.compute_pose()
    for k, v in pose.items():
        out[f"val/pose/{'samples' if k == 'count' else k}"] = float(v)
    return out


@torch.no_grad()
def evaluate(model: torch.nn.Module, loader, accelerator, *, cameras: list[str], step: int,
             min_depth: float = 0.1, max_depth: float | None = None, max_batches: int = 0,
             num_vis: int = 0, vis_dir: str | Path | None = None, vis_error_max: float = 5.0,
             autocast=contextlib.nullcontext) -> EvalResult:
    """Evaluate ``model`` (un-wrapped) on this rank's validation batches; collective (one reduce).

    model(images [B,2,N,3,H,W], K, E) -> {"depth": [ [B,2,N,1,H,W], ...], "T_src_tgt": [B,4,4]}.
    Metrics: frame f0 (target) at scale 0 against its LiDAR depth, in
    (min_depth, D_max) with D_max = ``max_depth`` or each sample's depth_range;
    pose: predicted ``T_src_tgt`` against odometry ``inv(T_world_ego[:,1]) @ T_world_ego[:,0]``.
    """
    device = accelerator.device
    was_training = model.training
    model.eval()
    acc = DepthMetricAccumulator(cameras, min_depth=min_depth, max_depth=max_depth)
    seen = 0
    vis_paths: list[Path] = []
    try:
        for i, batch in enumerate(loader):
            if max_batches and i >= max_batches:
                break
            batch = batch_to_device(batch, device)
            with autocast():
                out = model(batch["images"], batch["K"], batch["E"])
            pred = out["depth"][0][:, 0].float()  # [B,N,1,H,W] target frame, full resolution
            gt = batch["depth"][:, 0]
            acc.update(pred.cpu(), gt.cpu(), depth_range=batch["depth_range"].cpu(),
                       has_depth=batch["has_depth"].cpu())
            T = batch["T_world_ego"].double()
            T_gt = torch.linalg.inv(T[:, 1]) @ T[:, 0]
            acc.update_pose(out["T_src_tgt"].double().cpu(), T_gt.cpu())
            seen += pred.shape[0]
            if accelerator.is_main_process and vis_dir is not None and len(vis_paths) < num_vis:
                for b in range(pred.shape[0]):
                    if len(vis_paths) >= num_vis:
                        break
                    d_min, d_max = (float(v) for v in batch["depth_range"][b])
                    mosaic = depth_mosaic(batch["images"][b, 0].float().cpu().numpy(),
                                          pred[b, :, 0].cpu().numpy(), gt[b, :, 0].float().cpu().numpy(),
                                          d_min=max(d_min, 0.1), d_max=d_max, err_max=vis_error_max)
                    path = Path(vis_dir) / f"step-{step:08d}" / f"{batch['key'][b]}.png"
                    write_png(path, mosaic)
                    vis_paths.append(path)
    finally:
        if was_training:
            model.train()
    counts = torch.tensor([seen, int(loader.num_samples)], dtype=torch.int64, device=device)
    state = torch.cat([acc.state_tensor().to(device), counts])
    if accelerator.num_processes > 1:
        state = accelerator.reduce(state, reduction="sum")
    acc.load_state_tensor(state[:-2].cpu())
    samples, expected = int(state[-2]), int(state[-1])
    return EvalResult(metrics=flat_metrics(acc), table=acc.format_table(), samples=samples,
                      expected_samples=expected, vis=vis_paths)
