"""The training loop in one CPU process (pipeline/train/trainer.py) on tiny synthetic shards:
the loss falls, MLflow holds params/metrics/images/config, resume is exact, non-finite
steps are skipped and counted, run status is truthful."""
import math
import os
from pathlib import Path

import cv2
import pytest
import torch

from pipeline.train.config import load_config
from pipeline.train import trainer as tr

REPO = Path(__file__).resolve().parents[1]
H, W = 64, 96


def _build(root: Path, split: str, scenes: int, frames: int, per_shard: int, limit: int = 0) -> None:
    from pipeline.sources.synthetic import SyntheticWorld
    from pipeline.writer import write_shards

    class Limited(SyntheticWorld):
        def specs(self):
            return super().specs()[:limit] if limit else super().specs()

    write_shards(Limited(scenes=scenes, frames_per_scene=frames, height=H, width=W, seed=0, split=split),
                 root / split, samples_per_shard=per_shard, progress=False)


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    """one/: 1 train sample (the batch to overfit), 2 val samples in 2 shards.
    three/: 3 train samples in 2 shards (shuffled epochs for the resume test)."""
    root = tmp_path_factory.mktemp("shards")
    _build(root / "one", "train", 1, 2, 1, limit=1)
    _build(root / "one", "val", 1, 2, 1)
    _build(root / "three", "train", 2, 2, 2, limit=3)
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
    from pipeline.vis import depth_colorbar, error_colorbar

    bars = depth_colorbar(6 * W, 0.1, 80.0).shape[0] + error_colorbar(6 * W, 5.0).shape[0]
    assert img.shape == (3 * H + bars, 6 * W, 3)  # images, depth, error rows; a colour bar under depth and error
    assert load_config(local / "config.yaml") == cfg
    assert "CAM_FRONT" in (local / "eval" / "step-00000006.txt").read_text()


def test_default_tracking_uri(tmp_path, monkeypatch):
    from pipeline.train.tracking import resolve_tracking_uri

    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    assert resolve_tracking_uri("", tmp_path / "job") == (f"sqlite:///{(tmp_path / 'job').resolve()}/mlflow.db", True)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    assert resolve_tracking_uri("", tmp_path) == ("http://127.0.0.1:5000", False)
    assert resolve_tracking_uri("sqlite:///x.db", tmp_path) == ("sqlite:///x.db", False)


def test_resume_continues_run_and_matches_uninterrupted(tmp_path, shards):
    over = dict(train={"epochs": 2, "max_steps": 2, "log_every": 1}, data={"shuffle_buffer": 4})
    a = tr.run(_cfg(tmp_path, shards / "three", run="split", **over))
    assert a.step == 2 and a.steps_per_epoch == 3  # stopped mid-epoch
    assert [p.name for p in a.checkpoints] == ["step-00000002"]
    over2 = dict(train={"epochs": 2, "max_steps": 4, "log_every": 1}, data={"shuffle_buffer": 4})
    b = tr.run(_cfg(tmp_path, shards / "three", run="split", checkpoint={"resume": "auto"}, **over2))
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
    assert [m.step for m in client.get_metric_history(b.mlflow_run_id, "train/loss")] == [1, 2, 3, 4]
    exp = client.get_experiment_by_name(f"test-{tmp_path.name}")
    assert len(client.search_runs([exp.experiment_id])) == 2  # "split" (one run, resumed) and "full"
    # a fresh run may not overwrite an existing folder
    with pytest.raises(RuntimeError, match="already exists"):
        tr.run(_cfg(tmp_path, shards / "three", run="split", **over2))


def _patched_loss(monkeypatch, bad_steps=None, raise_at=None, exc=None):
    real = tr.SemiSMDLoss.__call__
    calls = {"n": 0}

    def fake(self, outputs, batch, sam_encoder=None, **kw):
        total, terms = real(self, outputs, batch, sam_encoder, **kw)
        i = calls["n"]
        calls["n"] += 1
        if raise_at is not None and i == raise_at:
            raise exc
        if bad_steps is not None and (bad_steps == "all" or i in bad_steps):
            total = total * float("nan")
        return total, terms

    monkeypatch.setattr(tr.SemiSMDLoss, "__call__", fake)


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


def test_gradient_accumulation_counts(tmp_path, shards):
    res = tr.run(_cfg(tmp_path, shards / "three", run="acc", train={"epochs": 1, "grad_accum_steps": 2},
                      tracking={"enabled": False}))
    assert res.steps_per_epoch == 1 and res.step == 1 and res.samples_seen == 2
    assert res.mlflow_run_id is None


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
    shards, trains, evaluates, logs to MLflow and prints how to open the UI."""
    import subprocess
    import sys

    env = dict(os.environ, MLFLOW_DISABLE_TELEMETRY="true")
    env.pop("MLFLOW_TRACKING_URI", None)
    proc = subprocess.run([sys.executable, str(REPO / "jobs" / "train_synthetic.py"), "--demo",
                           "--shards", str(tmp_path / "shards"), "--runs_dir", str(tmp_path / "runs"),
                           "--train.epochs", "1", "--eval.every_steps", "0"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    db = (tmp_path / "runs" / "synthetic" / "mlflow.db").resolve()
    assert f"mlflow ui --backend-store-uri sqlite:///{db}" in proc.stdout
    assert "evaluation at step 32" in proc.stdout
    for split in ("train", "val"):
        assert (tmp_path / "shards" / split / "manifest.json").is_file()
