"""Checkpoints: ``accelerator.save_state`` on all ranks, atomically published, checked on load, last K kept.

Layout of ``<run>/checkpoints/``::

    step-00000100/            a published checkpoint
        model.safetensors, optimizer.bin, random_states_<rank>.pkl, ...   (accelerate / DeepSpeed)
        ema.safetensors       the weight average, when train.ema_decay > 0 (pipeline/train/ema.py)
        train_state.json      step, epoch, samples seen, RNG per rank, MLflow run id, world size
        config.yaml           the TrainConfig of the run that wrote it
        COMPLETE              written last: JSON {"step", "files": {relative path: {"size", "sha256"}}}
    .tmp-step-00000200/       being written (or left by a killed run: ignored, removed on the next save)
    damaged-step-00000300/    a published checkpoint whose files no longer match its COMPLETE marker,
                              set aside by ``--resume auto`` (kept for inspection, never loaded)
    abandoned-step-00000400/  newer than the checkpoint an explicit ``--resume PATH`` went back to:
                              set aside so a later ``--resume auto`` continues the new line, not this one

Protocol (every rank calls ``save``; the same collectives on every rank):
all ranks ``save_state`` into the temp folder -> gather every rank's RNG state on
rank 0 -> barrier -> rank 0 writes ``train_state.json`` and ``config.yaml``,
records the size and sha256 of every file, renames the temp folder to
``step-XXXXXXXX`` and writes ``COMPLETE`` last -> rank 0 prunes to the last
``keep_last`` -> barrier.  A shared filesystem across nodes is assumed (as
accelerate's own ``save_state`` does for the weights).

Disk full (issue 20): before a save, rank 0 compares the free space of the checkpoint folder
(``shutil.disk_usage``) with the size of the newest published checkpoint, and a write that fails
for want of space (ENOSPC, or torch's ``unexpected pos`` / ``file write failed``) is caught on the
rank it hits; either way every rank learns it through a collective, the half-written temp folder is
removed, nothing is pruned, and ``CheckpointSpaceError`` names the folder, the bytes needed and free
(the trainer: one line, exit 1, MLflow run FAILED).  The previous checkpoint is untouched.

Why checksums: the COMPLETE marker proves the save finished, not that the bytes
are still there.  A file truncated or rewritten later (a full disk, a node that
lost power before the page cache reached the disk, a careless copy) would make
``load_state`` fail with a raw traceback or, worse, load silently wrong weights.
``verify`` compares every file with the marker; ``--resume auto`` falls back to
the newest checkpoint that passes.
"""
from __future__ import annotations

import base64
import errno
import hashlib
import json
import os
import random
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.fileio import write_atomic
from pipeline.train.errors import UserError

COMPLETE = "COMPLETE"
TRAIN_STATE = "train_state.json"
CONFIG = "config.yaml"
DAMAGED_PREFIX = "damaged-"
ABANDONED_PREFIX = "abandoned-"
_STEP_RE = re.compile(r"^step-(\d{8})$")


class CheckpointError(UserError):
    """A checkpoint cannot be used (missing, incomplete, damaged, another world size); the message names it."""


class CheckpointSpaceError(RuntimeError):
    """No room for a checkpoint in ``folder``: ``needed`` bytes (before the save: the newest checkpoint's
    size; at the write: more than the ``needed`` bytes written before the disk filled), ``free`` bytes
    free before the save.  A training failure (exit 1); the previous checkpoint is intact."""

    def __init__(self, folder: Path, name: str, needed: int, free: int, previous: Path | None, at_write: bool):
        self.folder, self.needed, self.free, self.previous = Path(folder), int(needed), int(free), previous
        keep = (f"the previous checkpoint {previous.name} is intact (--resume auto continues from it once there "
                f"is room)" if previous is not None else "there is no earlier checkpoint")
        if at_write:
            what = (f"the disk filled while writing it: it needs more than the {needed} bytes written, {free} were "
                    f"free before the save; the half-written checkpoint was removed")
        else:
            what = (f"it needs about {needed} bytes (the size of {previous.name}), {free} are free; nothing was "
                    f"written")
        super().__init__(f"no space for checkpoint {name} in {str(folder)!r}: {what}, {keep}. Free space there, "
                         f"or lower checkpoint.keep_last")


_DISK_FULL_TEXT = ("No space left", "unexpected pos", "file write failed", "StorageFull", "Disk quota exceeded",
                   "File too large", "FileTooLarge")


