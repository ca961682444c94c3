"""The pose network on its own learns the ego motion (issue 18): with the exact depth in the warp and
the photometric loss only, its error on the training pairs falls below what always predicting the
training pairs' mean motion scores.

Independent reference: the synthetic world's odometry (``T_world_ego`` of every frame), from which
this test computes, in numpy, the true motions and the constant-mean predictor's error.  Catches a
pose net that cannot learn (the previous form stayed at 78-126 cm/frame even under direct
supervision), a pose gradient cut, a warp with the inverse motion, and a bound too tight for the
world's motion.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.bench.pose_alone import PoseAloneConfig, run
from pipeline.sources.synthetic import SyntheticWorld

MODEL = dict(sam_encoder="tiny", stst_channels=32, stst_height=4, stst_width=6, stst_heads=2, pose_channels=16)
WORLD = dict(train_scenes=2, train_frames=8, val_scenes=1, val_frames=2, height=64, width=96)


def mean_predictor_cm(scenes: int, frames: int, h: int, w: int, seed: int = 0) -> float:
    """numpy: the training pairs' true translations t_i (inv(T_src) T_tgt, source = previous frame, the
    first frame's the next one), and the mean of |t_i - mean(t)| in cm."""
    world = SyntheticWorld(scenes, frames, h, w, seed=seed, split="train")
    ts = []
    for spec in world.specs():
        sc = world.scene(spec.scene)
        T_tgt = sc.T_world_ego(float(spec.frame))
        T_src = sc.T_world_ego(float(world.source_frame(spec.frame)))
        ts.append((np.linalg.inv(T_src) @ T_tgt)[:3, 3])
    ts = np.array(ts)
    return 100.0 * float(np.linalg.norm(ts - ts.mean(0), axis=1).mean())


def _run(steps: int, **kw) -> dict:
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        cfg = PoseAloneConfig(**WORLD, steps=steps, eval_every=max(1, steps // 6), batch_size=2, probe_pairs=16,
                              loss="photometric", model=MODEL, **kw)
        return run(cfg, log=lambda *_: None)
    finally:
        torch.set_num_threads(threads)


def test_with_the_exact_depth_the_pose_net_beats_the_constant_mean_predictor():
    """Measured (2 threads, 16 training pairs): 130 cm/frame at step 0 (no motion: the zero head),
    STEPS_MEASURED.  The constant-mean predictor scores MEAN_MEASURED on these pairs."""
    mean_cm = mean_predictor_cm(WORLD["train_scenes"], WORLD["train_frames"], WORLD["height"], WORLD["width"])
    res = _run(POSE_STEPS)
    first, last = res["points"][0], res["points"][-1]
    assert first["train_trans_cm"] > 1.5 * mean_cm  # the untrained net predicts no motion, far worse
    assert res["baselines"]["mean"]["train"][0] == pytest.approx(mean_cm, rel=0.02)  # the bench's own baseline agrees
    assert last["train_trans_cm"] < POSE_BOUND * mean_cm, (last, mean_cm)


POSE_STEPS = 150
POSE_BOUND = 0.9
