"""jobs/benchmark_data.py stopped mid-measurement, as an operator or a scheduler stops it.

The benchmark starts processes of three kinds: the loader's DataLoader workers, the forked
processes of the decode and encode limits (``pipeline.procs.die_with_parent``), and the shard
builder's workers.  Stopped by SIGTERM it must end them, remove its temporary folder and exit
143; killed with kill -9 its children must still end (the kernel's parent-death signal, torch's
worker watchdog).  The processes are the real ones, found by psutil.  (The JSON's fields are
checked by tests/test_loader.py's smoke test.)
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from processes import gone

REPO = Path(__file__).resolve().parents[1]
JOB = REPO / "jobs" / "benchmark_data.py"


@pytest.mark.parametrize("part,sig", [("loader", "SIGTERM"), ("loader", "SIGKILL"), ("builder", "SIGKILL")])
def test_the_benchmark_stopped_mid_measurement_leaves_no_process(tmp_path, part, sig):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = dict(os.environ, OMP_NUM_THREADS="1", TMPDIR=str(tmp))
    # small images, many repeats: the benchmark is measuring, with children, when it is stopped
    cmd = [sys.executable, str(JOB), "--parts", part, "--height", "64", "--width", "96", "--unique", "2",
           "--samples", "16", "--samples-per-shard", "2", "--builder-samples", "8", "--workers", "2",
           "--repeats", "100000"]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    seen: dict[int, psutil.Process] = {}
    try:
        parent = psutil.Process(proc.pid)
        deadline = time.monotonic() + 240
        alive: list[psutil.Process] = []
        # past the first measurement's processes (they come and go per measurement), stopped while some run
        while len(seen) < 4 or not alive:
            assert proc.poll() is None and time.monotonic() < deadline, (len(seen), proc.stderr.read()[-2000:])
            alive = parent.children(recursive=True)
            for c in alive:
                seen.setdefault(c.pid, c)
            time.sleep(0.05)
        os.kill(proc.pid, getattr(signal, sig))
        rc = proc.wait(timeout=60)
        assert rc == (143 if sig == "SIGTERM" else -signal.SIGKILL), (rc, proc.stderr.read()[-2000:])
        deadline = time.monotonic() + 30  # torch's worker watchdog looks at its parent every 5 s
        while not all(gone(p) for p in alive):
            assert time.monotonic() < deadline, f"processes left after {sig}: {[p.pid for p in alive if not gone(p)]}"
            time.sleep(0.2)
        if sig == "SIGTERM":
            assert list(tmp.iterdir()) == [], "the temporary folder was not removed"
    finally:
        if proc.poll() is None:
            proc.kill()
        for p in seen.values():
            if not gone(p):
                p.kill()
        proc.wait()


AFTER_FORK_SIGTERM = """
import os, signal, sys, time
from pipeline.bench import end_children_on_signal
end_children_on_signal()
def after_in_parent():
    os.kill(os.getpid(), signal.SIGTERM)  # the handler runs here, inside the callback
    time.sleep(0.2)
os.register_at_fork(after_in_parent=after_in_parent)
pid = os.fork()
if pid == 0:
    os._exit(0)
os.waitpid(pid, 0)
time.sleep(30)  # measuring on
sys.exit(0)
"""


def test_a_sigterm_handled_inside_an_after_fork_callback_still_ends_the_job():
    """Python drops an exception raised in an os.fork callback, a __del__ or a weakref callback ("Exception
    ignored in ..."); logging's _releaseLock runs after every fork, so a SIGTERM that arrived while a
    DataLoader worker or a forked decode process started was lost and the data benchmark measured on
    (seen: 1 of 4 SIGTERMs in its loader part, stderr naming _releaseLock).  Here the signal lands in
    such a callback on purpose: the job must still exit 143.  Bug caught: the handler's exit lost
    (planted: the hook that delivers it again removed -> exit 0 after 30 s)."""
    proc = subprocess.run([sys.executable, "-c", AFTER_FORK_SIGTERM], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 143, (proc.returncode, proc.stderr[-2000:])
