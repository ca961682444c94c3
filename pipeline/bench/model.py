"""Benchmark the Semi-SMD network: time and peak memory of a training step and of inference
(the logic of ``jobs/benchmark_model.py``, which parses nothing itself: ``main(argv)``).

One sample = 2 frames x N cameras (B = 1, N = 6 by default), as in training.  Every
measurement (one checkout, device, size and part) runs in a fresh subprocess, so its peak
memory is its own: on CPU the process's peak resident set (VmHWM), on CUDA the peak
allocated and reserved GPU memory.

* ``train``: one optimiser step as the trainer takes it: forward, the paper's loss
  (``SemiSMDLoss`` with its default config; the semantic loss runs the frozen SAM
  encoder), backward, Adam; bf16 autocast on CUDA, fp32 on CPU.
* ``infer``: depth only, as ``jobs/infer.py`` runs it: ``torch.inference_mode``, no
  losses, no pose net (``with_pose=False`` where the checkout has it), bf16 on CUDA.
  Per frame = per sample / 2 (a sample gives the depth of both of its frames).

``--profile`` adds, for one step of each measurement, a torch.profiler breakdown by
module (ResNet, SAM encoder, adapter, STST, decoder, pose), by loss term, backward (also
split by the module whose forward op made each autograd node) and optimiser: inclusive
time and the step's peak live tensor memory reached inside each (above the step's start).

``--baseline LABEL=PATH`` (repeatable) measures another checkout of this repository in
the same run and reports each ratio against it (``git worktree add ../semismd-bf7c629
bf7c629``).  Its own ``semismd`` is imported in the subprocess (with the same MobileSAM
or stand-in encoder choice and its own default loss); the benchmark code is this file's.

``--rss-limit-gib`` (default 20) kills a measurement whose resident memory passes the
limit and reports it as such: the machine's other processes are not put at risk.  A
measuring process ends with the benchmark, however the benchmark ends (SIGTERM, Ctrl-C,
kill -9: ``pipeline.procs.die_with_parent`` in the child, ``end_children_on_signal`` in the
parent), and a measurement is never left running on the machine.

    python jobs/benchmark_model.py --sam mobilesam --threads 2 --json bench/model.json
    python jobs/benchmark_model.py --sam mobilesam --threads 2 --sizes 384x640 \\
        --baseline bf7c629=../semismd-bf7c629 --rss-limit-gib 30 --json bench/vs-bf7c629.json
    python jobs/benchmark_model.py --profile --sam mobilesam --sizes 384x640 448x800 --json bench/profile.json
    python jobs/benchmark_model.py --devices cuda --sizes 448x800 --sam mobilesam --channels-last \\
        --json bench/table5.json        # the paper's Table V figures on a GPU
    python jobs/benchmark_model.py --quick --json out.json   # 64x96, stand-in SAM, 1 repeat (smoke test)

Without ``--sam-checkpoint`` MobileSAM is random-initialised: the time and memory are the same.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import inspect
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

from pipeline.bench import LIVE_GROUPS, end_children_on_signal
from pipeline.procs import die_with_parent

REPO_ROOT = Path(__file__).resolve().parents[2]
JOB = REPO_ROOT / "jobs" / "benchmark_model.py"  # what a measuring subprocess runs
G = 2
PARTS = ("train", "infer", "semantic")
# Module labels of the profile: SemiSMD's children by attribute name.
MODULE_LABELS = {"encoder": "resnet", "sam": "sam", "adapter": "adapter", "stst": "stst",
                 "depth_decoder": "decoder", "pose": "pose"}
# Loss functions of semismd.losses wrapped by the profile (whichever the checkout has).
LOSS_FUNCTIONS = {"sparse_depth_loss": "loss:depth", "curvature_loss": "loss:curvature",
                  "reprojection_loss": "loss:reprojection", "semantic_loss": "loss:semantic",
                  "semantic_feature_loss": "loss:semantic"}


# ============================================================================ the measuring subprocess


def _vm_status(pid: int | str = "self") -> dict[str, int]:
    """VmRSS / VmHWM of a process in bytes (Linux /proc)."""
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(("VmRSS:", "VmHWM:")):
                k, v = line.split(":", 1)
                out[k] = int(v.split()[0]) * 1024
    return out


def _reset_hwm() -> bool:
    """Reset the process's VmHWM to its current RSS (Linux: write 5 to clear_refs)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def make_batch(h: int, w: int, cameras: int, device, seed: int = 0) -> dict:
    """A training batch of docs/ARCHITECTURE.md (B = 1) with plausible content: a ring of
    ``cameras`` cameras (clockwise yaw), 5 % of pixels with LiDAR depth, a prior, a sky band."""
    import torch

    g = torch.Generator().manual_seed(seed)
    N = cameras
    images = torch.rand(1, G, N, 3, h, w, generator=g)
    K = torch.zeros(1, G, N, 3, 3)
    K[..., 0, 0] = K[..., 1, 1] = 0.8 * w
    K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = (w - 1) / 2, (h - 1) / 2, 1.0
    R0 = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # OpenCV camera -> ego (x fwd)
    E = torch.eye(4).repeat(1, N, 1, 1)
    for n in range(N):
        yaw = -2 * math.pi * n / N
        c, s = math.cos(yaw), math.sin(yaw)
        Rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        E[0, n, :3, :3] = Rz @ R0
        E[0, n, :3, 3] = torch.tensor([1.5 * c, 1.5 * s, 1.6])
    depth = torch.rand(1, G, N, 1, h, w, generator=g) * 60 + 2
    depth = depth * (torch.rand(1, G, N, 1, h, w, generator=g) < 0.05)
    sky = torch.zeros(1, G, N, 1, h, w)
    sky[..., : h // 5, :] = 1.0
    batch = {"images": images, "K": K, "E": E, "depth": depth,
             "prior": torch.rand(1, G, N, 1, h, w, generator=g), "sky": sky,
             "occ": torch.zeros(1, N, 1, h, w), "depth_range": torch.tensor([[0.1, 80.0]])}
    batch = {k: v.to(device) for k, v in batch.items()}
    for k in ("has_depth", "has_prior", "has_sky", "has_occ"):
        batch[k] = torch.ones(1, dtype=torch.bool, device=device)
    return batch


def _to_channels_last(model) -> None:
    """Convolution weights in channels-last memory format (the convolutions' outputs follow),
    as the trainer's ``train.channels_last`` does (``Module.to(memory_format=...)`` would also
    convert the STST's 5-D position codes)."""
    import torch

    for m in model.modules():
        if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)):
            m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last)


