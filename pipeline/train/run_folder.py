"""The run folder: where a run lives, who holds it, which MLflow run it logs to, where it resumes.

``<runs_dir>/<job>/<run>/``::

    run.json        the run's record, written when the run starts: the folder's own absolute path,
                    the MLflow run id and tracking store (so a restart before the first checkpoint
                    continues the same MLflow run), and, for a fork, where it came from
    run.lock        held (POSIX record lock) by the process that trains the run, for its whole life;
                    holds that process's PID and host
    config.yaml     the config of the latest launch
    checkpoints/    see pipeline/train/checkpoint.py
    eval/, vis/     evaluation tables and depth mosaics

``plan_run`` is rank 0's decision, taken under the lock before the trainer writes anything:
which folder, which checkpoint (checked file by file; damaged ones are set aside with a warning
and the previous one is used), which MLflow run, and one console line per thing worth saying.

Why a POSIX record lock (``fcntl.lockf``) and not ``flock``: a record lock belongs to the
process, so the DataLoader workers forked from it do not hold it; when the trainer dies (even by
kill -9) the kernel releases it at once, while orphaned workers may live on for seconds.  NFS
carries record locks between hosts; on Lustre mount with ``flock`` (it covers both kinds).
The one rule it brings: the process must not open ``run.lock`` a second time (closing any
descriptor of the file drops the lock), hence one ``RunLock`` per process.
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from pipeline.fileio import write_atomic
from pipeline.train import checkpoint as ck
from pipeline.train.errors import RunFolderError

RECORD = "run.json"
LOCK = "run.lock"


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


class RunLock:
    """An exclusive lock on ``<run_dir>/run.lock`` held until ``release`` or the end of the process."""

    def __init__(self, run_dir: str | os.PathLike):
        self.path = Path(run_dir) / LOCK
        self.fd: int | None = None

    def acquire(self) -> None:
        """Take the lock without waiting; RunFolderError naming the holder's PID if another process has it."""
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EACCES, errno.EAGAIN):
                os.close(fd)
                raise
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "a process that has not written its PID yet"
            os.close(fd)  # drops no lock of ours: this process holds none on the file
            raise RunFolderError(f"run folder {str(self.path.parent)!r} is in use: {holder} holds {self.path.name}; "
                                 f"wait for it to end or stop it (a process that died releases the lock by itself)"
                                 ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"process {os.getpid()} on host {socket.gethostname()} since {utc_now()}\n".encode(), 0)
        self.fd = fd

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def read_record(run_dir: str | os.PathLike) -> dict | None:
    """``run.json`` of a run folder, or None if it has none (a new folder, or one from before run records)."""
    path = Path(run_dir) / RECORD
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise RunFolderError(f"{str(path)!r} is not valid JSON ({e}); it records which MLflow run this folder "
                             f"logs to: restore it, or delete it to continue in a new MLflow run") from None
    if not isinstance(record, dict) or not isinstance(record.get("run_dir"), str):
        raise RunFolderError(f"{str(path)!r} is not a run record (no 'run_dir')")
    return record


def write_record(run_dir: str | os.PathLike, record: dict) -> None:
    write_atomic(Path(run_dir) / RECORD, json.dumps(record, indent=1) + "\n")


@dataclass
class RunPlan:
    """Rank 0's decision about the run folder (picklable: it is broadcast to every rank)."""

    run_dir: Path
    resume_from: Path | None = None  # checkpoint to load (its files checked)
    resume_step: int = 0
    mlflow_run_id: str | None = None  # MLflow run to continue; None = open a new one
    record: dict | None = None  # run.json as it will be (re)written once the MLflow run is open
    forked_from: dict | None = None  # the original's record when a copied folder is forked
    notes: list[str] = field(default_factory=list)  # console lines, in order


def _same_store(record: dict, tracking_uri: str | None, default_store: bool) -> bool:
    """A local default store moves with the run folder (it lives beside it); any other must be the same URI."""
    if record.get("default_store") and default_store:
        return True
    return record.get("tracking_uri") == tracking_uri


