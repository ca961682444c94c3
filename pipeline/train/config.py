"""The training configuration: typed dataclasses, YAML recipes, command-line overrides.

One ``TrainConfig`` per job.  A recipe YAML (``jobs/configs/<dataset>.yaml``)
overrides the dataclass defaults; command-line overrides override the recipe:

    --set optim.lr=2e-4 --set train.max_steps=100     (repeatable)
    --optim.lr 2e-4  /  --optim.lr=2e-4                (dotted flags)

Values are parsed as YAML scalars/lists (``true``, ``2e-4``, ``[1, 2]``) and
checked against the field's type.  An unknown key anywhere (recipe or command
line) is refused with an error naming the full dotted key.  The defaults are the
paper's recipe (Adam, lr 1e-4, 100 epochs, 5 warm-up epochs then per-step cosine
decay); the paper does not state its batch size, the default is one sample per GPU.

``flatten(cfg)`` gives the flat ``{"optim.lr": "0.0001", ...}`` dict logged to
MLflow as params; ``to_yaml`` / ``load_config(path)`` round-trip exactly.
"""
from __future__ import annotations

import dataclasses
import os
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from pipeline.augment import ColorJitter
from pipeline.fileio import write_atomic
from semismd.losses import LossConfig
from semismd.model import ModelConfig


class ConfigError(ValueError):
    """A configuration value or key is invalid; the message names the dotted key."""


# ----------------------------------------------------------------------------- sections owned by the trainer


@dataclass
class DataConfig:
    """Where the shards are and how they are streamed (``pipeline.loader.LoaderConfig`` knobs).

    ``shards`` is a shard-set root holding ``<train_split>/`` and ``<val_split>/``
    (each with ``manifest.json``), as written by ``jobs/build_shards.py``.  The
    loader's seed is ``train.seed``; its train/eval mode is set per split.
    """

    dataset: str = "nuscenes"
    shards: str = "shards/nuscenes"
    train_split: str = "train"
    val_split: str = "val"
    batch_size: int = 1  # samples (frame pairs, 12 images) per GPU; the paper states none (docs/decisions.md)
    val_batch_size: int = 1
    num_workers: int = 4
    val_num_workers: int = 2
    shuffle_buffer: int = 64
    augment: bool = True
    jitter: ColorJitter = field(default_factory=ColorJitter)
    prefetch_factor: int = 2
    pin_memory: bool = True  # only takes effect on GPU (the trainer turns it off on CPU)
    # with shards in object storage (data.shards = s3://bucket/prefix or https://...): keep each shard
    # read here too, named by its sha256, so later epochs read the local copy ("" = stream every epoch)
    cache_dir: str = ""

    def train_dir(self) -> str:
        """The training shard set: a folder, or an ``s3://`` / ``https://`` prefix (pipeline/storage.py)."""
        from pipeline import storage

        return storage.join(self.shards, self.train_split)

    def val_dir(self) -> str:
        from pipeline import storage

        return storage.join(self.shards, self.val_split)


@dataclass
class OptimConfig:
    """Adam (the paper: lr 1e-4; it does not say for which batch size)."""

    name: str = "adam"  # adam | adamw
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    weight_decay: float = 0.0
    # The paper does not clip; 10 only cuts rare spikes (the balanced loss keeps
    # gradients on the depth term's scale).  0 disables clipping.
    max_grad_norm: float = 10.0
    # torch's fused Adam kernel: one pass over every parameter instead of a loop of small ops per
    # tensor, the same update up to float rounding.  Measured on this 2-core CPU (33 M parameters,
    # the synthetic recipe's model): 36 ms a step against 142 ms for the loop (docs/benchmarks.md,
    # the model benchmark).  False: the per-parameter loop (torch's default).
    fused: bool = True


@dataclass
class ScheduleConfig:
    """Linear warm-up then cosine decay, evaluated per optimizer step (``schedule.py``)."""

    warmup_epochs: float = 5.0
    min_lr_ratio: float = 0.0  # final lr = lr * min_lr_ratio
    warmup_start_ratio: float = 0.0  # lr at step 0 = lr * (warmup_start_ratio + (1 - ratio) / warmup_steps)
    # a warm-up (warmup_epochs > 0) lasts at least this many optimizer steps: the direct alignment's
    # motion reaches the untrained depth at full strength from the first step, and 4 warm-up steps
    # drove it to its lower bound for good (docs/decisions.md); 0 = no floor
    warmup_min_steps: int = 0


