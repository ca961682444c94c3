"""The model learns: metric depth and ego motion on synthetic worlds it never saw, judged by the
world's exact dense depth (and its LiDAR) and odometry.

These are the tests that notice when training stops producing a model: a learning rate never
applied, a loss whose gradient does not reach the network or points the wrong way, a depth
loss switched off, a warp with the wrong frame, an evaluation against the wrong frame.  Each
trains the shipped synthetic recipe (``jobs/configs/synthetic.yaml``) on training worlds of seed
0 and evaluates on validation worlds of seed 1 (other scenes, never seen in training), with the
trainer's own evaluation at step 0 and at the end.  The bounds are measured (docs/benchmarks.md: the
learning benchmark), with a margin for the difference between machines' floating point.

``jobs/benchmark_learning.py`` is the long form (a time budget per variant, curves, JSON); the
last test runs it for a few steps and checks what it writes.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.sources.synthetic import SyntheticWorld
from pipeline.train.config import load_config
from pipeline.writer import write_shards

REPO = Path(__file__).resolve().parents[1]
RECIPE = REPO / "jobs" / "configs" / "synthetic.yaml"
H, W = 64, 96


@pytest.fixture(scope="module")
def worlds(tmp_path_factory) -> Path:
    """16 training pairs (4 scenes x 4 frames, seed 0) and 6 validation pairs (2 x 3, seed 1)."""
    root = tmp_path_factory.mktemp("learning_worlds")
    write_shards(SyntheticWorld(4, 4, H, W, seed=0, split="train"), root / "train", samples_per_shard=4,
                 progress=False)
    write_shards(SyntheticWorld(2, 3, H, W, seed=1, split="val"), root / "val", samples_per_shard=3, progress=False)
    return root


def _train(worlds: Path, tmp_path: Path, steps: int, *sets: str) -> list[dict]:
    """Train the shipped recipe for ``steps`` steps; the validation metrics at step 0 and at the end."""
    from pipeline.train.trainer import run

    tokens = ["--data.shards", str(worlds), "--runs_dir", str(tmp_path / "runs"), "--run", "learn",
              "--set", f"train.max_steps={steps}", "--set", "eval.every_steps=0", "--set", "eval.at_start=true",
              "--set", "checkpoint.every_steps=0", "--set", "eval.num_vis=0", "--set", "tracking.enabled=false",
              "--set", "train.progress_bar=false", "--set", "data.num_workers=0", "--set", "data.val_num_workers=0"]
    # The recipe warms up for 32 steps here (its floor, schedule.warmup_min_steps; a quarter epoch of
    # these 16 pairs is 4, with which the depth collapsed to its lower bound: dense AbsRel 0.98 for good)
    for kv in sets:
        tokens += ["--set", kv]
    # Two threads, as measured: the trajectory depends on the float rounding of the thread count, and
    # other test modules set torch's thread count for the whole session.
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        res = run(load_config(RECIPE, tokens))
    finally:
        torch.set_num_threads(threads)
    evals = sorted((Path(res.run_dir) / "eval").glob("step-*.json"))
    metrics = [json.loads(p.read_text())["metrics"] for p in evals]
    # the trajectory, for re-measuring the bounds (pytest -s shows it; a failure shows it anyway)
    print(f"learning run, {steps} steps: (dense AbsRel, dense δ<1.25, cm/frame, LiDAR AbsRel) per evaluation:",
          [tuple(round(x, 3) for x in _summary(m)) for m in metrics])
    return metrics


def _summary(m: dict) -> tuple[float, float, float, float]:
    """(dense AbsRel, dense δ<1.25, translation cm/frame, LiDAR AbsRel): the validation worlds carry
    their exact depth, the referee; the LiDAR is ~5 beams at 64x96 and can be fitted alone (issue 18)."""
    return (m["val_dense/all/abs_rel"], m["val_dense/all/a1"], 100.0 * m["val/pose/trans_err_m"],
            m["val/all/abs_rel"])


def _settled(evals: list[dict]) -> tuple[float, float, float]:
    """The median of the last three evaluations, metric by metric.  Short runs of this model swing
    by +-0.1 in AbsRel from one evaluation to the next (measured; the swing depends on the float
    rounding of the machine and thread count), so one evaluation is no fair judge."""
    rows = [_summary(m) for m in evals[-3:]]
    return tuple(sorted(col)[1] for col in zip(*rows))


@pytest.mark.slow  # 2.5-3 minutes: the default suite keeps the cheaper checks of the same bugs (docs/testing.md)
def test_a_short_run_learns_metric_depth_and_ego_motion_on_worlds_it_never_saw(worlds, tmp_path):
    """120 steps of the full model (about two minutes), evaluated every 20: validation AbsRel against the
    exact dense depth and the ego-motion error fall well below the untrained model's and δ<1.25 rises.
    Measured (64x96, 2 threads, the motion by direct alignment, the default since 2026-12-24, 32
    warm-up steps): step 0 dense AbsRel 0.742, δ<1.25 0.022, translation 83 cm/frame (aligned through
    the untrained depth); the last three evaluations dense AbsRel 0.684 / 0.509 / 0.523, δ<1.25 0.32 /
    0.40 / 0.50, translation 24 / 12 / 15 cm, LiDAR AbsRel 0.640 / 0.457 / 0.456: the dense bound
    moved from 0.57 to 0.60 and the translation's from 80 to 40 cm (the paper's pose net scores ~70
    here: a bound that catches the alignment's motion not reaching the output).
    Before (the paper's pose net of issue 18, the recipe's 4 warm-up steps): step 0 dense AbsRel 0.742, δ<1.25
    0.022, translation 88 cm/frame (the untrained net predicts exactly no motion); the last three
    evaluations dense AbsRel 0.419 / 0.505 / 0.463, δ<1.25 0.47 / 0.24 / 0.51, translation 70 / 69 /
    69 cm, LiDAR AbsRel 0.363 / 0.481 / 0.398 (re-measured after the semantic term's fix of issue 18;
    before it 0.453 / 0.473 / 0.485 dense); with the fused optimizer (optim.fused, float rounding
    only) dense 0.457 / 0.416 / 0.400, δ<1.25 0.31 / 0.43 / 0.55, 65 / 68 / 67 cm, LiDAR 0.413 / 0.371
    / 0.341.  Fails when the schedule is not applied (lr 0), the
    depth loss's gradient is cut or its sign flipped, the aligned motion does not reach the warp and
    the output (the pose net's instead), or the evaluation reads another frame's truth."""
    evals = _train(worlds, tmp_path, 120, "eval.every_steps=20")
    first, last = _summary(evals[0]), _settled(evals)
    assert len(evals) == 7 and first[0] > 0.6 and first[2] > 60, first  # the untrained model, for scale
    assert last[0] < LEARN_120["dense_abs_rel"], (first, last)
    assert last[1] > LEARN_120["dense_a1"], (first, last)
    assert last[2] < LEARN_120["trans_cm"], (first, last)
    assert last[3] < LEARN_120["abs_rel"], (first, last)


@pytest.mark.slow
def test_a_longer_run_learns_depth_and_ego_motion(worlds, tmp_path):
    """400 steps of the full model (25 epochs of the 16 pairs, about 9 minutes), evaluated every 50.
    Measured (2 threads, the motion by direct alignment, 32 warm-up steps): the last three
    evaluations dense AbsRel 0.397 / 0.400 / 0.397, δ<1.25 0.64 / 0.64 / 0.64, translation 11.0 / 9.8 /
    8.8 cm, LiDAR AbsRel 0.337 / 0.343 / 0.339 (from 0.742, 0.022, 83, 0.744 at step 0): the
    translation bound moved from 82 to 30 cm, the others kept.
    Before (2 threads, the pose net of issue 18, after the semantic term's fix): the last three
    evaluations dense AbsRel 0.426 / 0.415 / 0.429, δ<1.25 0.57 / 0.58 / 0.58, translation 72 / 71 /
    71 cm, LiDAR AbsRel 0.361 / 0.352 / 0.364 (from 0.742, 0.022, 88, 0.744 at step 0; before the fix
    0.523 / 0.388 / 0.394 dense); with the fused optimizer (optim.fused, float rounding only) dense
    0.494 / 0.439 / 0.451, δ<1.25 0.56 / 0.62 / 0.60, 70 / 71 / 71 cm, LiDAR 0.429 / 0.376 / 0.388:
    the dense bound moved from 0.47 to 0.50 and the LiDAR one from 0.42 to 0.45 to keep their
    margins.  Far from the goals: docs/benchmarks.md, the learning benchmark."""
    evals = _train(worlds, tmp_path, 400, "train.epochs=25", "eval.every_steps=50")
    first, last = _summary(evals[0]), _settled(evals)
    assert last[0] < LEARN_400["dense_abs_rel"], (first, last)
    assert last[1] > LEARN_400["dense_a1"], (first, last)
    assert last[2] < LEARN_400["trans_cm"], (first, last)
    assert last[3] < LEARN_400["abs_rel"], (first, last)


def test_learning_benchmark_writes_one_curve_per_variant_and_switched_off_modules_are_absent(tmp_path, capsys):
    """A few steps of two variants: the JSON holds one curve per variant, each with the untrained
    point (step 0) and a later one, its metrics (LiDAR and dense, validation and training-pair pose)
    equal to the trainer's evaluation files; the SAM-off variant's checkpoint has no adapter or SAM
    weights (a switched-off module has no parameters); depth_only switches the other losses off."""
    sys.path.insert(0, str(REPO / "jobs"))
    import benchmark_learning

    out = tmp_path / "learning.json"
    rc = benchmark_learning.main([
        "--minutes", "0.05", "--eval-minutes", "1", "--train-scenes", "1", "--train-frames", "2", "--val-scenes",
        "1", "--val-frames", "2", "--variants", "depth_only,no_sam", "--threads", "1", "--shards-dir",
        str(tmp_path / "shards"), "--runs-dir", str(tmp_path / "runs"), "--json", str(out),
        "--set", "tracking.enabled=false", "--set", "data.num_workers=0", "--set", "data.val_num_workers=0",
        "--set", "model.pose_refine=none"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert list(res["variants"]) == ["depth_only", "no_sam"] and out.with_suffix(".png").exists()
    # the constant-motion yardsticks come from the worlds' trajectories; the untrained pose net predicts
    # no motion, so the trainer's evaluation of it must score the "no motion" yardstick (hence the pose
    # net's own motion here, pose_refine none: the default aligns a motion through the untrained depth)
    base = res["config"]["motion_baselines"]
    assert base["mean"]["val_cm"] < base["zero"]["val_cm"]
    for v in res["variants"].values():
        assert v["pose_refine"] == "none"  # recorded: --report tells the recipes' motions apart
        assert v["points"][0]["trans_cm"] == pytest.approx(base["zero"]["val_cm"], rel=1e-4)
    for name, v in res["variants"].items():
        pts = v["points"]
        assert pts[0]["step"] == 0 and pts[-1]["step"] == v["steps"] > 0, (name, pts)
        files = sorted((Path(v["run_dir"]) / "eval").glob("step-*.json"))
        last = json.loads(files[-1].read_text())["metrics"]
        assert pts[-1]["abs_rel"] == last["val/all/abs_rel"]
        # the validation worlds carry the exact depth: dense metrics beside the LiDAR ones
        assert pts[-1]["dense_abs_rel"] == last["val_dense/all/abs_rel"] != last["val/all/abs_rel"]
        assert pts[-1]["dense_a1"] == last["val_dense/all/a1"]
        assert pts[-1]["trans_cm"] == pytest.approx(100 * last["val/pose/trans_err_m"])
        # how much the predictions vary over the pairs: none for the untrained net (it predicts no
        # motion for every pair); the truth's spread is the same pairs' at every evaluation
        assert pts[0]["spread_cm"] == pytest.approx(0.0, abs=1e-3)
        assert pts[-1]["spread_cm"] == pytest.approx(100 * last["val/pose/pred_spread_m"])
        assert pts[-1]["true_spread_cm"] == pytest.approx(pts[0]["true_spread_cm"]) and pts[0]["true_spread_cm"] > 10
        # the training pairs' pose error: none before the first step, the trainer's mean after
        train_pose = json.loads(files[-1].read_text())["train_pose"]
        assert pts[0]["train_trans_cm"] is None and pts[-1]["train_trans_cm"] == pytest.approx(
            100 * train_pose["trans_err_m"]) and train_pose["batches"] == v["steps"]
        ckpt = sorted((Path(v["run_dir"]) / "checkpoints").glob("step-*"))[-1]
        weights = next(p for p in ckpt.rglob("*") if p.suffix in (".safetensors", ".bin", ".pt") and "model" in p.name)
        if weights.suffix == ".safetensors":
            from safetensors.torch import load_file

            keys = set(load_file(str(weights)))
        else:
            keys = set(torch.load(weights, map_location="cpu", weights_only=True))
        has_adapter = any(k.startswith(("adapter.", "sam.")) for k in keys)
        assert has_adapter == (name != "no_sam"), (name, sorted(keys)[:5])
        config = (Path(v["run_dir"]) / "config.yaml").read_text()
        assert ("use_reprojection: false" in config) == (name == "depth_only"), name
    printed = capsys.readouterr().out
    assert "no_sam" in printed and "dense AbsRel" in printed



def test_sigterm_stops_the_learning_benchmark_not_just_its_variant(tmp_path):
    """SIGTERM (what a scheduler sends) during the first of two variants: the trainer saves its
    checkpoint and the benchmark stops with 143, the JSON holding the first variant marked as cut
    short and no second run started (before, the next variant began training as if nothing had
    happened, so an operator's SIGTERM did not stop the benchmark)."""
    import os
    import signal
    import subprocess
    import time

    out = tmp_path / "learning.json"
    runs = tmp_path / "runs"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([
        sys.executable, str(REPO / "jobs" / "benchmark_learning.py"), "--minutes", "10", "--eval-minutes", "0.05",
        "--train-scenes", "1", "--train-frames", "2", "--val-scenes", "1", "--val-frames", "2",
        "--variants", "depth_only,no_sam", "--threads", "1", "--shards-dir", str(tmp_path / "shards"),
        "--runs-dir", str(runs), "--json", str(out), "--set", "tracking.enabled=false",
        "--set", "data.num_workers=0", "--set", "data.val_num_workers=0"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 300
        while len(list(runs.glob("*/*depth_only/eval/step-*.json"))) < 2:  # trained past its first evaluation
            assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read()[-3000:]
            time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=180)
        log = proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == 143, log[-3000:]
    res = json.loads(out.read_text())
    assert list(res["variants"]) == ["depth_only"], log[-3000:]
    assert res["variants"]["depth_only"]["stopped_by_signal"] == signal.SIGTERM
    assert not list(runs.glob("*/*no_sam")), "the second variant started after SIGTERM"
    assert "variants after it not run" in log


def test_equal_steps_comparison_takes_each_variants_evaluation_at_the_common_step():
    """Variants are compared at equal steps as well as equal minutes: the common step is the fewest
    any variant reached (here 250), and each variant contributes its last evaluation at or before
    it, never a later one (which would credit a faster variant with training the slower never had)."""
    from pipeline.bench.learning import at_equal_steps, table_equal_steps

    def pt(step, dense):
        return {"step": step, "minutes": step / 50, "dense_abs_rel": dense, "dense_a1": 0.5, "abs_rel": 0.4,
                "a1": 0.5, "trans_cm": 50.0}

    result = {"variants": {"fast": {"points": [pt(0, 0.7), pt(200, 0.5), pt(300, 0.4), pt(400, 0.3)]},
                           "slow": {"points": [pt(0, 0.7), pt(120, 0.6), pt(250, 0.45)]}}}
    S, pts = at_equal_steps(result)
    assert S == 250 and pts["fast"]["step"] == 200 and pts["slow"]["step"] == 250
    text = table_equal_steps(result)
    assert "step 250" in text and "0.500" in text and "0.450" in text and "0.300" not in text


def test_repeats_interleave_the_variants_each_run_in_its_own_folder_and_the_summary_averages_them(
        tmp_path, monkeypatch, capsys):
    """--repeats 2 of two variants: the trainer is called full, depth_only, full, depth_only (the machine's
    speed drifts, so one variant's repeats back to back would give it another hour), each time with a
    run name of its own (the trainer refuses a run folder that exists, so a shared one would end the
    benchmark after the first run), the second runs with the next seed (the trainer reseeds every step
    from the seed: one seed twice retraces the first run step for step, measured on the 30-minute
    runs, which made the repeats copies of each other); the JSON keys are NAME, NAME.2, each with its
    seed; the summary's figures are the
    closed-form mean, lowest and highest of the runs' ends and the mean of their last-three medians.
    A name given twice in --variants is refused (exit 2).  The trainer is replaced by one that writes
    the evaluation files a run writes (the orchestration is under test; the real trainer is in the
    test above)."""
    import types

    sys.path.insert(0, str(REPO / "jobs"))
    import benchmark_learning
    from pipeline.train import trainer

    ends = {"full": [0.40, 0.30], "depth_only": [0.55, 0.51]}
    calls, seeds = [], []

    def fake_run(cfg):
        calls.append(cfg.run)
        seeds.append(cfg.train.seed)
        name = "full" if cfg.loss.use_reprojection else "depth_only"  # depth_only switches it off
        dense = [0.7, 0.6, 0.5, ends[name][1 if cfg.run.endswith(".2") else 0]]
        run_dir = Path(cfg.runs_dir) / "synthetic" / cfg.run
        (run_dir / "eval").mkdir(parents=True)
        for i, d in enumerate(dense):
            metrics = {"val/all/abs_rel": d, "val/all/a1": 0.5, "val_dense/all/abs_rel": d, "val_dense/all/a1": 0.5,
                       "val/pose/trans_err_m": 0.4, "val/pose/rot_err_deg": 0.2}
            (run_dir / "eval" / f"step-{100 * i:08d}.json").write_text(json.dumps(
                {"step": 100 * i, "train_minutes": float(i), "metrics": metrics}))
        return types.SimpleNamespace(step=300, run_dir=run_dir, signal=None)

    monkeypatch.setattr(trainer, "run", fake_run)
    common = ["--minutes", "1", "--train-scenes", "1", "--train-frames", "2", "--val-scenes", "1", "--val-frames",
              "2", "--threads", "1", "--shards-dir", str(tmp_path / "shards"), "--runs-dir", str(tmp_path / "runs"),
              "--set", "tracking.enabled=false"]
    out = tmp_path / "learning.json"
    assert benchmark_learning.main([*common, "--variants", "full,depth_only", "--repeats", "2",
                                    "--json", str(out)]) == 0
    assert [c.split("-", 2)[-1] for c in calls] == ["full", "depth_only", "full.2", "depth_only.2"]
    assert len(set(calls)) == 4
    assert seeds == [0, 0, 1, 1]  # the recipe's seed, then the next
    res = json.loads(out.read_text())
    assert list(res["variants"]) == ["full", "depth_only", "full.2", "depth_only.2"]
    assert res["variants"]["full.2"]["variant"] == "full" and res["variants"]["full.2"]["repeat"] == 2
    assert [v["seed"] for v in res["variants"].values()] == [0, 0, 1, 1]
    from pipeline.bench.learning import summary

    s = summary(res)
    assert s["full"]["runs"] == 2 and s["full"]["seeds"] == [0, 1] and s["full"]["dense_end"] == pytest.approx(0.35)
    assert (s["full"]["dense_end_min"], s["full"]["dense_end_max"]) == (0.30, 0.40)
    # medians of the last three: full (0.6, 0.5, 0.40) -> 0.5 and (0.6, 0.5, 0.30) -> 0.5; depth_only 0.55, 0.51
    assert s["full"]["dense_last3"] == pytest.approx(0.5) and s["depth_only"]["dense_last3"] == pytest.approx(0.53)
    assert "over the repeats" in capsys.readouterr().out

    calls.clear()
    assert benchmark_learning.main([*common, "--variants", "full,depth_only,full", "--json",
                                    str(tmp_path / "twice.json")]) == 2
    assert calls == [] and "names a variant twice (full)" in capsys.readouterr().err



def test_train_lidar_gives_the_training_worlds_a_denser_lidar_and_leaves_validation_and_later_runs_alone(
        tmp_path, monkeypatch, capsys):
    """--train-lidar 64x2048: the training shards the trainer is pointed at have LiDAR returns on about
    64 % of their pixels (counted in the decoded shards, against ~1 % for the default LiDAR), the
    validation shards keep the default LiDAR, and a later run without the flag in the same --shards-dir
    trains on the default LiDAR again (a shared folder name would either refuse the second set or,
    worse, hand a default run the dense one).  A malformed value is refused (exit 2).  The trainer is
    replaced by one that records its shards (the orchestration is under test)."""
    import types

    sys.path.insert(0, str(REPO / "jobs"))
    import benchmark_learning
    from pipeline.schema import decode_sample
    from pipeline.train import trainer
    from pipeline.writer import iter_shard_samples

    seen = []

    def fake_run(cfg):
        seen.append(Path(cfg.data.shards))
        run_dir = Path(cfg.runs_dir) / "synthetic" / cfg.run
        (run_dir / "eval").mkdir(parents=True)
        return types.SimpleNamespace(step=0, run_dir=run_dir, signal=None)

    def coverage(folder: Path) -> float:
        pairs = [decode_sample(raw) for t in sorted(folder.glob("shard-*.tar")) for raw in iter_shard_samples(t)]
        return float(np.mean([(p.depth > 0).mean() for p in pairs]))

    monkeypatch.setattr(trainer, "run", fake_run)
    common = ["--minutes", "1", "--train-scenes", "1", "--train-frames", "2", "--val-scenes", "1", "--val-frames",
              "2", "--threads", "1", "--shards-dir", str(tmp_path / "shards"), "--runs-dir", str(tmp_path / "runs"),
              "--variants", "depth_only", "--set", "tracking.enabled=false"]
    assert benchmark_learning.main([*common, "--train-lidar", "64x2048", "--json", str(tmp_path / "a.json")]) == 0
    assert benchmark_learning.main([*common, "--json", str(tmp_path / "b.json")]) == 0
    dense, default = seen
    assert dense != default
    assert coverage(dense / "train") > 0.5 and coverage(default / "train") < 0.03
    assert coverage(dense / "val") < 0.03 and coverage(default / "val") < 0.03
    assert json.loads((tmp_path / "a.json").read_text())["config"]["train_lidar"] == [64, 2048]
    for bad in ("64", "64x0", "axb"):
        assert benchmark_learning.main([*common, "--train-lidar", bad, "--json", str(tmp_path / "c.json")]) == 2
        assert "--train-lidar" in capsys.readouterr().err
    assert len(seen) == 2

# Bounds from the measured values (docstrings) with a margin for the run-to-run swing: AbsRel about
# 20 % above what was measured, translation 15 % (its swing between evaluations was 2 cm), δ<1.25
# below the measured median.  Not the goals of issue 18 (dense AbsRel 0.10, 5 cm), which the model
# does not reach yet: docs/benchmarks.md, the learning benchmark.
LEARN_120 = {"dense_abs_rel": 0.60, "dense_a1": 0.30, "trans_cm": 40.0, "abs_rel": 0.52}
LEARN_400 = {"dense_abs_rel": 0.50, "dense_a1": 0.50, "trans_cm": 30.0, "abs_rel": 0.45}


def _result(started, variants, *, extra=(), height=64, mean_val_cm=42.4, seeds=None, motions=None):
    """A learning-benchmark JSON as main() writes it: variants {key: (variant, overrides, [(step, dense)])};
    ``seeds`` {key: seed} (an entry without one is a file written before the seed was recorded);
    ``motions`` {key: model.pose_refine} (without: a file written before it was recorded)."""
    def pt(step, dense):
        return {"step": step, "minutes": step / 60, "dense_abs_rel": dense, "dense_a1": 0.5, "abs_rel": dense - 0.05,
                "a1": 0.6, "trans_cm": 45.0, "rot_deg": 0.2, "spread_cm": 0.0, "train_trans_cm": 40.0}

    cfg = {"minutes": 30.0, "height": height, "width": 96, "train_seed": 0, "val_seed": 1, "train_pairs": 1024,
           "val_pairs": 32, "train_lidar": None, "started": started, "extra": list(extra),
           "motion_baselines": {"mean": {"train_cm": 35.5, "val_cm": mean_val_cm}}}
    return {"config": cfg, "variants": {k: {"variant": name, "repeat": 1, "overrides": list(over),
                                            "points": [pt(*x) for x in pts],
                                            **({"seed": seeds[k]} if k in (seeds or {}) else {}),
                                            **({"pose_refine": motions[k]} if k in (motions or {}) else {})}
                                        for k, (name, over, pts) in variants.items()}}


def test_report_compares_variants_of_several_invocations_and_counts_a_variant_again_as_another_run(
        tmp_path, capsys):
    """--report A.json B.json prints one comparison of invocations run at different hours: the
    equal-steps table takes the common step over both files (here 1,500, B's variant's end, so A's
    variant is read at its evaluation at 1,400, not its end at 1,800), and ``full`` measured in both
    with the same recipe and another seed is two runs of it (``full``, ``full.2``: the summary's mean
    of their ends is the closed form 0.35); a third file written before seeds were recorded, whose
    seed is in its --set (``train.seed=2``), is a third run (the seed is not part of the recipe; its
    recorded ``pose_refine: none`` is what the other files, written before it was recorded, trained).
    Bugs it catches: a file's variants replacing the other's (one run of ``full``), the equal-steps
    row taken per file, not over the merged set, the seed's --set counted as another recipe, the
    untrained row taken from the first variant alone (each seed initialises another network)."""
    sys.path.insert(0, str(REPO / "jobs"))
    import benchmark_learning
    from pipeline.bench.learning import at_equal_steps, merge_results, summary, table

    ema = ["schedule.warmup_epochs=0.03125", "train.ema_decay=0.995"]
    a = tmp_path / "a.json"
    a.write_text(json.dumps(_result("20261223-194330", {
        "full": ("full", [], [(0, 0.71), (1400, 0.41), (1800, 0.30)])}, extra=ema)))
    b = tmp_path / "b.json"
    b.write_text(json.dumps(_result("20261224-000000", {
        "no_sam": ("no_sam", ["--set", "model.use_sam=false"], [(0, 0.71), (900, 0.5), (1500, 0.45)]),
        "full": ("full", [], [(0, 3.42), (1000, 0.52), (1600, 0.40)])}, extra=ema, seeds={"full": 1})))
    merged = merge_results([a, b])
    assert list(merged["variants"]) == ["full", "no_sam", "full.2"]
    assert merged["variants"]["full.2"]["repeat"] == 2 and merged["variants"]["full.2"]["source"] == str(b)
    assert (merged["variants"]["full"]["seed"], merged["variants"]["full.2"]["seed"]) == (0, 1)
    S, pts = at_equal_steps(merged)
    assert S == 1500 and pts["full"]["step"] == 1400 and pts["no_sam"]["step"] == 1500 and pts["full.2"]["step"] == 1000
    s = summary(merged)
    assert s["full"]["runs"] == 2 and s["full"]["dense_end"] == pytest.approx(0.35)
    # the untrained network is the seed's: one row per seed (seed 1's initialisation scores 3.42 here)
    rows = {line.split()[1]: line.split()[3] for line in table(merged).splitlines() if line.startswith("untrained")}
    assert rows == {"s0": "0.710", "s1": "3.420"}
    one = [line for line in table(json.loads(a.read_text())).splitlines() if line.startswith("untrained")]
    assert len(one) == 1 and one[0].split()[:3] == ["untrained", "0", "0.710"]

    assert benchmark_learning.main(["--report", str(a), str(b)]) == 0
    out = capsys.readouterr().out
    assert "step 1500" in out and "over the repeats" in out and str(a) in out and "train.ema_decay=0.995" in out

    c = tmp_path / "c.json"
    c.write_text(json.dumps(_result("20261224-010000", {"full": ("full", [], [(0, 0.71), (1500, 0.5)])},
                                    extra=[*ema, "train.seed=2"], motions={"full": "none"})))
    merged = merge_results([a, b, c])
    assert merged["variants"]["full.3"]["seed"] == 2 and summary(merged)["full"]["seeds"] == [0, 1, 2]


@pytest.mark.parametrize("case", ["other worlds", "other recipe", "other motion", "same seed", "same invocation",
                                  "damaged", "no points"])
def test_report_refuses_results_that_cannot_be_compared_naming_the_file(tmp_path, capsys, case):
    """Exit 2 and a message naming the file and what differs: results on other worlds (a size, or the
    worlds' own trajectories: the motion baselines differ), one name for two recipes (``full`` with and
    without the weight average is not two runs of one variant; nor is ``full`` before and after the
    recipe's motion became the direct alignment's, a file without the field being one written
    before), one recipe with one seed twice (the
    second retraces the first step for step: here the recipe's seed, 0, once recorded and once
    implied), the same invocation given twice (its runs would count as repeats of themselves), a
    damaged file, an entry without points."""
    sys.path.insert(0, str(REPO / "jobs"))
    import benchmark_learning

    a = tmp_path / "a.json"
    a.write_text(json.dumps(_result("s1", {"full": ("full", [], [(0, 0.7), (100, 0.5)])}, seeds={"full": 0})))
    b = tmp_path / "b.json"
    other, expect = {
        "other worlds": (_result("s2", {"x": ("x", [], [(0, 0.7)])}, height=128), "config.height is 128"),
        "other recipe": (_result("s2", {"full": ("full", [], [(0, 0.7)])}, extra=["train.ema_decay=0.995"]),
                         "variant 'full' was trained with train.ema_decay=0.995"),
        "other motion": (_result("s2", {"full": ("full", [], [(0, 0.7)])}, seeds={"full": 1},
                                 motions={"full": "direct"}),
                         "variant 'full' was trained with the recipe as shipped (model.pose_refine direct)"),
        "same seed": (_result("s2", {"full": ("full", [], [(0, 0.7), (200, 0.4)])}), "'full' with seed 0 again"),
        "same invocation": (_result("s1", {"x": ("x", [], [(0, 0.7)])}), "the same invocation"),
        "damaged": (None, "not JSON"),
        "no points": ({"config": {}, "variants": {"full": {"variant": "full"}}}, "variants.full has no 'points'"),
    }[case]
    if case == "other worlds":  # and worlds of the same size but other trajectories
        c = tmp_path / "c.json"
        c.write_text(json.dumps(_result("s3", {"x": ("x", [], [(0, 0.7)])}, mean_val_cm=40.0)))
        assert benchmark_learning.main(["--report", str(a), str(c)]) == 2
        assert f"{c}: config.motion_baselines" in capsys.readouterr().err
    b.write_text('{"config": {' if other is None else json.dumps(other))
    assert benchmark_learning.main(["--report", str(a), str(b)]) == 2
    err = capsys.readouterr().err
    assert str(b) in err and expect in err, err
