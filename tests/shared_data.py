"""The project's shared real-data samples: ``../shared`` beside the repository (``shared/data/real``,
``shared/docs/paper``).  A clone of the repository alone has no such folder: the tests that need it
skip, each with a one-line reason naming the missing path (README, docs/testing.md)."""
from __future__ import annotations

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared"
REAL = SHARED / "data" / "real"


def _reason(path: Path) -> str:
    return f"needs {path} (the shared real-data samples beside the repository, ../shared; absent here)"


def needs(path: Path):
    """A skip mark for a test or a module (``pytestmark = needs(PATH)``) that reads ``path``."""
    return pytest.mark.skipif(not Path(path).exists(), reason=_reason(Path(path)))


def require(path: Path) -> None:
    """Skip the calling test or fixture when ``path`` is absent."""
    if not Path(path).exists():
        pytest.skip(_reason(Path(path)))