@dataclass
class LoopConfig:
    """The training loop."""

    epochs: int = 100
    max_steps: int = 0  # stop after this many optimizer steps (0 = run all epochs); the schedule still spans all epochs
    # stop once this many minutes of training have been spent (0 = no budget): the clock of the train
    # steps, evaluations and checkpoints excluded, kept in the checkpoint; the schedule still spans all epochs
    max_minutes: float = 0.0
    grad_accum_steps: int = 1
    mixed_precision: str = "auto"  # auto (bf16 on GPU, fp32 on CPU) | no | bf16 | fp16
    cpu: str = "auto"  # auto (CPU when no GPU or ACCELERATE_USE_CPU is set) | true | false
    seed: int = 0
    log_every: int = 10  # steps between console lines and MLflow train metrics
    max_consecutive_nonfinite: int = 20  # stop the run after this many skipped steps in a row
    find_unused_parameters: bool = False  # DDP; needed when an ablation leaves parameters unused
    progress_bar: bool = True  # tqdm on the main process
    # GPU speed knobs, off by default (both run on CPU too, where they gain nothing):
    channels_last: bool = False  # convolution weights (hence activations) in channels-last memory format
    compile: bool = False  # torch.compile of the model for training (evaluation runs it uncompiled)
    compile_backend: str = "inductor"  # torch.compile backend; eager / aot_eager only trace (debugging, tests)
    # A moving average of the weights (pipeline/train/ema.py), 0 = off: when on, every evaluation (in the
    # loop, jobs/evaluate.py, jobs/infer.py) and export uses the average, which the checkpoint carries
    ema_decay: float = 0.0


@dataclass
class EvalConfig:
    """Evaluation on the validation split: in the loop, and the defaults of ``jobs/evaluate.py``
    (``pipeline/train/evaluate.py`` is the one code path of both)."""

    every_steps: int = 1000  # 0 = only at the end
    every_minutes: float = 0.0  # also evaluate each time this many more minutes of training are spent (0 = off)
    at_start: bool = False  # also evaluate the untrained model before the first step (a fresh run only)
    at_end: bool = True
    max_batches: int = 0  # 0 = the whole validation split (exact); >0 evaluates a part (needs allow_partial)
    num_vis: int = 2  # validation samples rendered as six-camera mosaics each evaluation
    vis_error_max: float = 5.0  # metres; LiDAR |error| colour range [0, vis_error_max]
    # Depth caps D_max in metres, all computed in one pass: the first is logged under val/, each
    # other under val_<cap>m/ (e.g. [200, 80]: DDAD's Table I cap and Tables III/IV's).
    # [] = each sample's own D_max (its shard depth_range: 200 m DDAD, 80 m nuScenes), under val/.
    max_depths: list[float] = field(default_factory=list)
    min_depth: float = 0.1  # metres; LiDAR points at or below it are not evaluated
    flip: bool = False  # SurroundDepth's flip post-processing (a second, mirrored forward pass)
    # An evaluation that saw fewer samples than the manifests list (a missing or damaged shard,
    # or max_batches) is logged under val_partial/ and tags the run; with allow_partial false
    # the final evaluation then fails the run (after its last checkpoint is saved).
    allow_partial: bool = False
    # With train.ema_decay > 0: also evaluate the raw (un-averaged) weights in the loop, logged under
    # raw_weights/ (the average's under val/ as always); a second pass, not counted by train.max_minutes
    raw_weights_too: bool = False


@dataclass
class CheckpointConfig:
    every_steps: int = 1000  # 0 = only at the end
    keep_last: int = 3
    # "" = a new run (refuses an existing run folder) | auto (the run folder's newest intact checkpoint;
    # starts the folder if it does not exist) | path to a checkpoint folder
    resume: str = ""
    fork: bool = False  # the run folder is a copy of another run's: continue it in a new MLflow run


@dataclass
class TrackingConfig:
    enabled: bool = True
    tracking_uri: str = ""  # "" = MLFLOW_TRACKING_URI, else sqlite:///<runs_dir>/<job>/mlflow.db
    experiment: str = ""  # "" = semismd-<dataset> (one experiment per dataset)


