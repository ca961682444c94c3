"""The training loop: one Accelerate loop from a CPU process to 8xH100 nodes.

``run(cfg) -> TrainResult`` is the whole job (the ``jobs/train_*.py`` scripts
only build the config).  The same code runs under ``python``, ``accelerate
launch`` with any config of ``jobs/configs/accelerate/`` (DDP or DeepSpeed
ZeRO-2), on CPU (gloo) or GPU (NCCL).

``run`` builds a ``Training`` (``_setup``: checks, run folder, model, resume,
MLflow) and calls ``Training.fit``, whose loop reads like its summary::

    while steps remain:
        train_step            (accum micro-batches, one optimizer step)
        stop on SIGTERM       (save a checkpoint at this step, exit 143)
        log / evaluate / save (each every N steps)
    final evaluation and save

Distributed invariants kept here:
* every rank runs the same collectives in the same order (one all-reduce per
  step carrying the non-finite flags, the loss and the stop requests; metric
  reduction each log interval; evaluation reduce; checkpoint save);
* every rank takes the same decisions: skip a step, stop on a signal, fail at
  start-up (an error found on any rank is raised on all of them);
* every rank sees the same number of batches (the loader guarantees it; the
  trainer checks it across ranks at start-up);
* only rank 0 writes run-level files and talks to MLflow; the MLflow run id
  is decided on rank 0 and broadcast.

Host synchronisation: the train step keeps its bookkeeping (loss sums,
non-finite flags) on the device and waits for it once per step, for the
decision that must precede the optimizer step (skip or apply, stop or go on).

Resume is exact on CPU: the learning rate is a pure function of the step, the
data position is (epoch = step // steps_per_epoch, then the first
``step - epoch_start`` steps' batches of that epoch are drawn and dropped; the
loader's order depends only on seed and epoch), and torch's global RNG is
re-seeded from (seed, step, rank) before every step, so nothing depends on
how many random numbers earlier code (e.g. DataLoader start-up) consumed.  The
weight average (``train.ema_decay``, ``pipeline/train/ema.py``) follows every
applied step, travels in the checkpoint, and is what every evaluation evaluates.
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
import itertools
import json
import math
import os
import signal
import sys
import tarfile
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import torch

from pipeline.loader import STAT_KEYS, LoaderConfig, batch_to_device, build_loader
from pipeline import storage
from pipeline.schema import CAMERA_RINGS
from pipeline.fileio import write_atomic
from pipeline.train.checkpoint import CheckpointError, CheckpointManager, CheckpointSpaceError
from pipeline.train.ema import EMA_FILE, WeightAverage
from pipeline.train.config import ConfigError, OptimConfig, TrainConfig, check_weight_files, flatten, to_yaml
from pipeline.train.errors import DataError, UserError
from pipeline.train.evaluate import EvalSpec, PartialEvaluationError, check_complete, evaluate, publish
from pipeline.train.run_folder import RunPlan, plan_run, write_record
from pipeline.train.schedule import build_schedule, set_lr
from pipeline.train.tracking import Tracker, local_artifact_root, resolve_tracking_uri
from pipeline.writer import ManifestError, read_manifest, split_member_name
from semismd.geometry import odometry_motion
from semismd.losses import LOSS_NAMES, SemiSMDLoss
from semismd.metrics import pose_errors
from semismd.model import SemiSMD, image_size_problem

# pose/*: the predicted ego motion against the batch's odometry (training pairs, train mode)
POSE_KEYS = ("pose/trans_err_m", "pose/rot_err_deg")
LOG_KEYS = ("total",) + LOSS_NAMES + tuple(f"weight/{n}" for n in LOSS_NAMES) + POSE_KEYS
# Config keys that say how a launch starts, not what the run is: not MLflow params, never "changed".
LAUNCH_KEYS = ("checkpoint.resume", "checkpoint.fork")


class MissingShardsError(FileNotFoundError):
    """A split's shard folder has no manifest.json.  ``split`` and ``path`` name it."""

    def __init__(self, split: str, path: Path):
        self.split = split
        self.path = path
        super().__init__(f"no {split} shards at {str(path)!r} (no manifest.json); build them first with "
                         f"jobs/build_shards.py (the job script prints the exact command)")


# Errors the user fixes: exit code 2 with one line, no traceback (job_main).
USER_ERRORS = (UserError, ConfigError, MissingShardsError, ManifestError, PartialEvaluationError)


class NonFiniteError(RuntimeError):
    pass


class RunKilled(BaseException):
    """A second SIGTERM before the first was acted on: stop at once, without a checkpoint (MLflow KILLED)."""


class _Stopped(Exception):
    """Raised by ``Training`` once the checkpoint of a SIGTERM has been saved."""

    def __init__(self, signum: int):
        self.signum = signum
        super().__init__(f"signal {signum}")


@dataclass
class TrainResult:
    """What a finished ``run`` reports (the same on every rank, except ``eval`` vis paths)."""

    run_dir: Path
    status: str  # FINISHED, or KILLED when a SIGTERM stopped the run after saving a checkpoint
    step: int
    epoch: int
    samples_seen: int
    steps_per_epoch: int
    total_steps: int
    mlflow_run_id: str | None
    tracking_uri: str | None
    losses: list[float] = field(default_factory=list)  # total loss per step of this call, mean over ranks
    eval_metrics: dict[str, float] = field(default_factory=dict)
    nonfinite_skipped: int = 0
    checkpoints: list[Path] = field(default_factory=list)
    resumed_from: Path | None = None
    param_digest: str = ""  # sha256 of this rank's final trainable parameters (equal on all ranks under DDP)
    signal: int | None = None  # the signal that stopped the run (status KILLED)


# ----------------------------------------------------------------------------- accelerator


def _want_cpu(cfg: TrainConfig) -> bool:
    if cfg.train.cpu == "true":
        return True
    if cfg.train.cpu == "false":
        return False
    env = os.environ.get("ACCELERATE_USE_CPU", "").lower() in ("1", "true", "yes")
    return env or not torch.cuda.is_available()


def _mixed_precision(cfg: TrainConfig, cpu: bool) -> str:
    if cfg.train.mixed_precision != "auto":
        return cfg.train.mixed_precision
    if cpu:
        return "no"
    return "bf16" if torch.cuda.is_bf16_supported() else "fp16"


def make_optimizer(cfg: OptimConfig, params: list[torch.nn.Parameter]) -> torch.optim.Optimizer:
    """The optimizer ``cfg`` names (Adam or AdamW), over ``params``."""
    opt_cls = torch.optim.Adam if cfg.name == "adam" else torch.optim.AdamW
    return opt_cls(params, lr=cfg.lr, betas=tuple(cfg.betas), eps=cfg.eps, weight_decay=cfg.weight_decay,
                   fused=cfg.fused)


def fill_deepspeed_auto(ds_config: dict, cfg: TrainConfig) -> dict:
    """A copy of a DeepSpeed config with the "auto" fields taken from ``cfg``:
    micro batch = data.batch_size, gradient accumulation = train.grad_accum_steps,
    clipping = optim.max_grad_norm.  A concrete value that disagrees with ``cfg`` is an error."""
    out = copy.deepcopy(ds_config)
    wanted = {
        "train_micro_batch_size_per_gpu": cfg.data.batch_size,
        "gradient_accumulation_steps": cfg.train.grad_accum_steps,
        "gradient_clipping": float(cfg.optim.max_grad_norm),
    }
    for key, value in wanted.items():
        have = out.get(key, "auto")
        if have == "auto":
            out[key] = value
        elif have != value:
            raise ValueError(f"DeepSpeed config {key}={have!r} disagrees with the training config's {value!r} "
                             f"(set it to \"auto\" in the JSON or change the training config)")
    if out.get("train_batch_size", "auto") == "auto":
        out.pop("train_batch_size", None)  # DeepSpeed derives it from micro batch x accumulation x world size
    return out


