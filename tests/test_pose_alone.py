"""The pose network on its own learns the ego motion (issue 18): with the synthetic world's exact
depth in the warp, the photometric loss alone must bring its error on the training pairs below
that of always predicting their mean motion.

This catches a pose net that cannot learn (the form before issue 18 went 72 -> 104 cm and then
diverged, worse than the mean's ~40 cm), a motion applied with the wrong sign or frame order in
the warp, a gradient that never reaches the pose head (a zero-initialised last layer left without
one), and bounds that clip the motion (a tanh bound below the world's per-frame motion).

The yardstick is computed here, independently of the code under test: the training pairs' true
motions ``T_src_tgt = inv(T_world_ego(source)) @ T_world_ego(target)`` straight from the world's
trajectories (numpy), their mean, and the mean distance to it.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
import yaml
from pathlib import Path

from pipeline.bench.pose_alone import PoseAloneConfig, run
from pipeline.sources.synthetic import SyntheticWorld

REPO = Path(__file__).resolve().parents[1]
SCENES, FRAMES = 2, 8  # 16 training pairs
# The pose net alone (the rest of the model frozen at its initialisation: no backward beyond the pose
# net, ~0.9 s a step here), batch 2, lr 5e-4, evaluated every 25 steps on all 16 training pairs.
# Measured (2 threads): 111.0 (no motion) -> 53.6 / 36.0 / 37.4 / 31.7 cm at steps 25 / 50 / 75 / 100
# (then 45.2 / 32.2 at 125 / 150) against 46.8 for the mean motion: the mean of steps 50-75 is 0.78x
# the mean predictor's (of 50-100 0.75x; the test stops at 75 to keep the default suite short); the
# bound leaves a margin for the evaluations' swing (+-7 cm).
STEPS, EVAL_EVERY, BATCH, LR, TRAINABLE = 75, 25, 2, 5e-4, "pose"
LATE_FROM, FACTOR = 50, 0.9


def _true_translations(world: SyntheticWorld) -> np.ndarray:
    """[pairs, 3] metres: the translation of T_src_tgt for every pair, in the world's own order."""
    out = []
    for spec in world.specs():
        sc = world.scene(spec.scene)
        T_tgt = sc.T_world_ego(float(spec.frame))
        T_src = sc.T_world_ego(float(world.source_frame(spec.frame)))
        out.append((np.linalg.inv(T_src) @ T_tgt)[:3, 3])
    return np.array(out)


def test_mean_motion_yardstick_matches_the_world():
    """The benchmark's 'predict the mean' baseline is the mean distance of the true motions to their
    mean (a numpy computation from the trajectories); a swapped frame order would not change the
    distance but a wrong source frame would."""
    world = SyntheticWorld(SCENES, FRAMES, 64, 96, seed=0, split="train")
    t = _true_translations(world)
    mean_cm = 100 * float(np.linalg.norm(t - t.mean(0), axis=1).mean())
    zero_cm = 100 * float(np.linalg.norm(t, axis=1).mean())
    assert 20.0 < mean_cm < zero_cm  # the world moves about 1 m per frame, with some spread


@pytest.fixture(scope="module")
def pose_run():
    model = yaml.safe_load((REPO / "jobs" / "configs" / "synthetic.yaml").read_text())["model"]
    cfg = PoseAloneConfig(train_scenes=SCENES, train_frames=FRAMES, val_scenes=1, val_frames=4, steps=STEPS,
                          eval_every=EVAL_EVERY, batch_size=BATCH, lr=LR, probe_pairs=SCENES * FRAMES,
                          trainable=TRAINABLE, model=model)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # as measured: the trajectory depends on the thread count's float rounding
    try:
        return run(cfg, log=lambda *a: None)
    finally:
        torch.set_num_threads(threads)


def test_the_pose_net_alone_beats_the_mean_motion_on_the_training_pairs(pose_run):
    world = SyntheticWorld(SCENES, FRAMES, 64, 96, seed=0, split="train")
    t = _true_translations(world)
    mean_cm = 100 * float(np.linalg.norm(t - t.mean(0), axis=1).mean())
    zero_cm = 100 * float(np.linalg.norm(t, axis=1).mean())
    pts = pose_run["points"]
    # the untrained net predicts no motion (zero-initialised head), so it scores the zero predictor
    assert pts[0]["train_trans_cm"] == pytest.approx(zero_cm, rel=1e-3)
    assert pose_run["baselines"]["mean"]["train"][0] == pytest.approx(mean_cm, rel=1e-6)
    late = [p["train_trans_cm"] for p in pts if p["step"] >= LATE_FROM]
    assert np.mean(late) < FACTOR * mean_cm, ([round(p["train_trans_cm"], 1) for p in pts], mean_cm)