@dataclass
class TrainConfig:
    """Everything a training run needs.  ``job`` and ``run`` name the run folder ``<runs_dir>/<job>/<run>``."""

    job: str = "nuscenes"
    run: str = ""  # "" = a UTC timestamp chosen on rank 0
    runs_dir: str = "runs"
    ablation: str = ""  # "" or a named ablation in jobs/configs/ablations/ (the paper's Tables III/IV)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    train: LoopConfig = field(default_factory=LoopConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)

    @property
    def experiment(self) -> str:
        """The MLflow experiment of this config's runs: ``tracking.experiment``, else semismd-<dataset>."""
        return self.tracking.experiment or f"semismd-{self.data.dataset}"

    def validate(self) -> "TrainConfig":
        _validate_trainer_sections(self)
        _validate_switches(self)
        return self


COMPILE_BACKENDS = ("inductor", "aot_eager", "eager", "cudagraphs")


def _check(cond: bool, key: str, message: str) -> None:
    if not cond:
        raise ConfigError(f"config key {key!r}: {message}")


def _validate_trainer_sections(cfg: TrainConfig) -> None:
    from pipeline.schema import CAMERA_RINGS

    _check(cfg.job != "" and "/" not in cfg.job, "job", f"must be a non-empty name without '/', got {cfg.job!r}")
    _check("/" not in cfg.run and cfg.run not in (".", ".."), "run", f"must be a plain name, got {cfg.run!r}")
    _check(cfg.data.dataset in CAMERA_RINGS, "data.dataset", f"must be one of {sorted(CAMERA_RINGS)}, got {cfg.data.dataset!r}")
    _check(cfg.data.batch_size >= 1, "data.batch_size", "must be >= 1")
    _check(cfg.data.val_batch_size >= 1, "data.val_batch_size", "must be >= 1")
    _check(cfg.data.num_workers >= 0, "data.num_workers", "must be >= 0")
    _check(cfg.data.val_num_workers >= 0, "data.val_num_workers", "must be >= 0")
    _check(cfg.data.shuffle_buffer >= 0, "data.shuffle_buffer", "must be >= 0")
    _check(cfg.data.prefetch_factor >= 1, "data.prefetch_factor", "must be >= 1")
    _check(cfg.optim.name in ("adam", "adamw"), "optim.name", f"must be adam or adamw, got {cfg.optim.name!r}")
    _check(cfg.optim.lr > 0, "optim.lr", f"must be > 0, got {cfg.optim.lr}")
    _check(cfg.optim.max_grad_norm >= 0, "optim.max_grad_norm", "must be >= 0 (0 = no clipping)")
    _check(all(0 <= b < 1 for b in cfg.optim.betas), "optim.betas", f"must be in [0, 1), got {cfg.optim.betas}")
    _check(cfg.schedule.warmup_epochs >= 0, "schedule.warmup_epochs", "must be >= 0")
    _check(0 <= cfg.schedule.min_lr_ratio <= 1, "schedule.min_lr_ratio", "must be in [0, 1]")
    _check(0 <= cfg.schedule.warmup_start_ratio <= 1, "schedule.warmup_start_ratio", "must be in [0, 1]")
    _check(cfg.schedule.warmup_min_steps >= 0, "schedule.warmup_min_steps", "must be >= 0")
    _check(cfg.train.epochs >= 1, "train.epochs", "must be >= 1")
    _check(cfg.schedule.warmup_epochs <= cfg.train.epochs, "schedule.warmup_epochs", "must not exceed train.epochs")
    _check(cfg.train.max_steps >= 0, "train.max_steps", "must be >= 0")
    _check(cfg.train.grad_accum_steps >= 1, "train.grad_accum_steps", "must be >= 1")
    _check(cfg.train.mixed_precision in ("auto", "no", "bf16", "fp16"), "train.mixed_precision",
           f"must be auto, no, bf16 or fp16, got {cfg.train.mixed_precision!r}")
    _check(cfg.train.cpu in ("auto", "true", "false"), "train.cpu", f"must be auto, true or false, got {cfg.train.cpu!r}")
    _check(cfg.train.log_every >= 1, "train.log_every", "must be >= 1")
    _check(cfg.train.max_consecutive_nonfinite >= 1, "train.max_consecutive_nonfinite", "must be >= 1")
    _check(cfg.eval.every_steps >= 0, "eval.every_steps", "must be >= 0")
    _check(cfg.eval.every_minutes >= 0, "eval.every_minutes", "must be >= 0 (0 = off)")
    _check(cfg.train.max_minutes >= 0, "train.max_minutes", "must be >= 0 (0 = no budget)")
    _check(0 <= cfg.train.ema_decay < 1, "train.ema_decay",
           f"must be in [0, 1) (0 = no weight average; 0.999 is usual), got {cfg.train.ema_decay}")
    _check(not cfg.eval.raw_weights_too or cfg.train.ema_decay > 0, "eval.raw_weights_too",
           "compares the raw weights with their average: it needs train.ema_decay > 0")
    _check(cfg.eval.max_batches >= 0, "eval.max_batches", "must be >= 0")
    _check(cfg.eval.num_vis >= 0, "eval.num_vis", "must be >= 0")
    _check(cfg.eval.vis_error_max > 0, "eval.vis_error_max", "must be > 0")
    _check(cfg.eval.min_depth > 0, "eval.min_depth", f"must be > 0, got {cfg.eval.min_depth}")
    _check(all(d > cfg.eval.min_depth for d in cfg.eval.max_depths), "eval.max_depths",
           f"every cap must exceed eval.min_depth ({cfg.eval.min_depth} m), got {cfg.eval.max_depths}")
    _check(len({f"{d:g}" for d in cfg.eval.max_depths}) == len(cfg.eval.max_depths), "eval.max_depths",
           f"caps must be distinct, got {cfg.eval.max_depths}")
    _check(not (cfg.eval.max_batches > 0 and cfg.eval.at_end and not cfg.eval.allow_partial), "eval.max_batches",
           f"{cfg.eval.max_batches} > 0 evaluates only part of the validation split, so the final evaluation "
           "would fail as partial: set eval.allow_partial=true as well (or eval.max_batches=0)")
    _check(cfg.checkpoint.every_steps >= 0, "checkpoint.every_steps", "must be >= 0")
    _check(cfg.checkpoint.keep_last >= 1, "checkpoint.keep_last", "must be >= 1")
    _check(not (cfg.checkpoint.resume == "auto" and cfg.run == ""), "run",
           "--resume auto needs the name of the run to continue (--run NAME)")
    _check(not cfg.checkpoint.fork or cfg.checkpoint.resume != "", "checkpoint.fork",
           "--fork continues a copied run folder: give --resume auto (or a checkpoint path) with it")
    _check(cfg.train.compile_backend in COMPILE_BACKENDS, "train.compile_backend",
           f"must be one of {COMPILE_BACKENDS}, got {cfg.train.compile_backend!r}")
    # Random MobileSAM weights would train the adapter and the semantic loss against noise
    # while looking like the paper's method: refuse instead of warning.
    _check(not (cfg.model.use_sam and cfg.model.sam_encoder == "mobilesam" and cfg.model.sam_checkpoint is None),
           "model.sam_checkpoint", "the 'mobilesam' semantic encoder needs MobileSAM's weights: the path of "
           "mobile_sam.pt (or model.use_sam=false for the paper's no-SAM ablation)")