def plan_run(*, runs_dir: str, job: str, run: str, resume: str, fork: bool, world_size: int,
             tracking_uri: str | None, default_store: bool, lock: RunLock | None = None) -> tuple[RunPlan, RunLock]:
    """Decide (on rank 0) where the run lives and where it resumes; take the folder's lock.

    ``resume``: "" (a new run: an existing non-empty folder is refused), "auto" (the newest intact
    checkpoint of the folder; a folder that does not exist is started), or a checkpoint path.
    ``fork``: the folder is a copy of another run folder; continue it in a new MLflow run.
    ``tracking_uri`` None when tracking is off.  Raises RunFolderError / CheckpointError before
    writing anything but the lock file (and the renames that set damaged checkpoints aside, under
    the lock).  Returns the plan and the held lock (the caller releases it when the run ends).
    """
    notes: list[str] = []
    if resume not in ("", "auto"):
        explicit = Path(resume).resolve()
        if not explicit.is_dir():
            raise ck.CheckpointError(f"--resume {resume!r}: no such checkpoint folder")
        ck.checkpoint_step(explicit)  # a folder named like a checkpoint (step-XXXXXXXX), before anything is read
        run_dir = explicit.parent.parent
    else:
        explicit = None
        run_dir = (Path(runs_dir) / job / run).resolve()
    exists = run_dir.is_dir() and any(run_dir.iterdir())
    if resume == "" and exists:
        raise RunFolderError(f"run folder {str(run_dir)!r} already exists: pass --resume auto to continue it, "
                             f"or choose another --run name")
    if resume == "auto" and not exists:
        notes.append(f"run folder {run_dir} {'is empty' if run_dir.is_dir() else 'does not exist'}: starting a new run")
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = lock or RunLock(run_dir)
    lock.acquire()
    try:
        plan = _plan_locked(run_dir, exists, explicit, resume, fork, world_size, tracking_uri, default_store, notes)
    except BaseException:
        lock.release()
        raise
    return plan, lock


