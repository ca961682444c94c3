"""Train Semi-SMD on DDAD shards (recipe jobs/configs/ddad.yaml: the paper's, D_max 200 m).

    python jobs/train_ddad.py --shards shards/ddad
    accelerate launch --config_file jobs/configs/accelerate/8xh100_ddp.yaml jobs/train_ddad.py --shards shards/ddad
"""
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from pipeline.train.trainer import job_main  # noqa: E402


def shard_command(split: str, path: Path) -> str:
    return f"python jobs/build_shards.py ddad --dataroot /path/to/ddad --split {split} --out {path}"


if __name__ == "__main__":
    sys.exit(job_main(sys.argv[1:], recipe=REPO_ROOT / "jobs/configs/ddad.yaml", shard_command=shard_command))