def _validate_switches(cfg: TrainConfig) -> None:
    """Refuse switch combinations that cannot run, naming the keys to change (before anything is written)."""
    m, loss = cfg.model, cfg.loss
    _check(m.use_sam or not loss.use_semantic, "loss.use_semantic",
           "the semantic loss runs the frozen SAM encoder, which model.use_sam=false removes: set "
           "loss.use_semantic=false as well (the paper's no-SAM ablation turns off both; "
           "--ablation t3-1 / t3-2 do)")
    if m.depth_head == "monodepth2":
        _check(loss.num_scales <= 4, "loss.num_scales", f"the monodepth2 depth head has 4 scales, got {loss.num_scales}")
    else:
        _check(loss.num_scales <= 6, "loss.num_scales", f"the pyramid of a full-size map halves an image whose sides "
               f"are multiples of 32 at most 5 times (6 levels), got {loss.num_scales}")


ABLATIONS_DIR = Path(__file__).resolve().parents[2] / "jobs" / "configs" / "ablations"


def load_ablations(folder: str | os.PathLike = ABLATIONS_DIR) -> dict[str, dict]:
    """The named ablations, one YAML per name in ``folder``: name -> {"table", "row", "label",
    "set": nested config overrides}."""
    folder = Path(folder)
    out = {}
    for path in sorted(folder.glob("*.yaml")):
        try:
            entry = yaml.safe_load(path.read_text())
        except yaml.YAMLError as e:
            raise ConfigError(f"ablation {str(path)!r} is not valid YAML: {e}") from None
        if not isinstance(entry, dict) or not isinstance(entry.get("set"), dict):
            raise ConfigError(f"ablation {str(path)!r} needs a mapping 'set' of config keys")
        out[path.stem] = entry
    return out


