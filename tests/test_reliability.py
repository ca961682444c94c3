"""Faults around the trainer, as an operator meets them (issue 20): a real ``mlflow server`` process
killed and restarted under a running training job, a run folder on a small filesystem (a tmpfs),
a failure inside the loop with DataLoader workers, SIGTERM to every job that starts processes.

Real parts throughout: jobs/train_synthetic.py (and the other jobs) as subprocesses in their own
session, the server as its own process group, real signals, psutil for the process tree.  Judged
by what a reader sees afterwards: the exit code and the time it took, the processes left, the run
folder, and the MLflow store read back with mlflow's own client.

The training jobs are launched by tests/train_jobs.py, whose wrapper parks a process at known points
(loss call k = step k in progress, one micro-batch per step) until the test releases it, or makes
loss call k raise (an arbitrary failure inside the loop).  Nothing else is patched.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
import urllib.request
from pathlib import Path

import psutil
import pytest
from processes import child_env, free_port, process_tree
from train_jobs import STARTED, TrainJob, kill_started

REPO = Path(__file__).resolve().parents[1]
MLFLOW = Path(sys.executable).with_name("mlflow")

@pytest.fixture(autouse=True)
def _no_process_outlives_its_test():
    yield
    kill_started()


@pytest.fixture(scope="module")
def world(tmp_path_factory, synthetic_shards):
    """Shards (the conftest's 6 samples as train/ and val/); the first launch writes the wrapper there."""
    root = tmp_path_factory.mktemp("reliability")
    (root / "shards").mkdir()
    (root / "shards" / "train").symlink_to(synthetic_shards)
    (root / "shards" / "val").symlink_to(synthetic_shards)
    return root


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
            cwd=self.folder, env=child_env(), stdout=log, stderr=log, start_new_session=True)
        STARTED.append(self.proc)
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


def launch(world, tmp_path, run, uri, *extra, park_at=(), raise_at=None, name="job", runs_dir=None,
           fsize_limit=None) -> TrainJob:
    """jobs/train_synthetic.py on the 6 samples, two epochs, a checkpoint every 2 steps, no evaluation,
    one DataLoader worker; logged to ``uri``."""
    args = ["--shards", str(world / "shards"), "--run", run, "--runs_dir", str(runs_dir or tmp_path / "runs"),
            "--resume", "auto", "--data.num_workers", "1", "--data.shuffle_buffer", "0",
            "--set", "model.use_sam=false", "--set", "loss.use_semantic=false", "--train.progress_bar", "false",
            "--train.epochs", "2", "--schedule.warmup_epochs", "0", "--train.log_every", "1",
            "--eval.every_steps", "0", "--eval.at_end", "false", "--checkpoint.every_steps", "2",
            "--tracking.experiment", f"reliability-{tmp_path.name}", *extra]
    return TrainJob(world / "wrapper.py", tmp_path, args, uri=uri, park_at=park_at, raise_at=raise_at, name=name,
                    fsize_limit=fsize_limit)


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
    job = launch(world, tmp_path, "r", uri, "--train.max_steps", "6", park_at=[2], raise_at=3)
    job.parked()
    kids = job.children()
    assert kids, "the job has no DataLoader worker to check"
    job.release()
    rc, took = job.wait(timeout=90)
    assert rc == 1, job.output()
    assert "injected failure at loss call 3" in job.err.read_text(), job.output()
    print(f"the failed run exited {took:.1f} s after its failure was released")  # (pytest -s shows it)
    assert took < 60, f"the failed run took {took:.0f} s to exit"
    assert_gone(kids, timeout=5)
    [run] = _runs(uri, tmp_path)
    assert run.info.status == "FAILED"


# ----------------------------------------------------------------------------- 2. tracking outages lose nothing


def _warnings(job) -> list[str]:
    return [l for l in job.err.read_text().splitlines() if "did not take" in l]


