"""Direct alignment of the ego motion on its own: what it recovers from the exact depth, and from worse ones.

    python jobs/benchmark_direct_alignment.py [--scenes 4 --frames 8 --seed 1]
        --json bench/direct_alignment.json

The logic is ``pipeline/bench/direct_alignment.py`` (what it renders and reports).
"""
from __future__ import annotations

import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from pipeline.bench.direct_alignment import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