class Ranges:
    """Profiler ranges named by module and loss term, with the path of enclosing ranges
    (``loss:semantic/sam`` is the SAM encoder run inside the semantic loss)."""

    def __init__(self, sync):
        self.stack: list[str] = []
        self.sync = sync  # CUDA: synchronise at range edges so a range's time is the GPU's
        self.handles = []
        self.patched = []

    @contextlib.contextmanager
    def range(self, label: str):
        from torch.profiler import record_function

        self.sync()
        self.stack.append(label)
        try:
            with record_function("/".join(self.stack)):
                yield
                self.sync()
        finally:
            self.stack.pop()

    def attach(self, model, losses_module) -> None:
        import torch

        def hooks(module, label):
            state = []

            def pre(mod, args):
                cm = self.range(label)
                cm.__enter__()
                state.append(cm)

            def post(mod, args, out):
                state.pop().__exit__(None, None, None)

            self.handles += [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]

        for attr, label in MODULE_LABELS.items():
            mod = getattr(model, attr, None)
            if mod is None:
                continue
            for m in (mod if isinstance(mod, torch.nn.ModuleList) else [mod]):  # STST: one module per level
                hooks(m, label)
        for name, label in LOSS_FUNCTIONS.items():
            fn = getattr(losses_module, name, None)
            if fn is None:
                continue

            def wrapped(*a, __fn=fn, __label=label, **kw):
                with self.range(__label):
                    return __fn(*a, **kw)

            setattr(losses_module, name, wrapped)
            self.patched.append((losses_module, name, fn))

    def detach(self) -> None:
        for h in self.handles:
            h.remove()
        for mod, name, fn in self.patched:
            setattr(mod, name, fn)