# The cost-volume option (model.pose_correlation_radius) on HELD-OUT worlds: 512 training pairs
# (32 worlds x 16, seed 0), 32 validation pairs (4 x 8, seed 1), the pose net alone, photometric,
# batch 2, lr 5e-4, 300 steps, evaluated every 50.  See the test's docstring for the measurement.
HELD_OUT = dict(train_scenes=32, train_frames=16, val_scenes=4, val_frames=8, steps=300, eval_every=50)
HELD_OUT_LATE_FROM, HELD_OUT_FACTOR = 200, 1.0
HELD_OUT_SPREAD = 0.1  # of the truth's spread (73.4 cm): measured 0.33x; the collapsed forms <= 0.04x


@pytest.mark.slow
def test_the_pose_net_with_cost_volumes_beats_the_mean_motion_on_held_out_worlds():
    """The paper's form of the pose net scores what always predicting the training pairs' mean motion
    scores on held-out worlds (docs/benchmarks.md); with the frames compared explicitly (cost volumes)
    it must do better there: the mean validation error over steps 200-300 below that predictor's
    (the training pairs' mean translation, from the trajectories in numpy, scored on the validation
    pairs).  Catches the cost volumes not reaching the head, their profiles left unstandardised (the
    output then barely varies: measured 2 cm of spread against the truth's 73), a net collapsed to one
    motion for every pair (the paper's form: spread < 0.1 cm), a camera's profile
    read through another camera's map, or the running statistics frozen at their start.
    Measured (2 threads, 3.5-6 min): validation 103.3 (no motion) -> 49.3 / 40.6 / 36.5 / 37.9 / 33.4 / 32.5 cm
    at steps 50 ... 300 against the mean predictor's 42.4: steps 200-300 average 34.6, 0.82x
    (2026-12-20); the same code on 2026-12-21, twice: 50.6 / 39.1 / 54.8 / 44.5 / 37.3 / 34.5, 0.92x (the
    trajectory repeats on one machine, not from machine to machine, so the bound is the predictor itself,
    not 0.9x of it); on 2026-12-24: 48.6 / 45.3 / 40.1 / 45.7 / 40.4 / 39.1, 0.98x, with the spread of
    its predictions 16.9 / 17.0 / 30.4 / 25.8 / 20.3 / 26.7 cm against the truth's 73.4 (steps 200-300:
    24.3, 0.33x of it; the bound is 0.1x).  Failing forms: the paper's form in the same run scored 66.1 / 42.7 / 42.1 over
    steps 200-300 (1.19x); the profiles left unstandardised (flow_norm bypassed) 67.2 / 50.9 / 50.4
    (1.33x)."""
    train_t = _true_translations(SyntheticWorld(32, 16, 64, 96, seed=0, split="train"))
    val_t = _true_translations(SyntheticWorld(4, 8, 64, 96, seed=1, split="val"))
    mean_cm = 100 * float(np.linalg.norm(val_t - train_t.mean(0), axis=1).mean())
    model = yaml.safe_load((REPO / "jobs" / "configs" / "synthetic.yaml").read_text())["model"]
    cfg = PoseAloneConfig(**HELD_OUT, batch_size=BATCH, lr=LR, trainable="pose",
                          model={**model, "pose_correlation_radius": 3})
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        result = run(cfg, log=print)
    finally:
        torch.set_num_threads(threads)
    assert result["baselines"]["mean"]["val"][0] == pytest.approx(mean_cm, rel=1e-3)
    # it must tell the pairs apart: one well-chosen motion for every pair can score below the training
    # mean (the best constant on these pairs, their geometric median, scores 42.0 against its 42.4),
    # never a spread of its predictions (the RMS distance from their mean, against the truth's in numpy)
    true_spread_cm = 100 * float(np.sqrt(((val_t - val_t.mean(0)) ** 2).sum(1).mean()))
    spread = [p["val_spread_cm"] for p in result["points"] if p["step"] >= HELD_OUT_LATE_FROM]
    assert np.mean(spread) > HELD_OUT_SPREAD * true_spread_cm, ([round(p["val_spread_cm"], 1) for p in result["points"]], true_spread_cm)
    late = [p["val_trans_cm"] for p in result["points"] if p["step"] >= HELD_OUT_LATE_FROM]
    assert np.mean(late) < HELD_OUT_FACTOR * mean_cm, ([round(p["val_trans_cm"], 1) for p in result["points"]], mean_cm)
