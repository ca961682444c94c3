"""Model-only exports, and loading a trained network for evaluation and inference.

A training checkpoint (``pipeline/train/checkpoint.py``) holds the optimizer, RNG and loop
state besides the weights.  An **export** is what a user ships or evaluates::

    <export>/
        model.safetensors   the network's state dict (safetensors: no pickle)
        config.yaml         the run's TrainConfig (data.dataset, model.*, eval.*)
        export.json         {"format": "semismd-model", "version": 1, "step", "source_checkpoint",
                             "run_dir", "mlflow_run_id", "tracking_uri", "weights" ("ema"
                             or "raw"), "sha256" (of model.safetensors), "parameters", "created"}

``load_model`` reads an export, a complete checkpoint folder, or a run folder (its newest
complete checkpoint), so ``jobs/evaluate.py`` and ``jobs/infer.py`` take any of them.  A checkpoint
of a run with a weight average (``train.ema_decay``, ``ema.safetensors``) gives the average by
default (``weights="auto"``: what the run's own evaluations evaluated), the raw weights with
``weights="raw"``; an export holds one of the two and records which (``"weights"``).  The
weights are loaded strictly (every key, every shape) into a network built from the recorded
config.  Frozen MobileSAM and ImageNet ResNet weights come from the checkpoint too, so the
original weight files need not exist where the model is loaded.

Errors a user can cause (no such folder, an incomplete checkpoint, a damaged export, weights
that do not fit their config) raise ``ModelSourceError`` naming the path; the jobs exit 2.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import warnings
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path

import torch

from pipeline.train.checkpoint import CONFIG, TRAIN_STATE, COMPLETE, is_complete, latest_complete

EXPORT_FORMAT = "semismd-model"
EXPORT_VERSION = 1
WEIGHTS = "model.safetensors"
EXPORT_META = "export.json"
EXPORT_CONFIG = "config.yaml"


class ModelSourceError(ValueError):
    """A run, checkpoint or export that cannot be loaded; the message names the path and what is wrong."""


@dataclass
class LoadedModel:
    """A network ready for evaluation: ``model`` (eval mode, CPU), the run's ``cfg`` (TrainConfig),
    the optimizer ``step`` it was saved at, where it came from (``kind``: "export" or
    "checkpoint"; ``source``: that folder), and the training run it belongs to."""

    model: torch.nn.Module
    cfg: object
    step: int
    kind: str
    source: Path
    run_dir: Path | None
    mlflow_run_id: str | None
    tracking_uri: str | None
    weights: str = "raw"  # "ema": the run's weight average (train.ema_decay); "raw": the optimizer's weights


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ----------------------------------------------------------------------------- finding the weights


def resolve_source(run: str | os.PathLike | None = None, checkpoint: str | os.PathLike | None = None) -> tuple[str, Path]:
    """("export" | "checkpoint", folder) for ``--checkpoint`` (an export or a checkpoint folder) or,
    without it, the newest complete checkpoint of the run folder ``--run``."""
    if checkpoint is not None:
        path = Path(checkpoint)
        if not path.is_dir():
            raise ModelSourceError(f"checkpoint {str(path)!r}: no such folder")
        if (path / EXPORT_META).is_file():
            return "export", path
        if is_complete(path):
            return "checkpoint", path
        if (path / "checkpoints").is_dir():  # a run folder given as --checkpoint
            return resolve_source(run=path)
        raise ModelSourceError(
            f"checkpoint {str(path)!r} is not complete (no {COMPLETE} marker or {TRAIN_STATE}): it was written "
            f"by a run interrupted while saving; complete ones: {_complete_list(path.parent)}")
    if run is None:
        raise ModelSourceError("give a run folder (--run runs/<job>/<name>) or a checkpoint or export (--checkpoint PATH)")
    run_dir = Path(run)
    if not run_dir.is_dir():
        hint = ""
        parent = run_dir.parent
        if parent.is_dir():
            names = sorted(p.name for p in parent.iterdir() if (p / "checkpoints").is_dir())
            hint = f"; run folders in {str(parent)!r}: {', '.join(names) or 'none'}"
        raise ModelSourceError(f"run {str(run_dir)!r}: no such run folder{hint}")
    ckpt = latest_complete(run_dir / "checkpoints")
    if ckpt is None:
        found = sorted(p.name for p in (run_dir / "checkpoints").iterdir()) if (run_dir / "checkpoints").is_dir() else []
        raise ModelSourceError(
            f"run {str(run_dir)!r} has no complete checkpoint in checkpoints/ (found: {', '.join(found) or 'nothing'}; "
            f"a folder without its {COMPLETE} marker was cut off while saving); resume the run to write one")
    return "checkpoint", ckpt


def _complete_list(folder: Path) -> str:
    try:
        done = [p.name for p in sorted(folder.iterdir()) if p.is_dir() and is_complete(p)]
    except OSError:
        done = []
    return ", ".join(done) or "none"


def _strip_prefix(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """accelerate saves a DDP-wrapped model's keys as ``module.<name>``."""
    if state and all(k.startswith("module.") for k in state):
        return {k[len("module."):]: v for k, v in state.items()}
    return state


