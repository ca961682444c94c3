"""Faults around the trainer, as an operator meets them (issue 20): a real ``mlflow server`` process
killed and restarted under a running training job, a run folder on a small filesystem (a tmpfs),
a failure inside the loop with DataLoader workers, SIGTERM to every job that starts processes.

Real parts throughout: jobs/train_synthetic.py (and the other jobs) as subprocesses in their own
session, the server as its own process group, real signals, psutil for the process tree.  Judged
by what a reader sees afterwards: the exit code and the time it took, the processes left, the run
folder, and the MLflow store read back with mlflow's own client.

The wrapper parks a training process at known points (loss call k = step k in progress, one
micro-batch per step): it writes ``<marker>.<i>`` with its PID and waits for ``<marker>.<i>.release``.
``RAISE_AT=k`` makes loss call k raise (an arbitrary failure inside the loop).  Nothing else is patched.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
import urllib.request
from pathlib import Path

import psutil
import pytest

REPO = Path(__file__).resolve().parents[1]
MLFLOW = Path(sys.executable).with_name("mlflow")

_WRAPPER = textwrap.dedent(r'''
    import os, runpy, sys, time
    from pathlib import Path
    import torch
    torch.set_num_threads(1)
    from pipeline.train import trainer as tr

    park_at = [int(k) for k in os.environ.get("PARK_AT", "").split(",") if k]
    raise_at = int(os.environ.get("RAISE_AT", "-1"))
    if park_at or raise_at >= 0:
        marker = os.environ.get("PARK_MARKER", "")
        real = tr.SemiSMDLoss.__call__
        calls = [0]

        def parked(self, outputs, batch, sam_encoder=None, **kw):
            k = calls[0]
            if k in park_at:
                i = park_at.index(k)
                Path(f"{marker}.{i}.tmp").write_text(str(os.getpid()))
                os.replace(f"{marker}.{i}.tmp", f"{marker}.{i}")  # whole, never empty, when the test sees it
                while not Path(f"{marker}.{i}.release").exists():
                    time.sleep(0.02)
            if k == raise_at:
                raise RuntimeError(f"injected failure at loss call {k}")
            calls[0] += 1
            return real(self, outputs, batch, sam_encoder, **kw)

        tr.SemiSMDLoss.__call__ = parked
    sys.argv = sys.argv[1:]
    runpy.run_path(sys.argv[0], run_name="__main__")  # the job script itself
''')

_STARTED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def _no_process_outlives_its_test():
    yield
    while _STARTED:
        proc = _STARTED.pop()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=60)


@pytest.fixture(scope="module")
def world(tmp_path_factory, synthetic_shards):
    """Shards (the conftest's 6 samples as train/ and val/) and the wrapper script."""
    root = tmp_path_factory.mktemp("reliability")
    (root / "shards").mkdir()
    (root / "shards" / "train").symlink_to(synthetic_shards)
    (root / "shards" / "val").symlink_to(synthetic_shards)
    (root / "wrapper.py").write_text(_WRAPPER)
    return root


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ACCELERATE_", "MLFLOW_"))}
    env.update(PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", MLFLOW_DISABLE_TELEMETRY="true", **extra)
    return env


class Server:
    """``mlflow server`` on 127.0.0.1 (sqlite store, local artifacts), in its own process group
    (it spawns about ten processes); ``kill`` ends the whole group with SIGKILL, as a lost host would."""

    def __init__(self, folder: Path, port: int | None = None):
        self.folder, self.port = folder, port or free_port()
        self.uri = f"http://127.0.0.1:{self.port}"
        self.proc = None

    def start(self, timeout: float = 180) -> "Server":
        self.folder.mkdir(parents=True, exist_ok=True)
        log = open(self.folder / "server.log", "a")
        self.proc = subprocess.Popen(
            [str(MLFLOW), "server", "--backend-store-uri", f"sqlite:///{self.folder / 'mlflow.db'}",
             "--artifacts-destination", str(self.folder / "artifacts"), "--host", "127.0.0.1",
             "--port", str(self.port), "--workers", "1"],
            cwd=self.folder, env=_env(), stdout=log, stderr=log, start_new_session=True)
        _STARTED.append(self.proc)
        t0 = time.monotonic()  # a start-up deadline, generous for a loaded machine
        while True:
            try:
                urllib.request.urlopen(f"{self.uri}/health", timeout=2)
                return self
            except OSError:
                pass
            if self.proc.poll() is not None or time.monotonic() - t0 > timeout:
                raise AssertionError(f"mlflow server did not come up in {timeout} s "
                                     f"(rc {self.proc.poll()}):\n{(self.folder / 'server.log').read_text()[-3000:]}")
            time.sleep(0.5)

    def kill(self) -> None:
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=60)


class Job:
    """One launch of jobs/train_synthetic.py through the wrapper, in its own session."""

    def __init__(self, world, tmp_path, run, uri, *extra, park_at=(), raise_at=None, name="job", runs_dir=None):
        self.marker = tmp_path / f"{name}.parked"
        self.out, self.err = tmp_path / f"{name}.out", tmp_path / f"{name}.err"
        env = _env(MLFLOW_TRACKING_URI=uri, PARK_MARKER=str(self.marker), PARK_AT=",".join(map(str, park_at)))
        if raise_at is not None:
            env["RAISE_AT"] = str(raise_at)
        args = ["--shards", str(world / "shards"), "--run", run, "--runs_dir", str(runs_dir or tmp_path / "runs"),
                "--resume", "auto", "--data.num_workers", "1", "--data.shuffle_buffer", "0",
                "--set", "model.use_sam=false", "--set", "loss.use_semantic=false", "--train.progress_bar", "false",
                "--train.epochs", "2", "--schedule.warmup_epochs", "0", "--train.log_every", "1",
                "--eval.every_steps", "0", "--eval.at_end", "false", "--checkpoint.every_steps", "2",
                "--tracking.experiment", f"reliability-{tmp_path.name}", *extra]
        with open(self.out, "w") as out, open(self.err, "w") as err:
            self.proc = subprocess.Popen([sys.executable, str(world / "wrapper.py"),
                                          str(REPO / "jobs" / "train_synthetic.py"), *args],
                                         cwd=tmp_path, env=env, stdout=out, stderr=err, start_new_session=True)
        _STARTED.append(self.proc)

    def output(self) -> str:
        return f"--- stdout\n{self.out.read_text()[-4000:]}\n--- stderr\n{self.err.read_text()[-6000:]}"

    def parked(self, i=0, timeout=300) -> int:
        marker = Path(f"{self.marker}.{i}")
        t0 = time.monotonic()
        while not marker.exists():
            if self.proc.poll() is not None:
                pytest.fail(f"the job ended (rc {self.proc.returncode}) before parking ({i})\n{self.output()}")
            if time.monotonic() - t0 > timeout:
                pytest.fail(f"the job did not park ({i}) within {timeout} s\n{self.output()}")
            time.sleep(0.05)
        return int(marker.read_text())

    def release(self, i=0) -> None:
        Path(f"{self.marker}.{i}.release").write_text("")

    def wait(self, timeout) -> tuple[int, float]:
        """(exit code, seconds it took); fails the test if the process has not ended within ``timeout``."""
        t0 = time.monotonic()
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            tree = [f"{p.pid} {p.name()} {p.status()}" for p in _tree(self.proc.pid)]
            os.killpg(self.proc.pid, signal.SIGKILL)
            pytest.fail(f"the job did not end within {timeout} s (processes: {tree})\n{self.output()}")
        return rc, time.monotonic() - t0

    def children(self) -> list[psutil.Process]:
        return psutil.Process(self.proc.pid).children(recursive=True)


def _tree(pid: int) -> list[psutil.Process]:
    try:
        p = psutil.Process(pid)
        return [p, *p.children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def assert_gone(procs: list[psutil.Process], timeout: float = 20) -> None:
    """Every process of ``procs`` has ended within ``timeout`` s (measured from now: the job has exited)."""
    gone, alive = psutil.wait_procs(procs, timeout=timeout)
    assert not alive, f"processes left behind: {[(p.pid, p.name(), p.cmdline()[:3]) for p in alive]}"


def _client(uri):
    from mlflow import MlflowClient

    return MlflowClient(tracking_uri=uri)


def _runs(uri, tmp_path):
    client = _client(uri)
    exp = client.get_experiment_by_name(f"reliability-{tmp_path.name}")
    return [] if exp is None else client.search_runs([exp.experiment_id])


def _steps(uri, run_id, key="train/loss") -> list[int]:
    """Every logged step of ``key``, duplicates included, in step order (the raw history, not metric_history)."""
    return sorted(m.step for m in _client(uri).get_metric_history(run_id, key))


# ----------------------------------------------------------------------------- 1. a failed run never hangs


def test_a_failure_inside_the_loop_ends_the_process_and_its_workers_within_seconds(world, tmp_path):
    """Item 1: an exception inside the loop that nothing catches (it ends in a traceback) with a
    DataLoader worker running: the process exits with code 1 within seconds, no worker left behind,
    the MLflow run FAILED.  (Before the fix: the process sat in waitpid on its worker for ever.)"""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    job = Job(world, tmp_path, "r", uri, "--train.max_steps", "6", park_at=[2], raise_at=3)
    job.parked()
    kids = job.children()
    assert kids, "the job has no DataLoader worker to check"
    job.release()
    rc, took = job.wait(timeout=90)
    assert rc == 1, job.output()
    assert "injected failure at loss call 3" in job.err.read_text(), job.output()
    assert took < 60, f"the failed run took {took:.0f} s to exit"
    assert_gone(kids, timeout=5)
    [run] = _runs(uri, tmp_path)
    assert run.info.status == "FAILED"
