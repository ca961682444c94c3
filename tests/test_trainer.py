"""The training loop in one CPU process (pipeline/train/trainer.py) on tiny synthetic shards:
the loss falls, MLflow holds params/metrics/images/config, resume is exact, non-finite
steps are skipped and counted, run status is truthful."""
import json
import math
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from synthetic_shards import build_shards

from pipeline.train.config import load_config
from pipeline.train import trainer as tr

REPO = Path(__file__).resolve().parents[1]
H, W = 64, 96


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    """one/: 1 train sample (the batch to overfit), 2 val samples in 2 shards.
    three/: 3 train samples in 2 shards (shuffled epochs for the resume test)."""
    root = tmp_path_factory.mktemp("shards")
    build_shards(root / "one", "train", 1, 2, 1, limit=1)
    build_shards(root / "one", "val", 1, 2, 1)
    build_shards(root / "three", "train", 2, 2, 2, limit=3)
    return root


def _cfg(tmp_path, shards_dir, run="r", **over):
    base = {
        "run": run, "runs_dir": str(tmp_path / "runs"),
        "data": {"shards": str(shards_dir), "num_workers": 0, "val_num_workers": 0, "shuffle_buffer": 0},
        "model": {"use_sam": False},
        "loss": {"use_semantic": False},
        "optim": {"lr": 1e-3},
        "schedule": {"warmup_epochs": 0, "min_lr_ratio": 1.0},
        "train": {"epochs": 4, "log_every": 2, "progress_bar": False},
        "eval": {"every_steps": 0, "at_end": False, "num_vis": 1},
        "checkpoint": {"every_steps": 0, "keep_last": 2},
        "tracking": {"experiment": f"test-{tmp_path.name}"},
    }
    for section, vals in over.items():
        if isinstance(vals, dict):
            base.setdefault(section, {}).update(vals)
        else:
            base[section] = vals
    return load_config(REPO / "jobs/configs/synthetic.yaml", base)


@pytest.fixture(scope="module")
def mlflow_uri(tmp_path_factory):
    """One real sqlite store for the module (creating one costs ~6 s of schema migrations);
    each test logs to its own experiment.  The default-store path is tested in
    test_default_tracking_uri and, end to end, in tests/test_distributed.py."""
    return f"sqlite:///{tmp_path_factory.mktemp('mlflow') / 'mlflow.db'}"


@pytest.fixture(autouse=True)
def _env(monkeypatch, mlflow_uri, request):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", mlflow_uri)
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
    torch.set_num_threads(1)


def _client(result):
    from mlflow import MlflowClient

    return MlflowClient(tracking_uri=result.tracking_uri)


def test_loss_falls_and_mlflow_holds_everything(tmp_path, shards):
    """One CPU process: the loss falls; the MLflow store holds params, metrics, images, config."""
    # Overfit one sample with the sparse depth loss at the paper's lr (measured: 0.519 -> 0.463
    # in 6 steps, 0.396 after 12, monotone); the other terms pull in other directions over so few steps.
    cfg = _cfg(tmp_path, shards / "one", train={"epochs": 6}, eval={"at_end": True}, optim={"lr": 1e-4},
               loss={"use_curvature": False, "use_reprojection": False})
    res = tr.run(cfg)
    assert res.status == "FINISHED" and res.step == 6 and res.steps_per_epoch == 1
    assert res.samples_seen == 6
    assert len(res.losses) == 6 and all(math.isfinite(v) for v in res.losses)
    assert res.losses[-1] < 0.93 * res.losses[0], res.losses
    assert sum(b < a for a, b in zip(res.losses, res.losses[1:])) >= 4, res.losses

    # run folder
    run_dir = tmp_path / "runs" / "synthetic" / "r"
    assert res.run_dir == run_dir
    assert load_config(run_dir / "config.yaml") == cfg
    assert [p.name for p in res.checkpoints] == ["step-00000006"]
    assert (run_dir / "eval" / "step-00000006.json").is_file()

    client = _client(res)
    exp = client.get_experiment_by_name(cfg.tracking.experiment)
    # artifacts beside the sqlite file, not in MLflow's default ./mlruns of the working directory
    db_dir = Path(res.tracking_uri.removeprefix("sqlite:///")).parent
    assert exp.artifact_location.startswith((db_dir / "mlartifacts").as_uri())
    runs = client.search_runs([exp.experiment_id])
    assert [r.info.run_id for r in runs] == [res.mlflow_run_id]
    run = runs[0]
    assert run.info.status == "FINISHED"
    assert run.data.params["optim.lr"] == "0.0001" and run.data.params["model.use_sam"] == "False"
    hist = client.get_metric_history(res.mlflow_run_id, "train/loss")
    assert [m.step for m in hist] == [2, 4, 6]
    assert hist[-1].value < hist[0].value
    for key in ("val/CAM_FRONT/abs_rel", "val/CAM_BACK_LEFT/rmse", "val/all/abs_rel", "val/all/a1",
                "val/pose/trans_err_m", "train/lr", "train/samples_per_s"):
        assert key in run.data.metrics, key
    assert run.data.metrics["val/all/images"] == 12  # 2 val samples x 6 cameras, each counted once
    assert run.data.metrics["train/lr"] == pytest.approx(1e-4)

    # images and the config artifact
    local = Path(client.download_artifacts(res.mlflow_run_id, "", str(tmp_path / "dl")))
    pngs = sorted((local / "vis" / "step-00000006").glob("*.png"))
    assert len(pngs) == 1
    img = cv2.imread(str(pngs[0]))
    from pipeline.schema import CAMERA_RINGS
    from pipeline.vis import depth_colorbar, depth_mosaic, error_colorbar

    bars = depth_colorbar(6 * W, 0.1, 80.0).shape[0] + error_colorbar(6 * W, 5.0).shape[0]
    # images, depth, error rows, a colour bar under depth and error, and the camera names above and the
    # row names left (the labels' size: a mosaic of blank inputs with the same names)
    blank = depth_mosaic(np.zeros((6, 3, H, W)), np.ones((6, H, W)), np.ones((6, H, W)), d_min=0.1, d_max=80.0,
                         cameras=list(CAMERA_RINGS["synthetic"]))
    header, margin = blank.shape[0] - (3 * H + bars), blank.shape[1] - 6 * W
    assert header > 0 and margin > 0
    assert img.shape == (3 * H + bars + header, 6 * W + margin, 3)
    assert load_config(local / "config.yaml") == cfg
    assert "CAM_FRONT" in (local / "eval" / "step-00000006.txt").read_text()