def read_checkpoint_weights(ckpt: Path) -> dict[str, torch.Tensor]:
    """The network's state dict from an ``accelerator.save_state`` folder: ``model.safetensors``
    (the default), else ``pytorch_model.bin`` or DeepSpeed's ``pytorch_model/mp_rank_00_model_states.pt``
    read with ``torch.load(weights_only=True)`` (tensors and plain containers only: nothing is
    unpickled beyond that)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    st = ckpt / WEIGHTS
    if st.is_file():
        try:
            return _strip_prefix(load_file(str(st)))
        except (SafetensorError, OSError) as e:
            raise ModelSourceError(f"{str(st)!r}: not a readable safetensors file ({e})") from None
    for rel, key in (("pytorch_model.bin", None), ("pytorch_model/mp_rank_00_model_states.pt", "module")):
        p = ckpt / rel
        if p.is_file():
            try:
                obj = torch.load(str(p), map_location="cpu", weights_only=True)
            except Exception as e:  # noqa: BLE001 - any failure here is "cannot read this file"
                raise ModelSourceError(f"{str(p)!r}: cannot be read as weights only ({type(e).__name__}: {e})") from None
            state = obj[key] if key else obj
            if not isinstance(state, dict):
                raise ModelSourceError(f"{str(p)!r}: no state dict inside")
            return _strip_prefix(state)
    raise ModelSourceError(f"checkpoint {str(ckpt)!r} holds no model weights ({WEIGHTS}, pytorch_model.bin or "
                           f"pytorch_model/mp_rank_00_model_states.pt)")


# ----------------------------------------------------------------------------- building the network


def build_model(cfg, state: dict[str, torch.Tensor], where: str) -> torch.nn.Module:
    """``SemiSMD(cfg.model)`` with ``state`` loaded strictly; eval mode, CPU.

    Built without the weight files the config names (``sam_checkpoint``, ``resnet_weights``):
    every weight, frozen ones included, comes from ``state``."""
    from semismd.model import SemiSMD

    mcfg = replace(cfg.model, sam_checkpoint=None, resnet_weights=None)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="MobileSAMEncoder without sam_checkpoint")
        model = SemiSMD(mcfg)
    missing, unexpected = _key_diff(model.state_dict(), state)
    if missing or unexpected:
        raise ModelSourceError(
            f"{where}: the weights do not fit the network of its config.yaml (model.*): "
            f"missing {missing[:6]}{'...' if len(missing) > 6 else ''}, "
            f"unexpected {unexpected[:6]}{'...' if len(unexpected) > 6 else ''}")
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:  # shapes
        raise ModelSourceError(f"{where}: the weights do not fit the network of its config.yaml: {e}") from None
    return model.eval()


def _key_diff(expected: dict, got: dict) -> tuple[list[str], list[str]]:
    return sorted(set(expected) - set(got)), sorted(set(got) - set(expected))


def _load_cfg(path: Path):
    from pipeline.train.config import ConfigError, load_config

    try:
        return load_config(path)
    except ConfigError as e:
        raise ModelSourceError(f"{str(path)!r}: {e}") from None


WEIGHT_CHOICES = ("auto", "ema", "raw")


def with_average(state: dict[str, torch.Tensor], ckpt: Path) -> dict[str, torch.Tensor]:
    """``state`` (a checkpoint's raw weights) with the tensors of its weight average (``ema.safetensors``)
    in their place, each in the raw tensor's dtype."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from pipeline.train.ema import EMA_FILE

    f = ckpt / EMA_FILE
    try:
        avg = load_file(str(f))
    except (SafetensorError, OSError) as e:
        raise ModelSourceError(f"{str(f)!r}: not a readable safetensors file ({e})") from None
    unknown = sorted(set(avg) - set(state))
    if unknown:
        raise ModelSourceError(f"{str(f)!r}: the weight average names tensors the checkpoint's weights do not "
                               f"have: {unknown[:4]}")
    return {k: (avg[k].to(v.dtype) if k in avg else v) for k, v in state.items()}


def load_model(run: str | os.PathLike | None = None, checkpoint: str | os.PathLike | None = None,
               weights: str = "auto") -> LoadedModel:
    """The network of an export, a checkpoint folder, or a run folder's newest complete checkpoint
    (see ``resolve_source``), without any optimizer state.  ``weights``: "auto" (a checkpoint's weight
    average when it has one, else its weights), "ema" (the average; an error where there is none) or
    "raw" (the optimizer's weights)."""
    from pipeline.train.ema import EMA_FILE

    if weights not in WEIGHT_CHOICES:
        raise ModelSourceError(f"weights {weights!r}: must be one of {', '.join(WEIGHT_CHOICES)}")
    kind, path = resolve_source(run, checkpoint)
    if kind == "export":
        meta = read_export_meta(path)
        held = meta.get("weights", "raw")
        if weights != "auto" and weights != held:
            raise ModelSourceError(f"export {str(path)!r} holds the {'weight average' if held == 'ema' else 'raw weights'}"
                                   f" only (export.json weights={held!r}); export the checkpoint again with "
                                   f"--weights {weights}")
        cfg = _load_cfg(path / EXPORT_CONFIG)
        weights_file = path / WEIGHTS
        if not weights_file.is_file():
            raise ModelSourceError(f"export {str(path)!r}: {WEIGHTS} is missing")
        digest = sha256_file(weights_file)
        if digest != meta["sha256"]:
            raise ModelSourceError(f"export {str(path)!r}: {WEIGHTS} is damaged (sha256 {digest[:12]}..., "
                                   f"{EXPORT_META} records {meta['sha256'][:12]}...)")
        from safetensors.torch import load_file

        model = build_model(cfg, load_file(str(weights_file)), f"export {str(path)!r}")
        run_dir = Path(meta["run_dir"]) if meta.get("run_dir") else None
        return LoadedModel(model, cfg, int(meta["step"]), kind, path, run_dir, meta.get("mlflow_run_id"),
                           meta.get("tracking_uri"), held)
    state = json.loads((path / TRAIN_STATE).read_text())
    if not (path / CONFIG).is_file():
        raise ModelSourceError(f"checkpoint {str(path)!r}: {CONFIG} is missing")
    cfg = _load_cfg(path / CONFIG)
    has_average = (path / EMA_FILE).is_file()
    if weights == "ema" and not has_average:
        raise ModelSourceError(f"checkpoint {str(path)!r} holds no weight average ({EMA_FILE}: its run had "
                               f"train.ema_decay 0); use --weights raw or auto")
    use = "ema" if has_average and weights != "raw" else "raw"
    tensors = read_checkpoint_weights(path)
    if use == "ema":
        tensors = with_average(tensors, path)
    model = build_model(cfg, tensors, f"checkpoint {str(path)!r}")
    return LoadedModel(model, cfg, int(state.get("step", 0)), kind, path, path.parent.parent,
                       state.get("mlflow_run_id"), state.get("tracking_uri"), use)


def read_export_meta(path: Path) -> dict:
    f = path / EXPORT_META
    try:
        meta = json.loads(f.read_text())
    except (OSError, ValueError) as e:
        raise ModelSourceError(f"{str(f)!r}: not readable JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != EXPORT_FORMAT:
        raise ModelSourceError(f"{str(f)!r}: not a Semi-SMD model export (format must be {EXPORT_FORMAT!r})")
    if meta.get("version") != EXPORT_VERSION:
        raise ModelSourceError(f"{str(f)!r}: export version {meta.get('version')!r}, this code reads {EXPORT_VERSION}")
    for k in ("step", "sha256"):
        if k not in meta:
            raise ModelSourceError(f"{str(f)!r}: field {k!r} missing")
    return meta


# ----------------------------------------------------------------------------- exporting


def export_model(out: str | os.PathLike, run: str | os.PathLike | None = None,
                 checkpoint: str | os.PathLike | None = None, weights: str = "auto") -> Path:
    """Write the model-only export of a checkpoint (or a run's newest) to the new folder ``out``:
    its weight average or raw weights as ``weights`` chooses (``load_model``).

    The folder appears whole or not at all (written beside it under a temporary name, then
    renamed); an existing non-empty ``out`` is refused."""
    from safetensors.torch import save_file

    from pipeline.train.config import to_yaml

    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ModelSourceError(f"export folder {str(out)!r} already exists and is not empty: choose another --out")
    loaded = load_model(run, checkpoint, weights)  # checks the weights against the config before anything is written
    if loaded.kind == "export":
        raise ModelSourceError(f"{str(loaded.source)!r} is already an export")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".tmp-{out.name}-"))
    try:
        state = {k: v.detach().contiguous() for k, v in loaded.model.state_dict().items()}
        save_file(state, str(tmp / WEIGHTS), metadata={"format": EXPORT_FORMAT, "version": str(EXPORT_VERSION)})
        (tmp / EXPORT_CONFIG).write_text(to_yaml(loaded.cfg))
        meta = {"format": EXPORT_FORMAT, "version": EXPORT_VERSION, "step": loaded.step,
                "source_checkpoint": str(loaded.source.resolve()),
                "run_dir": str(loaded.run_dir.resolve()) if loaded.run_dir else None,
                "mlflow_run_id": loaded.mlflow_run_id, "tracking_uri": loaded.tracking_uri, "weights": loaded.weights,
                "dataset": loaded.cfg.data.dataset, "sha256": sha256_file(tmp / WEIGHTS),
                "parameters": int(sum(v.numel() for v in state.values())),
                "created": datetime.now(timezone.utc).isoformat(timespec="seconds")}
        (tmp / EXPORT_META).write_text(json.dumps(meta, indent=1))
        for p in tmp.iterdir():
            os.chmod(p, 0o644)
        os.chmod(tmp, 0o755)
        if out.exists():
            out.rmdir()  # empty (checked above)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
