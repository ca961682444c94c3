"""Process helpers the tests share: a child's environment, a free port on 127.0.0.1, a process with
everything below it, whether a process has ended, ending a whole process tree, and a multi-process
launch run to completion or to its deadline with nothing of it left running afterwards.

torch's elastic agent starts every rank in a session of its own, so killing the launcher's process
group leaves the ranks alive (a rank waiting forever on a lock or a collective would outlive the test
and the CI job): :func:`end_tree` kills by ancestry instead, ranks and their DataLoader workers
included.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parents[1]


def child_env(**extra) -> dict:
    """The environment for a job or rank a test starts: this process's, without the caller's
    accelerate or MLflow settings (no tracking URI of its own), the repository on the path, one
    thread; ``extra`` on top."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ACCELERATE_", "MLFLOW_"))}
    env.update(PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", MLFLOW_DISABLE_TELEMETRY="true", **extra)
    return env


def free_port() -> int:
    """A TCP port nothing on 127.0.0.1 listens on now (the caller binds it soon after)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_tree(pid: int) -> list[psutil.Process]:
    """``[the process, *every process below it]``; ``[]`` when it has already gone."""
    try:
        p = psutil.Process(pid)
        return [p, *p.children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def gone(p: psutil.Process) -> bool:
    """Ended (a zombie not yet reaped by its parent counts as ended)."""
    try:
        return p.status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def end_tree(proc: subprocess.Popen) -> None:
    """SIGKILL ``proc`` and every process below it, then wait for all of them.  The tree is collected
    first: once ``proc`` is gone its children are re-parented and no longer found under it."""
    tree = process_tree(proc.pid)
    for p in tree:
        try:
            p.send_signal(signal.SIGKILL)
        except psutil.NoSuchProcess:
            pass
    proc.wait(timeout=60)
    psutil.wait_procs(tree[1:], timeout=60)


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
