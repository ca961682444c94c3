"""The benchmarks' logic (the jobs in ``jobs/benchmark_*.py`` parse arguments and call it).

* ``pipeline.bench.model``: time and peak memory of the network's training step and inference,
  each measurement in its own process (``jobs/benchmark_model.py``);
* ``pipeline.bench.data``: member decode costs, the loader against its limits, the shard builder
  (``jobs/benchmark_data.py``);
* ``pipeline.bench.learning``: the learning benchmark, variants of the synthetic recipe trained for
  equal minutes and judged on held-out worlds' exact dense depth (``jobs/benchmark_learning.py``);
* ``pipeline.bench.pose_alone``: the pose net alone with the exact depth (photometric or supervised);
* ``pipeline.bench.balance``: the loss balance's multipliers step by step, per ``balance_momentum``.

Child processes end with their parent, however it ends: each child asks the kernel for SIGKILL when
its parent dies (``pipeline.procs.die_with_parent``: Linux ``PR_SET_PDEATHSIG``, then a check that the parent did
not die first), which covers kill -9 of the parent; and the parent turns SIGTERM and SIGINT into a
clean exit that kills its children first (``end_children_on_signal``).
"""
from __future__ import annotations

import os
import signal
import sys
import threading


#: process groups (one per measuring child, started with start_new_session=True) to kill on exit
LIVE_GROUPS: set[int] = set()


def kill_live_groups() -> None:
    for pgid in list(LIVE_GROUPS):
        try:
            os.killpg(pgid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        LIVE_GROUPS.discard(pgid)


def end_children_on_signal() -> None:
    """In the parent (main thread): SIGTERM and SIGINT kill the children's process groups in
    ``LIVE_GROUPS`` and exit with 128 + the signal (SystemExit, so ``finally`` blocks and
    multiprocessing's exit handler, which terminates daemonic children, still run).  Where Python drops
    that exit (the handler ran inside an after-fork callback or a finaliser, ``sys.unraisablehook``),
    the signal is raised again.

    It also makes multiprocessing's temporary folder (``pymp-*``, where a process puts the sockets it
    passes file descriptors through: a DataLoader worker sending a tensor) the parent's, created now:
    the children inherit it instead of each creating one of their own, which stayed behind in TMPDIR
    when the signal ended the child (seen in CI); the parent's exit handler removes it."""
    import multiprocessing.util

    multiprocessing.util.get_temp_dir()

    def handler(signum, frame):
        kill_live_groups()
        raise SignalExit(signum)

    previous_hook = sys.unraisablehook

    def unraisable(info):
        # Python runs a signal handler wherever the main thread is, also inside code whose exceptions it
        # prints and drops ("Exception ignored in ..."): a callback after os.fork (logging's _releaseLock,
        # at every DataLoader worker's or forked process's start), a __del__, a weakref callback.  The
        # exit raised there is lost and the job would go on.  Deliver the signal again shortly, from
        # another thread, so that it lands where the main thread runs next (raised here, the handler
        # would run inside this hook, whose exceptions are dropped too); lost again, it comes back here.
        # Seen: 1 SIGTERM of 4 lost in the data benchmark's loader part (logging's _releaseLock).
        if isinstance(info.exc_value, SignalExit):
            again = threading.Timer(0.1, os.kill, (os.getpid(), info.exc_value.signum))
            again.daemon = True
            again.start()
            return
        previous_hook(info)

    sys.unraisablehook = unraisable
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, handler)


class SignalExit(SystemExit):
    """The exit ``end_children_on_signal``'s handler raises: code 128 + the signal."""

    def __init__(self, signum: int):
        super().__init__(128 + signum)
        self.signum = signum
