"""The training loop: one Accelerate loop from a CPU process to 8xH100 nodes.

``run(cfg) -> TrainResult`` is the whole job (the ``jobs/train_*.py`` scripts
only build the config).  The same code runs under ``python``, ``accelerate
launch`` with any config of ``jobs/configs/accelerate/`` (DDP or DeepSpeed
ZeRO-2), on CPU (gloo) or GPU (NCCL).

Distributed invariants kept here:
* every rank runs the same collectives in the same order (loss/finite
  reduction each micro-step, metric reduction each log interval, evaluation
  reduce, checkpoint save);
* every rank sees the same number of batches (the loader guarantees it; the
  trainer checks it across ranks at start-up);
* only rank 0 writes run-level files and talks to MLflow; the MLflow run id
  is decided on rank 0 and broadcast (or read from the checkpoint).

Resume is exact on CPU: the learning rate is a pure function of the step, the
data position is (epoch = step // steps_per_epoch, then the first
``step - epoch_start`` steps' batches of that epoch are drawn and dropped; the
loader's order depends only on seed and epoch), and torch's global RNG is
re-seeded from (seed, step, rank) before every step, so nothing depends on
how many random numbers earlier code (e.g. DataLoader start-up) consumed.
"""
from __future__ import annotations

import contextlib
import copy
import json
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import torch

from pipeline.loader import LoaderConfig, batch_to_device, build_loader
from pipeline.schema import CAMERA_RINGS
from pipeline.train.checkpoint import CheckpointError, CheckpointManager, resolve_resume, write_atomic
from pipeline.train.config import ConfigError, TrainConfig, check_weight_files, flatten, to_yaml
from pipeline.train.evaluate import EvalSpec, PartialEvaluationError, check_complete, evaluate, publish
from pipeline.train.schedule import build_schedule, set_lr
from pipeline.train.tracking import Tracker, local_artifact_root, resolve_tracking_uri
from semismd.losses import LOSS_NAMES, SemiSMDLoss
from semismd.model import SemiSMD

LOG_KEYS = ("total",) + LOSS_NAMES + tuple(f"weight/{n}" for n in LOSS_NAMES)


class MissingShardsError(FileNotFoundError):
    """A split's shard folder has no manifest.json.  ``split`` and ``path`` name it."""

    def __init__(self, split: str, path: Path):
        self.split = split
        self.path = path
        super().__init__(f"no {split} shards at {str(path)!r} (no manifest.json); build them first with "
                         f"jobs/build_shards.py (the job script prints the exact command)")


class NonFiniteError(RuntimeError):
    pass


class RunKilled(BaseException):
    """SIGTERM during training (reported to MLflow as KILLED, like KeyboardInterrupt)."""


@dataclass
class TrainResult:
    """What a finished ``run`` reports (the same on every rank, except ``eval`` vis paths)."""

    run_dir: Path
    status: str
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
        # Without a photometric loss nothing trains the pose net: DDP must then be told its parameters go unused.
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=cfg.train.find_unused_parameters or not (
            cfg.loss.use_reprojection or cfg.loss.use_semantic))],
        step_scheduler_with_optimizer=False,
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


# ----------------------------------------------------------------------------- helpers


def _broadcast(acc, obj):
    if acc.num_processes == 1:
        return obj
    from accelerate.utils import broadcast_object_list

    holder = [obj]
    broadcast_object_list(holder, from_process=0)
    return holder[0]


def _raise_agreed(acc, message: str | None, exc_type=RuntimeError):
    """Rank 0's decision to fail, raised on every rank (so no rank waits in a collective)."""
    message = _broadcast(acc, message)
    if message:
        raise exc_type(message)


def _check_shards(split: str, path: Path) -> None:
    if not (path / "manifest.json").is_file():
        raise MissingShardsError(split, path)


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


