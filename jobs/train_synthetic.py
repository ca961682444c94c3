"""Train Semi-SMD on the embedded synthetic world (recipe jobs/configs/synthetic.yaml).

    python jobs/train_synthetic.py --demo
        The README's main command: builds small synthetic train/val shards under
        shards/synthetic/ if they are missing, trains a few minutes on the CPU
        (96 steps at 64x96, lr 5e-4), evaluates before the first step, half-way and at
        the end, logs everything to MLflow (sqlite in runs/synthetic/) and prints, ready to paste
        without an active venv (.venv/bin/...), the commands that open the MLflow UI, the URL of
        the run's page there, and the command that compares the runs.
        Overrides still apply: --demo --train.epochs 1

    python jobs/train_synthetic.py --shards shards/synthetic --run NAME [--resume auto] [--set k=v ...]
"""
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from pipeline.train.trainer import job_main  # noqa: E402

# The demo world: 4 scenes x 8 frames = 32 training pairs, 2 x 4 = 8 validation pairs, 64x96 px.
DEMO_WORLD = {"train": (4, 8), "val": (2, 4)}
DEMO_SIZE = (64, 96)
# The synthetic recipe's CPU schedule (lr 5e-4) for 3 epochs: 96 steps, the first 32 of them warm-up
# (the recipe's floor, schedule.warmup_min_steps: its quarter epoch would be 8).
DEMO_TRAIN = ["--train.epochs", "3", "--train.log_every", "8", "--eval.at_start", "true",
              "--eval.every_steps", "48", "--checkpoint.every_steps", "48", "--data.num_workers", "1",
              "--data.val_num_workers", "1"]


def shard_command(split: str, path: Path) -> str:
    scenes, frames = DEMO_WORLD.get(split, DEMO_WORLD["val"])
    return (f"python jobs/build_shards.py synthetic --split {split} --out {path} --scenes {scenes} "
            f"--frames-per-scene {frames} --height {DEMO_SIZE[0]} --width {DEMO_SIZE[1]} --samples-per-shard 4"
            f"   (or: python jobs/train_synthetic.py --demo)")


def demo(recipe: str, overrides: list[str]) -> int:
    import importlib.util

    from pipeline.train.config import ConfigError, load_config

    # jobs/ is a folder of scripts, not a package: load the shard builder from its file
    spec = importlib.util.spec_from_file_location("build_shards", REPO_ROOT / "jobs" / "build_shards.py")
    build_shards = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(build_shards)

    shards = REPO_ROOT / "shards" / "synthetic"
    over = ["--data.shards", str(shards), "--runs_dir", str(REPO_ROOT / "runs"),
            "--run", time.strftime("demo-%Y%m%d-%H%M%S", time.gmtime()), *DEMO_TRAIN, *overrides]
    try:
        cfg = load_config(recipe, over)
    except ConfigError as e:
        print(f"config error: {e}", file=sys.stderr)
        return 2
    for split in ("train", "val"):
        out = Path(cfg.data.shards) / split
        if (out / "manifest.json").is_file():
            print(f"using the existing {split} shards in {out}")
            continue
        scenes, frames = DEMO_WORLD[split]
        print(f"building the synthetic {split} shards in {out} ...", flush=True)
        rc = build_shards.main(["synthetic", "--split", split, "--out", str(out), "--scenes", str(scenes),
                                "--frames-per-scene", str(frames), "--height", str(DEMO_SIZE[0]),
                                "--width", str(DEMO_SIZE[1]), "--samples-per-shard", "4", "--no-progress"])
        if rc != 0:
            return rc
    return job_main(["--config", recipe, *over], recipe=Path(recipe), shard_command=shard_command)


if __name__ == "__main__":
    sys.exit(job_main(sys.argv[1:], recipe=REPO_ROOT / "jobs/configs/synthetic.yaml", shard_command=shard_command,
                      demo=demo))