def test_default_tracking_uri(tmp_path, monkeypatch):
    from pipeline.train.tracking import resolve_tracking_uri

    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    assert resolve_tracking_uri("", tmp_path / "job") == (f"sqlite:///{(tmp_path / 'job').resolve()}/mlflow.db", True)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    assert resolve_tracking_uri("", tmp_path) == ("http://127.0.0.1:5000", False)
    assert resolve_tracking_uri("sqlite:///x.db", tmp_path) == ("sqlite:///x.db", False)


def _lr_spy():
    """The lr every optimizer step really uses (Adam's param group when its step() is called)."""
    from torch.optim.optimizer import register_optimizer_step_pre_hook

    seen = []
    handle = register_optimizer_step_pre_hook(lambda opt, args, kwargs: seen.append(opt.param_groups[0]["lr"]))
    return seen, handle


def _closed_form_lr(step, base, warmup, total, min_ratio):
    """Linear warm-up to ``base`` over ``warmup`` steps (reaching it at the last one), then cosine decay
    to ``base * min_ratio`` over the remaining steps of all epochs (the paper's recipe, per step)."""
    if step < warmup:
        return base * (step + 1) / warmup
    return base * (min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * (step - warmup) / (total - warmup))))


@pytest.mark.parametrize("floor, warmup", [(0, 3), (4, 4)])
def test_the_schedule_is_what_the_optimizer_applies_at_every_step(tmp_path, shards, floor, warmup):
    """Issue 10.4: with warm-up and decay (3 samples: 3 steps per epoch, 2 epochs = 6 steps, 1 warm-up
    epoch, min_lr_ratio 0.1), the lr in the optimizer at each of its steps is the closed form of that
    step, also where train.max_steps stops before the schedule's end (the schedule spans all epochs).
    With schedule.warmup_min_steps 4 the warm-up lasts 4 steps, not the epoch's 3 (catches the floor
    not passed from the config to the schedule)."""
    seen, handle = _lr_spy()
    try:
        res = tr.run(_cfg(tmp_path, shards / "three", run="lr", optim={"lr": 1e-3}, tracking={"enabled": False},
                          schedule={"warmup_epochs": 1, "min_lr_ratio": 0.1, "warmup_min_steps": floor},
                          train={"epochs": 2, "max_steps": 5, "log_every": 5}))
    finally:
        handle.remove()
    assert res.step == 5 and res.nonfinite_skipped == 0
    assert seen == pytest.approx([_closed_form_lr(s, 1e-3, warmup, 6, 0.1) for s in range(5)], rel=1e-12)


@pytest.mark.parametrize("name", ["adam", "adamw"])
@pytest.mark.parametrize("fused", [True, False])
def test_the_optimizer_takes_adams_first_step_fused_or_not(name, fused):
    """optim.fused reaches the optimizer, and either way the first step is Adam's closed form: with
    bias correction m̂ = g and v̂ = g², so p ← p − lr·g/(|g| + eps) (AdamW first decays p by lr·wd).
    Catches the option not passed, betas/eps/weight decay not passed, the wrong class for a name."""
    from pipeline.train.config import OptimConfig

    g = torch.Generator().manual_seed(0)
    p0 = [torch.randn(7, 5, generator=g, dtype=torch.float64).float(), torch.randn(3, generator=g).float()]
    grads = [torch.randn(p.shape, generator=g) * 10.0 ** torch.randint(-3, 2, p.shape, generator=g) for p in p0]
    params = [torch.nn.Parameter(p.clone()) for p in p0]
    cfg = OptimConfig(name=name, lr=0.01, eps=1e-3, weight_decay=0.5, fused=fused)
    opt = tr.make_optimizer(cfg, params)
    assert type(opt) is (torch.optim.Adam if name == "adam" else torch.optim.AdamW)
    assert opt.param_groups[0]["fused"] is fused
    for p, gr in zip(params, grads):
        p.grad = gr.clone()
    opt.step()
    for p, p_0, gr in zip(params, p0, grads):
        p_0, gr = p_0.double(), gr.double()
        if name == "adam":  # L2 on the gradient
            gr = gr + 0.5 * p_0
            expect = p_0 - 0.01 * gr / (gr.abs() + 1e-3)
        else:  # decoupled decay
            expect = p_0 * (1 - 0.01 * 0.5) - 0.01 * gr / (gr.abs() + 1e-3)
        np.testing.assert_allclose(p.detach().double().numpy(), expect.numpy(), rtol=1e-5, atol=1e-6)


def test_a_resume_takes_optim_fused_from_its_config_not_from_the_checkpoint(tmp_path, shards):
    """The optimizer state a checkpoint holds carries the saving run's param-group flags; a resume
    with ``optim.fused=false`` after a run with the default (fused) steps with the per-parameter loop."""
    from torch.optim.optimizer import register_optimizer_step_pre_hook

    over = dict(train={"epochs": 2, "max_steps": 1, "log_every": 1}, tracking={"enabled": False})
    tr.run(_cfg(tmp_path, shards / "three", run="r", **over))
    seen = []
    handle = register_optimizer_step_pre_hook(lambda opt, args, kwargs: seen.append(opt.param_groups[0]["fused"]))
    try:
        over["train"]["max_steps"] = 2
        tr.run(_cfg(tmp_path, shards / "three", run="r", checkpoint={"resume": "auto"}, optim={"fused": False},
                    **over))
    finally:
        handle.remove()
    assert seen == [False]


