"""The pose network on its own (issue 18): can it learn the ego motion when the depth is exact?

Training pairs of the synthetic world (seed ``train_seed``) and validation pairs of another seed are
rendered in memory with their exact dense depth.  The model of the synthetic recipe is trained with
ONE of two losses, every parameter free (the pose net reads the encoder's, STST's and depth
decoder's features, so they learn with it):

* ``photometric``: the paper's reprojection loss with the EXACT target depth in the warp (only the
  motion is predicted): what self-supervision asks of the pose net;
* ``supervised``: L1 between the predicted and the true ego motion (axis-angle radians and metres):
  a diagnostic of capacity, no photometry.

``trainable="pose"`` trains the pose network only, on the features of the untrained (frozen) encoder,
STST and depth decoder: the fast form the default test suite uses (no backward beyond the pose net).

The recipe's ``model.pose_refine`` is overridden with ``none``: this measures the pose network itself,
not the direct alignment that refines its motion by default (``jobs/benchmark_direct_alignment.py``).

Reported every ``eval_every`` steps: the translation (cm/frame) and rotation (°/frame) error on a
fixed probe of training pairs and on the validation pairs, in eval mode, beside the two
predictors a learner must beat: always the training pairs' mean motion, and no motion.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from pipeline import schema
from pipeline.loader import collate
from pipeline.sources.synthetic import SyntheticWorld
from semismd.geometry import matrix_to_axis_angle, odometry_motion, pose_vec_to_mat
from semismd.losses import SemiSMDLoss, LossConfig
from semismd.metrics import DepthMetricAccumulator
from semismd.model import ModelConfig, SemiSMD

REPO_ROOT = Path(__file__).resolve().parents[2]
LOSSES = ("photometric", "supervised")
TRAINABLE = ("all", "pose")


@dataclass
class PoseAloneConfig:
    height: int = 64
    width: int = 96
    train_scenes: int = 16
    train_frames: int = 16
    val_scenes: int = 4
    val_frames: int = 8
    train_seed: int = 0
    val_seed: int = 1
    steps: int = 300
    batch_size: int = 2
    lr: float = 5e-4
    loss: str = "photometric"
    eval_every: int = 50
    probe_pairs: int = 32
    seed: int = 0
    trainable: str = "all"  # "all": every parameter; "pose": the pose network only
    model: dict = field(default_factory=dict)


def render_pairs(scenes: int, frames: int, h: int, w: int, seed: int, split: str) -> list:
    world = SyntheticWorld(scenes, frames, h, w, seed=seed, split=split, dense_depth=True)
    return [world.build(s) for s in world.specs()]


def true_motion(batch: dict) -> torch.Tensor:
    """T_src_tgt [B,4,4] float64 from the batch's odometry (``odometry_motion``)."""
    return odometry_motion(batch["T_world_ego"])


def exact_depth(batch: dict, max_depth: float) -> torch.Tensor:
    """The dense truth [B,G,N,1,H,W] metres, sky (0 = none) set to ``max_depth`` (masked by the loss anyway)."""
    d = batch["dense"].float()
    return torch.where(d > 0, d, torch.full_like(d, max_depth))


def _accumulate(pairs) -> tuple[float, float, float]:
    """(translation error cm, rotation error °, spread of the predicted translations cm: the RMS distance
    from their mean) of ``(T_pred, T_true)`` pairs of [B,4,4], through the evaluation's own accumulator
    (``DepthMetricAccumulator.update_pose``)."""
    acc = DepthMetricAccumulator(schema.CAMERA_RINGS["synthetic"])
    for T_pred, T_true in pairs:
        acc.update_pose(T_pred, T_true)
    res = acc.compute_pose()
    return 100.0 * res["trans_err_m"], res["rot_err_deg"], 100.0 * res["pred_spread_m"]


def _errors(model: SemiSMD, batches: list[dict]) -> tuple[float, float, float]:
    """The model's errors on ``batches`` in eval mode (``_accumulate``; the spread is 0 for a net that
    predicts one motion for every pair)."""
    model.eval()
    with torch.no_grad():
        res = _accumulate((model(b["images"], b["K"], b["E"])["T_src_tgt"].double(), true_motion(b)) for b in batches)
    model.train()
    return res


def _baseline(batches: list[dict], T_const: torch.Tensor) -> tuple[float, float]:
    """(translation error cm, rotation error °) of always predicting ``T_const`` [1,4,4]."""
    return _accumulate((T_const.expand_as(T), T) for T in map(true_motion, batches))[:2]