def make_accelerator(cfg: TrainConfig):
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    cpu = _want_cpu(cfg)
    acc = Accelerator(
        cpu=cpu,
        mixed_precision=_mixed_precision(cfg, cpu),
        gradient_accumulation_steps=cfg.train.grad_accum_steps,
        # Without a photometric loss, or with the odometry's motion in it, nothing trains the pose net: DDP
        # must then be told its parameters go unused.
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=cfg.train.find_unused_parameters or not (
            cfg.loss.use_reprojection or cfg.loss.use_semantic) or cfg.loss.motion == "odometry")],
        step_scheduler_with_optimizer=False,
        # torch.compile through accelerate (after the DDP wrap, as accelerate orders it); "no" is explicit
        # so that a launch config's dynamo setting cannot switch it on behind the training config's back
        dynamo_backend=cfg.train.compile_backend if cfg.train.compile else "no",
    )
    if acc.distributed_type.value == "DEEPSPEED":
        plugin = acc.state.deepspeed_plugin
        filled = fill_deepspeed_auto(plugin.deepspeed_config, cfg)
        plugin.deepspeed_config.clear()
        plugin.deepspeed_config.update(filled)
    return acc


def _reset_accelerate_state() -> None:
    """Let a later ``run`` in the same process build a fresh Accelerator (tests call run() repeatedly);
    the process group, if any, is kept."""
    from accelerate.state import AcceleratorState, GradientState

    AcceleratorState._reset_state(reset_partial_state=False)
    GradientState._reset_state()


# ----------------------------------------------------------------------------- signals


class StopSignal:
    """SIGTERM (what SLURM and Kubernetes send before a kill) as a request to stop at the next step
    boundary: the handler only records it; the train step's all-reduce carries it to every rank, so
    all ranks save the same step and exit.  A second SIGTERM before that raises ``RunKilled`` at once.

    Installed only in the main thread (Python signal handlers run there and nowhere else)."""

    def __init__(self):
        self.signum: int | None = None
        self.acting = False  # the stop is being carried out: further signals are ignored
        self._previous = None
        self._installed = False

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def _handler(self, signum, frame):
        if self.acting:
            return
        if self.signum is not None:
            raise RunKilled(f"second signal {signum} before the first was acted on")
        self.signum = signum

    def __enter__(self) -> "StopSignal":
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGTERM, self._handler)
            self._installed = True
        return self

    def __exit__(self, *exc) -> None:
        if self._installed:
            signal.signal(signal.SIGTERM, self._previous)
            self._installed = False


@contextlib.contextmanager
def sigterm_deferred():
    """Block SIGTERM in this thread for the block; one that arrives meanwhile is delivered at its end.

    Around what forks DataLoader workers: they inherit the blocked mask, so the SIGTERM that SLURM
    sends to every process of the job does not kill them (a dead worker makes torch's SIGCHLD
    handler raise in the main process at an arbitrary point of a step, before any checkpoint).
    The workers still end through the loader's shutdown, or when the main process dies (torch's
    worker watchdog).  Also around evaluation, which the signal would otherwise cut short."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


# ----------------------------------------------------------------------------- collectives


def _broadcast(acc, obj):
    if acc.num_processes == 1:
        return obj
    from accelerate.utils import broadcast_object_list

    holder = [obj]
    broadcast_object_list(holder, from_process=0)
    return holder[0]


def _agreed(acc, fn, *, main_only: bool = False):
    """``fn()`` on every rank (or rank 0 only, its value broadcast); a user error on any rank is raised on
    every rank (so none is left waiting in a collective).  Collective."""
    value, err = None, None
    if acc.is_main_process or not main_only:
        try:
            value = fn()
        except USER_ERRORS as e:
            err = e
    if acc.num_processes > 1:
        from accelerate.utils import gather_object

        errors = gather_object([None if err is None else str(err)])
        first = next(((r, m) for r, m in enumerate(errors) if m is not None), None)
        if first is not None and err is None:
            raise UserError(first[1] if main_only else f"rank {first[0]}: {first[1]}")
        if main_only:
            value = _broadcast(acc, value)
    if err is not None:
        raise err
    return value


def _min_over_ranks(acc, t: torch.Tensor) -> torch.Tensor:
    import torch.distributed as dist

    t = t.clone()
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return t


# ----------------------------------------------------------------------------- checks before anything is written


def _check_shards(split: str, path: str) -> None:
    if not storage.exists(storage.join(path, "manifest.json")):
        raise MissingShardsError(split, path)


def shard_image_size(shard_dir: str | os.PathLike) -> tuple[int, int]:
    """(H, W) of a shard set's images, from the JSON metadata of its first readable sample (a folder or
    an object-storage prefix: only the start of one shard is read)."""
    shard_dir = str(shard_dir)
    manifest = read_manifest(shard_dir)
    problems = []
    for entry in manifest["shards"]:
        if entry["samples"] == 0:
            continue
        path = storage.join(shard_dir, entry["name"])
        try:
            with storage.open_stream(path) as stream, tarfile.open(fileobj=stream, mode="r|") as tar:
                for member in tar:
                    if member.isfile() and split_member_name(member.name)[1] == "json":  # not <key>.crc.json
                        h, w = json.load(tar.extractfile(member))["image_size"]
                        return int(h), int(w)
        except (OSError, tarfile.TarError, ValueError, KeyError, TypeError) as e:
            problems.append(f"{path}: {e}")
    raise DataError(f"no readable sample metadata in the shards of {str(shard_dir)!r}"
                    + (f" ({'; '.join(problems)})" if problems else "") + "; check them with "
                    f"python jobs/build_shards.py verify {shard_dir}")


def _check_image_size(split: str, path: Path) -> None:
    h, w = shard_image_size(path)
    problem = image_size_problem(h, w)
    if problem:
        raise DataError(f"the {split} shards in {str(path)!r} hold an {problem}: rebuild them with --height/--width")


def _build_loader_checked(cfg: TrainConfig, split: str, path: Path, train: bool, on_gpu: bool, rank: int, world: int):
    try:
        return build_loader(_loader_cfg(cfg, path, train, on_gpu), rank=rank, world_size=world)
    except ManifestError:
        raise
    except ValueError as e:  # an incomplete build, an empty shard list, too few shards for ranks x workers
        raise DataError(f"{split} shards: {e}") from None


# ----------------------------------------------------------------------------- small pieces


def eta_seconds(steps_left: int, steps_done: int, wall_s: float, train_s: float,
                budget_left_s: float | None) -> float:
    """Wall seconds until the run stops, at this run's pace so far: the sooner of the step schedule's end
    (``steps_left`` at ``wall_s / steps_done`` each) and, when ``train.max_minutes`` is set, its budget
    (``budget_left_s`` seconds of the training clock, which counts only train steps, turned into wall
    seconds by this run's ratio ``wall_s / train_s``: evaluations and checkpoints take wall time the
    budget does not count).  ``budget_left_s`` None: no budget.  NaN before the first step."""
    if steps_done <= 0:
        return math.nan
    eta = steps_left * wall_s / steps_done
    if budget_left_s is not None and train_s > 0:
        eta = min(eta, max(budget_left_s, 0.0) * wall_s / train_s)
    return eta


def _fmt_eta(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(seconds)
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


class _Console:
    """Console lines and a tqdm bar on the main process only."""

    def __init__(self, enabled: bool, bar: bool, total: int, initial: int):
        self.enabled = enabled
        self.bar = None
        if enabled and bar and sys.stderr.isatty():  # a bar in a log file is noise; the lines say it all
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True, file=sys.stderr,
                            mininterval=1.0)

    def line(self, text: str) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.write(text)
        else:
            print(text, flush=True)

    def update(self, n: int = 1) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _loader_cfg(cfg: TrainConfig, path: str, train: bool, on_gpu: bool) -> LoaderConfig:
    d = cfg.data
    return LoaderConfig(
        shards=str(path),
        cache_dir=d.cache_dir or None,
        batch_size=d.batch_size if train else d.val_batch_size,
        num_workers=d.num_workers if train else d.val_num_workers,
        seed=cfg.train.seed,
        shuffle_buffer=d.shuffle_buffer,
        augment=d.augment and train,
        train=train,
        jitter=d.jitter,
        prefetch_factor=d.prefetch_factor,
        pin_memory=d.pin_memory and on_gpu,
    )


def _step_seed(seed: int, step: int, rank: int) -> int:
    return (seed * 1_000_003 + step * 4099 + rank) % (2**63 - 1)


def _to_channels_last(model: torch.nn.Module) -> None:
    """Convolution weights in channels-last memory format (the convolutions' outputs follow them).
    ``Module.to(memory_format=...)`` cannot be used: it also converts the STST's 5-D position codes."""
    for m in model.modules():
        if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)):
            m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last)