def ablation_settings(name: str, folder: str | os.PathLike = ABLATIONS_DIR) -> dict:
    """The nested config overrides of ablation ``name`` (ConfigError naming the known ones if unknown)."""
    table = load_ablations(folder)
    if name not in table:
        raise ConfigError(f"config key 'ablation': unknown ablation {name!r}; known: {', '.join(table)} "
                          f"(the YAML files in {folder})")
    return table[name]["set"]


def check_weight_files(cfg: TrainConfig) -> None:
    """Raise ConfigError naming the key when a weight file the model will load does not exist.

    Separate from ``validate`` so shipped recipes validate on machines without the weights;
    the trainer calls it before it creates a run folder or an MLflow run."""
    for key, path in (("model.sam_checkpoint", cfg.model.sam_checkpoint), ("model.resnet_weights", cfg.model.resnet_weights)):
        if path is not None and not os.path.isfile(path):
            raise ConfigError(f"config key {key!r}: file {path!r} does not exist (paths are relative to the "
                              f"working directory, {os.getcwd()!r})")


# ----------------------------------------------------------------------------- dict <-> dataclass


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """``value`` (from YAML) as type ``tp``, or ConfigError naming ``key``."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"config key {key!r}: {value!r} matches none of {tp}")
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"config key {key!r}: must be one of {typing.get_args(tp)}, got {value!r}")
        return value
    if _is_dataclass_type(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"config key {key!r}: expected a mapping for section {tp.__name__}, got {value!r}")
        return from_dict(tp, value, prefix=key)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key {key!r}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"config key {key!r}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        inner = args[0] if args else Any
        out = [_coerce(v, inner, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"config key {key!r}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"config key {key!r}: expected true/false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise ConfigError(f"config key {key!r}: expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # YAML 1.1 reads "1e-4" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"config key {key!r}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, bool):  # a YAML `true` given to a string field such as train.cpu
            return "true" if value else "false"
        if isinstance(value, (str, int, float)):
            return str(value)
        raise ConfigError(f"config key {key!r}: expected a string, got {value!r}")
    if isinstance(tp, type):
        if isinstance(value, tp):
            return value
        raise ConfigError(f"config key {key!r}: expected {tp.__name__}, got {value!r}")
    return value


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def from_dict(cls: type, data: dict, prefix: str = "") -> Any:
    """Build dataclass ``cls`` from a nested dict; unknown keys raise ConfigError naming the dotted key."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"config section {prefix or '<root>'!r}: expected a mapping, got {data!r}")
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for k in data:
        if k not in names:
            full = f"{prefix}.{k}" if prefix else str(k)
            raise ConfigError(f"unknown config key {full!r} (known in {prefix or '<root>'}: {', '.join(sorted(names))})")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            full = f"{prefix}.{f.name}" if prefix else f.name
            kwargs[f.name] = _coerce(data[f.name], hints[f.name], full)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:  # the section's own __post_init__ validation
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(f"config section {prefix or '<root>'!r}: {e}") from e


