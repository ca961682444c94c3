"""pipeline.fileio.write_atomic: the old file or the whole new one, never a part."""
import os

import pytest

from pipeline import fileio


def test_write_atomic_replaces_whole_and_leaves_no_temp(tmp_path):
    p = tmp_path / "sub" / "a.json"
    fileio.write_atomic(p, "old")
    fileio.write_atomic(p, b"new bytes")
    assert p.read_bytes() == b"new bytes"
    assert oct(os.stat(p).st_mode & 0o777) == oct(0o644)
    assert sorted(x.name for x in p.parent.iterdir()) == ["a.json"]


def test_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    p = tmp_path / "a.txt"
    fileio.write_atomic(p, "old")

    def boom(*a):
        raise OSError("disk full")

    monkeypatch.setattr(fileio.os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        fileio.write_atomic(p, "new")
    assert p.read_text() == "old"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.txt"]
