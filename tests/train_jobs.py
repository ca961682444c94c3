"""Real training processes for the fault tests (tests/test_train_faults.py, tests/test_reliability.py):
jobs/train_synthetic.py launched through a wrapper, in its own session, so that a test can signal
its whole process group as an operator (or SLURM) would.

The wrapper (:data:`WRAPPER`) patches one thing, the loss call, and only when asked:
``PARK_AT=k1,k2,...`` parks the process at loss call k_i (step k_i in progress, one micro-batch per
step): it writes ``<PARK_MARKER>.<i>`` with its PID and waits for ``<PARK_MARKER>.<i>.release``;
``RAISE_AT=k`` makes loss call k raise (an arbitrary failure inside the loop); ``FSIZE_LIMIT=n``
makes any write past n bytes fail with EFBIG (a full disk, as a file sees it).

Every process started here is recorded in :data:`STARTED`; :func:`kill_started` (each test module's
autouse fixture) ends whatever a test left running.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import psutil
import pytest

from processes import child_env, process_tree

REPO = Path(__file__).resolve().parents[1]

WRAPPER = textwrap.dedent(r'''
    import os, runpy, sys, time
    from pathlib import Path
    import torch
    torch.set_num_threads(1)
    from pipeline.train import trainer as tr

    if os.environ.get("FSIZE_LIMIT"):  # a size-limited file: a write past it fails with EFBIG
        import resource, signal
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        limit = int(os.environ["FSIZE_LIMIT"])
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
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

STARTED: list[subprocess.Popen] = []


def kill_started() -> None:
    """SIGKILL the process group of every process started here that is still running."""
    while STARTED:
        proc = STARTED.pop()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=60)


class TrainJob:
    """One launch of ``jobs/train_synthetic.py ARGS`` through :data:`WRAPPER` (written to ``wrapper``),
    in its own session, with ``cwd`` as its working folder and its output in ``cwd/<name>.out|.err``."""

    def __init__(self, wrapper: Path, cwd: Path, args: list[str], *, uri: str, park_at=(), raise_at=None,
                 name: str = "job", fsize_limit: int | None = None):
        if not wrapper.is_file():
            wrapper.write_text(WRAPPER)
        self.marker = cwd / f"{name}.parked"
        self.out, self.err = cwd / f"{name}.out", cwd / f"{name}.err"
        env = child_env(MLFLOW_TRACKING_URI=uri, PARK_MARKER=str(self.marker), PARK_AT=",".join(map(str, park_at)))
        if raise_at is not None:
            env["RAISE_AT"] = str(raise_at)
        if fsize_limit is not None:
            env["FSIZE_LIMIT"] = str(fsize_limit)
        with open(self.out, "w") as out, open(self.err, "w") as err:
            self.proc = subprocess.Popen([sys.executable, str(wrapper), str(REPO / "jobs" / "train_synthetic.py"),
                                          *args], cwd=cwd, env=env, stdout=out, stderr=err, start_new_session=True)
        STARTED.append(self.proc)

    def output(self) -> str:
        return f"--- stdout\n{self.out.read_text()[-4000:]}\n--- stderr\n{self.err.read_text()[-6000:]}"

    def parked(self, i: int = 0, timeout: float = 600) -> int:  # deadlines against hangs, generous when loaded
        """Wait until the process is parked at its i-th PARK_AT call; returns its PID."""
        marker = Path(f"{self.marker}.{i}")
        t0 = time.monotonic()
        while not marker.exists():
            if self.proc.poll() is not None:
                pytest.fail(f"the job ended (rc {self.proc.returncode}) before parking ({i})\n{self.output()}")
            if time.monotonic() - t0 > timeout:
                pytest.fail(f"the job did not park ({i}) within {timeout} s\n{self.output()}")
            time.sleep(0.05)
        return int(marker.read_text())

    def release(self, i: int = 0) -> None:
        Path(f"{self.marker}.{i}.release").write_text("")

    def wait(self, timeout: float = 600) -> tuple[int, float]:
        """(exit code, seconds it took); fails the test if the process has not ended within ``timeout``."""
        t0 = time.monotonic()
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            tree = [f"{p.pid} {p.name()} {p.status()}" for p in process_tree(self.proc.pid)]
            os.killpg(self.proc.pid, signal.SIGKILL)
            pytest.fail(f"the job did not end within {timeout} s (processes: {tree})\n{self.output()}")
        return rc, time.monotonic() - t0

    def kill9(self) -> None:
        """SIGKILL to the whole process group: the trainer and any worker, as a lost node would."""
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=60)

    def children(self) -> list[psutil.Process]:
        """Every process below the job's own (``[]`` once it has gone)."""
        return process_tree(self.proc.pid)[1:]