def test_a_tracking_server_that_cannot_be_reached_at_start_refuses_the_run(world, tmp_path):
    """Item 2: no server at the URI: exit 2 within seconds, one line naming the URI, no step, no run folder."""
    uri = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    job = launch(world, tmp_path, "r", uri, "--train.max_steps", "2")
    rc, took = job.wait(timeout=120)
    err = job.err.read_text()
    assert rc == 2, job.output()
    assert f"cannot reach the MLflow tracking server {uri!r}" in err and "Traceback" not in err, job.output()
    assert "step 1/" not in job.out.read_text()
    assert not (tmp_path / "runs" / "synthetic" / "r").exists()


@pytest.mark.slow  # two server starts (8 s each on a quiet machine, a minute under load)
def test_server_killed_mid_run_and_restarted_every_step_logged_once(world, tmp_path):
    """Item 2, as met: the real ``mlflow server`` killed (SIGKILL to its process group) after step 3 and
    started again (same port, same store) after step 6 while the run trains on.  The run goes on,
    says so in ONE warning line, exits 0 within the deadline, and MLflow holds train/loss for every
    step 1..10 exactly once (the raw history: no duplicates, no holes), the run FINISHED."""
    server = Server(tmp_path / "server").start()
    job = launch(world, tmp_path, "r", server.uri, "--train.max_steps", "10", park_at=[3, 6])
    job.parked(0)  # steps 1..3 done, checkpoint 2 sent, step 4 in progress
    server.kill()
    job.release(0)
    job.parked(1)  # steps 4..6 trained and checkpointed while the server was away
    assert len(_warnings(job)) == 1, job.output()
    assert sorted(p.name for p in (tmp_path / "runs/synthetic/r/tracking-spool").iterdir()) == \
        ["step-00000004.json", "step-00000006.json"]
    server.start()
    job.release(1)
    rc, took = job.wait(timeout=600)
    assert rc == 0, job.output()
    err = job.err.read_text()
    assert len(_warnings(job)) == 1 and "answers again" in err and "Traceback" not in err, job.output()
    [run] = _runs(server.uri, tmp_path)
    assert run.info.status == "FINISHED"
    for key in ("train/loss", "train/lr", "train/samples_seen"):
        assert _steps(server.uri, run.info.run_id, key) == list(range(1, 11)), key
    assert not list((tmp_path / "runs/synthetic/r/tracking-spool").iterdir())


@pytest.mark.slow  # two server starts (8 s each on a quiet machine, a minute under load)
def test_server_away_until_the_end_then_resume_sends_the_spool(world, tmp_path):
    """Item 2: the server killed after step 3 and still away when training ends: the run finishes its
    steps (exit 0, within the deadline, its DataLoader worker gone) and says the metrics wait in the
    run folder; with the server back, the same command (--resume auto) sends them: every step once,
    the run FINISHED."""
    server = Server(tmp_path / "server").start()
    a = launch(world, tmp_path, "r", server.uri, "--train.max_steps", "10", park_at=[3], name="a")
    a.parked(0)
    kids = a.children()
    server.kill()
    a.release(0)
    rc, took = a.wait(timeout=600)
    assert rc == 0, a.output()
    assert len(_warnings(a)) == 1 and "Traceback" not in a.err.read_text(), a.output()
    assert "wait in" in a.err.read_text() and "--resume auto sends them" in a.err.read_text(), a.output()
    assert_gone(kids, timeout=5)
    server.start()
    b = launch(world, tmp_path, "r", server.uri, "--train.max_steps", "10", name="b")
    assert b.wait(timeout=600)[0] == 0, b.output()
    assert "sent the metrics of 4 checkpoint interval(s)" in b.out.read_text(), b.output()
    [run] = _runs(server.uri, tmp_path)
    assert run.info.status == "FINISHED"
    assert _steps(server.uri, run.info.run_id) == list(range(1, 11))