@contextlib.contextmanager
def _sigterm_as_exception():
    """Turn SIGTERM into ``RunKilled`` in the main thread (MLflow status KILLED, not left RUNNING)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise RunKilled(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _loader_cfg(cfg: TrainConfig, path: Path, train: bool, on_gpu: bool) -> LoaderConfig:
    d = cfg.data
    return LoaderConfig(
        shards=str(path),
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


# ----------------------------------------------------------------------------- the run


def run(cfg: TrainConfig) -> TrainResult:
    """Train according to ``cfg``; returns a ``TrainResult`` (raises on failure, after marking the
    MLflow run FAILED, or KILLED for KeyboardInterrupt/SIGTERM).  Call on every rank."""
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    cfg.validate()
    acc = make_accelerator(cfg)
    try:
        with _sigterm_as_exception():
            return _run(cfg, acc)
    finally:
        _reset_accelerate_state()


def _resolve_run_dir(cfg: TrainConfig, acc) -> tuple[Path, Path | None]:
    """(run folder, checkpoint to resume or None); agreed on rank 0 and broadcast."""
    decision = None
    if acc.is_main_process:
        try:
            if cfg.checkpoint.resume not in ("", "auto"):
                ckpt = resolve_resume(cfg.checkpoint.resume, ".")
                run_dir = ckpt.resolve().parent.parent
            else:
                name = cfg.run or datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
                run_dir = (Path(cfg.runs_dir) / cfg.job / name).resolve()
                ckpt = resolve_resume(cfg.checkpoint.resume, run_dir / "checkpoints")
                if ckpt is None and cfg.checkpoint.resume == "" and run_dir.exists() and any(run_dir.iterdir()):
                    raise FileExistsError(
                        f"run folder {str(run_dir)!r} already exists: pass --checkpoint.resume auto to continue it, "
                        f"or choose another --run name")
            decision = ("ok", str(run_dir), str(ckpt) if ckpt else None)
        except (CheckpointError, FileExistsError) as e:
            decision = ("error", f"{type(e).__name__}: {e}", None)
    decision = _broadcast(acc, decision)
    if decision[0] == "error":
        raise RuntimeError(decision[1])
    return Path(decision[1]), (Path(decision[2]) if decision[2] else None)


def _run(cfg: TrainConfig, acc) -> TrainResult:
    rank, world = acc.process_index, acc.num_processes
    main = acc.is_main_process
    on_gpu = acc.device.type == "cuda"
    is_deepspeed = acc.distributed_type.value == "DEEPSPEED"
    cameras = list(CAMERA_RINGS[cfg.data.dataset])

    # -- data (checked before anything is written) --------------------------------------------------
    train_dir, val_dir = cfg.data.train_dir(), cfg.data.val_dir()
    _check_shards("train", train_dir)
    need_val = cfg.eval.every_steps > 0 or cfg.eval.at_end
    if need_val:
        _check_shards("val", val_dir)
    check_weight_files(cfg)  # after the shards (whose error prints the builder command), before any write
    train_loader = build_loader(_loader_cfg(cfg, train_dir, True, on_gpu), rank=rank, world_size=world)
    val_loader = build_loader(_loader_cfg(cfg, val_dir, False, on_gpu), rank=rank, world_size=world) if need_val else None
    accum = cfg.train.grad_accum_steps
    batches = torch.tensor([len(train_loader), -len(train_loader)], device=acc.device)
    if world > 1:
        batches = _minmax(acc, batches)  # [min, -max] over ranks
    if int(batches[0]) != -int(batches[1]):
        raise RuntimeError(f"ranks disagree on the number of training batches per epoch "
                           f"(min {int(batches[0])}, max {-int(batches[1])}); the loader must give equal counts")
    steps_per_epoch = len(train_loader) // accum
    if steps_per_epoch < 1:
        raise RuntimeError(f"{len(train_loader)} batches per epoch per rank are fewer than "
                           f"train.grad_accum_steps={accum}")
    total_steps = cfg.train.epochs * steps_per_epoch
    stop_step = min(total_steps, cfg.train.max_steps) if cfg.train.max_steps else total_steps
    schedule = build_schedule(cfg.optim.lr, steps_per_epoch, cfg.train.epochs, cfg.schedule.warmup_epochs,
                              cfg.schedule.min_lr_ratio, cfg.schedule.warmup_start_ratio)

    # -- run folder --------------------------------------------------------------------------------
    run_dir, resume_from = _resolve_run_dir(cfg, acc)
    ckpt_dir, eval_dir, vis_dir = run_dir / "checkpoints", run_dir / "eval", run_dir / "vis"
    config_yaml = to_yaml(cfg)
    if main:
        for d in (ckpt_dir, eval_dir, vis_dir):
            d.mkdir(parents=True, exist_ok=True)
        write_atomic(run_dir / "config.yaml", config_yaml)
    acc.wait_for_everyone()

    # -- model, optimizer --------------------------------------------------------------------------
    torch.manual_seed(cfg.train.seed)  # identical initial weights on every rank (DDP also broadcasts them)
    model = SemiSMD(cfg.model)
    params = [p for p in model.parameters() if p.requires_grad]
    opt_cls = torch.optim.Adam if cfg.optim.name == "adam" else torch.optim.AdamW
    optimizer = opt_cls(params, lr=cfg.optim.lr, betas=tuple(cfg.optim.betas), eps=cfg.optim.eps,
                        weight_decay=cfg.optim.weight_decay)
    model, optimizer = acc.prepare(model, optimizer)
    core = acc.unwrap_model(model)
    loss_fn = SemiSMDLoss(cfg.loss)
    sam = core.sam_features if (cfg.loss.use_semantic and cfg.model.use_sam) else None

    # -- resume ------------------------------------------------------------------------------------
    ckpt = CheckpointManager(ckpt_dir, acc, keep_last=cfg.checkpoint.keep_last)
    state = {"step": 0, "epoch": 0, "samples_seen": 0, "nonfinite_total": 0, "consecutive_nonfinite": 0,
             "mlflow_run_id": None, "tracking_uri": None}
    if resume_from is not None:
        loaded = ckpt.load(resume_from)
        state.update({k: loaded[k] for k in state if k in loaded})
        if main:
            print(f"resumed from {resume_from} at step {state['step']} (epoch {state['epoch']})", flush=True)
            if loaded.get("steps_per_epoch") not in (None, steps_per_epoch):
                print(f"warning: the checkpoint had {loaded['steps_per_epoch']} steps per epoch, the data now gives "
                      f"{steps_per_epoch}: the step count continues, but the position in the epoch is not the "
                      f"one the interrupted run would have reached", flush=True)

    # -- tracking ----------------------------------------------------------------------------------
    job_dir = run_dir.parent
    uri, _ = resolve_tracking_uri(cfg.tracking.tracking_uri, job_dir)
    if state["tracking_uri"] and state["tracking_uri"] != uri and state["mlflow_run_id"]:
        raise RuntimeError(f"the checkpoint's MLflow run {state['mlflow_run_id']} lives in {state['tracking_uri']!r}, "
                           f"this run would log to {uri!r}: set MLFLOW_TRACKING_URI (or tracking.tracking_uri) to it")
    tracker = Tracker(acc, cfg.tracking.enabled, uri, cfg.tracking.experiment or f"semismd-{cfg.data.dataset}",
                      artifact_root=local_artifact_root(uri))
    status = "FAILED"
    result = TrainResult(run_dir=run_dir, status="RUNNING", step=state["step"], epoch=state["epoch"],
                         samples_seen=state["samples_seen"], steps_per_epoch=steps_per_epoch,
                         total_steps=total_steps, mlflow_run_id=None, tracking_uri=uri if cfg.tracking.enabled else None,
                         resumed_from=resume_from)
    console = None
    try:
        run_id = tracker.start(run_name=run_dir.name, resume_run_id=state["mlflow_run_id"],
                               tags={"job": cfg.job, "dataset": cfg.data.dataset, "run_dir": str(run_dir)})
        state["mlflow_run_id"] = run_id
        state["tracking_uri"] = uri if cfg.tracking.enabled else None
        result.mlflow_run_id = run_id
        if tracker.is_logger:
            changed = tracker.log_params(flatten(cfg))
            if changed:
                print(f"note: resumed with changed config keys {changed}; MLflow keeps their first values, "
                      f"the new config is logged as config-step-{state['step']:08d}.yaml", flush=True)
            tracker.log_text(config_yaml, "config.yaml" if resume_from is None else f"config-step-{state['step']:08d}.yaml")
            tracker.set_tags({"world_size": world, "distributed_type": acc.distributed_type.value,
                              "mixed_precision": acc.mixed_precision, "steps_per_epoch": steps_per_epoch,
                              "total_steps": total_steps})
        if main:
            print(f"run folder {run_dir} | world size {world} ({acc.distributed_type.value}, {acc.device}, "
                  f"precision {acc.mixed_precision}) | {steps_per_epoch} steps/epoch, {total_steps} total, "
                  f"stopping at {stop_step} | MLflow {uri} run {run_id}", flush=True)

        console = _Console(main, cfg.train.progress_bar, stop_step, state["step"])
        _loop(cfg, acc, model, core, optimizer, loss_fn, sam, train_loader, val_loader, schedule, ckpt, tracker,
              console, state, result, stop_step, steps_per_epoch, cameras, config_yaml, eval_dir, vis_dir,
              is_deepspeed)
        status = "FINISHED"
    except (KeyboardInterrupt, RunKilled):
        status = "KILLED"
        raise
    finally:
        if console is not None:
            console.close()
        tracker.end(status)
        result.status = status
    result.step, result.epoch, result.samples_seen = state["step"], state["epoch"], state["samples_seen"]
    result.nonfinite_skipped = state["nonfinite_total"]
    result.checkpoints = [p for p in sorted(ckpt_dir.glob("step-*")) if (p / "COMPLETE").is_file()]
    result.param_digest = param_digest(core)
    acc.wait_for_everyone()
    return result


def param_digest(model: torch.nn.Module) -> str:
    """sha256 over the bytes of every trainable parameter, in ``named_parameters`` order."""
    import hashlib

    h = hashlib.sha256()
    for name, p in model.named_parameters():
        if p.requires_grad:
            h.update(name.encode())
            h.update(p.detach().float().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _minmax(acc, t: torch.Tensor) -> torch.Tensor:
    import torch.distributed as dist

    t = t.clone()
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return t


def _loop(cfg, acc, model, core, optimizer, loss_fn, sam, train_loader, val_loader, schedule, ckpt, tracker,
          console, state, result, stop_step, steps_per_epoch, cameras, config_yaml, eval_dir, vis_dir,
          is_deepspeed):
    world, rank = acc.num_processes, acc.process_index
    accum = cfg.train.grad_accum_steps
    device = acc.device
    per_step_samples = cfg.data.batch_size * accum * world
    max_norm = cfg.optim.max_grad_norm if cfg.optim.max_grad_norm > 0 else float("inf")
    params = [p for p in model.parameters() if p.requires_grad]
    n_keys = len(LOG_KEYS)
    last_saved = None

    def fresh_window():
        return {"sums": torch.zeros(n_keys, dtype=torch.float64), "counts": torch.zeros(n_keys, dtype=torch.float64),
                "steps": 0, "data": 0.0, "compute": 0.0, "t0": time.perf_counter(), "grad_norm": 0.0}

    window = fresh_window()
    run_t0, run_step0 = time.perf_counter(), state["step"]
    range_checked = False

    def do_eval(step: int):
        # the one evaluation path (pipeline/train/evaluate.py), shared with jobs/evaluate.py
        res = evaluate(core, val_loader, acc, EvalSpec.from_config(cfg), step=step, vis_dir=vis_dir,
                       autocast=acc.autocast, progress=cfg.train.progress_bar)
        result.eval_metrics = res.metrics
        if acc.is_main_process:
            console.line(res.summary())
            publish(res, eval_dir / f"step-{step:08d}", tracker)
        return res

    def do_save(step: int) -> None:
        nonlocal last_saved
        train_state = {k: state[k] for k in ("step", "epoch", "samples_seen", "nonfinite_total",
                                             "consecutive_nonfinite", "mlflow_run_id", "tracking_uri")}
        train_state["seed"] = cfg.train.seed
        train_state["steps_per_epoch"] = steps_per_epoch
        path = ckpt.save(step, train_state, config_yaml)
        last_saved = step
        if acc.is_main_process:
            console.line(f"checkpoint {path}")

    while state["step"] < stop_step:
        epoch = state["step"] // steps_per_epoch
        state["epoch"] = epoch
        train_loader.set_epoch(epoch)
        it = iter(train_loader)
        skip = state["step"] - epoch * steps_per_epoch
        for _ in range(skip * accum):  # resume mid-epoch: the same batches, in the same order, dropped
            next(it)
        for _ in range(skip, steps_per_epoch):
            step = state["step"]
            if step >= stop_step:
                break
            torch.manual_seed(_step_seed(cfg.train.seed, step, rank))
            lr = schedule(step)
            set_lr(optimizer, lr)
            bad = False
            step_loss = torch.zeros((), dtype=torch.float64)
            for _micro in range(accum):
                t_data = time.perf_counter()
                batch = next(it)
                if not range_checked and acc.is_main_process:
                    _check_depth_range(batch, cfg, console)
                    range_checked = True
                batch = batch_to_device(batch, device)
                t_compute = time.perf_counter()
                window["data"] += t_compute - t_data
                with acc.accumulate(model):
                    outputs = model(batch["images"], batch["K"], batch["E"])
                    with acc.autocast():
                        total, terms = loss_fn(outputs, batch, sam, step=step)
                    # [non-finite flag, loss]: one all-reduce; every rank takes the same decision
                    probe = torch.stack([(~torch.isfinite(total.detach())).double(),
                                         torch.nan_to_num(total.detach().double(), nan=0.0, posinf=0.0, neginf=0.0)])
                    probe = acc.reduce(probe.to(device), reduction="sum") if world > 1 else probe
                    micro_bad = bool(probe[0] > 0)
                    bad = bad or micro_bad
                    step_loss += float(probe[1]) / world / accum
                    if not (is_deepspeed and micro_bad):
                        # DDP needs the backward on every rank even for a bad step (its reducer expects
                        # it); NaN gradients are then dropped by zero_grad below.  DeepSpeed steps
                        # inside backward, so there a bad loss never reaches backward (all ranks agree).
                        acc.backward(total)
                    if acc.sync_gradients:
                        if not bad:
                            norm = acc.clip_grad_norm_(params, max_norm)  # None under DeepSpeed before its 1st step
                            norm_ok = norm is None or math.isfinite(float(norm))
                            if norm is not None and norm_ok:
                                window["grad_norm"] = max(window["grad_norm"], float(norm))
                            if acc.scaler is not None:
                                # fp16: the GradScaler skips an overflowing update itself and lowers the scale
                                optimizer.step()
                                bad = acc.optimizer_step_was_skipped
                            elif norm_ok or is_deepspeed:
                                optimizer.step()  # (DeepSpeed already stepped inside backward; this is a no-op)
                            else:
                                bad = True  # grads are all-reduced, so every rank sees the same norm
                        optimizer.zero_grad(set_to_none=True)
                for i, k in enumerate(LOG_KEYS):
                    v = terms.get(k)
                    if torch.is_tensor(v) and v.numel() == 1 and bool(torch.isfinite(v)):
                        window["sums"][i] += float(v)
                        window["counts"][i] += 1
                window["compute"] += time.perf_counter() - t_compute
            if bad:
                state["nonfinite_total"] += 1
                state["consecutive_nonfinite"] += 1
                if acc.is_main_process:
                    console.line(f"step {step}: non-finite loss or gradient, step skipped "
                                 f"({state['consecutive_nonfinite']} in a row, {state['nonfinite_total']} in total)")
                tracker.log_metrics({"train/nonfinite_skipped": state["nonfinite_total"]}, step)
                if state["consecutive_nonfinite"] >= cfg.train.max_consecutive_nonfinite:
                    raise NonFiniteError(
                        f"{state['consecutive_nonfinite']} consecutive steps had a non-finite loss or gradient "
                        f"(last at step {step}, lr {lr:.3g}); stopping. Lower optim.lr, check the data "
                        f"(loader stats), or raise train.max_consecutive_nonfinite")
            else:
                state["consecutive_nonfinite"] = 0
            result.losses.append(float(step_loss) if not bad else float("nan"))
            state["step"] = step + 1
            state["samples_seen"] += per_step_samples
            window["steps"] += 1
            console.update()
            step = state["step"]

            if step % cfg.train.log_every == 0 or step == stop_step:
                _log_window(cfg, acc, tracker, console, window, train_loader, state, lr, stop_step,
                            per_step_samples, run_t0, run_step0)
                window = fresh_window()
            if cfg.eval.every_steps and step % cfg.eval.every_steps == 0 and val_loader is not None and step < stop_step:
                do_eval(step)
            if cfg.checkpoint.every_steps and step % cfg.checkpoint.every_steps == 0 and step < stop_step:
                do_save(step)
        del it

    final_eval = do_eval(state["step"]) if (val_loader is not None and cfg.eval.at_end) else None
    if last_saved != state["step"]:
        do_save(state["step"])
    if final_eval is not None:  # after the save: a partial final evaluation fails the run, loses nothing
        check_complete(final_eval, cfg.eval.allow_partial)


def _check_depth_range(batch: dict, cfg, console) -> None:
    """Warn when the shards' depth range (used by the losses and metrics) is not the model's output range."""
    dr = batch["depth_range"]
    lo, hi = float(dr[:, 0].min()), float(dr[:, 1].max())
    if abs(hi - cfg.model.max_depth) > 1e-6 or lo < cfg.model.min_depth - 1e-6:
        console.line(f"warning: the shards' depth range is [{lo:g}, {hi:g}] m but the model outputs "
                     f"[{cfg.model.min_depth:g}, {cfg.model.max_depth:g}] m (model.min_depth / model.max_depth)")


def _log_window(cfg, acc, tracker, console, window, train_loader, state, lr, stop_step, per_step_samples,
                run_t0, run_step0):
    """Reduce the interval's loss sums and loader counters over ranks (one collective); rank 0 logs."""
    from pipeline.loader import STAT_KEYS

    stats = torch.tensor([float(train_loader.stats_total.get(k, 0)) for k in STAT_KEYS], dtype=torch.float64)
    times = torch.tensor([window["data"], window["compute"]], dtype=torch.float64)
    vec = torch.cat([window["sums"], window["counts"], stats, times]).to(acc.device)
    if acc.num_processes > 1:
        vec = acc.reduce(vec, reduction="sum")
    vec = vec.cpu()
    n = len(LOG_KEYS)
    sums, counts = vec[:n], vec[n:2 * n]
    stat_vals = vec[2 * n:2 * n + len(STAT_KEYS)]
    data_t, compute_t = (vec[-2:] / acc.num_processes).tolist()
    if not acc.is_main_process:
        return
    elapsed = time.perf_counter() - window["t0"]
    steps = max(1, window["steps"])
    sps = steps * per_step_samples / max(elapsed, 1e-9)
    done = state["step"] - run_step0
    eta = (stop_step - state["step"]) * (time.perf_counter() - run_t0) / max(done, 1)
    metrics = {"train/lr": lr, "train/samples_per_s": sps, "train/data_time_s": data_t / steps,
               "train/compute_time_s": compute_t / steps, "train/epoch": state["epoch"],
               "train/samples_seen": state["samples_seen"], "train/nonfinite_skipped": state["nonfinite_total"],
               "train/grad_norm_max": window["grad_norm"]}
    for i, k in enumerate(LOG_KEYS):
        if counts[i] > 0:
            metrics[f"train/{'loss' if k == 'total' else k}"] = float(sums[i] / counts[i])
    for k, v in zip(STAT_KEYS, stat_vals.tolist()):
        metrics[f"data/{k}"] = v
    tracker.log_metrics(metrics, state["step"])
    losses = " ".join(f"{k} {metrics[f'train/{k}']:.4f}" for k in LOSS_NAMES if f"train/{k}" in metrics)
    console.line(f"step {state['step']}/{stop_step} | epoch {state['epoch']} | {sps:.2f} samples/s | "
                 f"data {data_t / steps:.3f}s compute {compute_t / steps:.3f}s | lr {lr:.3e} | "
                 f"loss {metrics.get('train/loss', float('nan')):.4f} {losses} | ETA {_fmt_eta(eta)}")