def _plan_locked(run_dir: Path, existed: bool, explicit: Path | None, resume: str, fork: bool, world_size: int,
                 tracking_uri: str | None, default_store: bool, notes: list[str]) -> RunPlan:
    record = read_record(run_dir)
    plan = RunPlan(run_dir=run_dir, notes=notes)

    # -- whose folder is this: a copy (or a moved folder) records another path --------------------
    forked_from = None
    if record is not None and record["run_dir"] != str(run_dir):
        original = Path(record["run_dir"])
        other = read_record(original) if original.is_dir() else None
        # a copy shares the original's MLflow run; without one (tracking was off) it harms nobody
        is_copy = other is not None and record.get("mlflow_run_id") is not None \
            and other.get("mlflow_run_id") == record.get("mlflow_run_id")
        if is_copy and not fork:
            raise RunFolderError(
                f"run folder {str(run_dir)!r} is a copy of {str(original)!r} (its {RECORD} records that path): "
                f"continuing it would log into the original's MLflow run {record.get('mlflow_run_id')} and "
                f"overwrite its artifacts. Pass --fork to continue the copy in a new MLflow run, or continue "
                f"the original in its own folder")
        if is_copy:
            forked_from = dict(record)
        elif other is None:
            notes.append(f"run folder moved here from {original} (no run folder with that record there any more): "
                         f"continuing as the same run")
        else:
            notes.append(f"run folder copied from {original}, which logs to no MLflow run: continuing it here")
    if fork and forked_from is None:
        raise RunFolderError(f"--fork: run folder {str(run_dir)!r} is not a copy of another run folder "
                             f"(its {RECORD} {'records this folder' if record else 'is missing'}); nothing to fork")
    if record is not None and forked_from is None and tracking_uri is not None and record.get("mlflow_run_id") \
            and not _same_store(record, tracking_uri, default_store):
        raise RunFolderError(f"run folder {str(run_dir)!r} logs to MLflow run {record['mlflow_run_id']} in "
                             f"{record.get('tracking_uri')!r}, this launch would log to {tracking_uri!r}: set "
                             f"MLFLOW_TRACKING_URI (or tracking.tracking_uri) to the recorded store")

    # -- which checkpoint -------------------------------------------------------------------------
    ckpt_dir = run_dir / "checkpoints"
    if explicit is not None:
        ckpt = ck.resolve_resume(str(explicit), ckpt_dir)  # must be complete and intact: no fallback
        step = ck.checkpoint_step(ckpt)
        later = [p for p in ck.list_complete(ckpt_dir) if ck.checkpoint_step(p) > step]
        for p in later:  # a later --resume auto must continue this line, not the abandoned one
            moved = ck.set_aside(p, ck.ABANDONED_PREFIX)
            notes.append(f"resuming from the earlier {ckpt.name}: set {p.name} aside as {moved.name}")
    elif resume == "auto":
        ckpt, damaged = ck.latest_intact(ckpt_dir)
        if damaged and ckpt is None:
            raise ck.CheckpointError(
                "every checkpoint in " + repr(str(ckpt_dir)) + " is damaged (" + "; ".join(str(d) for d in damaged)
                + "): nothing to resume from; move them away to start the run again at step 0")
        for d in damaged:
            moved = ck.set_aside(d.path, ck.DAMAGED_PREFIX)
            notes.append(f"warning: {d}; set aside as {moved.name}, resuming from the previous complete "
                         f"checkpoint {ckpt.name}")
    else:
        ckpt = None
    state = None
    if ckpt is not None:
        state = ck.read_train_state(ckpt)
        ck.check_world_size(ckpt, state, world_size)
        plan.resume_from, plan.resume_step = ckpt, int(state["step"])

    # -- which MLflow run -------------------------------------------------------------------------
    if tracking_uri is None:
        run_id = None
    elif forked_from is not None:
        run_id = None  # a new MLflow run, tagged with where it came from
    elif record is not None:
        run_id = record.get("mlflow_run_id")  # the record wins: it exists from the first second of the run
    else:
        run_id = state.get("mlflow_run_id") if state else None  # a folder from before run records
        if state and state.get("tracking_uri") not in (None, tracking_uri) and run_id:
            raise RunFolderError(f"the checkpoint's MLflow run {run_id} lives in {state['tracking_uri']!r}, this "
                                 f"launch would log to {tracking_uri!r}: set MLFLOW_TRACKING_URI (or "
                                 f"tracking.tracking_uri) to it")
    plan.mlflow_run_id = run_id
    plan.forked_from = forked_from
    if forked_from is not None:
        notes.append(f"run folder {run_dir} is a copy of {forked_from['run_dir']}: --fork: continuing "
                     f"{'from ' + ckpt.name if ckpt else 'at step 0'} in a new MLflow run (forked from MLflow run "
                     f"{forked_from.get('mlflow_run_id')})")
    elif resume == "auto" and ckpt is None and existed:
        where = f"in MLflow run {run_id}" if run_id else ("in a new MLflow run" if tracking_uri else "(MLflow off)")
        notes.append(f"no complete checkpoint in {ckpt_dir}: starting at step 0 {where}")
    plan.record = {
        "run_dir": str(run_dir),
        "created": record["created"] if record and forked_from is None and record.get("created") else utc_now(),
        "mlflow_run_id": run_id,  # filled in by the trainer once the MLflow run is open
        "tracking_uri": tracking_uri,
        "default_store": default_store,
    }
    if forked_from is not None:
        plan.record["forked_from"] = {"run_dir": forked_from["run_dir"], "mlflow_run_id": forked_from.get("mlflow_run_id"),
                                      "step": plan.resume_step}
    elif record and record.get("forked_from"):
        plan.record["forked_from"] = record["forked_from"]
    return plan