@pytest.mark.slow  # two server starts (8 s each on a quiet machine, a minute under load)
def test_run_killed_during_an_outage_resumes_with_every_durable_step_sent_once(world, tmp_path):
    """Item 2: the issue's case.  Server killed after step 3; the run goes on, checkpoints 4 and 6 land
    in the spool; the run is killed -9 during step 8 (step 7 logged only in memory).  Server back,
    --resume auto from step 6: the spool (steps 3..6, whose checkpoints were durable) is sent, steps
    7..10 are trained and logged: every step once."""
    server = Server(tmp_path / "server").start()
    a = launch(world, tmp_path, "r", server.uri, "--train.max_steps", "10", park_at=[3, 7], name="a")
    a.parked(0)
    server.kill()
    a.release(0)
    a.parked(1)
    os.killpg(a.proc.pid, signal.SIGKILL)
    a.proc.wait(timeout=60)
    server.start()
    b = launch(world, tmp_path, "r", server.uri, "--train.max_steps", "10", name="b")
    assert b.wait(timeout=600)[0] == 0, b.output()
    out = b.out.read_text()
    assert "resumed from" in out and "step-00000006 at step 6" in out, b.output()
    [run] = _runs(server.uri, tmp_path)
    assert run.info.status == "FINISHED"
    for key in ("train/loss", "train/samples_seen"):
        assert _steps(server.uri, run.info.run_id, key) == list(range(1, 11)), key


# ----------------------------------------------------------------------------- 3. disk full during a checkpoint save


class Tmpfs:
    """A tmpfs of ``size`` mounted at ``path`` for the test (root and a kernel that allows it), else None."""

    def __init__(self, path: Path, size: str):
        self.path, self.size = path, size
        path.mkdir(parents=True)
        self.mounted = False
        if not os.environ.get("SEMISMD_TEST_NO_MOUNT"):  # (set it to run the fallbacks where mount works)
            r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
            self.mounted = r.returncode == 0

    def resize(self, size: str) -> None:
        subprocess.run(["mount", "-o", f"remount,size={size}", str(self.path)], check=True)

    def close(self) -> None:
        if self.mounted:
            subprocess.run(["umount", "-l", str(self.path)], check=False)


@pytest.fixture
def small_fs(tmp_path):
    made = []

    def make(size):
        fs = Tmpfs(tmp_path / f"fs{len(made)}", size)
        made.append(fs)
        return fs

    yield make
    kill_started()  # nothing may hold files there when it is unmounted
    for fs in made:
        fs.close()


def _bytes(folder: Path) -> int:
    return sum(os.stat(p).st_size for p in folder.rglob("*") if p.is_file())


def _one_error_line(job) -> str:
    err = job.err.read_text()
    assert "Traceback" not in err, job.output()
    lines = [l for l in err.splitlines() if l.startswith("error:")]
    assert len(lines) == 1, job.output()
    return lines[0]


@pytest.mark.slow  # three launches with 315 MB checkpoints (over a minute on this machine)
def test_disk_too_small_for_the_next_checkpoint_is_refused_before_writing_it(world, tmp_path, small_fs):
    """Item 3: the run folder on a 480 MB tmpfs, room for one ~315 MB checkpoint.  The save at step 4
    is refused before it writes (free space against the step-2 checkpoint's size): one line naming the
    folder, the bytes needed (= the step-2 checkpoint's bytes, summed here with os.stat) and free
    (= statvfs of the filesystem afterwards), exit 1, MLflow run FAILED, no half-written checkpoint;
    step 2 intact, and resumable once there is room."""
    fs = small_fs("480m")
    if not fs.mounted:
        pytest.skip("cannot mount a tmpfs here (not root, or no CAP_SYS_ADMIN): the write-time test covers ENOSPC")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    job = launch(world, tmp_path, "r", uri, "--train.max_steps", "4", runs_dir=fs.path)
    rc, took = job.wait(timeout=300)
    assert rc == 1, job.output()
    ckpts = fs.path / "synthetic" / "r" / "checkpoints"
    st = os.statvfs(fs.path)
    line = _one_error_line(job)
    assert f"no space for checkpoint step-00000004 in {str(ckpts)!r}: it needs about " \
           f"{_bytes(ckpts / 'step-00000002')} bytes (the size of step-00000002)" in line, line
    assert "nothing was written, the previous checkpoint step-00000002 is intact" in line, line
    free = int(line.split(" bytes (the size of step-00000002), ")[1].split(" are free")[0])
    assert abs(free - st.f_bavail * st.f_frsize) < 1 << 20, (free, st.f_bavail * st.f_frsize)
    assert sorted(p.name for p in ckpts.iterdir()) == ["step-00000002"]
    from pipeline.train import checkpoint as ck

    assert ck.verify(ckpts / "step-00000002")
    [run] = _runs(uri, tmp_path)
    assert run.info.status == "FAILED"
    fs.resize("1200m")
    again = launch(world, tmp_path, "r", uri, "--train.max_steps", "4", runs_dir=fs.path, name="again")
    assert again.wait(timeout=300)[0] == 0, again.output()
    assert f"resumed from {ckpts / 'step-00000002'} at step 2" in again.out.read_text()


