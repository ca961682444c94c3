"""Benchmark the Semi-SMD network: time and peak memory of a training step and of inference.

    python jobs/benchmark_model.py --sam mobilesam --threads 2 --json bench/model.json
    python jobs/benchmark_model.py --profile --sam mobilesam --sizes 384x640 --baseline bf7c629=../base
    python jobs/benchmark_model.py --quick --json out.json   # 64x96, stand-in SAM, 1 repeat (smoke test)

The logic, and what each figure means, is in pipeline/bench/model.py (``--help`` prints it).  Each
measurement runs in its own subprocess (this script with ``--worker``), which ends with the benchmark.
"""
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from pipeline.bench.model import main  # noqa: E402

if __name__ == "__main__":
    main()
