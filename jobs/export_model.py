"""Export the network of a checkpoint alone (safetensors weights + its config), without the optimizer state.

    python jobs/export_model.py --run runs/ddad/NAME --out exports/ddad-NAME
    python jobs/export_model.py --checkpoint runs/ddad/NAME/checkpoints/step-00010000 --out exports/ddad-10k

The export folder (model.safetensors, config.yaml, export.json with the step, the source
checkpoint, the MLflow run and a sha256 of the weights; pipeline/export.py) is what
jobs/evaluate.py and jobs/infer.py take as --checkpoint.  It appears whole or not at all;
an existing non-empty --out, an unknown run or an incomplete checkpoint is refused (exit 2).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], allow_abbrev=False)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", help="run folder runs/<job>/<name> (its newest complete checkpoint)")
    src.add_argument("--checkpoint", help="a checkpoint folder step-XXXXXXXX")
    p.add_argument("--weights", choices=("auto", "ema", "raw"), default="auto",
                   help="a checkpoint's weight average (train.ema_decay) or its raw weights (default auto: the "
                        "average when the checkpoint has one, as the run's own evaluations)")
    p.add_argument("--out", required=True, help="the new export folder")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    from pipeline.export import ModelSourceError, export_model, read_export_meta

    try:
        out = export_model(args.out, run=args.run, checkpoint=args.checkpoint, weights=args.weights)
    except ModelSourceError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    meta = read_export_meta(out)
    print(f"exported step {meta['step']} of {meta['source_checkpoint']} ({meta['weights']} weights) to {out} "
          f"({meta['parameters']:,} values, sha256 {meta['sha256'][:16]}...)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