def test_disk_filling_during_the_first_checkpoint_ends_cleanly(world, tmp_path, small_fs):
    """Item 3 at the write: no earlier checkpoint to measure, the 200 MB filesystem fills while the
    first one is written (ENOSPC inside torch's or safetensors' writer).  One line naming the folder,
    exit 1, MLflow run FAILED, the half-written temp folder removed.  Where no tmpfs can be mounted,
    the same through a size-limited file (RLIMIT_FSIZE: the write fails with EFBIG)."""
    fs = small_fs("200m")
    runs, limit = (fs.path, None) if fs.mounted else (tmp_path / "runs", 50 << 20)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    job = launch(world, tmp_path, "r", uri, "--train.max_steps", "2", runs_dir=runs, fsize_limit=limit)
    rc, took = job.wait(timeout=300)
    assert rc == 1, job.output()
    ckpts = runs / "synthetic" / "r" / "checkpoints"
    line = _one_error_line(job)
    assert f"no space for checkpoint step-00000002 in {str(ckpts)!r}: the disk filled while writing it" in line, line
    written = int(line.split("more than the ")[1].split(" bytes written")[0])
    free = int(line.split(" bytes written, ")[1].split(" were free")[0])
    if fs.mounted:
        assert 0 < written <= free <= 200 << 20, line  # it stopped at the filesystem's size
    assert "the half-written checkpoint was removed, there is no earlier checkpoint" in line, line
    assert list(ckpts.iterdir()) == []
    [run] = _runs(uri, tmp_path)
    assert run.info.status == "FAILED"


# ----------------------------------------------------------------------------- 4. child processes end with their job

_JOB_WRAPPER = textwrap.dedent(r'''
    import os, runpy, sys, time
    from pathlib import Path
    import torch
    torch.set_num_threads(1)
    park_at = int(os.environ.get("PARK_BATCH", "-1"))
    if park_at >= 0:  # park the main process at loader batch k (its DataLoader workers are running)
        from pipeline import loader
        marker, real, seen = os.environ["PARK_MARKER"], loader.materialize_deferred, [0]

        def parked(batch, pin):
            if seen[0] == park_at:
                Path(marker + ".tmp").write_text(str(os.getpid()))
                os.replace(marker + ".tmp", marker)
                while not Path(marker + ".release").exists():
                    time.sleep(0.02)
            seen[0] += 1
            return real(batch, pin)

        loader.materialize_deferred = parked
    sys.argv = sys.argv[1:]
    runpy.run_path(sys.argv[0], run_name="__main__")
''')


@pytest.fixture(scope="module")
def small_checkpoint(tmp_path_factory):
    """A complete checkpoint of a small random synthetic model (test_infer's), for evaluate and infer."""
    from test_infer import write_checkpoint

    return write_checkpoint(tmp_path_factory.mktemp("ckpt") / "run", "synthetic.yaml", {})