def test_resume_continues_run_and_matches_uninterrupted(tmp_path, shards, capsys):
    # a warm-up of one epoch, 3 steps (the recipe's 32-step floor off), so that a resume that restarts the schedule shows
    sched = {"warmup_epochs": 1, "min_lr_ratio": 0.2, "warmup_min_steps": 0}
    over = dict(train={"epochs": 2, "max_steps": 2, "log_every": 1}, data={"shuffle_buffer": 4}, schedule=sched)
    a = tr.run(_cfg(tmp_path, shards / "three", run="split", **over))
    assert a.step == 2 and a.steps_per_epoch == 3  # stopped mid-epoch
    assert [p.name for p in a.checkpoints] == ["step-00000002"]
    capsys.readouterr()
    over2 = dict(train={"epochs": 2, "max_steps": 4, "log_every": 1}, data={"shuffle_buffer": 4}, schedule=sched)
    seen, handle = _lr_spy()
    try:
        b = tr.run(_cfg(tmp_path, shards / "three", run="split", checkpoint={"resume": "auto"}, **over2))
    finally:
        handle.remove()
    out = capsys.readouterr().out
    # the launch flag is not a config change (issue 13.10); the real change is named
    assert "changed config keys ['train.max_steps']" in out, out
    assert seen == pytest.approx([_closed_form_lr(s, 1e-3, 3, 6, 0.2) for s in (2, 3)], rel=1e-12)
    assert b.resumed_from == a.checkpoints[0]
    assert b.mlflow_run_id == a.mlflow_run_id
    assert b.step == 4 and b.samples_seen == 4 and b.epoch == 1
    full = tr.run(_cfg(tmp_path, shards / "three", run="full", **over2))
    assert full.step == 4
    assert a.losses + b.losses == full.losses  # bit-exact on CPU
    assert b.param_digest == full.param_digest
    client = _client(b)
    run = client.get_run(b.mlflow_run_id)
    assert run.info.status == "FINISHED"
    assert "checkpoint.resume" not in run.data.params  # how a launch started is not a property of the run
    assert [m.step for m in client.get_metric_history(b.mlflow_run_id, "train/loss")] == [1, 2, 3, 4]
    exp = client.get_experiment_by_name(f"test-{tmp_path.name}")
    assert len(client.search_runs([exp.experiment_id])) == 2  # "split" (one run, resumed) and "full"
    # a fresh run may not overwrite an existing folder
    with pytest.raises(RuntimeError, match="already exists"):
        tr.run(_cfg(tmp_path, shards / "three", run="split", **over2))


def _patched_loss(monkeypatch, bad_steps=None, raise_at=None, exc=None, act_at=None, act=None):
    """The loss, with ``exc`` raised at call ``raise_at``, ``act()`` run at call ``act_at`` (0-based) and the
    totals of ``bad_steps`` made NaN.  Returns the call counter ``{"n": calls so far}``."""
    real = tr.SemiSMDLoss.__call__
    calls = {"n": 0}

    def fake(self, outputs, batch, sam_encoder=None, **kw):
        total, terms = real(self, outputs, batch, sam_encoder, **kw)
        i = calls["n"]
        calls["n"] += 1
        if raise_at is not None and i == raise_at:
            raise exc
        if act_at is not None and i == act_at:
            act()
        if bad_steps is not None and (bad_steps == "all" or i in bad_steps):
            total = total * float("nan")
        return total, terms

    monkeypatch.setattr(tr.SemiSMDLoss, "__call__", fake)
    return calls


def test_nonfinite_steps_are_skipped_counted_and_stop_the_run(tmp_path, shards, monkeypatch):
    _patched_loss(monkeypatch, bad_steps={1, 2})
    res = tr.run(_cfg(tmp_path, shards / "one", run="nan", train={"epochs": 4},
                      loss={"use_curvature": False, "use_reprojection": False}))
    assert res.status == "FINISHED" and res.nonfinite_skipped == 2
    assert [math.isnan(v) for v in res.losses] == [False, True, True, False]
    client = _client(res)
    assert client.get_run(res.mlflow_run_id).data.metrics["train/nonfinite_skipped"] == 2

    _patched_loss(monkeypatch, bad_steps="all")
    with pytest.raises(tr.NonFiniteError, match="3 consecutive steps"):
        tr.run(_cfg(tmp_path, shards / "one", run="nan2", train={"epochs": 5, "max_consecutive_nonfinite": 3},
                    loss={"use_curvature": False, "use_reprojection": False}))
    exp = client.get_experiment_by_name(f"test-{tmp_path.name}")
    status = {r.info.run_name: r.info.status for r in client.search_runs([exp.experiment_id])}
    assert status == {"nan": "FINISHED", "nan2": "FAILED"}


def test_interrupt_marks_run_killed(tmp_path, shards, monkeypatch, mlflow_uri):
    _patched_loss(monkeypatch, raise_at=1, exc=KeyboardInterrupt())
    with pytest.raises(KeyboardInterrupt):
        tr.run(_cfg(tmp_path, shards / "one", run="k"))
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=mlflow_uri)
    exp = client.get_experiment_by_name(f"test-{tmp_path.name}")
    [run] = client.search_runs([exp.experiment_id])
    assert run.info.status == "KILLED"


