"""Train Semi-SMD on nuScenes shards (recipe jobs/configs/nuscenes.yaml: the paper's).

    python jobs/train_nuscenes.py --shards shards/nuscenes                       # one process
    accelerate launch --config_file jobs/configs/accelerate/8xh100_ddp.yaml jobs/train_nuscenes.py --shards shards/nuscenes
    accelerate launch --config_file jobs/configs/accelerate/8xh100_zero2.yaml jobs/train_nuscenes.py --shards shards/nuscenes
    ... --run NAME --resume auto          # first launch and every requeue: starts the run folder, or continues
                                          # it (same MLflow run, same step) from its newest intact checkpoint
    ... --run COPY --resume auto --fork   # continue a copied run folder in a new MLflow run
    exit codes: 0 done, 2 a user error (nothing written), 143 SIGTERM (checkpoint saved), 130 Ctrl-C, 1 failure
    ... --set optim.lr=2e-4 --train.epochs 50   # any config key
"""
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # run as a script from a checkout without the editable install
    sys.path.insert(0, str(REPO_ROOT))

from pipeline.train.trainer import job_main  # noqa: E402


def shard_command(split: str, path: Path) -> str:
    return (f"python jobs/build_shards.py nuscenes --dataroot /path/to/nuscenes --version v1.0-trainval "
            f"--split {split} --out {path}")


if __name__ == "__main__":
    sys.exit(job_main(sys.argv[1:], recipe=REPO_ROOT / "jobs/configs/nuscenes.yaml", shard_command=shard_command))
