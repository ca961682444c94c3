"""Data benchmark: member decode costs, the loader against its limits, and the shard builder.

    python jobs/benchmark_data.py --json bench/data.json            # 800x448, 1 and 2 workers, everything
    python jobs/benchmark_data.py --quick --json /tmp/q.json        # tiny smoke run
    python jobs/benchmark_data.py --parts loader --json ...         # only one part (members, loader, builder)

The logic, and what each figure means, is in pipeline/bench/data.py (``--help`` prints it).
"""
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from pipeline.bench.data import main  # noqa: E402

if __name__ == "__main__":
    main()