def is_disk_full(e: BaseException) -> bool:
    """Whether ``e`` (or what caused it) is a write that failed for want of space: ENOSPC / EDQUOT / EFBIG
    (a quota, a file size limit), or the way torch's zip writer (``unexpected pos``, ``file write
    failed``) and safetensors (``StorageFull``) say it."""
    seen = 0
    while e is not None and seen < 8:
        if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
            return True
        if any(t in str(e) for t in _DISK_FULL_TEXT):
            return True
        e, seen = e.__cause__ or e.__context__, seen + 1
    return False


def _nearly_full(folder: Path) -> bool:
    """Under 16 MiB free where ``folder`` lives (after a write failed there: it failed for want of room)."""
    try:
        return shutil.disk_usage(folder).free < 16 << 20
    except OSError:
        return False


def folder_bytes(folder: str | os.PathLike) -> int:
    """Bytes of every file under ``folder`` (0 if it does not exist)."""
    folder = Path(folder)
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) if folder.is_dir() else 0


class CheckpointDamaged(CheckpointError):
    """A published checkpoint's files do not match its COMPLETE marker.  ``path`` the checkpoint, ``file`` the file."""

    def __init__(self, path: Path, file: str, problem: str):
        self.path = Path(path)
        self.file = file
        super().__init__(f"checkpoint {str(path)!r} is damaged: {file} {problem}")


# ----------------------------------------------------------------------------- RNG states as JSON


def _b64(t: torch.Tensor) -> str:
    return base64.b64encode(t.cpu().numpy().tobytes()).decode("ascii")


def _unb64(s: str) -> torch.Tensor:
    return torch.from_numpy(np.frombuffer(base64.b64decode(s), dtype=np.uint8).copy())


def capture_rng() -> dict:
    """This process's python, numpy, torch (and CUDA) RNG states, JSON-serialisable."""
    py = random.getstate()
    npst = np.random.get_state()
    state = {
        "python": [py[0], list(py[1]), py[2]],
        "numpy": [npst[0], npst[1].tolist(), int(npst[2]), int(npst[3]), float(npst[4])],
        "torch": _b64(torch.get_rng_state()),
    }
    if torch.cuda.is_available():
        state["cuda"] = [_b64(s) for s in torch.cuda.get_rng_state_all()]
    return state


