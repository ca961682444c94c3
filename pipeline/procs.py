"""Child processes that end with their parent (the shard builder's, the loader's and the benchmarks' workers).

``die_with_parent(parent_pid)``, called first thing in the child: Linux ``prctl(PR_SET_PDEATHSIG,
SIGKILL)``, so the kernel kills the child when the parent dies however it dies (kill -9 included),
then a check that the parent did not die before that took effect.  Elsewhere: a watchdog thread that
polls the parent PID.
"""
from __future__ import annotations

import os
import signal
import sys
import threading
import time

__all__ = ["die_with_parent"]


def die_with_parent(parent_pid: int) -> None:
    """Make this process end when ``parent_pid`` does (see the module docstring)."""
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        if os.getppid() != parent_pid:
            os._exit(1)
        return

    def watch():  # pragma: no cover - not Linux
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="die-with-parent").start()