def summarize_profile(prof, device_type: str) -> list[dict]:
    """Per range path: inclusive time (ms), calls, and the peak live tensor memory reached
    inside it above the level at the profile's start (MiB).  Backward is also split by the
    range of the forward op whose autograd node each backward function is."""
    kr = prof.profiler.kineto_results
    events = kr.events()
    want_dev = "CUDA" if device_type == "cuda" else "CPU"
    mem = sorted((e.start_ns(), e.nbytes()) for e in events
                 if e.name() == "[memory]" and e.device_type().name == want_dev)
    times = [t for t, _ in mem]
    live, cum = [], 0
    for _, b in mem:
        cum += b
        live.append(cum)
    import bisect

    def peak_in(t0, t1):
        i, j = bisect.bisect_left(times, t0), bisect.bisect_right(times, t1)
        base = live[i - 1] if i > 0 else 0
        return max(live[i:j], default=base)

    # our ranges all sit under "step" (torch's own annotations, e.g. Optimizer.step#Adam.step, do not)
    labelled = [e for e in events if e.name() == "step" or e.name().startswith("step/")]
    ranges = sorted(((e.start_ns(), e.end_ns(), e.name()) for e in labelled), key=lambda r: (r[0], -r[1]))
    rows: dict[str, dict] = {}
    for t0, t1, name in ranges:
        name = name[len("step/"):] if name.startswith("step/") else name
        r = rows.setdefault(name, {"range": name, "ms": 0.0, "calls": 0, "peak_mib": 0.0})
        r["ms"] += (t1 - t0) / 1e6
        r["calls"] += 1
        r["peak_mib"] = max(r["peak_mib"], peak_in(t0, t1) / 2**20)
    # backward by module: sequence_nr of each autograd node -> the innermost range holding its forward op
    starts = [r[0] for r in ranges]

    def innermost(t):
        best = None
        for k in range(bisect.bisect_right(starts, t) - 1, -1, -1):
            t0, t1, name = ranges[k]
            if t0 <= t <= t1 and (best is None or t1 - t0 < best[1] - best[0]):
                best = (t0, t1, name)
            if best is not None and t0 < best[0] - 60e9:
                break
        return best[2] if best else None

    fwd_seq = {}
    bwd = []
    for e in events:
        n = e.name()
        if n.startswith("autograd::engine::evaluate_function:"):
            bwd.append(e)
        elif e.sequence_nr() >= 0 and "::" in n and not n.startswith("autograd::") \
                and e.fwd_thread_id() == 0 and e.sequence_nr() not in fwd_seq:
            fwd_seq[e.sequence_nr()] = e.start_ns()
    split: dict[str, float] = {}
    split_peak: dict[str, float] = {}
    for e in bwd:
        t = fwd_seq.get(e.sequence_nr())
        label = innermost(t) if t is not None else None
        if label is not None:
            parts = [p for p in label.split("/") if p not in ("step", "forward", "backward")]
            label = parts[-1] if parts else None
            if label == "sam" and any(p.startswith("loss:") for p in parts):
                label = "sam (in loss)"
        key = f"backward/{label or 'other'}"
        split[key] = split.get(key, 0.0) + e.duration_ns() / 1e6
        split_peak[key] = max(split_peak.get(key, 0.0), peak_in(e.start_ns(), e.end_ns()) / 2**20)
    out = sorted(rows.values(), key=lambda r: -r["ms"])
    out += [{"range": k, "ms": v, "calls": None, "peak_mib": split_peak[k]}
            for k, v in sorted(split.items(), key=lambda kv: -kv[1])]
    overall = max(live, default=0) / 2**20
    out.append({"range": "peak (whole step)", "ms": None, "calls": None, "peak_mib": overall})
    return out