def test_a_second_sigterm_before_the_stop_is_acted_on_stops_at_once(tmp_path, shards, monkeypatch, mlflow_uri,
                                                                     capsys):
    """``StopSignal``: a first SIGTERM asks for a stop at the next step boundary (a checkpoint, exit 143:
    tests/test_train_faults.py); a second one before that boundary stops at once (``RunKilled``): no
    checkpoint, the MLflow run KILLED, exit 143 and a message saying how to continue.  Real signals to
    this process, both from inside step 2's loss, so both arrive before the step's all-reduce.  Bugs
    caught: the second signal only recorded (the run would save step 2 and end as a plain stop), the
    run then marked FAILED or left RUNNING, the exit code."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("Python delivers signals to the main thread only; the StopSignal handler is not installed here")

    def two_sigterms():
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGTERM)  # the handler raises here, before the step ends

    calls = _patched_loss(monkeypatch, act_at=1, act=two_sigterms)
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(tr.to_yaml(_cfg(tmp_path, shards / "one", run="twice", checkpoint={"every_steps": 1})))
    before = signal.getsignal(signal.SIGTERM)
    rc = tr.job_main(["--config", str(recipe)], recipe=recipe, shard_command=lambda s, p: "build")
    err = capsys.readouterr().err
    assert rc == 128 + signal.SIGTERM, err
    assert "second SIGTERM" in err and "--resume auto" in err
    assert signal.getsignal(signal.SIGTERM) == before  # the handler is removed again
    assert calls["n"] == 2  # stopped inside step 2: no step after it
    ckpts = sorted(p.name for p in (tmp_path / "runs" / "synthetic" / "twice" / "checkpoints").glob("step-*")
                   if (p / "COMPLETE").is_file())
    assert ckpts == ["step-00000001"]  # step 1's (checkpoint.every_steps 1), none of the step cut short
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=mlflow_uri)
    exp = client.get_experiment_by_name(f"test-{tmp_path.name}")
    [run] = client.search_runs([exp.experiment_id])
    assert run.info.status == "KILLED"


def test_gradient_accumulation_counts(tmp_path, shards):
    res = tr.run(_cfg(tmp_path, shards / "three", run="acc", train={"epochs": 1, "grad_accum_steps": 2},
                      tracking={"enabled": False}))
    assert res.steps_per_epoch == 1 and res.step == 1 and res.samples_seen == 2
    assert res.mlflow_run_id is None


def test_training_gives_the_model_the_batchs_ego_body(tmp_path, shards, monkeypatch):
    """The training step passes the batch's ``occ`` (the ego body; zeros where a dataset has none) to
    the model, whose direct alignment must not read those pixels (tests/test_direct_alignment.py)."""
    from semismd.model import SemiSMD

    seen, forward = [], SemiSMD.forward

    def spy(self, images, K, E, with_pose=True, ego_body=None):
        seen.append(None if ego_body is None else tuple(ego_body.shape))
        return forward(self, images, K, E, with_pose=with_pose, ego_body=ego_body)

    monkeypatch.setattr(SemiSMD, "forward", spy)
    res = tr.run(_cfg(tmp_path, shards / "one", run="body", train={"epochs": 1}, tracking={"enabled": False}))
    assert res.step == 1 and seen
    assert all(s is not None and len(s) == 5 and s[0] == 1 and s[2] == 1 for s in seen), seen


def test_train_max_minutes_ends_the_run_at_the_step_that_spends_it(tmp_path, shards, capsys):
    """A budget of 60 microseconds is spent by the first step whatever the machine's load: training
    stops there (not at the 12 steps of its 4 epochs) and the run ends as at its last step, saved.
    Bug caught: the budget not applied, or applied only at an epoch's end."""
    res = tr.run(_cfg(tmp_path, shards / "three", run="budget", train={"epochs": 4, "max_minutes": 1e-6, "log_every": 1},
                      tracking={"enabled": False}))
    assert res.steps_per_epoch == 3 and res.step == 1
    assert [p.name for p in res.checkpoints] == ["step-00000001"]
    assert "train.max_minutes=1e-06 spent at step 1" in capsys.readouterr().out


@pytest.mark.parametrize("steps_left,done,wall,train,budget_left,expect", [
    (100, 10, 20.0, 20.0, None, 200.0),  # no budget: the step schedule at 2 s a step
    (1000, 10, 20.0, 10.0, 30.0, 60.0),  # 30 s of training clock left, each costing 2 s of wall time
    (5, 10, 20.0, 20.0, 1000.0, 10.0),  # the schedule ends first
    (1000, 10, 20.0, 20.0, -3.0, 0.0),  # the budget overspent by the last step: ends now
])
def test_the_eta_is_the_sooner_of_the_schedule_and_the_budget(steps_left, done, wall, train, budget_left, expect):
    """Closed forms.  Bug caught: a train.max_minutes run printing the epoch schedule's ETA (2 h 13 min
    in a 30-minute benchmark run), or the budget's training seconds taken for wall seconds."""
    assert tr.eta_seconds(steps_left, done, wall, train, budget_left) == pytest.approx(expect)
    assert math.isnan(tr.eta_seconds(5, 0, 0.0, 0.0, None))  # before the first step


def test_missing_shards_error_names_split(tmp_path):
    with pytest.raises(tr.MissingShardsError, match="train shards"):
        tr.run(_cfg(tmp_path, tmp_path / "nothing"))


def _job(name):
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"job_{name}", REPO / "jobs" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("name,expect", [
    ("train_nuscenes", "python jobs/build_shards.py nuscenes --dataroot /path/to/nuscenes --version v1.0-trainval "
                       "--split train --out {root}/train"),
    ("train_ddad", "python jobs/build_shards.py ddad --dataroot /path/to/ddad --split train --out {root}/train"),
    ("train_synthetic", "python jobs/build_shards.py synthetic --split train --out {root}/train"),
])
def test_job_scripts_print_the_shard_builder_command(name, expect, tmp_path, capsys):
    job = _job(name)
    rc = tr.job_main(["--shards", str(tmp_path / "none"), "--run", "x", "--runs_dir", str(tmp_path / "runs")],
                     recipe=REPO / "jobs" / "configs" / f"{name.removeprefix('train_')}.yaml",
                     shard_command=job.shard_command)
    err = capsys.readouterr().err
    assert rc == 2
    assert expect.format(root=tmp_path / "none") in err
    assert not (tmp_path / "runs").exists()  # nothing written before the data is there


