"""Faults an operator meets, as an operator meets them (issue 13): real processes of
jobs/train_synthetic.py, real signals (kill -9, SIGTERM to the process group), a second
launch of the same run.  Judged by what a reader sees afterwards: the run folder, the exit
code, and the MLflow store read back with mlflow's own client.

A training process is parked at a known point by the wrapper of tests/train_jobs.py, which patches
the loss: at loss call k (step k in progress, one micro-batch per step) it writes a marker file with
its PID and waits until the test releases it.  Nothing else is patched.
"""
import json
import os
import signal
import time
from pathlib import Path

import pytest
import torch
from train_jobs import TrainJob, kill_started


@pytest.fixture(scope="module")
def world(tmp_path_factory, synthetic_shards):
    """Shards (the conftest's 6 samples as train/), one MLflow sqlite store (the first launch writes the wrapper there)."""
    root = tmp_path_factory.mktemp("faults")
    (root / "shards").mkdir()
    (root / "shards" / "train").symlink_to(synthetic_shards)
    return {"root": root, "uri": f"sqlite:///{root / 'mlflow.db'}"}


@pytest.fixture(autouse=True)
def _no_job_outlives_its_test():
    yield
    kill_started()


def launch(world, tmp_path, run, *extra, park_at=None, name="job") -> TrainJob:
    """jobs/train_synthetic.py on the 6 samples, one epoch, no evaluation or checkpoint unless ``extra``
    asks; parked at loss call ``park_at`` if given."""
    args = ["--shards", str(world["root"] / "shards"), "--run", run, "--runs_dir", str(tmp_path / "runs"),
            "--resume", "auto", "--data.num_workers", "0", "--data.shuffle_buffer", "0",
            "--set", "model.use_sam=false", "--set", "loss.use_semantic=false", "--train.progress_bar", "false",
            "--train.epochs", "1", "--schedule.warmup_epochs", "0", "--train.log_every", "1",
            "--eval.every_steps", "0", "--eval.at_end", "false", "--checkpoint.every_steps", "0",
            "--tracking.experiment", f"faults-{tmp_path.name}", *extra]
    return TrainJob(world["root"] / "wrapper.py", tmp_path, args, uri=world["uri"],
                    park_at=() if park_at is None else (park_at,), name=name)


def _client(world):
    from mlflow import MlflowClient

    return MlflowClient(tracking_uri=world["uri"])


def _runs(world, tmp_path):
    client = _client(world)
    exp = client.get_experiment_by_name(f"faults-{tmp_path.name}")
    return [] if exp is None else client.search_runs([exp.experiment_id])


def _adam_steps(checkpoint: Path) -> int:
    """Optimizer steps really applied, as Adam counts them in the saved optimizer state."""
    state = torch.load(checkpoint / "optimizer.bin", weights_only=True)["state"]
    return {int(s["step"]) for s in state.values()}.pop()


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_kill9_before_the_first_checkpoint_resumes_in_the_same_mlflow_run(world, tmp_path):
    """13.1: a run killed before its first checkpoint restarts at step 0 in the MLflow run it had opened
    (one run, none left RUNNING), and both launches say in one line what they do."""
    run_dir = tmp_path / "runs" / "synthetic" / "r"
    a = launch(world, tmp_path, "r", "--train.max_steps", "2", park_at=1, name="a")
    a.parked()  # step 0 done, step 1 in progress, nothing saved
    a.kill9()
    assert f"run folder {run_dir} does not exist: starting a new run" in a.out.read_text(), a.output()
    run_id = json.loads((run_dir / "run.json").read_text())["mlflow_run_id"]
    assert [(r.info.run_id, r.info.status) for r in _runs(world, tmp_path)] == [(run_id, "RUNNING")]
    assert not list((run_dir / "checkpoints").glob("step-*"))

    b = launch(world, tmp_path, "r", "--train.max_steps", "2", name="b")
    assert b.wait()[0] == 0, b.output()
    assert (f"no complete checkpoint in {run_dir / 'checkpoints'}: starting at step 0 in MLflow run {run_id}"
            in b.out.read_text()), b.output()
    runs = _runs(world, tmp_path)
    assert [(r.info.run_id, r.info.status) for r in runs] == [(run_id, "FINISHED")]
    assert [m.step for m in _client(world).get_metric_history(run_id, "train/loss")] == [1, 2]
    assert _adam_steps(run_dir / "checkpoints" / "step-00000002") == 2


