"""The pose network on its own (issue 18): with the exact depth in the warp, does it learn the ego motion?

    python jobs/benchmark_pose_alone.py --steps 300 --loss photometric [--trainable all|pose]
        [--train-scenes 16 --train-frames 16] --json bench/pose_alone.json

The logic is ``pipeline/bench/pose_alone.py`` (what it renders, trains and reports).
"""
from __future__ import annotations

import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from pipeline.bench.pose_alone import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
