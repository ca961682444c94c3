"""Direct alignment of the ego motion on its own (``semismd.direct_alignment``, ``model.pose_refine='direct'``).

Validation pairs of the synthetic world are rendered with their exact dense depth, and the rig's
motion is aligned from the images and a depth map: the exact one, the exact one with per-pixel
log-normal noise, one uniformly too far, and one constant (what an untrained depth net gives).
Nothing is trained: this measures what the alignment can recover when the depth is right, and how
its error follows the depth's, beside always predicting the pairs' mean motion and no motion.

Reported per case: the translation error (cm/frame: mean, median, worst), the rotation error
(°/frame, mean), the ratio of the predicted to the true forward motion (median; 1 = the metric
scale is right), and seconds per pair.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from pipeline.bench.pose_alone import exact_depth, render_pairs, true_motion
from pipeline.fileio import write_atomic
from pipeline.loader import collate
from semismd.direct_alignment import align_ego_motion, forward_starts
from semismd.geometry import matrix_to_axis_angle

REPO_ROOT = Path(__file__).resolve().parents[2]


@dataclass
class DirectAlignmentBenchConfig:
    height: int = 64
    width: int = 96
    scenes: int = 4
    frames: int = 8
    seed: int = 1
    split: str = "val"
    levels: int = 4
    iters: int = 5
    noise: float = 0.2
    """Sigma of the per-pixel log-normal depth noise of the 'noisy' case."""
    scale: float = 1.3
    """Depth factor of the 'too far' case."""
    constant_depth: float = 10.0
    starts: list = field(default_factory=lambda: [0.0, 1.0, -1.0])
    max_depth: float = 80.0


def _errors(T_pred: torch.Tensor, T_true: torch.Tensor) -> dict:
    t_err = 100 * (T_pred[:, :3, 3] - T_true[:, :3, 3]).norm(dim=-1)
    w_err = np.degrees(1) * (matrix_to_axis_angle(T_pred[:, :3, :3]) - matrix_to_axis_angle(T_true[:, :3, :3])).norm(dim=-1)
    ratio = T_pred[:, 0, 3] / T_true[:, 0, 3]
    return {"trans_cm_mean": float(t_err.mean()), "trans_cm_median": float(t_err.median()),
            "trans_cm_max": float(t_err.max()), "rot_deg_mean": float(w_err.mean()),
            "forward_ratio_median": float(ratio.median())}


def run(cfg: DirectAlignmentBenchConfig, log=print) -> dict:
    pairs = render_pairs(cfg.scenes, cfg.frames, cfg.height, cfg.width, cfg.seed, cfg.split)
    b = collate(pairs)
    T_true = true_motion(b)
    B = T_true.shape[0]
    exact = exact_depth(b, cfg.max_depth)[:, 0, :, 0].double()
    gen = torch.Generator().manual_seed(0)
    depths = {
        "exact depth": exact,
        f"exact x lognormal noise (sigma {cfg.noise})": exact * torch.exp(cfg.noise * torch.randn(exact.shape, generator=gen,
                                                                                                  dtype=exact.dtype)),
        f"exact x {cfg.scale} (too far)": exact * cfg.scale,
        f"constant {cfg.constant_depth:g} m": torch.full_like(exact, cfg.constant_depth),
    }
    eye = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
    mean_T = eye.clone()
    mean_T[:, :3, 3] = T_true[:, :3, 3].mean(0)
    rows = {"always the mean motion": _errors(mean_T, T_true), "always no motion": _errors(eye, T_true)}
    cases = [("exact depth, from no motion only", depths["exact depth"], [0.0])]
    cases += [(f"{name}, from {cfg.starts}", d, cfg.starts) for name, d in depths.items()]
    for name, depth, xs in cases:
        t0 = time.perf_counter()
        T, _ = align_ego_motion(b["images"][:, 0], b["images"][:, 1], depth, b["K"][:, 0], b["K"][:, 1], b["E"],
                                forward_starts(B, xs), levels=cfg.levels, iters=cfg.iters)
        rows[name] = {**_errors(T, T_true), "seconds_per_pair": (time.perf_counter() - t0) / B}
        log(f"{name}: {rows[name]}")
    return {"config": cfg.__dict__, "pairs": B, "rows": rows}


def table(result: dict) -> str:
    lines = [f"{result['pairs']} pairs ({result['config']['split']} worlds, seed {result['config']['seed']}, "
             f"{result['config']['height']}x{result['config']['width']})",
             f"{'case':<58} {'t mean cm':>9} {'median':>7} {'worst':>7} {'rot °':>6} {'fwd ratio':>9} {'s/pair':>7}"]
    for name, r in result["rows"].items():
        s = r.get("seconds_per_pair")
        lines.append(f"{name:<58} {r['trans_cm_mean']:9.1f} {r['trans_cm_median']:7.1f} {r['trans_cm_max']:7.1f} "
                     f"{r['rot_deg_mean']:6.3f} {r['forward_ratio_median']:9.2f} {'' if s is None else f'{s:.3f}':>7}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``jobs/benchmark_direct_alignment.py``: the config's fields as flags; prints the table, writes the JSON."""
    import argparse

    d = DirectAlignmentBenchConfig()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], allow_abbrev=False)
    for name, value in d.__dict__.items():
        if name == "starts":
            p.add_argument("--starts", type=float, nargs="+", default=value, help="forward metres per frame")
        else:
            p.add_argument("--" + name.replace("_", "-"), type=type(value), default=value)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", default=str(REPO_ROOT / "bench" / "direct_alignment.json"))
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    result = run(DirectAlignmentBenchConfig(**{k: getattr(args, k) for k in d.__dict__}))
    print(table(result))
    write_atomic(args.json, json.dumps(result, indent=1))
    print(f"wrote {args.json}")
    return 0
