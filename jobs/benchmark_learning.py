"""The learning benchmark (issues 9, 18): does training produce a good metric-depth model, and how fast?

    python jobs/benchmark_learning.py --minutes 30 [--height 64 --width 96] [--train-seed 0 --val-seed 1]
        [--variants full,depth_only,no_stst,no_sam,no_dm,no_curvature] [--threads 2] --json bench/learning.json

The logic is ``pipeline/bench/learning.py`` (what it builds, trains, measures and writes).
"""
from __future__ import annotations

import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from pipeline.bench.learning import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