def test_a_second_launch_of_a_running_run_is_refused_with_the_holders_pid(world, tmp_path):
    """13.3: while one process trains a run, a second launch of it exits 2 naming the holder's PID and
    writes nothing."""
    run_dir = tmp_path / "runs" / "synthetic" / "r"
    a = launch(world, tmp_path, "r", "--train.max_steps", "2", park_at=0, name="a")
    pid = a.parked()
    before = _snapshot(run_dir)
    b = launch(world, tmp_path, "r", "--train.max_steps", "2", name="b")
    rc, _ = b.wait()
    err = b.err.read_text()
    assert rc == 2, b.output()
    assert f"process {pid} on host" in err and "in use" in err, b.output()
    assert "Traceback" not in err
    assert _snapshot(run_dir) == before  # nothing written (the lock file is the holder's, unchanged)
    assert len(_runs(world, tmp_path)) == 1
    a.kill9()  # (that the lock dies with its holder: the kill -9 tests above and below resume at once)


def test_kill9_after_a_checkpoint_then_resume_logs_every_step_once(world, tmp_path):
    """13.2: steps trained after the last checkpoint by a killed run are not in MLflow twice after the
    resume: the history read back with MlflowClient holds each step once; the resume is recorded."""
    run_dir = tmp_path / "runs" / "synthetic" / "r"
    common = ("--train.max_steps", "4", "--checkpoint.every_steps", "2")
    a = launch(world, tmp_path, "r", *common, park_at=3, name="a")
    a.parked()  # steps 1..3 done (step 3 logged on the console), checkpoint at 2, step 4 in progress
    a.kill9()
    assert "step 3/4" in a.out.read_text(), a.output()
    b = launch(world, tmp_path, "r", *common, name="b")
    assert b.wait()[0] == 0, b.output()
    assert f"resumed from {run_dir / 'checkpoints' / 'step-00000002'} at step 2" in b.out.read_text()
    [run] = _runs(world, tmp_path)
    client = _client(world)
    for key in ("train/loss", "train/lr", "train/samples_seen"):
        assert [m.step for m in client.get_metric_history(run.info.run_id, key)] == [1, 2, 3, 4], key
    from pipeline.train.tracking import metric_history

    assert [s for s, _ in metric_history(client, run.info.run_id, "train/samples_seen")] == [1, 2, 3, 4]
    assert [v for _, v in metric_history(client, run.info.run_id, "train/samples_seen")] == [1, 2, 3, 4]
    assert run.data.tags["resumes"] == "1"
    record = json.loads(run.data.tags["resume.1"])
    assert record["step"] == 2 and record["checkpoint"].endswith("step-00000002")
    assert record["previous_status"] == "RUNNING" and record["logged_up_to"] == 2
    assert run.info.status == "FINISHED"


def test_sigterm_to_the_process_group_saves_and_resumes_at_the_next_step(world, tmp_path):
    """13.5: SIGTERM to the whole process group (as SLURM sends it; the DataLoader worker gets it too)
    finishes the step in progress, saves it, marks the MLflow run KILLED and exits 143 without a
    traceback; --resume auto continues at the next step."""
    run_dir = tmp_path / "runs" / "synthetic" / "r"
    common = ("--train.max_steps", "4", "--data.num_workers", "1")
    a = launch(world, tmp_path, "r", *common, park_at=1, name="a")
    a.parked()  # step 0 done, step 1 in progress
    os.killpg(a.proc.pid, signal.SIGTERM)
    time.sleep(0.5)  # let it reach the worker too before the step goes on
    a.release()
    assert a.wait()[0] == 143, a.output()
    out, err = a.out.read_text(), a.err.read_text()
    assert "SIGTERM: saving a checkpoint at step 2 and stopping" in out, a.output()
    assert "Traceback" not in err, a.output()
    ckpt = run_dir / "checkpoints" / "step-00000002"
    assert (ckpt / "COMPLETE").is_file() and _adam_steps(ckpt) == 2
    [run] = _runs(world, tmp_path)
    assert run.info.status == "KILLED"
    assert [m.step for m in _client(world).get_metric_history(run.info.run_id, "train/loss")] == [1, 2]

    b = launch(world, tmp_path, "r", *common, name="b")
    assert b.wait()[0] == 0, b.output()
    assert f"resumed from {ckpt} at step 2" in b.out.read_text()
    [run] = _runs(world, tmp_path)
    assert run.info.status == "FINISHED" and json.loads(run.data.tags["resume.1"])["previous_status"] == "KILLED"
    assert [m.step for m in _client(world).get_metric_history(run.info.run_id, "train/loss")] == [1, 2, 3, 4]
    assert _adam_steps(run_dir / "checkpoints" / "step-00000004") == 4
