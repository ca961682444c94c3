"""Evaluate a saved model on a shard split: the exact per-camera table and pose errors, logged to MLflow.

    python jobs/evaluate.py --run runs/ddad/NAME --shards shards/ddad --split val [--max-depth 200 80] [--flip]
    python jobs/evaluate.py --checkpoint runs/ddad/NAME/checkpoints/step-00010000 --shards shards/ddad
    python jobs/evaluate.py --checkpoint exports/ddad-best --shards shards/ddad/val --out reports/ddad-best
    accelerate launch --config_file jobs/configs/accelerate/8xh100_ddp.yaml jobs/evaluate.py --run ...

The model is the run's newest complete checkpoint, or ``--checkpoint`` (a checkpoint folder or a
model export from jobs/export_model.py); only the weights are read.  The evaluation is the one
the training loop runs (pipeline/train/evaluate.py): every sample counted once across ranks, every
cap of --max-depth (default: the run's eval.max_depths) in one pass, the first under ``val/``, the
others under ``val_<cap>m/``.

Writes ``<run>/eval/<checkpoint>-<split>-<time>/{metrics.json, metrics.md, vis/}`` (or ``--out``),
whole or not at all, and logs an MLflow run (tag ``semismd.kind=evaluation``) nested under the
training run it evaluates; the training run lists it (tag ``semismd.evaluations`` and its
artifacts ``evaluations/<id>.json``).  Bad input (no such run, no complete checkpoint, shards of
another dataset, depth range, camera ring or split) is refused before anything is written, exit 2.
An evaluation that covered fewer samples than the manifests list is logged as ``val_partial/...``
and exits 2 unless --allow-partial.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from datetime import datetime, timezone
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))


class UsageError(ValueError):
    pass


_WEIGHTS = {"ema": "the weight average", "raw": "raw weights"}


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], allow_abbrev=False)
    p.add_argument("--run", help="run folder runs/<job>/<name> (its newest complete checkpoint)")
    p.add_argument("--checkpoint", help="a checkpoint folder (step-XXXXXXXX) or a model export")
    p.add_argument("--weights", choices=("auto", "ema", "raw"), default="auto",
                   help="a checkpoint's weight average (train.ema_decay) or its raw weights (default auto: the "
                        "average when the checkpoint has one, as the run's own evaluations)")
    p.add_argument("--shards", required=True, help="a shard set, or a root holding <split>/")
    p.add_argument("--split", default=None, help="split to evaluate (default: the run's data.val_split)")
    p.add_argument("--max-depth", type=float, nargs="+", default=None, metavar="M",
                   help="depth caps in metres, e.g. 200 80 (default: the run's eval.max_depths)")
    p.add_argument("--flip", action="store_true", help="flip post-processing (SurroundDepth's protocol)")
    p.add_argument("--allow-partial", action="store_true",
                   help="accept an evaluation over fewer samples than the manifests list (exit 0)")
    p.add_argument("--max-batches", type=int, default=0, help="stop after N batches per rank (a partial evaluation)")
    p.add_argument("--batch-size", type=int, default=None, help="samples per batch (default data.val_batch_size)")
    p.add_argument("--num-workers", type=int, default=None, help="loader workers (default data.val_num_workers)")
    p.add_argument("--num-vis", type=int, default=None, help="mosaics rendered (default eval.num_vis)")
    p.add_argument("--out", default=None, help="output folder (default <run>/eval/<checkpoint>-<split>-<time>)")
    p.add_argument("--tracking-uri", default=None,
                   help="MLflow store (default: the one the checkpoint's run logged to, else MLFLOW_TRACKING_URI, "
                        "else the run's default sqlite store)")
    p.add_argument("--no-mlflow", action="store_true", help="do not log to MLflow")
    p.add_argument("--cpu", action="store_true", help="evaluate on the CPU even when a GPU is present")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p.parse_args(argv)


def _main_rank() -> bool:
    return int(os.environ.get("RANK", "0")) == 0


def _precision(cfg, cpu: bool) -> str:
    # The training loop's rule (trainer.py): the same precision gives the in-loop numbers.
    if cfg.train.mixed_precision != "auto":
        return cfg.train.mixed_precision
    import torch

    return "no" if cpu else ("bf16" if torch.cuda.is_bf16_supported() else "fp16")


def _tracking(args, loaded) -> tuple[str, str | None]:
    """(tracking URI, training run id or None) checked against the store before any work."""
    from pipeline.train.tracking import default_tracking_uri

    uri = args.tracking_uri or loaded.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI")
    if not uri:
        if loaded.run_dir is None:
            raise UsageError("no MLflow store known for this export: pass --tracking-uri or --no-mlflow")
        uri = default_tracking_uri(loaded.run_dir.parent)
    if uri.startswith("sqlite:///") and not Path(uri[len("sqlite:///"):]).is_file():
        # MlflowClient would create an empty store there: a typo must not leave a database behind
        raise UsageError(f"MLflow store {uri!r} does not exist: pass --tracking-uri, or --no-mlflow")
    from mlflow import MlflowClient
    from mlflow.exceptions import MlflowException

    client = MlflowClient(tracking_uri=uri)
    train_id = loaded.mlflow_run_id
    if train_id:
        try:
            client.get_run(train_id)
        except MlflowException:
            raise UsageError(f"the model's MLflow run {train_id} is not in the store {uri!r}: pass the store with "
                             f"--tracking-uri, or --no-mlflow") from None
    return uri, train_id


def _out_dir(args, loaded, split: str) -> Path:
    if args.out:
        out = Path(args.out)
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise UsageError(f"--out {str(out)!r} already exists and is not empty: choose a new folder")
        return out
    if loaded.run_dir is None:
        raise UsageError("this export records no run folder: pass --out")
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    name = f"{loaded.source.name}-{split}{'-flip' if args.flip else ''}-{stamp}"
    return loaded.run_dir / "eval" / name


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    from pipeline.export import ModelSourceError, load_model
    from pipeline.train.evaluate import EvalSpec, ShardMismatchError, check_shards, split_dir

    # -- everything that can be wrong with the input, before any work or write --------------------
    try:
        if args.run is None and args.checkpoint is None:
            raise UsageError("give --run runs/<job>/<name> or --checkpoint PATH")
        for flag in ("max_batches",):
            if getattr(args, flag) < 0:
                raise UsageError(f"--{flag.replace('_', '-')} must be >= 0")
        loaded = load_model(args.run, args.checkpoint, args.weights)
        cfg = loaded.cfg
        split = args.split or cfg.data.val_split
        shard_dir = split_dir(args.shards, split)
        check_shards(cfg, shard_dir, split)
        max_depths = tuple(args.max_depth) if args.max_depth else tuple(cfg.eval.max_depths)
        spec = EvalSpec.from_config(cfg)
        try:
            spec = type(spec)(cameras=spec.cameras, max_depths=max_depths, min_depth=spec.min_depth,
                              flip=args.flip or spec.flip, max_batches=args.max_batches,
                              num_vis=cfg.eval.num_vis if args.num_vis is None else args.num_vis,
                              vis_error_max=spec.vis_error_max)
        except ValueError as e:
            raise UsageError(f"--max-depth: {e}") from None
        # every rank checks (read-only), so all of them stop together on bad input
        out = _out_dir(args, loaded, split)
        uri, train_id = (None, None) if args.no_mlflow else _tracking(args, loaded)
    except (UsageError, ModelSourceError, ShardMismatchError) as e:
        if _main_rank():
            print(f"error: {e}", file=sys.stderr)
        return 2
    return _run(args, loaded, cfg, split, shard_dir, spec, out, uri, train_id)


def _run(args, loaded, cfg, split, shard_dir, spec, out, uri, train_id) -> int:
    import torch
    from accelerate import Accelerator

    from pipeline.loader import LoaderConfig, build_loader
    from pipeline.train.evaluate import check_complete, evaluate, PartialEvaluationError, publish

    cpu = args.cpu or not torch.cuda.is_available()
    acc = Accelerator(cpu=cpu, mixed_precision=_precision(cfg, cpu))
    main = acc.is_main_process
    model = loaded.model.to(acc.device)
    loader = build_loader(LoaderConfig(
        shards=str(shard_dir), batch_size=args.batch_size or cfg.data.val_batch_size,
        num_workers=cfg.data.val_num_workers if args.num_workers is None else args.num_workers,
        seed=cfg.train.seed, train=False, pin_memory=acc.device.type == "cuda"),
        rank=acc.process_index, world_size=acc.num_processes)
    tmp = None
    if main:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".tmp-{out.name}-"))
        print(f"evaluating {loaded.kind} {loaded.source} (step {loaded.step}, {_WEIGHTS[loaded.weights]}) on {shard_dir} ({loader.num_samples} "
              f"samples on rank 0, {acc.num_processes} process(es), {acc.device}, precision {acc.mixed_precision})",
              flush=True)
    try:
        res = evaluate(model, loader, acc, spec, step=loaded.step, vis_dir=(tmp / "vis") if main else None,
                       autocast=acc.autocast, progress=not args.no_progress)
    except BaseException:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    if not main:
        return 0 if (res.complete or args.allow_partial) else 2
    provenance = {"model": {"kind": loaded.kind, "path": str(loaded.source.resolve()), "step": loaded.step,
                            "weights": loaded.weights, "run_dir": str(loaded.run_dir.resolve()) if loaded.run_dir else None,
                            "training_run_id": train_id},
                  "shards": str(shard_dir.resolve()), "split": split, "world_size": acc.num_processes,
                  "precision": acc.mixed_precision}
    title = f"Evaluation of {loaded.source.name} (step {loaded.step}) on {split}"
    try:
        publish(res, tmp / "metrics", None, extra=provenance, title=title)
        if out.exists():
            out.rmdir()  # an empty --out (checked before)
        os.replace(tmp, out)
        os.chmod(out, 0o755)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    print(res.summary(), flush=True)
    print(f"wrote {out}/metrics.json and metrics.md", flush=True)
    partial_ok = res.complete or args.allow_partial
    if uri is not None:
        eval_id = _log_mlflow(uri, train_id, loaded, cfg, split, shard_dir, spec, res, out, partial_ok)
        print(f"MLflow: evaluation run {eval_id} in {uri}" + (f", linked to training run {train_id}" if train_id else ""),
              flush=True)
        provenance["mlflow"] = {"tracking_uri": uri, "evaluation_run_id": eval_id}
        # the local report learns its MLflow run id (rewritten atomically, nothing else changes)
        doc = json.loads((out / "metrics.json").read_text())
        doc.update(provenance)
        from pipeline.fileio import write_atomic

        write_atomic(out / "metrics.json", json.dumps(doc, indent=1))
    try:
        check_complete(res, args.allow_partial)
    except PartialEvaluationError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def _log_mlflow(uri, train_id, loaded, cfg, split, shard_dir, spec, res, out: Path, partial_ok: bool) -> str:
    from mlflow import MlflowClient
    from mlflow.entities import Metric, Param, RunTag
    import time

    from pipeline.train.evaluate import PARTIAL_TAG, TAG_EVALUATES, TAG_KIND, link_evaluation

    client = MlflowClient(tracking_uri=uri)
    if train_id:
        train = client.get_run(train_id)
        exp_id, train_name = train.info.experiment_id, train.info.run_name
    else:
        name = cfg.experiment
        exp = client.get_experiment_by_name(name)
        exp_id = exp.experiment_id if exp else client.create_experiment(name)
        train_name = loaded.run_dir.name if loaded.run_dir else loaded.source.name
    tags = {TAG_KIND: "evaluation", "semismd.checkpoint": str(loaded.source.resolve()),
            "semismd.checkpoint_step": str(loaded.step), "semismd.weights": loaded.weights, "semismd.split": split,
            "semismd.shards": str(shard_dir.resolve()), "semismd.report": str(out.resolve()),
            "dataset": cfg.data.dataset}
    if train_id:
        tags |= {TAG_EVALUATES: train_id, "mlflow.parentRunId": train_id}  # nested under it in the UI
    if not res.complete:
        tags[PARTIAL_TAG] = res.partial_message()
    if res.image_size:
        tags["semismd.image_size"] = f"{res.image_size[0]}x{res.image_size[1]}"
    run = client.create_run(exp_id, run_name=f"eval-{train_name}-step{loaded.step}-{split}", tags=tags)
    rid = run.info.run_id
    try:
        params = {"eval.max_depths": str(list(spec.max_depths)), "eval.flip": str(spec.flip),
                  "eval.min_depth": str(spec.min_depth), "eval.split": split, "eval.max_batches": str(spec.max_batches)}
        ts = int(time.time() * 1000)
        client.log_batch(rid, metrics=[Metric(k, float(v), ts, int(res.step)) for k, v in res.metrics.items()],
                         params=[Param(k, v) for k, v in params.items()], tags=[RunTag(k, v) for k, v in tags.items()])
        client.log_artifacts(rid, str(out))
        if train_id:
            link_evaluation(client, train_id, rid, {
                "evaluation_run_id": rid, "checkpoint": str(loaded.source.resolve()), "step": loaded.step,
                "split": split, "max_depths": list(spec.max_depths), "flip": spec.flip, "complete": res.complete,
                "samples": res.samples, "expected_samples": res.expected_samples, "report": str(out.resolve()),
                "created": datetime.now(timezone.utc).isoformat(timespec="seconds")})
        client.set_terminated(rid, status="FINISHED" if partial_ok else "FAILED")
    except BaseException:
        client.set_terminated(rid, status="FAILED")
        raise
    return rid


if __name__ == "__main__":
    sys.exit(main())
