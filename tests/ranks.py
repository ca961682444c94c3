"""Multi-process launches for the distributed tests (tests/test_distributed.py, test_deepspeed.py,
test_evaluate.py): a free port for the rendezvous, and a launch run to completion or to its deadline
with nothing of it left running afterwards.

torch's elastic agent starts every rank in a session of its own, so killing the launcher's process
group leaves the ranks alive (a rank waiting forever on a lock or a collective would outlive the test
and the CI job): :func:`run_launch` ends the launcher's whole process tree, ranks and their DataLoader
workers included.
"""
from __future__ import annotations

import signal
import socket
import subprocess
from pathlib import Path

import psutil


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def end_tree(proc: subprocess.Popen) -> None:
    """SIGKILL the launcher and every process below it (collected first: once the launcher is gone
    its ranks are re-parented and no longer found under it)."""
    try:
        tree = psutil.Process(proc.pid).children(recursive=True)
    except psutil.NoSuchProcess:
        tree = []
    for p in [*tree, psutil.Process(proc.pid) if proc.poll() is None else None]:
        if p is None:
            continue
        try:
            p.send_signal(signal.SIGKILL)
        except psutil.NoSuchProcess:
            pass
    proc.wait(timeout=60)
    psutil.wait_procs(tree, timeout=60)


def run_launch(cmd: list[str], cwd: Path, env: dict, log: Path, deadline_s: float) -> int | None:
    """Run ``cmd`` (a launcher of several ranks) with its output in ``log``; wait up to ``deadline_s``
    (a deadline against a hang, not a speed limit), then end whatever of it is still running.
    Returns the launcher's exit code, or None when the deadline ended it."""
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            return proc.wait(timeout=deadline_s)
        except subprocess.TimeoutExpired:
            return None
        finally:
            end_tree(proc)