def to_dict(obj: Any) -> Any:
    """Dataclass -> nested plain dict of YAML-safe values (tuples become lists)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): to_dict(v) for k, v in obj.items()}
    if isinstance(obj, Path):
        return str(obj)
    return obj


def flatten(cfg: Any) -> dict[str, str]:
    """Flat ``{"optim.lr": "0.0001", ...}``: the MLflow params of a run."""
    out: dict[str, str] = {}

    def walk(d: Any, prefix: str) -> None:
        if isinstance(d, dict):
            for k, v in d.items():
                walk(v, f"{prefix}.{k}" if prefix else k)
        else:
            out[prefix] = yaml.safe_dump(d, default_flow_style=True).strip().removesuffix("...").strip() if isinstance(d, list) else str(d)

    walk(to_dict(cfg), "")
    return out


def to_yaml(cfg: TrainConfig) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def save_yaml(cfg: TrainConfig, path: str | os.PathLike) -> None:
    """Write ``cfg`` as YAML atomically (temp file in the same folder, then os.replace)."""
    write_atomic(path, to_yaml(cfg))


# ----------------------------------------------------------------------------- overrides


def _set_dotted(tree: dict, key: str, value: Any) -> None:
    parts = key.split(".")
    if any(p == "" for p in parts):
        raise ConfigError(f"bad override key {key!r}")
    node = tree
    for p in parts[:-1]:
        nxt = node.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"override {key!r}: {p!r} is a value, not a section")
        node = nxt
    node[parts[-1]] = value


def _deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def parse_overrides(args: list[str]) -> dict:
    """``["--set", "optim.lr=2e-4", "--train.epochs", "3", "--eval.at_end=false"]`` -> nested dict.

    Anything that is not ``--set K=V``, ``--K=V`` or ``--K V`` with a dotted or
    plain key raises ConfigError.
    """
    tree: dict = {}
    i = 0
    while i < len(args):
        a = args[i]
        if a == "--set":
            if i + 1 >= len(args) or "=" not in args[i + 1]:
                raise ConfigError(f"--set needs KEY=VALUE, got {args[i + 1] if i + 1 < len(args) else 'nothing'!r}")
            k, v = args[i + 1].split("=", 1)
            i += 2
        elif a.startswith("--set="):
            k, v = a[len("--set="):].split("=", 1) if "=" in a[len("--set="):] else (None, None)
            if k is None:
                raise ConfigError(f"--set needs KEY=VALUE, got {a!r}")
            i += 1
        elif a.startswith("--") and len(a) > 2:
            body = a[2:]
            if "=" in body:
                k, v = body.split("=", 1)
                i += 1
            else:
                if i + 1 >= len(args):
                    raise ConfigError(f"flag {a!r} needs a value")
                k, v = body, args[i + 1]
                i += 2
        else:
            raise ConfigError(f"cannot parse override {a!r}: use --set KEY=VALUE or --KEY VALUE")
        _set_dotted(tree, k.strip(), yaml.safe_load(v) if v.strip() != "" else "")
    return tree


def load_config(recipe: str | os.PathLike | None = None, overrides: list[str] | dict | None = None,
                base: dict | None = None) -> TrainConfig:
    """Defaults <- ``base`` dict <- recipe YAML <- the named ablation's settings <- overrides; validated.

    ``overrides`` is either a list of command-line tokens (``parse_overrides``)
    or an already nested dict.  The ablation is named by the key ``ablation`` (in the
    recipe or the overrides; ``--ablation NAME`` on the command line).
    """
    tree: dict = dict(base or {})
    if recipe is not None:
        recipe = Path(recipe)
        try:
            loaded = yaml.safe_load(recipe.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config recipe {str(recipe)!r} does not exist") from None
        except yaml.YAMLError as e:
            raise ConfigError(f"config recipe {str(recipe)!r} is not valid YAML: {e}") from None
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise ConfigError(f"config recipe {str(recipe)!r}: top level must be a mapping")
        tree = _deep_merge(tree, loaded)
    over = {}
    if overrides:
        over = parse_overrides(list(overrides)) if isinstance(overrides, (list, tuple)) else overrides
    ablation = over.get("ablation", tree.get("ablation", ""))
    if ablation:
        if not isinstance(ablation, str):
            raise ConfigError(f"config key 'ablation': expected a name, got {ablation!r}")
        tree = _deep_merge(tree, ablation_settings(ablation))
    tree = _deep_merge(tree, over)
    try:
        cfg = from_dict(TrainConfig, tree)
    except ConfigError as e:
        where = f" (recipe {str(recipe)!r})" if recipe is not None else ""
        raise ConfigError(f"{e}{where}") from None
    return cfg.validate()