def run(cfg: PoseAloneConfig, log=print) -> dict:
    if cfg.loss not in LOSSES:
        raise ValueError(f"pose_alone: loss must be one of {LOSSES}, got {cfg.loss!r}")
    if cfg.trainable not in TRAINABLE:
        raise ValueError(f"pose_alone: trainable must be one of {TRAINABLE}, got {cfg.trainable!r}")
    torch.manual_seed(cfg.seed)
    t0 = time.perf_counter()
    train = render_pairs(cfg.train_scenes, cfg.train_frames, cfg.height, cfg.width, cfg.train_seed, "train")
    val = render_pairs(cfg.val_scenes, cfg.val_frames, cfg.height, cfg.width, cfg.val_seed, "val")
    log(f"rendered {len(train)} training and {len(val)} validation pairs in {time.perf_counter() - t0:.0f} s")
    probe = [collate(train[i:i + 8]) for i in range(0, min(cfg.probe_pairs, len(train)), 8)]
    val_b = [collate(val[i:i + 8]) for i in range(0, len(val), 8)]
    # the constant predictors: the training pairs' mean motion (as a matrix from the mean vectors), none
    all_T = torch.cat([true_motion(collate(train[i:i + 32])) for i in range(0, len(train), 32)])
    mean_T = pose_vec_to_mat(matrix_to_axis_angle(all_T[:, :3, :3]).mean(0, keepdim=True),
                             all_T[:, :3, 3].mean(0, keepdim=True)).double()
    eye = torch.eye(4, dtype=torch.float64)[None]
    baselines = {"mean": {"train": _baseline(probe, mean_T), "val": _baseline(val_b, mean_T)},
                 "zero": {"train": _baseline(probe, eye), "val": _baseline(val_b, eye)}}
    # the pose NET is measured: the direct alignment (the default, model.pose_refine) would replace its
    # motion by one found from the depth and the images (jobs/benchmark_direct_alignment.py measures that)
    mcfg = ModelConfig(**{**cfg.model, "pose_refine": "none"})
    model = SemiSMD(mcfg)
    model.train()
    if cfg.trainable == "pose":
        for name, p in model.named_parameters():
            p.requires_grad_(name.startswith("pose."))
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.lr)
    loss_fn = SemiSMDLoss(LossConfig(use_depth=False, use_curvature=False, use_semantic=False, balance=False))
    rng = np.random.default_rng(cfg.seed)
    points = []

    def record(step: int, seconds: float) -> None:
        tr, vr = _errors(model, probe), _errors(model, val_b)
        points.append({"step": step, "seconds": seconds, "train_trans_cm": tr[0], "train_rot_deg": tr[1],
                       "train_spread_cm": tr[2], "val_trans_cm": vr[0], "val_rot_deg": vr[1], "val_spread_cm": vr[2]})
        log(f"step {step:5d}  train {tr[0]:7.1f} cm {tr[1]:6.3f} deg (spread {tr[2]:5.1f} cm)   "
            f"val {vr[0]:7.1f} cm {vr[1]:6.3f} deg (spread {vr[2]:5.1f} cm)")

    record(0, 0.0)
    clock = 0.0
    for step in range(1, cfg.steps + 1):
        t = time.perf_counter()
        idx = rng.choice(len(train), size=cfg.batch_size, replace=False)
        batch = collate([train[i] for i in idx])
        out = model(batch["images"], batch["K"], batch["E"])
        if cfg.loss == "photometric":
            d = exact_depth(batch, mcfg.max_depth)
            total, _ = loss_fn({"depth": [d], "T_cam": out["T_cam"]}, batch)
        else:
            T = true_motion(batch).float()
            total = ((out["axisangle"] - matrix_to_axis_angle(T[:, :3, :3])).abs().sum(-1)
                     + (out["translation"] - T[:, :3, 3]).abs().sum(-1)).mean()
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        clock += time.perf_counter() - t
        if step % cfg.eval_every == 0 or step == cfg.steps:
            record(step, clock)
    return {"config": cfg.__dict__, "baselines": baselines, "points": points}


def table(result: dict) -> str:
    b = result["baselines"]
    lines = [f"{'':<22} {'train cm':>9} {'train °':>8} {'val cm':>8} {'val °':>7} {'val spread cm':>13}"]
    for name, key in (("predict the mean", "mean"), ("predict no motion", "zero")):
        lines.append(f"{name:<22} {b[key]['train'][0]:9.1f} {b[key]['train'][1]:8.3f} "
                     f"{b[key]['val'][0]:8.1f} {b[key]['val'][1]:7.3f} {0.0:13.1f}")
    for p in result["points"]:
        lines.append(f"{'step ' + str(p['step']):<22} {p['train_trans_cm']:9.1f} {p['train_rot_deg']:8.3f} "
                     f"{p['val_trans_cm']:8.1f} {p['val_rot_deg']:7.3f} {p['val_spread_cm']:13.1f}")
    return "\n".join(lines)


def write_json(result: dict, path: str | os.PathLike) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(result, indent=1))
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    """``jobs/benchmark_pose_alone.py``: the model of a recipe (default the synthetic one), the
    PoseAloneConfig fields as flags; prints the table and writes the JSON."""
    import argparse
    import sys

    import yaml

    d = PoseAloneConfig()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], allow_abbrev=False)
    for name, value in d.__dict__.items():
        if name == "model":
            continue
        p.add_argument("--" + name.replace("_", "-"), type=type(value), default=value,
                       choices=LOSSES if name == "loss" else TRAINABLE if name == "trainable" else None)
    p.add_argument("--recipe", default=str(REPO_ROOT / "jobs" / "configs" / "synthetic.yaml"),
                   help="the model section of this recipe is the model trained")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", default=str(REPO_ROOT / "bench" / "pose_alone.json"))
    args = p.parse_args(argv)
    try:
        model = (yaml.safe_load(Path(args.recipe).read_text()) or {}).get("model") or {}
    except (OSError, yaml.YAMLError) as e:
        print(f"benchmark_pose_alone: --recipe {args.recipe}: {e}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    cfg = PoseAloneConfig(**{k: getattr(args, k) for k in d.__dict__ if k != "model"}, model=model)
    result = run(cfg)
    print(table(result))
    write_json(result, args.json)
    print(f"wrote {args.json}")
    return 0