def test_job_cli_print_config_and_bad_key(tmp_path, capsys):
    job = _job("train_ddad")
    recipe = REPO / "jobs/configs/ddad.yaml"
    assert tr.job_main(["--print-config", "--set", "optim.lr=3e-4", "--shards", "s/d"], recipe=recipe,
                       shard_command=job.shard_command) == 0
    (tmp_path / "c.yaml").write_text(capsys.readouterr().out)
    cfg = load_config(tmp_path / "c.yaml")
    assert cfg.optim.lr == 3e-4 and cfg.data.shards == "s/d" and cfg.model.max_depth == 200.0
    assert tr.job_main(["--optim.lrate", "1"], recipe=recipe, shard_command=job.shard_command) == 2
    assert "optim.lrate" in capsys.readouterr().err


@pytest.mark.slow
def test_demo_command_end_to_end(tmp_path):
    """The README's main command (shortened to one epoch), into a temporary folder: builds the
    shards, trains, evaluates, logs to MLflow and prints how to look at the run.  The interpreter is
    the venv's, reached as ``.venv/bin/python`` below the working folder, as from a fresh clone;
    the commands it prints are then run as printed by a shell whose PATH lacks the venv: the MLflow
    UI serves the run named by the printed page URL, and the comparison (no --tracking-uri: the
    default store) holds the demo's final AbsRel."""
    import signal
    import socket
    import subprocess
    import sys
    import time
    import urllib.request

    venv = Path(sys.prefix)
    assert (venv / "pyvenv.cfg").is_file(), "the tests run in the project's venv"
    (tmp_path / ".venv").symlink_to(venv)  # a clone's .venv/, seen from its root
    bare_path = "/usr/local/bin:/usr/bin:/bin"  # no venv on it
    env = dict(os.environ, MLFLOW_DISABLE_TELEMETRY="true", PATH=bare_path)
    env.pop("MLFLOW_TRACKING_URI", None)
    env.pop("VIRTUAL_ENV", None)
    proc = subprocess.run([".venv/bin/python", str(REPO / "jobs" / "train_synthetic.py"), "--demo",
                           "--shards", str(tmp_path / "shards"), "--runs_dir", str(tmp_path / "runs"),
                           "--train.epochs", "1", "--eval.every_steps", "0"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    db = (tmp_path / "runs" / "synthetic" / "mlflow.db").resolve()
    assert "evaluation at step 0" in proc.stdout and "evaluation at step 32" in proc.stdout
    for split in ("train", "val"):
        assert (tmp_path / "shards" / split / "manifest.json").is_file()
    lines = proc.stdout.split("(no need to activate the venv):\n", 1)[1].splitlines()
    printed = {lines[i].rstrip(":"): lines[i + 1].strip() for i in range(0, len(lines) - 1, 2)}
    ui, url, compare = (next(v for k, v in printed.items() if k.startswith(w)) for w in ("open the MLflow UI",
                                                                                         "then this run", "compare"))
    assert ui == f".venv/bin/mlflow ui --backend-store-uri sqlite:///{db} --port 5000", ui
    assert compare.startswith(".venv/bin/python ") and "--tracking-uri" not in compare, compare

    def shell(line, **kw):
        return subprocess.Popen(["/bin/bash", "-c", line], cwd=tmp_path, env=env, **kw)

    # the comparison, as printed: its table holds the demo's final AbsRel
    cmp_ = shell(compare, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out, err = cmp_.communicate(timeout=600)
    assert cmp_.returncode == 0, out[-3000:] + err[-3000:]
    final = json.loads(sorted((tmp_path / "runs" / "synthetic").glob("demo-*/eval/step-*.json"))[-1].read_text())
    report = "\n".join(p.read_text() for p in (tmp_path / "reports" / "synthetic").glob("*.md"))
    assert f"{final['metrics']['val/all/abs_rel']:.3f}" in report, report[:2000]

    # the MLflow UI, as printed (on a free port instead of 5000: the last --port wins), serves the run of the URL
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = shell(f"{ui} --port {port}", stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   start_new_session=True)
    try:
        experiment_id, run_id = url.split("#/experiments/", 1)[1].split("?")[0].split("/runs/")
        assert url.startswith("http://127.0.0.1:5000/#/experiments/") and "workflowType=machine_learning" in url
        api = f"http://127.0.0.1:{port}/api/2.0/mlflow"
        deadline = time.monotonic() + 120
        while True:
            try:
                with urllib.request.urlopen(f"{api}/runs/get?run_id={run_id}", timeout=60) as r:
                    run = json.loads(r.read())["run"]
                break
            except OSError:
                assert server.poll() is None and time.monotonic() < deadline, "the printed mlflow ui did not serve"
                time.sleep(1)
        assert run["info"]["experiment_id"] == experiment_id and run["info"]["status"] == "FINISHED"
        with urllib.request.urlopen(f"{api}/experiments/get?experiment_id={experiment_id}", timeout=120) as r:
            tags = {t["key"]: t["value"] for t in json.loads(r.read())["experiment"].get("tags", [])}
        assert tags.get("mlflow.experimentKind") == "custom_model_development"  # opens as training, not GenAI
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=60)


def test_a_damaged_checkpoint_falls_back_to_the_previous_one_with_a_warning(tmp_path, shards, capsys):
    """13.4: the newest checkpoint (COMPLETE marker present) has a truncated weight file: --resume auto
    names it, sets it aside and resumes from the one before, training the same steps again."""
    over = dict(train={"epochs": 2, "max_steps": 4, "log_every": 1}, checkpoint={"every_steps": 2, "keep_last": 2})
    a = tr.run(_cfg(tmp_path, shards / "three", run="dmg", **over))
    ckpts = tmp_path / "runs" / "synthetic" / "dmg" / "checkpoints"
    assert [p.name for p in a.checkpoints] == ["step-00000002", "step-00000004"]
    weights = ckpts / "step-00000004" / "model.safetensors"
    size = weights.stat().st_size
    with open(weights, "r+b") as f:
        f.truncate(size // 2)
    capsys.readouterr()
    over["train"]["max_steps"] = 5
    b = tr.run(_cfg(tmp_path, shards / "three", run="dmg", checkpoint={"resume": "auto", "every_steps": 2,
                                                                       "keep_last": 2}, train=over["train"]))
    out = capsys.readouterr().out
    assert (f"warning: checkpoint {str(ckpts / 'step-00000004')!r} is damaged: model.safetensors has {size // 2} "
            f"bytes, the marker records {size}; set aside as damaged-step-00000004, resuming from the previous "
            f"complete checkpoint step-00000002") in out, out
    assert b.resumed_from == ckpts / "step-00000002" and b.step == 5
    assert b.losses[:2] == a.losses[2:4]  # steps 3 and 4 again, from the intact checkpoint (exact on CPU)
    assert (ckpts / "damaged-step-00000004" / "model.safetensors").stat().st_size == size // 2  # kept as it was
    # MLflow already had steps 3 and 4 (flushed by the damaged checkpoint): said, recorded, and read once
    assert "already holds metrics up to step 4" in out and "steps 3..4 are logged again" in out
    from pipeline.train.tracking import metric_history

    client = _client(b)
    assert [s for s, _ in metric_history(client, b.mlflow_run_id, "train/loss")] == [1, 2, 3, 4, 5]
    assert json.loads(client.get_run(b.mlflow_run_id).data.tags["resume.1"])["logged_up_to"] == 4


def test_metric_history_keeps_the_latest_value_of_each_step(tmp_path, mlflow_uri):
    """Replayed steps (a run that went back behind what it had logged) are read once, the later value;
    later by timestamp, whatever order the store returns them in."""
    from mlflow import MlflowClient
    from mlflow.entities import Metric

    from pipeline.train.tracking import metric_history

    client = MlflowClient(tracking_uri=mlflow_uri)
    exp = client.create_experiment(f"hist-{tmp_path.name}")
    run_id = client.create_run(exp).info.run_id
    client.log_batch(run_id, metrics=[Metric("m", 9.0, 5000, 3), Metric("m", 1.0, 1000, 1), Metric("m", 2.0, 2000, 2),
                                      Metric("m", 3.0, 3000, 3), Metric("m", 20.0, 6000, 2)])
    assert metric_history(client, run_id, "m") == [(1, 1.0), (2, 20.0), (3, 9.0)]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory, shards, mlflow_uri):
    """A finished one-step run (checkpoint at step 1) in its own runs folder."""
    import os as _os

    tmp = tmp_path_factory.mktemp("finished")
    old = _os.environ.get("MLFLOW_TRACKING_URI")
    _os.environ["MLFLOW_TRACKING_URI"] = mlflow_uri
    try:
        res = tr.run(_cfg(tmp, shards / "three", run="orig", train={"epochs": 1, "max_steps": 1, "log_every": 1},
                          tracking={"experiment": "test-finished"}))
    finally:
        if old is None:
            _os.environ.pop("MLFLOW_TRACKING_URI")
        else:
            _os.environ["MLFLOW_TRACKING_URI"] = old
    return tmp, res


def _tree(folder: Path) -> dict:
    """Every file under ``folder`` with its size and mtime; the lock file records its current holder
    and is not data."""
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != "run.lock"}


def _main(args, capsys):
    rc = tr.job_main(args, recipe=REPO / "jobs/configs/synthetic.yaml", shard_command=lambda split, path: "build")
    out = capsys.readouterr()
    return rc, out.out, out.err


_SMALL = ["--data.num_workers", "0", "--data.val_num_workers", "0", "--set", "model.use_sam=false",
          "--set", "loss.use_semantic=false", "--schedule.warmup_epochs", "0", "--train.epochs", "1",
          "--train.progress_bar", "false", "--eval.every_steps", "0", "--eval.at_end", "false"]


def test_user_errors_exit_2_before_anything_is_written(tmp_path, shards, finished_run, capsys):
    """13.9: each early error is one line on stderr, exit code 2, no traceback, and nothing written:
    no run folder (or the existing one unchanged), no MLflow run."""
    from pipeline.sources.synthetic import SyntheticWorld
    from pipeline.writer import write_shards

    # images of 48x96: not a multiple of 32 in height
    class One(SyntheticWorld):
        def specs(self):
            return super().specs()[:1]

    odd = tmp_path / "odd"
    write_shards(One(scenes=1, frames_per_scene=2, height=48, width=96, seed=0, split="train"), odd / "train",
                 samples_per_shard=1, progress=False)
    runs = tmp_path / "runs"
    rc, out, err = _main(["--shards", str(odd), "--run", "x", "--runs_dir", str(runs), *_SMALL], capsys)
    assert rc == 2 and "48x96" in err and "multiples of 32" in err and str(odd / "train") in err, err
    assert not runs.exists()

    # --resume auto without a run name; a checkpoint path that does not exist; a shard folder without shards
    rc, out, err = _main(["--shards", str(shards / "three"), "--resume", "auto", "--runs_dir", str(runs), *_SMALL],
                         capsys)
    assert rc == 2 and "--run NAME" in err, err
    rc, out, err = _main(["--shards", str(shards / "three"), "--resume", str(runs / "r" / "checkpoints" / "step-00000001"),
                          "--runs_dir", str(runs), *_SMALL], capsys)
    assert rc == 2 and "no such checkpoint folder" in err, err
    assert not runs.exists()

    # a new run on an existing run folder
    tmp, res = finished_run
    before = _tree(res.run_dir)
    client = _client(res)
    n_runs = len(client.search_runs([client.get_experiment_by_name("test-finished").experiment_id]))
    rc, out, err = _main(["--shards", str(shards / "three"), "--run", "orig", "--runs_dir", str(tmp / "runs"),
                          "--tracking.experiment", "test-finished", *_SMALL], capsys)
    assert rc == 2 and "already exists: pass --resume auto" in err, err
    assert _tree(res.run_dir) == before
    # a run record naming an MLflow run the store does not hold
    bad = tmp_path / "runs" / "synthetic" / "bad"
    shutil.copytree(res.run_dir, bad)
    record = json.loads((bad / "run.json").read_text())
    (bad / "run.json").write_text(json.dumps({**record, "run_dir": str(bad), "mlflow_run_id": "0" * 32}))
    before_bad = _tree(bad)
    rc, out, err = _main(["--shards", str(shards / "three"), "--run", "bad", "--resume", "auto", "--runs_dir",
                          str(tmp_path / "runs"), "--tracking.experiment", "test-finished", *_SMALL], capsys)
    assert rc == 2 and f"MLflow run {'0' * 32}" in err and "is not in the tracking store" in err, err
    assert _tree(bad) == before_bad
    # --fork of a folder that is not a copy
    rc, out, err = _main(["--shards", str(shards / "three"), "--run", "orig", "--resume", "auto", "--fork",
                          "--runs_dir", str(tmp / "runs"), "--tracking.experiment", "test-finished", *_SMALL], capsys)
    assert rc == 2 and "is not a copy of another run folder" in err, err
    assert _tree(res.run_dir) == before
    assert len(client.search_runs([client.get_experiment_by_name("test-finished").experiment_id])) == n_runs


def test_a_copied_run_folder_is_refused_or_forked_into_a_new_mlflow_run(tmp_path, shards, finished_run, capsys):
    """13.3: a copy of a run folder would log into the original's MLflow run and overwrite its artifacts:
    refused (exit 2, nothing written), or, with --fork, continued in a new MLflow run that says where
    it came from, the original left as it was."""
    tmp, res = finished_run
    client = _client(res)
    copy = tmp_path / "runs" / "synthetic" / "copy"
    shutil.copytree(res.run_dir, copy)
    before = _tree(copy)
    original_run = client.get_run(res.mlflow_run_id)
    args = ["--shards", str(shards / "three"), "--run", "copy", "--resume", "auto", "--runs_dir", str(tmp_path / "runs"),
            "--tracking.experiment", "test-finished", "--train.max_steps", "2", "--train.log_every", "1", *_SMALL]
    rc, out, err = _main(args, capsys)
    assert rc == 2 and f"{str(copy)!r} is a copy of {str(res.run_dir)!r}" in err and "--fork" in err, err
    assert _tree(copy) == before

    rc, out, err = _main(args + ["--fork"], capsys)
    assert rc == 0, err
    assert f"is a copy of {res.run_dir}: --fork: continuing from step-00000001 in a new MLflow run" in out, out
    record = json.loads((copy / "run.json").read_text())
    assert record["run_dir"] == str(copy) and record["mlflow_run_id"] != res.mlflow_run_id
    assert record["forked_from"] == {"run_dir": str(res.run_dir), "mlflow_run_id": res.mlflow_run_id, "step": 1}
    fork = client.get_run(record["mlflow_run_id"])
    assert fork.info.status == "FINISHED" and fork.data.tags["forked_from_run_id"] == res.mlflow_run_id
    assert [m.step for m in client.get_metric_history(fork.info.run_id, "train/loss")] == [2]
    # the original: same status, history, artifacts and run record as before
    after = client.get_run(res.mlflow_run_id)
    assert (after.info.status, after.info.end_time, after.data.metrics) == \
        (original_run.info.status, original_run.info.end_time, original_run.data.metrics)
    assert [m.step for m in client.get_metric_history(res.mlflow_run_id, "train/loss")] == [1]
    assert json.loads((res.run_dir / "run.json").read_text())["mlflow_run_id"] == res.mlflow_run_id
    # the fork moved elsewhere (its recorded path gone): the same run, continued, said so
    moved = tmp_path / "runs" / "synthetic" / "moved"
    shutil.move(copy, moved)
    rc, out, err = _main([a if a != "copy" else "moved" for a in args], capsys)
    assert rc == 0, err
    assert f"run folder moved here from {copy}" in out, out
    assert json.loads((moved / "run.json").read_text())["mlflow_run_id"] == fork.info.run_id
    assert json.loads((moved / "run.json").read_text())["run_dir"] == str(moved)


def test_channels_last_runs_and_changes_only_the_memory_format(tmp_path, shards, monkeypatch):
    """train.channels_last on CPU: every convolution weight is channels-last during training (as are the
    activations they produce), and the losses are those of the default layout."""
    built = []

    class Spy(tr.SemiSMD):
        def __init__(self, cfg):
            super().__init__(cfg)
            built.append(self)

    monkeypatch.setattr(tr, "SemiSMD", Spy)
    over = dict(train={"epochs": 1, "max_steps": 2, "log_every": 2}, tracking={"enabled": False})
    plain = tr.run(_cfg(tmp_path, shards / "three", run="plain", **over))
    outputs = []
    over["train"]["channels_last"] = True
    fast = tr.run(_cfg(tmp_path, shards / "three", run="cl", **over))
    convs = [m for m in built[-1].modules() if isinstance(m, torch.nn.Conv2d)]
    assert convs and all(m.weight.is_contiguous(memory_format=torch.channels_last) for m in convs)
    assert not all(m.weight.is_contiguous() for m in convs)  # (a 1x1 kernel is both; the 3x3 ones are not)
    h = convs[1].register_forward_hook(lambda mod, inp, out: outputs.append(out))
    with torch.no_grad():
        built[-1].encoder(torch.rand(1, 3, H, W).contiguous())
    h.remove()
    assert outputs and outputs[0].is_contiguous(memory_format=torch.channels_last)
    # the first step's loss differs only by the convolutions' summation order; after one Adam step
    # (which divides each gradient by its own magnitude, so near-zero gradients of either sign move a
    # weight by the full step) the second by more: 1.15e-4 relative measured in CI. A model or data
    # that differs (a bug) moves them by percents.
    assert fast.losses[0] == pytest.approx(plain.losses[0], rel=1e-4)
    assert fast.losses[1:] == pytest.approx(plain.losses[1:], rel=1e-3)


@pytest.mark.slow
def test_compile_trains_saves_and_resumes(tmp_path, shards):
    """train.compile with torch.compile's default backend (inductor; several minutes on a small CPU):
    the compiled run trains like the eager one, its checkpoint has the plain module's keys (no
    ``_orig_mod.`` prefix), and a compiled run resumes from it."""
    from safetensors.torch import load_file

    over = dict(train={"epochs": 1, "max_steps": 2, "log_every": 1}, tracking={"enabled": False})
    eager = tr.run(_cfg(tmp_path, shards / "three", run="eager", **over))
    over["train"].update(compile=True, channels_last=True)
    comp = tr.run(_cfg(tmp_path, shards / "three", run="comp", **over))
    assert comp.losses == pytest.approx(eager.losses, rel=1e-3)
    keys = set(load_file(str(comp.checkpoints[-1] / "model.safetensors")))
    assert keys == set(load_file(str(eager.checkpoints[-1] / "model.safetensors")))
    over["train"]["max_steps"] = 3
    resumed = tr.run(_cfg(tmp_path, shards / "three", run="comp", checkpoint={"resume": "auto"}, **over))
    assert resumed.step == 3 and math.isfinite(resumed.losses[0])


def test_held_metrics_reach_mlflow_when_the_run_ends(tmp_path, mlflow_uri):
    """The tracker holds metrics until their steps are durable; ending the run sends what it holds (here
    2400 metrics: more than one MLflow request takes), each step once."""
    from accelerate import Accelerator

    from pipeline.train.tracking import Tracker

    tracker = Tracker(Accelerator(cpu=True), True, mlflow_uri, f"held-{tmp_path.name}")
    run_id = tracker.start("held")
    for step in range(1, 61):
        tracker.log_metrics({f"k{i}": step + i for i in range(40)}, step)
    assert _client_for(mlflow_uri).get_metric_history(run_id, "k0") == []  # held, not yet durable
    tracker.end("FAILED")  # a failed run's last metrics are what one inspects
    history = _client_for(mlflow_uri).get_metric_history(run_id, "k39")
    assert sorted((m.step, m.value) for m in history) == [(s, s + 39.0) for s in range(1, 61)]
    assert _client_for(mlflow_uri).get_run(run_id).info.status == "FAILED"


def test_a_spool_file_the_store_refuses_or_cannot_read_holds_back_nothing_after_it(tmp_path, mlflow_uri, capsys):
    """A real sqlite store refuses a metric name with '#' (a camera named 'cam#1' in a user's dataset)
    with HTTP 400; a spool file can also be damaged.  Neither may block the spool: the refused key is
    set aside in tracking-spool/rejected/ (the file's other metrics are sent), the damaged file moved
    there whole, the later files sent; no outage is declared.  A tag the store refuses is named and
    dropped, the others set."""
    from accelerate import Accelerator

    from pipeline.train.tracking import Tracker

    tracker = Tracker(Accelerator(cpu=True), True, mlflow_uri, f"refused-{tmp_path.name}")
    run_id = tracker.start("refused")
    tracker.attach(tmp_path / "run")
    tracker.log_metrics({"val/cam#1/abs_rel": 0.5, "val/all/abs_rel": 0.25}, 1)
    tracker.spool(1)
    (tmp_path / "run" / "tracking-spool" / "step-00000002.json").write_text('{"run_id": "')  # torn
    tracker.log_metrics({"train/loss": 1.5}, 3)
    tracker.spool(3)
    assert tracker.send_spool() is True
    err = capsys.readouterr().err
    client = _client_for(mlflow_uri)
    assert [(m.step, m.value) for m in client.get_metric_history(run_id, "val/all/abs_rel")] == [(1, 0.25)]
    assert [(m.step, m.value) for m in client.get_metric_history(run_id, "train/loss")] == [(3, 1.5)]
    spool = tmp_path / "run" / "tracking-spool"
    assert sorted(p.name for p in spool.iterdir()) == ["rejected"]
    kept = json.loads((spool / "rejected" / "step-00000001.json").read_text())
    assert [row[:2] for row in kept["metrics"]] == [["val/cam#1/abs_rel", 0.5]] and list(kept["refused"]) == [
        "val/cam#1/abs_rel"]
    assert (spool / "rejected" / "step-00000002.json").read_text() == '{"run_id": "'
    assert "step-00000001.json is not sent to MLflow as it is: the store refused val/cam#1/abs_rel" in err, err
    assert "step-00000002.json is not sent to MLflow as it is: it cannot be read" in err, err
    assert "did not take" not in err, err  # no outage: the store answered
    tracker.set_tags({"ok": "1", "bad#tag": "2"})
    err = capsys.readouterr().err
    assert "refused the tag 'bad#tag'" in err and "did not take" not in err, err
    assert client.get_run(run_id).data.tags["ok"] == "1" and not tracker._pending_tags
    tracker.end("FINISHED")


def _client_for(uri):
    from mlflow import MlflowClient

    return MlflowClient(tracking_uri=uri)


def test_the_train_step_reads_the_device_once_per_step(tmp_path, shards, monkeypatch):
    """On a GPU every host read of a tensor value (item, tolist, bool(), float()) waits for the device.
    The train step makes one per optimizer step (the decision every rank takes together), none per
    micro-batch: counted here, with gradient accumulation of 2, at the trainer's own lines."""
    import sys

    from torch.overrides import TorchFunctionMode

    reads = []

    class HostReads(TorchFunctionMode):
        def __torch_function__(self, func, types, args=(), kwargs=None):
            if getattr(func, "__name__", "") in ("item", "tolist", "__bool__", "__float__", "__int__"):
                caller = sys._getframe(1).f_code
                if caller.co_filename == tr.__file__ and caller.co_name in ("train_step", "add"):
                    reads.append(caller.co_name)
            return func(*args, **(kwargs or {}))

    real = tr.Training.train_step

    def counted(self, batches):
        with HostReads():
            return real(self, batches)

    monkeypatch.setattr(tr.Training, "train_step", counted)
    res = tr.run(_cfg(tmp_path, shards / "three", run="sync", tracking={"enabled": False},
                      train={"epochs": 1, "max_steps": 1, "grad_accum_steps": 2, "log_every": 1}))
    assert res.step == 1 and reads == ["train_step"]