def measure(spec: dict) -> dict:
    """One measurement in this process (the subprocess): spec = {checkout, device, height, width,
    cameras, sam, sam_checkpoint, part, repeats, warmup, threads, profile, channels_last, compile,
    model (ModelConfig overrides), loss (LossConfig overrides)}."""
    checkout = str(Path(spec["checkout"]).resolve())
    sys.path.insert(0, checkout)
    import torch

    if spec.get("threads"):
        torch.set_num_threads(int(spec["threads"]))
    import semismd
    import semismd.losses as losses_module
    from semismd.model import ModelConfig, SemiSMD

    where = str(Path(semismd.__file__).resolve())
    if not where.startswith(checkout + os.sep):
        raise RuntimeError(f"imported semismd from {where}, not from the checkout {checkout}")
    device = torch.device(spec["device"])
    cuda = device.type == "cuda"
    fields = {f.name for f in dataclasses.fields(ModelConfig)}
    kw = {"sam_encoder": spec["sam"], "num_cameras": spec["cameras"]}
    if spec["sam"] == "mobilesam" and spec.get("sam_checkpoint"):
        kw["sam_checkpoint"] = spec["sam_checkpoint"]
    for k, v in (spec.get("model") or {}).items():
        if k not in fields:
            raise ValueError(f"the checkout {checkout} has no ModelConfig field {k!r}")
        kw[k] = v
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="MobileSAMEncoder without sam_checkpoint")
        model = SemiSMD(ModelConfig(**kw)).to(device)
    if spec.get("channels_last"):
        _to_channels_last(model)
    loss_fn = losses_module.SemiSMDLoss(losses_module.LossConfig(**(spec.get("loss") or {})))
    use_sem = loss_fn.cfg.use_semantic and model.sam is not None
    loss_params = inspect.signature(loss_fn.__call__).parameters
    fwd_params = inspect.signature(model.forward).parameters
    batch = make_batch(spec["height"], spec["width"], spec["cameras"], device)
    images, K, E = batch["images"], batch["K"], batch["E"]
    amp = torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=cuda)
    forward = torch.compile(model) if spec.get("compile") else model
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=1e-4, fused=True)  # the trainer's default (optim.fused)
    ranges = Ranges(sync=(lambda: torch.cuda.synchronize(device)) if cuda else (lambda: None))
    part = spec["part"]
    step_no = [0]

    def train_step():
        opt.zero_grad(set_to_none=True)
        with ranges.range("forward"), amp:
            out = forward(images, K, E)
        with amp:
            extra = {"step": step_no[0]} if "step" in loss_params else {}
            total, _ = loss_fn(out, batch, model.sam_features if use_sem else None, **extra)
        with ranges.range("backward"):
            total.backward()
        with ranges.range("optimizer"):
            opt.step()
        step_no[0] += 1
        return total

    # "semantic": the semantic loss alone on ONE image (forward + backward into a depth map
    # through the warp), as the checkout computes it: a per-image cost that a training step
    # pays N times.  For checkouts whose full step does not fit in memory it gives, with a
    # "train" measurement under loss.use_semantic=false, the step as their sum.
    sem_fn = getattr(losses_module, "semantic_loss", None)
    sem_new = sem_fn is not None and "f_tgt" in inspect.signature(sem_fn).parameters
    sem_src = sem_fn is not None and "f_src" in inspect.signature(sem_fn).parameters  # issue 18's form
    if part == "semantic":
        if model.sam is None or sem_fn is None:
            raise ValueError("part 'semantic' needs the SAM encoder and semismd.losses.semantic_loss")
        from semismd.geometry import inverse_warp

        tgt1, src1 = images[0, 0, :1], images[0, 1, :1]
        K1 = K[0, 0, :1]
        T1 = torch.eye(4, device=device)[None].clone()
        T1[0, 0, 3] = 0.3  # 30 cm sideways: a real warp
        depth_leaf = torch.full((1, 1, spec["height"], spec["width"]), 10.0, device=device, requires_grad=True)
        with torch.no_grad():
            f_tgt = model.sam_features(tgt1) if sem_new else None  # the new forward has it already
            f_src = model.sam_features(src1) if sem_src else None

    def semantic_step():
        depth_leaf.grad = None
        with amp:
            warped, valid = inverse_warp(src1, depth_leaf, K1, K1, T1)
            fn_ = losses_module.semantic_loss  # looked up here so that --profile's wrapper labels it
            if sem_new:
                loss = (fn_(f_tgt, warped, valid, model.sam_features, tgt1, f_src=f_src)
                        if sem_src else fn_(f_tgt, warped, valid, model.sam_features, tgt1))
            else:
                loss = fn_(tgt1, warped, valid, model.sam_features)
        with ranges.range("backward"):
            loss.backward()
        return loss

    def infer_step():
        with torch.inference_mode(), amp, ranges.range("forward"):
            kwargs = {"with_pose": False} if "with_pose" in fwd_params else {}
            return forward(images, K, E, **kwargs)

    if part == "train":
        model.train()
        fn = train_step
    elif part == "infer":
        model.eval()
        fn = infer_step
    elif part == "semantic":
        model.train()
        fn = semantic_step
    else:
        raise ValueError(f"part must be one of {PARTS}, got {part!r}")

    def sync():
        if cuda:
            torch.cuda.synchronize(device)

    res = {"checkout": checkout, "device": device.type, "height": spec["height"], "width": spec["width"],
           "cameras": spec["cameras"], "sam": spec["sam"], "part": part, "amp": "bf16" if cuda else "fp32",
           "threads": torch.get_num_threads(), "torch": torch.__version__, "pid": os.getpid(),
           "channels_last": bool(spec.get("channels_last")), "compile": bool(spec.get("compile")),
           "model": kw, "loss": dataclasses.asdict(loss_fn.cfg)}
    if cuda:
        res["cuda_device"] = torch.cuda.get_device_name(device)
        sync()
        res["model_mib"] = torch.cuda.memory_allocated(device) / 2**20
        torch.cuda.reset_peak_memory_stats(device)
    else:
        res["rss_before_gib"] = _vm_status()["VmRSS"] / 2**30
        res["hwm_reset"] = _reset_hwm()
    times, cpu_times = [], []
    for i in range(spec["warmup"] + spec["repeats"]):
        sync()
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        sync()
        dt, dc = (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3
        if i >= spec["warmup"]:
            times.append(dt)
            cpu_times.append(dc)
        if part != "infer" and not bool(torch.isfinite(out.detach()).all()):
            raise RuntimeError("non-finite training loss")
        del out
    res["ms_all"], res["cpu_ms_all"] = times, cpu_times
    res["ms"] = sorted(times)[len(times) // 2]
    # CPU time of all the process's threads: on a machine shared with other work it is much less
    # disturbed than wall time (which also counts the time the threads waited for a core)
    res["cpu_ms"] = sorted(cpu_times)[len(cpu_times) // 2]
    res["ms_mean"] = sum(times) / len(times)  # loss.semantic_every=k: the mean over k steps is the cost
    if cuda:
        res["peak_allocated_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
        res["peak_reserved_mib"] = torch.cuda.max_memory_reserved(device) / 2**20
    else:
        st = _vm_status()
        res["peak_rss_gib"] = st["VmHWM"] / 2**30
    if part == "infer":
        res["ms_per_frame"] = res["ms"] / G
    elif part == "train":
        res["samples_per_s"] = 1e3 / res["ms"]
    if spec.get("profile"):
        from torch.profiler import ProfilerActivity, profile

        acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
        ranges.attach(model, losses_module)
        try:
            with profile(activities=acts, profile_memory=True, record_shapes=False) as prof:
                with ranges.range("step"):
                    out = fn()
                sync()
            del out
        finally:
            ranges.detach()
        res["profile"] = summarize_profile(prof, device.type)
    return res


# ============================================================================ the parent: configurations, table


@dataclasses.dataclass
class Config:
    label: str
    checkout: str
    device: str
    height: int
    width: int
    part: str

    def name(self) -> str:
        return f"{self.label} {self.device} {self.height}x{self.width} {self.part}"


def run_worker(spec: dict, rss_limit_gib: float, timeout_s: float, threads: int | None) -> dict:
    """Run one measurement in a fresh subprocess, killing it if its RSS passes the limit."""
    with tempfile.TemporaryDirectory(prefix="bench-model-") as tmp:
        spec_path, out_path = Path(tmp) / "spec.json", Path(tmp) / "out.json"
        spec_path.write_text(json.dumps(spec))
        env = dict(os.environ)
        if threads:
            env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
        env.pop("PYTHONPATH", None)
        env["SEMISMD_BENCH_PARENT"] = str(os.getpid())  # the worker dies with this process
        proc = subprocess.Popen([sys.executable, str(JOB), "--worker", str(spec_path),
                                 "--worker-out", str(out_path)], env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, start_new_session=True)
        LIVE_GROUPS.add(proc.pid)
        try:
            return _watch_worker(proc, out_path, rss_limit_gib, timeout_s)
        finally:  # however this ends (a signal's SystemExit, KeyboardInterrupt, an error): no measurement left
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            LIVE_GROUPS.discard(proc.pid)


def _watch_worker(proc, out_path: Path, rss_limit_gib: float, timeout_s: float) -> dict:
    """Wait for the measuring process, killing its group when its RSS passes the limit or it takes too long."""
    peak, killed = 0, None
    t0 = time.monotonic()
    import threading

    log: list[str] = []
    reader = threading.Thread(target=lambda: log.extend(proc.stdout), daemon=True)
    reader.start()
    while proc.poll() is None:
        try:
            rss = _vm_status(proc.pid).get("VmRSS", 0)
        except (OSError, ValueError):
            rss = 0
        peak = max(peak, rss)
        if rss_limit_gib and rss > rss_limit_gib * 2**30:
            killed = f"resident memory passed --rss-limit-gib {rss_limit_gib:g}"
        elif time.monotonic() - t0 > timeout_s:
            killed = f"took longer than --timeout-s {timeout_s:g}"
        if killed:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            break
        time.sleep(0.05)
    reader.join(timeout=5)
    if killed:
        return {"error": killed, "observed_rss_gib": peak / 2**30}
    if proc.returncode != 0 or not out_path.is_file():
        return {"error": f"exit code {proc.returncode}", "log_tail": "".join(log)[-3000:]}
    return json.loads(out_path.read_text())


def parse_size(s: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {s!r}: expected HxW, e.g. 448x800") from None
    if h % 32 or w % 32 or h <= 0 or w <= 0:
        raise argparse.ArgumentTypeError(f"size {s!r}: H and W must be positive multiples of 32")
    return h, w


def parse_baseline(s: str) -> tuple[str, str]:
    label, sep, path = s.partition("=")
    if not sep:
        label, path = Path(s).name, s
    if not (Path(path) / "semismd" / "model" / "semismd.py").is_file():
        raise argparse.ArgumentTypeError(f"--baseline {s!r}: {path} is not a checkout of this repository "
                                         "(no semismd/model/semismd.py)")
    return label, path


def param_counts(sam: str) -> dict:
    import torch

    from semismd.model import ModelConfig, SemiSMD

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="MobileSAMEncoder without sam_checkpoint")
        torch.manual_seed(0)
        model = SemiSMD(ModelConfig(sam_encoder=sam))
    total = sum(p.numel() for p in model.parameters())
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    by_module: dict[str, int] = {}
    for name, p in model.named_parameters():
        top = name.split(".")[0]
        by_module[top] = by_module.get(top, 0) + p.numel()
    return {"total": total, "trainable": trainable, "frozen": total - trainable, "by_module": by_module}


def _mem(r: dict) -> str:
    if "peak_rss_gib" in r:
        return f"{r['peak_rss_gib']:.2f} GiB RSS"
    return f"{r['peak_allocated_mib']:.0f} MiB alloc / {r['peak_reserved_mib']:.0f} reserved"


def format_report(report: dict) -> str:
    lines = [f"torch {report['torch']}, {report['threads']} threads, sam={report['sam']}, "
             f"{report['cameras']} cameras, B=1 x G=2", ""]
    p = report.get("params")
    if p:
        lines += [f"parameters: total {p['total']:,}  trainable {p['trainable']:,}  frozen {p['frozen']:,}",
                  "  " + "  ".join(f"{k} {v:,}" for k, v in p["by_module"].items()), ""]
    hdr = (f"{'checkout':14} {'device':6} {'size':8} {'part':8} {'ms':>9} {'cpu ms':>9} {'ms/frame':>9} "
           f"{'peak memory':>30} {'speed-up':>9} {'(cpu)':>7} {'mem ratio':>9}")
    lines += [hdr, "-" * len(hdr)]
    for e in report["results"]:
        c = e["config"]
        r = e["result"]
        size = f"{c['height']}x{c['width']}"
        if "error" in r:
            lines.append(f"{c['label']:14} {c['device']:6} {size:8} {c['part']:8} {'-':>9} {'':>9} {'':>9} "
                         f"{'not measured: ' + r['error']:>30}")
            continue
        per_frame = f"{r['ms_per_frame']:9.0f}" if "ms_per_frame" in r else f"{'':9}"
        sp, cs, mr = e.get("speedup"), e.get("cpu_speedup"), e.get("memory_ratio")
        fmt = lambda v, w: "" if v is None else f"{v:{w - 1}.2f}x"
        lines.append(f"{c['label']:14} {c['device']:6} {size:8} {c['part']:8} {r['ms']:9.0f} {r['cpu_ms']:9.0f} "
                     f"{per_frame} {_mem(r):>30} {fmt(sp, 9):>9} {fmt(cs, 7):>7} {fmt(mr, 9):>9}")
    lines.append("speed-up = baseline time / this time (wall; cpu: CPU time of the process's threads); mem ratio = "
                 "this peak / baseline peak (against the first --baseline, same device, size and part).")
    for e in report["results"]:
        prof = e["result"].get("profile")
        if not prof:
            continue
        c = e["config"]
        total = next((r["ms"] for r in prof if r["range"] == "step"), None)
        lines += ["", f"profile: {c['label']} {c['device']} {c['height']}x{c['width']} {c['part']} "
                  f"(inclusive ms; peak = the step's live tensor memory inside the range, above its start)",
                  f"{'range':44} {'ms':>10} {'share':>6} {'calls':>5} {'peak MiB':>9}"]
        for r in prof:
            share = f"{100 * r['ms'] / total:5.1f}%" if (total and r["ms"] is not None) else ""
            ms = "" if r["ms"] is None else f"{r['ms']:10.0f}"
            calls = "" if r["calls"] is None else str(r["calls"])
            pk = "" if r["peak_mib"] is None else f"{r['peak_mib']:9.0f}"
            lines.append(f"{r['range']:44} {ms:>10} {share:>6} {calls:>5} {pk:>9}")
    return "\n".join(lines)


def table_v(report: dict) -> dict | None:
    """The paper's Table V figures from CUDA results at 448x800 (None without them)."""
    out = {}
    for e in report["results"]:
        c, r = e["config"], e["result"]
        if c["label"] != "this" or c["device"] != "cuda" or (c["height"], c["width"]) != (448, 800) or "error" in r:
            continue
        if c["part"] == "infer":
            out.update(infer_ms_per_frame=r["ms_per_frame"], infer_ms_per_sample=r["ms"],
                       infer_peak_allocated_mib=r["peak_allocated_mib"], infer_peak_reserved_mib=r["peak_reserved_mib"])
        else:
            out.update(train_samples_per_s=r["samples_per_s"], train_peak_allocated_mib=r["peak_allocated_mib"],
                       train_peak_reserved_mib=r["peak_reserved_mib"])
    if not out:
        return None
    out["note"] = ("one sample = 2 frames x 6 cameras; per frame = per sample / 2; peak memory is that of one "
                   "sample (model weights included)")
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--sizes", type=parse_size, nargs="+", default=[(384, 640), (448, 800)], help="HxW list")
    ap.add_argument("--parts", nargs="+", choices=PARTS, default=["train", "infer"],
                    help="train, infer (default both); semantic: the semantic loss alone on one image")
    ap.add_argument("--cameras", type=int, default=6, help="cameras per frame (fewer: a cheaper proxy)")
    ap.add_argument("--repeats", type=int, default=2, help="timed repeats (median reported)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed runs before timing")
    ap.add_argument("--devices", nargs="+", choices=["cpu", "cuda"], default=None,
                    help="default: cuda when available, else cpu")
    ap.add_argument("--sam", choices=["tiny", "mobilesam"], default="mobilesam",
                    help="semantic encoder (default mobilesam, the paper's)")
    ap.add_argument("--sam-checkpoint", default=None, help="mobile_sam.pt (optional; timing does not need it)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="model.KEY=VALUE|loss.KEY=VALUE",
                    help="ModelConfig / LossConfig override for this checkout (YAML value), repeatable")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads in each measurement")
    ap.add_argument("--profile", action="store_true", help="add a torch.profiler breakdown of one step")
    ap.add_argument("--baseline", type=parse_baseline, action="append", default=[], metavar="LABEL=PATH",
                    help="another checkout measured in the same run (ratios against the first)")
    ap.add_argument("--baseline-set", dest="baseline_sets", action="append", default=[],
                    metavar="model.KEY=VALUE|loss.KEY=VALUE", help="--set for the baseline checkouts")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=model.KEY=VALUE[,loss.KEY=VALUE...]",
                    help="this checkout again with these overrides (on top of --set), measured in the same run")
    ap.add_argument("--channels-last", action="store_true", help="channels-last convolution weights (CUDA)")
    ap.add_argument("--compile", action="store_true", help="torch.compile the model (CUDA)")
    ap.add_argument("--rounds", type=int, default=1,
                    help="measure the whole list this many times, interleaved (A B A B ...); times are the median "
                         "over all rounds' repeats, memory the largest (on a shared machine the load varies)")
    ap.add_argument("--rss-limit-gib", type=float, default=20.0, help="kill a measurement above this RSS (0: off)")
    ap.add_argument("--timeout-s", type=float, default=3600.0, help="kill a measurement after this long")
    ap.add_argument("--quick", action="store_true", help="64x96, stand-in SAM, 1 repeat, no warm-up (smoke test)")
    ap.add_argument("--json", default=None, help="write the report here (atomic)")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--worker-out", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.worker:
        if os.environ.get("SEMISMD_BENCH_PARENT"):
            die_with_parent(int(os.environ["SEMISMD_BENCH_PARENT"]))
        res = measure(json.loads(Path(args.worker).read_text()))
        Path(args.worker_out).write_text(json.dumps(res))
        return res

    end_children_on_signal()
    import torch
    import yaml

    from pipeline.fileio import write_atomic

    if args.quick:
        args.sizes, args.repeats, args.warmup, args.sam = [(64, 96)], 1, 0, "tiny"
    if args.cameras < 2:
        ap.error("--cameras must be >= 2 (the spatial attention pairs neighbours)")
    devices = args.devices or (["cuda"] if torch.cuda.is_available() else ["cpu"])
    if "cuda" in devices and not torch.cuda.is_available():
        ap.error("--devices cuda: no CUDA device is available")
    def parse_sets(items: list[str], flag: str) -> dict[str, dict]:
        out: dict[str, dict] = {"model": {}, "loss": {}}
        for s in items:
            key, sep, value = s.partition("=")
            section, _, name = key.partition(".")
            if not sep or section not in out or not name:
                ap.error(f"{flag} {s!r}: expected model.KEY=VALUE or loss.KEY=VALUE")
            out[section][name] = yaml.safe_load(value)
        return out

    overrides = parse_sets(args.sets, "--set")
    base_overrides = parse_sets(args.baseline_sets, "--baseline-set")
    variants: dict[str, dict] = {}
    for v in args.variant:
        name, sep, body = v.partition("=")
        if not sep or not name or name == "this" or name in dict(args.baseline):
            ap.error(f"--variant {v!r}: expected NAME=model.KEY=VALUE[,...] with a new NAME")
        extra = parse_sets([x for x in body.split(",") if x], "--variant")
        variants[name] = {k: {**overrides[k], **extra[k]} for k in ("model", "loss")}
    checkouts = [("this", str(REPO_ROOT))] + [(n, str(REPO_ROOT)) for n in variants] + list(args.baseline)
    configs = [Config(label, path, dev, h, w, part) for dev in devices for (h, w) in args.sizes
               for part in args.parts for label, path in reversed(checkouts)]
    report = {"torch": torch.__version__, "threads": args.threads or torch.get_num_threads(), "sam": args.sam,
              "cameras": args.cameras, "sizes": [f"{h}x{w}" for h, w in args.sizes], "repeats": args.repeats,
              "warmup": args.warmup, "baselines": dict(args.baseline), "overrides": overrides,
              "baseline_overrides": base_overrides,
              "params": param_counts(args.sam), "results": []}
    if torch.cuda.is_available():
        report["cuda_device"] = torch.cuda.get_device_name(0)
    def settings(label: str) -> dict:
        return overrides if label == "this" else variants.get(label, base_overrides)

    report["variants"] = variants
    merged: dict[int, dict] = {}
    for rnd in range(max(1, args.rounds)):
        for i, cfg in enumerate(configs):
            spec = {"checkout": cfg.checkout, "device": cfg.device, "height": cfg.height, "width": cfg.width,
                    "cameras": args.cameras, "sam": args.sam, "sam_checkpoint": args.sam_checkpoint, "part": cfg.part,
                    "repeats": args.repeats, "warmup": args.warmup, "threads": args.threads,
                    "profile": args.profile and rnd == 0, "channels_last": args.channels_last, "compile": args.compile,
                    # --set applies to this checkout only, --baseline-set to the baselines
                    "model": settings(cfg.label)["model"], "loss": settings(cfg.label)["loss"]}
            print(f"measuring {cfg.name()} (round {rnd + 1}) ...", file=sys.stderr, flush=True)
            res = run_worker(spec, args.rss_limit_gib, args.timeout_s, args.threads)
            if "error" in res:
                print(f"  {cfg.name()}: not measured: {res['error']}\n{res.get('log_tail', '')}", file=sys.stderr)
            prev = merged.get(i)
            if prev is None or "error" in prev:
                merged[i] = res
            elif "error" not in res:
                for k in ("ms_all", "cpu_ms_all"):
                    prev[k] = prev[k] + res[k]
                prev["ms"] = sorted(prev["ms_all"])[len(prev["ms_all"]) // 2]
                prev["cpu_ms"] = sorted(prev["cpu_ms_all"])[len(prev["cpu_ms_all"]) // 2]
                prev["ms_mean"] = sum(prev["ms_all"]) / len(prev["ms_all"])
                for k in ("peak_rss_gib", "peak_allocated_mib", "peak_reserved_mib"):
                    if k in res:
                        prev[k] = max(prev[k], res[k])
                if "ms_per_frame" in prev:
                    prev["ms_per_frame"] = prev["ms"] / G
                if "samples_per_s" in prev:
                    prev["samples_per_s"] = 1e3 / prev["ms"]
                prev["rounds"] = prev.get("rounds", 1) + 1
    for i, cfg in enumerate(configs):
        report["results"].append({"config": dataclasses.asdict(cfg), "result": merged[i]})
    if args.baseline:
        base_label = args.baseline[0][0]
        index = {(e["config"]["label"], e["config"]["device"], e["config"]["height"], e["config"]["width"],
                  e["config"]["part"]): e["result"] for e in report["results"]}
        for e in report["results"]:
            c, r = e["config"], e["result"]
            b = index.get((base_label, c["device"], c["height"], c["width"], c["part"]))
            if c["label"] == base_label or b is None or "error" in r or "error" in b:
                continue
            e["speedup"] = b["ms"] / r["ms"]
            e["cpu_speedup"] = b["cpu_ms"] / r["cpu_ms"]
            key = "peak_rss_gib" if "peak_rss_gib" in r else "peak_allocated_mib"
            e["memory_ratio"] = r[key] / b[key]
    tv = table_v(report)
    if tv:
        report["table_v"] = tv
    print(format_report(report))
    if args.json:
        write_atomic(args.json, json.dumps(report, indent=2))
    failed = [e for e in report["results"] if "error" in e["result"] and not
              e["result"]["error"].startswith("resident memory passed")]
    if failed and argv is None:
        sys.exit(1)
    return report


if __name__ == "__main__":
    main()
