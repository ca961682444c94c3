"""Atomic file writes: one helper for every file the project writes whole."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

TMP_MARK = ".tmp-"  # temporary names are "<name>.tmp-<random>"; shard building sweeps them up


def write_atomic(path: str | os.PathLike, data: bytes | str) -> None:
    """Write ``data`` to ``path`` so a reader sees the old file or the whole new one, never a part.

    A temp file in the same folder, fsync, mode 0644 (mkstemp makes 0600; runs and shard sets
    are meant to be shared), then os.replace.  Creates the parent folder.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + TMP_MARK)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