# ----------------------------------------------------------------------------- the job scripts' command line


def job_main(argv: list[str], *, recipe: Path, shard_command, demo=None) -> int:
    """Command line shared by ``jobs/train_*.py``: ``[--config YAML] [--shards DIR] [--run NAME]
    [--resume auto|PATH] [--print-config] [overrides: --set k=v | --k v ...]``.

    ``shard_command(split, path) -> str`` is the exact shard-builder command printed
    when a split's shards are missing.  ``demo(cfg_overrides) -> int``, if given, runs
    instead when ``--demo`` is passed.  Returns the process exit code.
    """
    import argparse

    from pipeline.train.config import load_config

    p = argparse.ArgumentParser(description=f"Semi-SMD training ({Path(recipe).stem})", allow_abbrev=False,
                                epilog="Any config key can be overridden: --set optim.lr=2e-4 or --optim.lr 2e-4.")
    p.add_argument("--config", default=str(recipe), help=f"recipe YAML (default {recipe})")
    p.add_argument("--shards", help="shard-set root holding train/ and val/ (data.shards)")
    p.add_argument("--run", help="run name: the run folder is <runs_dir>/<job>/<run>")
    p.add_argument("--resume", help="auto (latest complete checkpoint of --run) or a checkpoint folder")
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
    over += rest
    if demo is not None and args.demo:
        return demo(args.config, over)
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
        print(f"config error: {e}", file=sys.stderr)
        return 2
    except MissingShardsError as e:
        print(f"error: {e}\nbuild them with:\n  {shard_command(e.split, e.path)}", file=sys.stderr)
        return 2
    except PartialEvaluationError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if result.mlflow_run_id and result.tracking_uri and is_main_process_env():
        print(f"done: {result.step} steps, run folder {result.run_dir}, MLflow run {result.mlflow_run_id} "
              f"in {result.tracking_uri}")
        if result.tracking_uri.startswith("sqlite:///"):
            print(f"open the MLflow UI with:\n  mlflow ui --backend-store-uri {result.tracking_uri}")
    return 0


def is_main_process_env() -> bool:
    return int(os.environ.get("RANK", "0")) == 0