def _start(tmp_path, script, *args, park=None) -> tuple[subprocess.Popen, Path]:
    (tmp_path / "jobwrap.py").write_text(_JOB_WRAPPER)
    marker = tmp_path / "parked"
    env = child_env(PARK_MARKER=str(marker), PARK_BATCH=str(-1 if park is None else park),
                  MLFLOW_TRACKING_URI=f"sqlite:///{tmp_path / 'mlflow.db'}")
    with open(tmp_path / "job.log", "w") as log:
        proc = subprocess.Popen([sys.executable, str(tmp_path / "jobwrap.py"), str(REPO / "jobs" / script), *args],
                                cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    STARTED.append(proc)
    return proc, marker


def _wait_for(cond, proc, what, log: Path, timeout=300):
    t0 = time.monotonic()
    while not cond():
        if proc.poll() is not None:
            pytest.fail(f"the job ended (rc {proc.returncode}) before {what}\n{log.read_text()[-4000:]}")
        if time.monotonic() - t0 > timeout:
            pytest.fail(f"no {what} within {timeout} s\n{log.read_text()[-4000:]}")
        time.sleep(0.05)


@pytest.mark.parametrize("job", ["evaluate", "infer", "train", "build_shards"])
def test_sigterm_to_a_job_leaves_no_child_process(job, world, tmp_path, small_checkpoint):
    """Item 4: SIGTERM (to the job's main process only, as ``kill PID`` sends it) while the job's children
    run (DataLoader workers of evaluate, infer and training; the shard builder's worker processes):
    the job ends and, within seconds, none of the children collected before the signal is left."""
    shards = world / "shards"
    if job == "evaluate":
        proc, marker = _start(tmp_path, "evaluate.py", "--checkpoint", str(small_checkpoint), "--shards",
                              str(shards / "train"), "--split", "train", "--num-workers", "1", "--no-mlflow", "--no-progress",
                              "--out", str(tmp_path / "out"), park=1)
    elif job == "infer":
        proc, marker = _start(tmp_path, "infer.py", "--checkpoint", str(small_checkpoint), "--shards",
                              str(shards / "val"), "--num-workers", "1", "--no-progress", "--no-cloud",
                              "--out", str(tmp_path / "out"), park=1)
    elif job == "train":
        proc, marker = _start(tmp_path, "train_synthetic.py", "--shards", str(shards), "--run", "r", "--runs_dir",
                              str(tmp_path / "runs"), "--data.num_workers", "1", "--set", "model.use_sam=false",
                              "--set", "loss.use_semantic=false", "--train.progress_bar", "false",
                              "--train.max_steps", "3", "--eval.every_steps", "0", "--eval.at_end", "false",
                              "--checkpoint.every_steps", "0", park=1)
    else:
        proc, marker = _start(tmp_path, "build_shards.py", "synthetic", "--out", str(tmp_path / "shards"),
                              "--scenes", "4", "--frames-per-scene", "4", "--samples-per-shard", "2",
                              "--workers", "2", "--no-progress")
    log = tmp_path / "job.log"
    if job == "build_shards":  # both spawned workers are building a shard (each writes <shard>.tmp-<its pid>)
        _wait_for(lambda: len({p.name.split(".tmp-")[1] for p in (tmp_path / "shards").glob("*.tmp-*")}) >= 2,
                  proc, "two shard workers building", log)
    else:
        _wait_for(marker.exists, proc, "the park at batch 1", log)
    kids = process_tree(proc.pid)[1:]
    assert kids, "no child process to check"
    os.kill(proc.pid, signal.SIGTERM)
    if job == "train":  # the trainer acts on it at the next step boundary
        (tmp_path / "parked.release").write_text("")
    try:
        rc = proc.wait(timeout=120)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{job} did not end within 120 s of SIGTERM\n{log.read_text()[-4000:]}")
    assert rc == (143 if job == "train" else -signal.SIGTERM), log.read_text()[-4000:]
    # within 2 s of the job's end: a worker left to torch's own watchdog (which polls its parent every
    # 5 s while it waits for work) or to a queue's EOF would not make it; one that dies with its parent does
    assert_gone(kids, timeout=2)