def param_digest(model: torch.nn.Module) -> str:
    """sha256 over the bytes of every trainable parameter, in ``named_parameters`` order."""
    import hashlib

    h = hashlib.sha256()
    for name, p in model.named_parameters():
        if p.requires_grad:
            h.update(name.encode())
            h.update(p.detach().float().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _check_depth_range(batch: dict, cfg, console) -> None:
    """Warn when the shards' depth range (used by the losses and metrics) is not the model's output range."""
    dr = batch["depth_range"]
    lo, hi = float(dr[:, 0].min()), float(dr[:, 1].max())
    if abs(hi - cfg.model.max_depth) > 1e-6 or lo < cfg.model.min_depth - 1e-6:
        console.line(f"warning: the shards' depth range is [{lo:g}, {hi:g}] m but the model outputs "
                     f"[{cfg.model.min_depth:g}, {cfg.model.max_depth:g}] m (model.min_depth / model.max_depth)")


# ----------------------------------------------------------------------------- the run


@dataclass
class TrainState:
    """The counters a checkpoint carries (``train_state.json``) besides the weights and RNG."""

    step: int = 0  # optimizer steps taken
    epoch: int = 0
    samples_seen: int = 0  # over all ranks
    nonfinite_total: int = 0
    consecutive_nonfinite: int = 0
    mlflow_run_id: str | None = None
    tracking_uri: str | None = None
    train_seconds: float = 0.0  # time spent in train steps (train.max_minutes, eval.every_minutes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def update(self, saved: dict) -> None:
        for f in dataclasses.fields(self):
            if f.name in saved:
                setattr(self, f.name, saved[f.name])


@dataclass
class StepOutcome:
    """What one train step did, as every rank agreed: ``loss`` (mean over micro-batches and ranks, NaN when
    skipped), ``skipped`` (a non-finite loss or gradient: no update), ``stop`` (some rank got SIGTERM),
    ``budget_spent`` (some rank's clock passed train.max_minutes), ``eval_due`` (some rank's clock passed
    the next eval.every_minutes mark)."""

    loss: float
    skipped: bool
    stop: bool
    lr: float
    budget_spent: bool = False
    eval_due: bool = False


class _Window:
    """One log interval's loss sums and counts (on the device: no host sync per micro-step) and timers."""

    def __init__(self, device: torch.device):
        n = len(LOG_KEYS)
        self.sums = torch.zeros(n, dtype=torch.float64, device=device)
        self.counts = torch.zeros(n, dtype=torch.float64, device=device)
        self.steps = 0
        self.data_time = 0.0
        self.compute_time = 0.0
        self.grad_norm_max = 0.0
        self.t0 = time.perf_counter()

    def add(self, terms: dict) -> None:
        """Add one micro-batch's loss terms; a term absent or non-finite is not counted.  Only device
        operations (a Python-list mask would be a host-to-device copy, which waits for the device)."""
        for i, k in enumerate(LOG_KEYS):
            v = terms.get(k)
            if torch.is_tensor(v) and v.numel() == 1:
                v = v.detach().reshape(()).to(self.sums)
                ok = torch.isfinite(v)
                self.sums[i] += torch.where(ok, v, 0.0)
                self.counts[i] += ok.to(self.counts)


def _pose_terms(outputs: dict, batch: dict) -> dict:
    """The batch's mean ego-motion error (metres, degrees) against its odometry, detached, on the device."""
    T_pred = outputs.get("T_src_tgt")
    if T_pred is None:
        return {}
    err = pose_errors(T_pred.detach().double(), odometry_motion(batch["T_world_ego"]))
    return {k: err[k.split("/")[1]].mean() for k in POSE_KEYS}


class Training:
    """One training run: its state (model, optimizer, loaders, tracker, step counters), the train step
    and the periodic actions.  Built by ``_setup``; ``fit`` is the loop.  Methods that say "collective"
    run on every rank in the same order."""

    def __init__(self, *, cfg: TrainConfig, acc, stop: StopSignal, plan: RunPlan, train_loader, val_loader,
                 steps_per_epoch: int, total_steps: int, stop_step: int, schedule, model, core, optimizer, loss_fn,
                 sam, ckpt: CheckpointManager, tracker: Tracker, state: TrainState, result: TrainResult,
                 ema: WeightAverage | None = None):
        self.cfg, self.acc, self.stop, self.plan = cfg, acc, stop, plan
        self.run_dir, self.resume_from = plan.run_dir, plan.resume_from
        self.cameras = list(CAMERA_RINGS[cfg.data.dataset])
        self.train_loader, self.val_loader = train_loader, val_loader  # val_loader None: no evaluation
        self.steps_per_epoch, self.total_steps, self.stop_step = steps_per_epoch, total_steps, stop_step
        self.schedule = schedule  # lr = schedule(step)
        self.model = model  # prepared (DDP / DeepSpeed / compiled): the training forward
        self.core = core  # the plain SemiSMD module: evaluation, SAM features, parameter digest
        self.optimizer, self.loss_fn, self.sam = optimizer, loss_fn, sam
        self.ema = ema  # the weight average (train.ema_decay), or None; what every evaluation evaluates
        self.ckpt, self.tracker = ckpt, tracker
        self.state, self.result = state, result  # step counters (checkpointed); what run() returns
        self.config_yaml = to_yaml(cfg)
        self.console = _Console(False, False, 0, 0)  # the real one once the MLflow run is open
        self.rank, self.world = acc.process_index, acc.num_processes
        self.main = acc.is_main_process
        self.device = acc.device
        self.is_deepspeed = acc.distributed_type.value == "DEEPSPEED"
        self.accum = cfg.train.grad_accum_steps
        self.per_step_samples = cfg.data.batch_size * self.accum * self.world
        self.max_norm = cfg.optim.max_grad_norm if cfg.optim.max_grad_norm > 0 else float("inf")
        self.params = [p for p in model.parameters() if p.requires_grad]
        self.window = _Window(self.device)
        # [translation m, rotation deg, micro-batches] summed since the last evaluation (training pairs)
        self.pose_since_eval = torch.zeros(3, dtype=torch.float64, device=self.device)
        self.last_saved = state.step if plan.resume_from is not None else None
        self.run_t0, self.run_step0 = time.perf_counter(), state.step
        self.run_train_s0 = state.train_seconds  # the training clock at this run's start (a resume's is not 0)
        self.range_checked = False
        self.last_lr = schedule(state.step)
        every = cfg.eval.every_minutes * 60.0
        # the next mark of the training clock at which to evaluate (marks already passed before a resume are done)
        self.next_eval_s = (math.floor(state.train_seconds / every) + 1) * every if every > 0 else math.inf

    # -- the loop ----------------------------------------------------------------------------------

    def fit(self) -> None:
        """Train from the current step to ``stop_step``, then evaluate and save.  Raises ``_Stopped`` after
        saving when a SIGTERM arrived.  Collective."""
        if self.cfg.eval.at_start and self.state.step == 0 and self.val_loader is not None:
            with sigterm_deferred():
                self._evaluate(0)
        while self.state.step < self.stop_step:
            batches = self._epoch_batches()
            epoch_end = (self.state.epoch + 1) * self.steps_per_epoch
            while self.state.step < min(epoch_end, self.stop_step):
                outcome = self.train_step(batches)
                self._account(outcome)
                step = self.state.step
                if outcome.stop:
                    self._stop(step)
                if outcome.budget_spent:  # every rank agreed: this step is the last
                    self.stop_step = step
                    if self.main:
                        self.console.line(f"train.max_minutes={self.cfg.train.max_minutes:g} spent at step {step}")
                if step % self.cfg.train.log_every == 0 or step == self.stop_step:
                    self._log(step, outcome.lr)
                if outcome.eval_due:
                    every = self.cfg.eval.every_minutes * 60.0
                    self.next_eval_s = (math.floor(self.state.train_seconds / every) + 1) * every
                if ((outcome.eval_due and step < self.stop_step) or self._due(self.cfg.eval.every_steps, step)) \
                        and self.val_loader is not None:
                    with sigterm_deferred():
                        self._evaluate(step)
                if self._due(self.cfg.checkpoint.every_steps, step):
                    self._save(step)
            del batches
        step = self.state.step
        if self._any_rank(self.stop.requested):  # before the final evaluation, which may be long
            self._stop(step)
        final_eval = None
        if self.val_loader is not None and self.cfg.eval.at_end:
            with sigterm_deferred():
                final_eval = self._evaluate(step)
        if self.last_saved != step:
            self._save(step)
        if final_eval is not None:  # after the save: a partial final evaluation fails the run, loses nothing
            check_complete(final_eval, self.cfg.eval.allow_partial)

    def close_loaders(self) -> None:
        """End every DataLoader worker of this run now (the loop's iterator may still be held by a
        traceback).  Called on every way out of ``_train``."""
        for loader in (self.train_loader, self.val_loader):
            if loader is not None:
                loader.close()

    def _due(self, every: int, step: int) -> bool:
        return bool(every) and step % every == 0 and step < self.stop_step

    def _epoch_batches(self):
        """An iterator over this epoch's micro-batches, positioned at the current step (on resume the
        epoch's earlier batches are drawn and dropped: the loader's order depends on seed and epoch only)."""
        self.state.epoch = self.state.step // self.steps_per_epoch
        self.train_loader.set_epoch(self.state.epoch)
        it = iter(self.train_loader)
        with sigterm_deferred():  # the loader's workers fork at its first batch
            first = next(it)
        it = itertools.chain([first], it)
        for _ in range((self.state.step - self.state.epoch * self.steps_per_epoch) * self.accum):
            next(it)
        return it

    # -- one step ----------------------------------------------------------------------------------

    def train_step(self, batches) -> StepOutcome:
        """One optimizer step over ``accum`` micro-batches.  The ranks agree on the outcome through one
        all-reduce, and the host waits for the device once, for that decision.  Collective."""
        step = self.state.step
        t_step = time.perf_counter()
        torch.manual_seed(_step_seed(self.cfg.train.seed, step, self.rank))
        lr = self.last_lr = self.schedule(step)
        set_lr(self.optimizer, lr)
        nonfinite = torch.zeros((), dtype=torch.float64, device=self.device)  # micro-batches with a bad loss
        loss_sum = torch.zeros((), dtype=torch.float64, device=self.device)
        norm = None
        ds_bad = False
        for _ in range(self.accum):
            t_data = time.perf_counter()
            batch = next(batches)
            if not self.range_checked and self.main:
                _check_depth_range(batch, self.cfg, self.console)
                self.range_checked = True
            batch = batch_to_device(batch, self.device)
            t_compute = time.perf_counter()
            self.window.data_time += t_compute - t_data
            with self.acc.accumulate(self.model):
                outputs = self.model(batch["images"], batch["K"], batch["E"], ego_body=batch.get("occ"))
                with self.acc.autocast():
                    total, terms = self.loss_fn(outputs, batch, self.sam, step=step)
                pose_terms = _pose_terms(outputs, batch)
                if pose_terms:
                    terms = {**terms, **pose_terms}
                    self.pose_since_eval += torch.stack([pose_terms[k].to(self.pose_since_eval) for k in POSE_KEYS]
                                                        + [self.pose_since_eval.new_ones(())])
                finite = torch.isfinite(total.detach())
                nonfinite += (~finite).double()
                loss_sum += torch.where(finite, total.detach().double(), 0.0)
                self.window.add(terms)
                if self.is_deepspeed:
                    # DeepSpeed steps inside backward, so a bad loss must never reach it: the ranks agree
                    # before every backward (a host sync per micro-batch, on this path only).
                    ds_bad = ds_bad or self._any_rank(not bool(finite))
                    if not ds_bad:
                        self.acc.backward(total)
                else:
                    # DDP needs the backward on every rank even for a bad loss (its reducer expects it);
                    # the NaN gradients are dropped by zero_grad below.
                    self.acc.backward(total)
                if self.acc.sync_gradients and not ds_bad:
                    norm = self.acc.clip_grad_norm_(self.params, self.max_norm)  # None under DeepSpeed before its 1st step
            self.window.compute_time += time.perf_counter() - t_compute
        # One all-reduce: [bad micro-batches, loss sum, ranks asking to stop, non-finite gradient norm].
        # DDP all-reduced the gradients, so the norm is the same on every rank; it is reduced all the same
        # so that the decision provably is.
        norm_t = (torch.as_tensor(norm, dtype=torch.float64, device=self.device).reshape(())
                  if norm is not None else torch.zeros((), dtype=torch.float64, device=self.device))
        stop = loss_sum.new_full((), 1.0 if self.stop.requested else 0.0)  # a fill, not a host-to-device copy
        # The training clock: each rank's own; a mark passed on any rank counts for all (the sums below).
        clock = self.state.train_seconds + (time.perf_counter() - t_step)
        budget = self.cfg.train.max_minutes * 60.0
        spent = loss_sum.new_full((), 1.0 if (budget > 0 and clock >= budget) else 0.0)
        due = loss_sum.new_full((), 1.0 if clock >= self.next_eval_s else 0.0)
        probe = torch.stack([nonfinite, loss_sum, stop, (~torch.isfinite(norm_t)).double(), spent, due])
        if self.world > 1:
            probe = self.acc.reduce(probe, reduction="sum")
        bad_loss, loss, stops, bad_norm, spent, due, norm_v = torch.cat([probe, norm_t.reshape(1)]).tolist()  # the host sync
        skipped = ds_bad or bad_loss > 0 or (bad_norm > 0 and not self.is_deepspeed)
        if self.is_deepspeed:
            self.optimizer.step()  # a no-op: DeepSpeed stepped inside backward
        elif self.acc.scaler is not None:  # fp16 (GPU): clipping has unscaled the gradients
            if skipped:
                self.acc.scaler.update()  # no update, but the GradScaler must end its step (and lowers the scale)
            else:
                self.optimizer.step()  # the GradScaler skips an overflowing update itself
                skipped = self.acc.optimizer_step_was_skipped
        elif not skipped:
            self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        if self.ema is not None and not skipped:
            self.ema.update(self.core)
        if not skipped and math.isfinite(norm_v):
            self.window.grad_norm_max = max(self.window.grad_norm_max, norm_v)
        self.state.train_seconds += time.perf_counter() - t_step
        return StepOutcome(loss=float("nan") if skipped else loss / self.world / self.accum, skipped=skipped,
                           stop=stops > 0, lr=lr, budget_spent=spent > 0, eval_due=due > 0)

    def _account(self, outcome: StepOutcome) -> None:
        """Advance the counters after a step; count skipped steps and stop after too many in a row."""
        st = self.state
        step = st.step
        if outcome.skipped:
            st.nonfinite_total += 1
            st.consecutive_nonfinite += 1
            if self.main:
                self.console.line(f"step {step}: non-finite loss or gradient, step skipped "
                                  f"({st.consecutive_nonfinite} in a row, {st.nonfinite_total} in total)")
            self.tracker.log_metrics({"train/nonfinite_skipped": st.nonfinite_total}, step)
            if st.consecutive_nonfinite >= self.cfg.train.max_consecutive_nonfinite:
                raise NonFiniteError(
                    f"{st.consecutive_nonfinite} consecutive steps had a non-finite loss or gradient "
                    f"(last at step {step}, lr {outcome.lr:.3g}); stopping. Lower optim.lr, check the data "
                    f"(loader stats), or raise train.max_consecutive_nonfinite")
        else:
            st.consecutive_nonfinite = 0
        self.result.losses.append(outcome.loss)
        st.step = step + 1
        st.samples_seen += self.per_step_samples
        self.window.steps += 1
        self.console.update()

    def _any_rank(self, flag: bool) -> bool:
        """Whether ``flag`` is true on any rank.  Collective (one all-reduce and a host sync)."""
        t = torch.full((), 1.0 if flag else 0.0, device=self.device)
        if self.world > 1:
            t = self.acc.reduce(t, reduction="sum")
        return bool(t.item() > 0)

    # -- the periodic actions ----------------------------------------------------------------------

    def _log(self, step: int, lr: float) -> None:
        """Reduce the interval's loss sums and loader counters over ranks (one collective); rank 0 logs
        them to MLflow (held until the next checkpoint, tracking.py) and prints the console line."""
        w = self.window
        self.window = _Window(self.device)
        stats = torch.tensor([float(self.train_loader.stats_total.get(k, 0)) for k in STAT_KEYS], dtype=torch.float64)
        times = torch.tensor([w.data_time, w.compute_time], dtype=torch.float64)
        vec = torch.cat([w.sums, w.counts, stats.to(self.device), times.to(self.device)])
        if self.world > 1:
            vec = self.acc.reduce(vec, reduction="sum")
        vec = vec.cpu()
        if not self.main:
            return
        n = len(LOG_KEYS)
        sums, counts = vec[:n], vec[n:2 * n]
        stat_vals = vec[2 * n:2 * n + len(STAT_KEYS)]
        data_t, compute_t = (vec[-2:] / self.world).tolist()
        elapsed = time.perf_counter() - w.t0
        steps = max(1, w.steps)
        sps = steps * self.per_step_samples / max(elapsed, 1e-9)
        st = self.state
        budget = self.cfg.train.max_minutes * 60.0
        eta = eta_seconds(self.stop_step - step, step - self.run_step0, time.perf_counter() - self.run_t0,
                          st.train_seconds - self.run_train_s0, budget - st.train_seconds if budget > 0 else None)
        metrics = {"train/lr": lr, "train/samples_per_s": sps, "train/data_time_s": data_t / steps,
                   "train/compute_time_s": compute_t / steps, "train/epoch": st.epoch,
                   "train/samples_seen": st.samples_seen, "train/nonfinite_skipped": st.nonfinite_total,
                   "train/grad_norm_max": w.grad_norm_max}
        for i, k in enumerate(LOG_KEYS):
            if counts[i] > 0:
                metrics[f"train/{'loss' if k == 'total' else k}"] = float(sums[i] / counts[i])
        for k, v in zip(STAT_KEYS, stat_vals.tolist()):
            metrics[f"data/{k}"] = v
        self.tracker.log_metrics(metrics, step)
        losses = " ".join(f"{k} {metrics[f'train/{k}']:.4f}" for k in LOSS_NAMES if f"train/{k}" in metrics)
        self.console.line(f"step {step}/{self.stop_step} | epoch {st.epoch} | {sps:.2f} samples/s | "
                          f"data {data_t / steps:.3f}s compute {compute_t / steps:.3f}s | lr {lr:.3e} | "
                          f"loss {metrics.get('train/loss', float('nan')):.4f} {losses} | ETA {_fmt_eta(eta)}")

    def _evaluate(self, step: int):
        """Evaluate on the validation shards through the one evaluation path (pipeline/train/evaluate.py,
        shared with jobs/evaluate.py); rank 0 writes eval/step-*.json and .md and logs the metrics.
        Returns the ``EvalResult``.  Collective."""
        acc, cfg = self.acc, self.cfg
        self._buffers_from_rank0()
        spec = EvalSpec.from_config(cfg)
        raw = None
        if self.ema is not None and cfg.eval.raw_weights_too:  # the same pass over the raw weights, no mosaics
            raw = evaluate(self.core, self.val_loader, acc, spec, step=step, autocast=acc.autocast,
                           progress=cfg.train.progress_bar).metrics
        with self.ema.applied(self.core) if self.ema is not None else contextlib.nullcontext():
            res = evaluate(self.core, self.val_loader, acc, spec, step=step, vis_dir=self.run_dir / "vis",
                           autocast=acc.autocast, progress=cfg.train.progress_bar)
        self.result.eval_metrics = res.metrics
        pose = self.pose_since_eval
        if self.world > 1:
            pose = acc.reduce(pose, reduction="sum")
        t_m, r_deg, n = pose.tolist()
        self.pose_since_eval = torch.zeros_like(self.pose_since_eval)
        train_pose = ({"trans_err_m": t_m / n, "rot_err_deg": r_deg / n, "batches": int(n)} if n else None)
        if acc.is_main_process:
            self.console.line(res.summary() + (f" (the weight average, {self.ema.updates} updates)"
                                               if self.ema is not None else ""))
            if raw is not None:
                self.console.line("raw weights: " + ", ".join(
                    f"{k} {raw[k]:.4f}" for k in ("val_dense/all/abs_rel", "val/all/abs_rel", "val/pose/trans_err_m")
                    if raw.get(k) is not None))
                self.tracker.log_metrics({f"raw_weights/{k}": v for k, v in raw.items() if v is not None}, step)
            if train_pose:
                self.console.line(f"pose on the training pairs since the last evaluation ({int(n)} batches, train "
                                  f"mode): translation {t_m / n:.4f} m, rotation {r_deg / n:.4f} deg")
            publish(res, self.run_dir / "eval" / f"step-{step:08d}", self.tracker,
                    extra={"train_minutes": self.state.train_seconds / 60.0, "train_pose": train_pose,
                           "weights": "ema" if self.ema is not None else "raw",
                           **({"raw_weights": raw} if raw is not None else {})})
        return res

    def _buffers_from_rank0(self) -> None:
        """Every rank's BatchNorm statistics (and their average's) made rank 0's, before an evaluation.
        Collective.  Under DDP each rank's running statistics follow its own batches (DDP sends rank 0's
        at the start of each forward, and the forward moves them again), so without this each rank would
        evaluate its share of the samples with statistics of its own, not the ones rank 0 saves and
        ``jobs/evaluate.py`` reads."""
        if self.world == 1:
            return
        import torch.distributed as dist

        tensors = [b for b in self.core.buffers() if b.is_floating_point()]
        if self.ema is not None:
            tensors += [self.ema.shadow[n] for n in self.ema.buffer_names]
        if not tensors:
            return
        flat = torch.cat([t.detach().reshape(-1).to(torch.float64) for t in tensors])
        dist.broadcast(flat, src=0)
        offset = 0
        with torch.no_grad():
            for t in tensors:
                t.copy_(flat[offset:offset + t.numel()].view(t.shape).to(t.dtype))
                offset += t.numel()

    def _save(self, step: int) -> None:
        """Checkpoint ``step`` (collective); the metrics it makes durable are spooled in the run folder
        just before it is published, then the spool is sent to MLflow (tracking.py: outages)."""
        train_state = self.state.to_dict()
        train_state["seed"] = self.cfg.train.seed
        train_state["steps_per_epoch"] = self.steps_per_epoch
        train_state["loss_balance"] = self.loss_fn.state_dict()  # running magnitudes (loss.balance_momentum)
        write_extra = None
        if self.ema is not None:
            train_state["ema_updates"] = self.ema.updates
            write_extra = lambda folder: self.ema.save(folder / EMA_FILE)  # noqa: E731
        path = self.ckpt.save(step, train_state, self.config_yaml, before_publish=lambda: self.tracker.spool(step),
                              write_extra=write_extra)
        self.last_saved = step
        self.tracker.send_spool()
        if self.main:
            self.console.line(f"checkpoint {path}")

    def _stop(self, step: int) -> None:
        """Every rank saw a stop request after ``step``: log the open interval, save, raise ``_Stopped``."""
        self.stop.acting = True
        signum = self.stop.signum or signal.SIGTERM  # the rank that got it knows; the others stop with it
        if self.window.steps:
            self._log(step, self.last_lr)
        if self.main:
            self.console.line(f"{signal.Signals(signum).name}: saving a checkpoint at step {step} and stopping")
        if self.last_saved != step:
            self._save(step)
        raise _Stopped(int(signum))


# ----------------------------------------------------------------------------- setting a run up


def run(cfg: TrainConfig) -> TrainResult:
    """Train according to ``cfg``; call on every rank.  Returns a ``TrainResult`` with status FINISHED,
    or KILLED when a SIGTERM stopped it after saving a checkpoint.  Raises on failure (after marking
    the MLflow run FAILED, or KILLED for KeyboardInterrupt), and raises the errors of ``USER_ERRORS``
    before writing anything."""
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    cfg.validate()
    acc = make_accelerator(cfg)
    try:
        with StopSignal() as stop, contextlib.ExitStack() as cleanup:  # cleanup: releases the run folder's lock
            return _train(_setup(cfg, acc, stop, cleanup))
    finally:
        _reset_accelerate_state()


def _job_dir(cfg: TrainConfig) -> Path:
    """The folder above the run folder (home of the default MLflow store)."""
    if cfg.checkpoint.resume not in ("", "auto"):
        return Path(cfg.checkpoint.resume).resolve().parent.parent.parent
    return (Path(cfg.runs_dir) / cfg.job).resolve()


def _setup(cfg: TrainConfig, acc, stop: StopSignal, cleanup: contextlib.ExitStack) -> Training:
    """Everything before the first step, ordered so that every error a user can fix comes before any write:

    1. data and weight files, on every rank (an error on one rank is raised on all);
    2. the run folder: rank 0 takes its lock and decides folder, checkpoint and MLflow run (broadcast);
    3. model, optimizer, and the checkpoint's state (collective).
    The MLflow run, ``run.json`` and ``config.yaml`` are written by ``Training.open_run``."""
    rank, world, main = acc.process_index, acc.num_processes, acc.is_main_process
    on_gpu = acc.device.type == "cuda"
    train_dir, val_dir = cfg.data.train_dir(), cfg.data.val_dir()
    need_val = cfg.eval.every_steps > 0 or cfg.eval.every_minutes > 0 or cfg.eval.at_start or cfg.eval.at_end

    # -- 1. data -----------------------------------------------------------------------------------
    def check_data():
        _check_shards("train", train_dir)
        if need_val:
            _check_shards("val", val_dir)
        check_weight_files(cfg)  # after the shards (whose error prints the builder command)
        _check_image_size("train", train_dir)
        if need_val:
            _check_image_size("val", val_dir)
        train = _build_loader_checked(cfg, "train", train_dir, True, on_gpu, rank, world)
        val = _build_loader_checked(cfg, "val", val_dir, False, on_gpu, rank, world) if need_val else None
        return train, val

    train_loader, val_loader = _agreed(acc, check_data)
    cleanup.callback(train_loader.close)  # a failure before the loop: no worker outlives run()
    if val_loader is not None:
        cleanup.callback(val_loader.close)
    accum = cfg.train.grad_accum_steps
    batches = torch.tensor([len(train_loader), -len(train_loader)], device=acc.device)
    if world > 1:
        batches = _min_over_ranks(acc, batches)  # [min, -max] over ranks
    if int(batches[0]) != -int(batches[1]):
        raise RuntimeError(f"ranks disagree on the number of training batches per epoch "
                           f"(min {int(batches[0])}, max {-int(batches[1])}); the loader must give equal counts")
    steps_per_epoch = len(train_loader) // accum
    if steps_per_epoch < 1:
        raise DataError(f"{len(train_loader)} batches per epoch per rank are fewer than "
                        f"train.grad_accum_steps={accum}")
    total_steps = cfg.train.epochs * steps_per_epoch
    stop_step = min(total_steps, cfg.train.max_steps) if cfg.train.max_steps else total_steps
    schedule = build_schedule(cfg.optim.lr, steps_per_epoch, cfg.train.epochs, cfg.schedule.warmup_epochs,
                              cfg.schedule.min_lr_ratio, cfg.schedule.warmup_start_ratio,
                              cfg.schedule.warmup_min_steps)

    # -- 2. run folder (rank 0 decides, under the folder's lock) ------------------------------------
    uri, default_store = resolve_tracking_uri(cfg.tracking.tracking_uri, _job_dir(cfg))
    tracking_uri = uri if cfg.tracking.enabled else None
    tracker = Tracker(acc, cfg.tracking.enabled, uri, cfg.experiment,
                      artifact_root=local_artifact_root(uri))

    def decide() -> RunPlan:
        tracker.check_reachable()  # a tracking server that does not answer: refused before anything is written
        plan, lock = plan_run(runs_dir=cfg.runs_dir, job=cfg.job,
                              run=cfg.run or datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S"),
                              resume=cfg.checkpoint.resume, fork=cfg.checkpoint.fork, world_size=world,
                              tracking_uri=tracking_uri, default_store=default_store)
        cleanup.callback(lock.release)  # held until run() returns; the OS releases it if the process dies
        tracker.attach(plan.run_dir)
        if plan.mlflow_run_id:
            tracker.check_resumable(plan.mlflow_run_id)
        return plan

    plan = _agreed(acc, decide, main_only=True)
    if main:
        for line in plan.notes:
            print(line, flush=True)

    # -- 3. model, optimizer, checkpoint -----------------------------------------------------------
    torch.manual_seed(cfg.train.seed)  # identical initial weights on every rank (DDP also broadcasts them)
    model = SemiSMD(cfg.model)
    if cfg.train.channels_last:
        _to_channels_last(model)
    optimizer = make_optimizer(cfg.optim, [p for p in model.parameters() if p.requires_grad])
    model, optimizer = acc.prepare(model, optimizer)  # compiled here when train.compile is on
    core = acc.unwrap_model(model, keep_torch_compile=False)  # evaluation runs the plain module
    ckpt = CheckpointManager(plan.run_dir / "checkpoints", acc, keep_last=cfg.checkpoint.keep_last)
    state = TrainState()
    loss_fn = SemiSMDLoss(cfg.loss)
    if plan.resume_from is not None:
        loaded = ckpt.load(plan.resume_from)
        for group in optimizer.param_groups:  # the loaded groups carry the saving run's flag; the config decides
            group["fused"] = cfg.optim.fused
        state.update(loaded)
        loss_fn.load_state_dict(loaded.get("loss_balance"))
        if main:
            print(f"resumed from {plan.resume_from} at step {state.step} (epoch {state.epoch})", flush=True)
            if loaded.get("steps_per_epoch") not in (None, steps_per_epoch):
                print(f"warning: the checkpoint had {loaded['steps_per_epoch']} steps per epoch, the data now gives "
                      f"{steps_per_epoch}: the step count continues, but the position in the epoch is not the "
                      f"one the interrupted run would have reached", flush=True)
    ema = _weight_average(cfg, core, plan.resume_from, loaded if plan.resume_from is not None else None, main)
    result = TrainResult(run_dir=plan.run_dir, status="RUNNING", step=state.step, epoch=state.epoch,
                         samples_seen=state.samples_seen, steps_per_epoch=steps_per_epoch, total_steps=total_steps,
                         mlflow_run_id=None, tracking_uri=tracking_uri, resumed_from=plan.resume_from)
    return Training(cfg=cfg, acc=acc, stop=stop, plan=plan, train_loader=train_loader, val_loader=val_loader,
                    steps_per_epoch=steps_per_epoch, total_steps=total_steps, stop_step=stop_step, schedule=schedule,
                    model=model, core=core, optimizer=optimizer, loss_fn=loss_fn,
                    sam=core.sam_features if (cfg.loss.use_semantic and cfg.model.use_sam) else None,
                    ckpt=ckpt, tracker=tracker, state=state, result=result, ema=ema)


def _weight_average(cfg: TrainConfig, core: torch.nn.Module, resume_from: Path | None, loaded: dict | None,
                    main: bool) -> WeightAverage | None:
    """The weight average of ``train.ema_decay`` (None when 0): a resume continues the checkpoint's
    (``ema.safetensors``, ``ema_updates``); a checkpoint without one starts it from its weights."""
    saved = resume_from / EMA_FILE if resume_from is not None else None
    if cfg.train.ema_decay <= 0:
        if saved is not None and saved.is_file() and main:
            print(f"note: {saved} (a weight average) is not continued: train.ema_decay is 0 in this launch", flush=True)
        return None
    ema = WeightAverage(core, cfg.train.ema_decay)
    if saved is not None:
        if saved.is_file():
            try:
                ema.load(saved, int(loaded.get("ema_updates", 0)))
            except ValueError as e:
                raise CheckpointError(str(e)) from None
        elif main:
            print(f"note: {resume_from} holds no weight average ({EMA_FILE}): train.ema_decay={cfg.train.ema_decay:g} "
                  f"starts one from its weights", flush=True)
    return ema


def _open_run(t: Training) -> None:
    """Open the MLflow run (or re-open it), write run.json and config.yaml, log params and tags (rank 0).
    Collective (the run id is broadcast)."""
    cfg, acc, plan, tracker = t.cfg, t.acc, t.plan, t.tracker
    tags = {"job": cfg.job, "dataset": cfg.data.dataset, "run_dir": str(t.run_dir)}
    if cfg.ablation:  # jobs/compare_runs.py labels the run's row with it (else with the run's name)
        tags["recipe"] = cfg.ablation
    if plan.forked_from is not None:
        tags.update({"forked_from_run_id": plan.forked_from.get("mlflow_run_id"),
                     "forked_from_run_dir": plan.forked_from["run_dir"], "forked_at_step": t.state.step})
    run_id = tracker.start(run_name=t.run_dir.name, resume_run_id=plan.mlflow_run_id, tags=tags)
    t.state.mlflow_run_id, t.state.tracking_uri = run_id, t.result.tracking_uri
    t.result.mlflow_run_id = run_id
    if t.main:
        for d in ("checkpoints", "eval", "vis"):
            (t.run_dir / d).mkdir(parents=True, exist_ok=True)
        write_record(t.run_dir, {**plan.record, "mlflow_run_id": run_id})
        write_atomic(t.run_dir / "config.yaml", t.config_yaml)
    if tracker.is_logger:
        step = t.state.step
        # the spool of an earlier launch: steps after this checkpoint are trained (and logged) again, the rest is sent
        dropped = tracker.drop_spool_after(step)
        if dropped:
            print(f"note: spooled metrics up to step {dropped[-1]} dropped: "
                  + ("they belong to the MLflow run this folder was forked from" if plan.forked_from is not None
                     else f"steps after {step} had no durable checkpoint, they are trained and logged again"),
                  flush=True)
        spooled = len(tracker.spool_files())
        if spooled and tracker.send_spool(force=True):
            print(f"sent the metrics of {spooled} checkpoint interval(s) that waited in {tracker.spool_dir}", flush=True)
        if plan.mlflow_run_id is not None:  # an existing MLflow run continues: a resume, or a restart at 0
            logged = tracker.record_resume(step, str(t.resume_from) if t.resume_from else None)
            if logged is not None:
                print(f"note: MLflow run {run_id} already holds metrics up to step {logged} (logged before the "
                      f"run stopped behind them): steps {step + 1}..{logged} are logged again; "
                      f"pipeline.train.tracking.metric_history keeps the latest value per step", flush=True)
        changed = tracker.log_params({k: v for k, v in flatten(cfg).items() if k not in LAUNCH_KEYS})
        if changed:
            print(f"note: resumed with changed config keys {changed}; MLflow keeps their first values, "
                  f"the new config is logged as config-step-{step:08d}.yaml", flush=True)
        tracker.log_text(t.config_yaml, "config.yaml" if plan.mlflow_run_id is None else f"config-step-{step:08d}.yaml")
        tracker.set_tags({"world_size": t.world, "distributed_type": acc.distributed_type.value,
                          "mixed_precision": acc.mixed_precision, "steps_per_epoch": t.steps_per_epoch,
                          "total_steps": t.total_steps})
    if t.main:
        print(f"run folder {t.run_dir} | world size {t.world} ({acc.distributed_type.value}, {acc.device}, "
              f"precision {acc.mixed_precision}) | {t.steps_per_epoch} steps/epoch, {t.total_steps} total, "
              f"stopping at {t.stop_step} | MLflow {tracker.tracking_uri if run_id else 'off'} run {run_id}", flush=True)
    t.console = _Console(t.main, cfg.train.progress_bar, t.stop_step, t.state.step)


def _train(t: Training) -> TrainResult:
    """Open the run, fit, and end the MLflow run with the true status.  Collective."""
    status = "FAILED"
    try:
        _open_run(t)
        t.fit()
        status = "FINISHED"
    except _Stopped as e:
        status = "KILLED"
        t.result.signal = e.signum
    except (KeyboardInterrupt, RunKilled):
        status = "KILLED"
        raise
    finally:
        t.console.close()
        t.close_loaders()  # first: whatever failed, no worker outlives this call (issue 20)
        t.tracker.end(status)
        t.result.status = status
    r, st = t.result, t.state
    r.step, r.epoch, r.samples_seen, r.nonfinite_skipped = st.step, st.epoch, st.samples_seen, st.nonfinite_total
    r.checkpoints = [p for p in sorted((t.run_dir / "checkpoints").glob("step-*")) if (p / "COMPLETE").is_file()]
    r.param_digest = param_digest(t.core)
    t.acc.wait_for_everyone()  # leave together: a launcher stops the other ranks as soon as one exits
    return r


# ----------------------------------------------------------------------------- the job scripts' command line


def job_main(argv: list[str], *, recipe: Path, shard_command, demo=None) -> int:
    """Command line shared by ``jobs/train_*.py``: ``[--config YAML] [--shards DIR] [--run NAME]
    [--resume auto|PATH] [--fork] [--print-config] [overrides: --set k=v | --k v ...]``.

    ``shard_command(split, path) -> str`` is the exact shard-builder command printed
    when a split's shards are missing.  ``demo(cfg_overrides) -> int``, if given, runs
    instead when ``--demo`` is passed.  Returns the process exit code: 0 done, 2 a user
    error (one line, nothing written), 128 + N stopped by signal N after saving a
    checkpoint (143 for SIGTERM), 130 Ctrl-C, 1 a training failure.
    """
    import argparse

    from pipeline.train.config import load_config

    p = argparse.ArgumentParser(description=f"Semi-SMD training ({Path(recipe).stem})", allow_abbrev=False,
                                epilog="Any config key can be overridden: --set optim.lr=2e-4 or --optim.lr 2e-4.")
    p.add_argument("--config", default=str(recipe), help=f"recipe YAML (default {recipe})")
    p.add_argument("--shards", help="shard-set root holding train/ and val/ (data.shards)")
    p.add_argument("--run", help="run name: the run folder is <runs_dir>/<job>/<run>")
    p.add_argument("--resume", help="auto: continue the run folder of --run from its newest intact checkpoint, or "
                                    "start it if it does not exist (one command for the first launch and every "
                                    "requeue); or a checkpoint folder")
    p.add_argument("--fork", action="store_true", help="the run folder is a copy of another: continue it in a new "
                                                      "MLflow run (with --resume)")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    if demo is not None:
        p.add_argument("--demo", action="store_true", help="build small shards if missing, train a few minutes, evaluate")
    args, rest = p.parse_known_args(argv)
    over: list[str] = []
    if args.shards:
        over += ["--data.shards", args.shards]
    if args.run:
        over += ["--run", args.run]
    if args.resume:
        over += ["--checkpoint.resume", args.resume]
    if args.fork:
        over += ["--checkpoint.fork", "true"]
    over += rest
    if demo is not None and args.demo:
        return demo(args.config, over)
    say = is_main_process_env()  # errors are raised on every rank; one of them says so
    try:
        cfg = load_config(args.config, over)
    except ConfigError as e:
        print(f"config error: {e}", file=sys.stderr)
        return 2
    if args.print_config:
        print(to_yaml(cfg), end="")
        return 0
    try:
        result = run(cfg)
    except ConfigError as e:
        if say:
            print(f"config error: {e}", file=sys.stderr)
        return 2
    except MissingShardsError as e:
        if say:
            print(f"error: {e}\nbuild them with:\n  {shard_command(e.split, e.path)}", file=sys.stderr)
        return 2
    except USER_ERRORS as e:
        if say:
            print(f"error: {e}", file=sys.stderr)
        return 2
    except (NonFiniteError, CheckpointSpaceError) as e:
        if say:
            print(f"error: {e}", file=sys.stderr)
        return 1
    except RunKilled:
        if say:
            print("stopped by a second SIGTERM before a checkpoint could be saved (MLflow run KILLED); "
                  "--resume auto continues from the last checkpoint", file=sys.stderr)
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        if say:
            print("interrupted (MLflow run KILLED); --resume auto continues from the last checkpoint", file=sys.stderr)
        return 130
    if result.status == "KILLED":
        if say:
            print(f"stopped by {signal.Signals(result.signal).name} at step {result.step}: checkpoint "
                  f"{result.checkpoints[-1] if result.checkpoints else '?'} saved, MLflow run "
                  f"{result.mlflow_run_id or '(off)'} marked KILLED; continue with --run {result.run_dir.name} "
                  f"--resume auto", flush=True)
        return 128 + int(result.signal)
    if result.mlflow_run_id and result.tracking_uri and say:
        print(f"done: {result.step} steps, run folder {result.run_dir}, MLflow run {result.mlflow_run_id} "
              f"in {result.tracking_uri}")
        _print_finish_commands(cfg, result)
    return 0


def _print_finish_commands(cfg: TrainConfig, result: TrainResult) -> None:
    """The commands to look at a finished run, as paths that run without an active venv, and the run's page
    in the MLflow UI (``pipeline/train/commands.py``)."""
    from mlflow import MlflowClient

    from pipeline.train.commands import finish_commands

    try:
        experiment_id = MlflowClient(tracking_uri=result.tracking_uri).get_run(result.mlflow_run_id).info.experiment_id
    except Exception as e:  # the store went away at the very end: the run is done, only the hint is lost
        print(f"(MLflow did not answer for the run's experiment: {type(e).__name__}; see docs/evaluation.md for "
              f"jobs/compare_runs.py)")
        return
    print("\nthis run, with commands that run as printed (no need to activate the venv):")
    for what, command in finish_commands(tracking_uri=result.tracking_uri, experiment=cfg.experiment,
                                         experiment_id=experiment_id, run_id=result.mlflow_run_id, job=cfg.job,
                                         repo_root=Path(__file__).resolve().parents[2]):
        print(f"{what}:\n  {command}")


def is_main_process_env() -> bool:
    return int(os.environ.get("RANK", "0")) == 0