def restore_rng(state: dict) -> None:
    """Inverse of ``capture_rng``."""
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    torch.set_rng_state(_unb64(state["torch"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([_unb64(s) for s in state["cuda"]])


# ----------------------------------------------------------------------------- file records


def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def file_records(folder: str | os.PathLike) -> dict[str, dict]:
    """``{relative posix path: {"size": bytes, "sha256": hex}}`` of every file under ``folder``
    (recursively: DeepSpeed writes sub-folders), the COMPLETE marker excepted."""
    folder = Path(folder)
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.name != COMPLETE:
            out[p.relative_to(folder).as_posix()] = {"size": p.stat().st_size, "sha256": _sha256(p)}
    return out


def read_marker(path: str | os.PathLike) -> dict | None:
    """The COMPLETE marker's record ``{"step", "files"}``, or None for a marker of the earlier
    format (the step number alone, no file records)."""
    text = (Path(path) / COMPLETE).read_text()
    try:
        marker = json.loads(text)
    except json.JSONDecodeError:
        marker = None
    if isinstance(marker, dict) and isinstance(marker.get("files"), dict):
        return marker
    if text.strip().isdigit():
        return None
    raise CheckpointDamaged(Path(path), COMPLETE, "is not a checkpoint marker")


def verify(path: str | os.PathLike) -> bool:
    """Check every file of a published checkpoint against its COMPLETE marker (size, then sha256).

    Raises ``CheckpointDamaged`` naming the first file that is missing or differs.  Returns
    False for a marker without file records (written before they existed: nothing to check),
    True when every file matched."""
    path = Path(path)
    try:
        marker = read_marker(path)
    except OSError as e:
        raise CheckpointDamaged(path, COMPLETE, f"cannot be read ({e})") from None
    if marker is None:
        return False
    for rel, rec in marker["files"].items():
        f = path / rel
        if not f.is_file():
            raise CheckpointDamaged(path, rel, "is missing")
        size = f.stat().st_size
        if size != rec["size"]:
            raise CheckpointDamaged(path, rel, f"has {size} bytes, the marker records {rec['size']}")
        if _sha256(f) != rec["sha256"]:
            raise CheckpointDamaged(path, rel, "does not match the sha256 recorded in the marker")
    return True


# ----------------------------------------------------------------------------- finding checkpoints


def checkpoint_name(step: int) -> str:
    return f"step-{step:08d}"


def checkpoint_step(path: str | os.PathLike) -> int:
    m = _STEP_RE.match(Path(path).name)
    if not m:
        raise CheckpointError(f"{str(path)!r} is not a checkpoint folder (expected a name like step-00000100)")
    return int(m.group(1))


def is_complete(path: str | os.PathLike) -> bool:
    path = Path(path)
    return (path / COMPLETE).is_file() and (path / TRAIN_STATE).is_file()


def list_complete(root: str | os.PathLike) -> list[Path]:
    """Published checkpoints under ``root``, oldest first (by step)."""
    root = Path(root)
    if not root.is_dir():
        return []
    found = []
    for p in root.iterdir():
        m = _STEP_RE.match(p.name)
        if m and p.is_dir() and is_complete(p):
            found.append((int(m.group(1)), p))
    return [p for _, p in sorted(found)]


def latest_complete(root: str | os.PathLike) -> Path | None:
    done = list_complete(root)
    return done[-1] if done else None


def set_aside(path: str | os.PathLike, prefix: str) -> Path:
    """Rename checkpoint ``path`` to ``<prefix><name>`` beside it (a free name), so that it is never
    resumed from nor counted by pruning, and nothing in it is lost.  Returns the new path."""
    path = Path(path)
    target = path.with_name(prefix + path.name)
    n = 1
    while target.exists():
        target = path.with_name(f"{prefix}{path.name}.{n}")
        n += 1
    os.replace(path, target)
    return target


def latest_intact(root: str | os.PathLike) -> tuple[Path | None, list[CheckpointDamaged]]:
    """The newest published checkpoint whose files match its marker, and the damaged ones newer than
    it (newest first), for the caller to report and set aside."""
    damaged = []
    for p in reversed(list_complete(root)):
        try:
            verify(p)
        except CheckpointDamaged as e:
            damaged.append(e)
            continue
        return p, damaged
    return None, damaged


def read_train_state(path: str | os.PathLike) -> dict:
    path = Path(path)
    if not is_complete(path):
        raise CheckpointError(f"checkpoint {str(path)!r} is not complete (no {COMPLETE} marker or {TRAIN_STATE}); "
                              "it was written by a run that was interrupted while saving")
    try:
        return json.loads((path / TRAIN_STATE).read_text())
    except json.JSONDecodeError as e:
        raise CheckpointDamaged(path, TRAIN_STATE, f"is not valid JSON: {e}") from None


def resolve_resume(resume: str, checkpoints_dir: str | os.PathLike) -> Path | None:
    """``""`` -> None; ``"auto"`` -> the newest complete checkpoint in ``checkpoints_dir`` or None
    (not verified: the trainer uses ``latest_intact``); a path -> that checkpoint, which must be
    complete and intact (``verify``)."""
    if resume == "":
        return None
    if resume == "auto":
        return latest_complete(checkpoints_dir)
    path = Path(resume)
    if not path.is_dir():
        raise CheckpointError(f"--resume {resume!r}: no such checkpoint folder")
    if not is_complete(path):
        raise CheckpointError(f"--resume {resume!r}: checkpoint is incomplete (missing {COMPLETE} or {TRAIN_STATE}); "
                              f"use an earlier one from {str(path.parent)!r} or --resume auto")
    verify(path)
    return path


def check_world_size(path: str | os.PathLike, state: dict, world_size: int) -> None:
    ws = state.get("world_size")
    if ws != world_size:
        raise CheckpointError(
            f"checkpoint {str(path)!r} was written with world size {ws}, this run has {world_size}: the data "
            "position and schedule are per world size, so resume with the same number of processes")


# ----------------------------------------------------------------------------- the manager


class CheckpointManager:
    """Saves and loads training state through an ``accelerate.Accelerator``.

    Every method that touches the accelerator must be called on all ranks.
    """

    def __init__(self, root: str | os.PathLike, accelerator, keep_last: int = 3):
        if keep_last < 1:
            raise ValueError(f"CheckpointManager: keep_last must be >= 1, got {keep_last}")
        self.root = Path(root)
        self.accelerator = accelerator
        self.keep_last = keep_last

    def save(self, step: int, train_state: dict[str, Any], config_yaml: str, before_publish=None,
             write_extra=None) -> Path:
        """Write checkpoint ``step-<step>``; returns its path.  Collective.

        ``write_extra(folder)`` runs on rank 0 after the training state is written, before the file
        records: what it writes into ``folder`` is part of the checkpoint (checked by ``verify``; the
        trainer writes the weight average, ``ema.safetensors``).

        ``before_publish()`` runs on rank 0 once every file is written, before the checkpoint is
        renamed into place (the trainer spools the MLflow metrics it makes durable there).
        Raises ``CheckpointSpaceError`` on every rank when there is no room (checked before the save
        against the newest checkpoint's size, and caught at the write), after removing the temp folder."""
        from accelerate.utils import gather_object

        acc = self.accelerator
        final = self.root / checkpoint_name(step)
        tmp = self.root / f".tmp-{checkpoint_name(step)}"
        previous = latest_complete(self.root) if acc.is_main_process else None
        need, free = (folder_bytes(previous) if previous is not None else 0), 0
        refused = None
        if acc.is_main_process:
            self.root.mkdir(parents=True, exist_ok=True)
            if tmp.exists():
                shutil.rmtree(tmp)
            free = shutil.disk_usage(self.root).free
            if need > free:
                refused = (need, free)
            else:
                tmp.mkdir()
        refused = self._from_main(refused)
        if refused is not None:
            raise CheckpointSpaceError(self.root, final.name, *refused, previous, at_write=False)
        acc.wait_for_everyone()

        def failed(stage: str, error: BaseException | None) -> None:
            """Every rank learns whether the stage failed on any rank (one collective); then all raise."""
            # full: the error says so, or whatever it says, the folder's filesystem has (almost) no room left
            # (torch's writer may report ENOSPC as "basic_ios::clear: iostream error")
            report = None if error is None else (is_disk_full(error) or _nearly_full(self.root),
                                                 f"{type(error).__name__}: {error}")
            reports = gather_object([report]) if acc.num_processes > 1 else [report]
            bad = [(r, x) for r, x in enumerate(reports) if x is not None]
            if not bad:
                return
            written = 0
            if acc.is_main_process:
                written = folder_bytes(tmp)
                shutil.rmtree(tmp, ignore_errors=True)
            if any(full for _, (full, _) in bad):
                raise CheckpointSpaceError(self.root, final.name, written, free, previous, at_write=True) from error
            if error is not None:
                raise error
            rank, (_, text) = bad[0]
            raise RuntimeError(f"checkpoint {final.name}: rank {rank} failed while {stage}: {text}")

        error = None
        try:
            acc.save_state(str(tmp))
        except Exception as e:  # noqa: BLE001 - every rank must learn it (failed), not only this one
            error = e
        failed("writing the model and optimizer state", error)
        # gather_object concatenates lists: one dict per rank, in rank order.
        rngs = gather_object([capture_rng()])
        acc.wait_for_everyone()
        error = None
        if acc.is_main_process:
            try:
                state = dict(train_state)
                state["rng"] = rngs
                state["world_size"] = acc.num_processes
                write_atomic(tmp / TRAIN_STATE, json.dumps(state, indent=1))
                write_atomic(tmp / CONFIG, config_yaml)
                if write_extra is not None:
                    write_extra(tmp)
                if before_publish is not None:
                    before_publish()
                marker = json.dumps({"step": step, "files": file_records(tmp)}, indent=1)
                if final.exists():  # re-saving a step (e.g. the end of a run that just saved it)
                    shutil.rmtree(final)
                os.replace(tmp, final)
                try:
                    write_atomic(final / COMPLETE, marker)
                except Exception:  # (a kill leaves it published without its marker: never resumed from)
                    os.replace(final, tmp)  # unpublished again: removed by failed()
                    raise
            except Exception as e:  # noqa: BLE001
                error = e
        failed("publishing it", error)
        if acc.is_main_process:
            self._prune()
        acc.wait_for_everyone()
        return final

    def _from_main(self, value):
        """Rank 0's ``value`` on every rank (collective when there are several)."""
        if self.accelerator.num_processes == 1:
            return value
        from accelerate.utils import broadcast_object_list

        holder = [value]
        broadcast_object_list(holder, from_process=0)
        return holder[0]

    def _prune(self) -> None:
        done = list_complete(self.root)
        for old in done[: max(0, len(done) - self.keep_last)]:
            shutil.rmtree(old, ignore_errors=True)
        for p in self.root.iterdir():  # leftovers of runs killed while saving
            if p.name.startswith(".tmp-step-") and p.is_dir():
                shutil.rmtree(p, ignore_errors=True)

    def load(self, path: str | os.PathLike) -> dict:
        """Restore model/optimizer/scaler (``load_state``) and this rank's RNG; returns the train state.
        Collective.  The files are expected to have been checked (``verify``) by the caller."""
        path = Path(path)
        state = read_train_state(path)
        check_world_size(path, state, self.accelerator.num_processes)
        self.accelerator.load_state(str(path))
        restore_rng(state["rng"][self.accelerator.process_index])
        return state
