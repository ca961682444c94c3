"""Benchmark the Semi-SMD network: parameters, time and peak memory per sample.

One sample = 2 frames x 6 cameras (B = 1), as in training.  For each device and size:

* CPU (always): forward (train mode, with autograd) and forward+backward wall time,
  and the peak increase of the process's resident memory during the step (sampled
  every 2 ms from /proc/self/statm; CPU has no allocator statistics like CUDA's).
* CUDA (when present): the same training step under bf16 autocast, plus inference
  (eval, no_grad, bf16): time per sample and peak allocated GPU memory, the figures of
  the paper's Table 6 (which reports "one frame": we print the time per sample and
  per frame = per sample / 2, labelled).

The SAM encoder is the small stand-in on CPU by default (MobileSAM at 1024 px costs
about 1 s per image on a laptop CPU) and MobileSAM on CUDA; ``--sam`` overrides both.
Without ``--sam-checkpoint`` MobileSAM is random-initialised: the timing is the same.

    python jobs/benchmark_model.py                       # 384x640 and 448x800, CPU (+ CUDA)
    python jobs/benchmark_model.py --quick --json out.json   # 64x96, 1 repeat (smoke test)
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

from semismd.model import ModelConfig, SemiSMD  # noqa: E402
from pipeline.fileio import write_atomic  # noqa: E402

G, N = 2, 6


class RSSPeak:
    """Peak resident set size (bytes) above the level at entry, sampled in a thread."""

    def __init__(self, interval_s: float = 0.002):
        self.interval_s = interval_s
        self.page = os.sysconf("SC_PAGE_SIZE")
        self.peak = 0

    def _rss(self) -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * self.page

    def __enter__(self):
        self.base = self._rss()
        self.peak = self.base
        self._stop = threading.Event()

        def run():
            while not self._stop.is_set():
                self.peak = max(self.peak, self._rss())
                time.sleep(self.interval_s)

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._rss())
        self.increase = self.peak - self.base


def make_inputs(h: int, w: int, device: torch.device):
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, G, N, 3, h, w, generator=g)
    K = torch.zeros(1, G, N, 3, 3)
    K[..., 0, 0] = K[..., 1, 1] = 0.8 * w
    K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = (w - 1) / 2, (h - 1) / 2, 1.0
    E = torch.eye(4).expand(1, N, 4, 4).clone()
    return images.to(device), K.to(device), E.to(device)


def step_loss(out: dict) -> torch.Tensor:
    """A loss touching every output (depth at all scales, pose), like training does."""
    return sum(d.mean() for d in out["depth"]) + out["translation"].abs().sum() + out["axisangle"].abs().sum()


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_it(fn, device: torch.device, repeats: int, warmup: int) -> float:
    """Median wall time of fn() in milliseconds."""
    for _ in range(warmup):
        fn()
    sync(device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append((time.perf_counter() - t0) * 1e3)
    return sorted(times)[len(times) // 2]


def bench_one(model: SemiSMD, device: torch.device, h: int, w: int, repeats: int, warmup: int) -> dict:
    images, K, E = make_inputs(h, w, device)
    amp = device.type == "cuda"  # bf16 autocast on GPU, fp32 on CPU (DESIGN.md §8)

    def forward():
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=amp):
            return model(images, K, E)

    def train_step():
        model.zero_grad(set_to_none=True)
        step_loss(forward()).backward()

    def infer():
        with torch.no_grad():
            forward()

    res = {"device": device.type, "height": h, "width": w, "amp": "bf16" if amp else "fp32"}
    model.train()
    res["forward_ms"] = time_it(forward, device, repeats, warmup)
    res["forward_backward_ms"] = time_it(train_step, device, repeats, warmup)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
        train_step()
        sync(device)
        res["train_peak_mib"] = (torch.cuda.max_memory_allocated(device) - base) / 2**20
        model.zero_grad(set_to_none=True)
        model.eval()
        res["infer_ms_per_sample"] = time_it(infer, device, repeats, warmup)
        res["infer_ms_per_frame"] = res["infer_ms_per_sample"] / G
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
        infer()
        sync(device)
        res["infer_peak_mib"] = (torch.cuda.max_memory_allocated(device) - base) / 2**20
        res["total_reserved_mib"] = torch.cuda.max_memory_reserved(device) / 2**20
    else:
        with RSSPeak() as mem:
            train_step()
        res["train_peak_rss_increase_mib"] = mem.increase / 2**20
        model.zero_grad(set_to_none=True)
        model.eval()
        res["infer_ms_per_sample"] = time_it(infer, device, repeats, warmup)
        res["infer_ms_per_frame"] = res["infer_ms_per_sample"] / G
        with RSSPeak() as mem:
            infer()
        res["infer_peak_rss_increase_mib"] = mem.increase / 2**20
    return res


def param_counts(model: SemiSMD) -> dict:
    total = sum(p.numel() for p in model.parameters())
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    by_module = {}
    for name, p in model.named_parameters():
        top = name.split(".")[0]
        by_module[top] = by_module.get(top, 0) + p.numel()
    return {"total": total, "trainable": trainable, "frozen": total - trainable, "by_module": by_module}


def parse_size(s: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {s!r}: expected HxW, e.g. 448x800") from None
    return h, w


def format_table(report: dict) -> str:
    lines = []
    for dev, p in report["params"].items():
        lines += [f"parameters ({dev}, sam={report['config'][dev]['sam_encoder']}): total {p['total']:,}  "
                  f"trainable {p['trainable']:,}  frozen {p['frozen']:,}",
                  "  " + "  ".join(f"{k} {v:,}" for k, v in p["by_module"].items())]
    hdr = (f"{'device':6} {'sam':9} {'size':8} {'amp':4} {'fwd ms':>9} {'fwd+bwd ms':>11} {'train MiB':>10} "
           f"{'infer ms/sample':>16} {'ms/frame':>9} {'infer MiB':>10}")
    lines += [hdr, "-" * len(hdr)]
    for r in report["results"]:
        tm = r.get("train_peak_mib", r.get("train_peak_rss_increase_mib"))
        im = r.get("infer_peak_mib", r.get("infer_peak_rss_increase_mib"))
        lines.append(f"{r['device']:6} {r['sam']:9} {r['height']}x{r['width']:<5} {r['amp']:4} {r['forward_ms']:9.1f} "
                     f"{r['forward_backward_ms']:11.1f} {tm:10.1f} {r['infer_ms_per_sample']:16.1f} "
                     f"{r['infer_ms_per_frame']:9.1f} {im:10.1f}")
    lines.append("memory: CUDA = peak allocated above the model's own; CPU = peak RSS increase during the step. "
                 "ms/frame = per sample / 2 frames.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=parse_size, nargs="+", default=[(384, 640), (448, 800)], help="HxW list")
    ap.add_argument("--repeats", type=int, default=2, help="timed repeats (median reported)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed runs before timing")
    ap.add_argument("--devices", nargs="+", choices=["cpu", "cuda"], default=None,
                    help="default: cpu, plus cuda when available")
    ap.add_argument("--sam", choices=["tiny", "mobilesam"], default=None,
                    help="SAM encoder (default: tiny on CPU, mobilesam on CUDA)")
    ap.add_argument("--sam-checkpoint", default=None, help="mobile_sam.pt (optional; timing does not need it)")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--quick", action="store_true", help="64x96, 1 repeat, no warm-up (smoke test)")
    ap.add_argument("--json", default=None, help="write the report here (atomic)")
    args = ap.parse_args(argv)
    if args.quick:
        args.sizes, args.repeats, args.warmup = [(64, 96)], 1, 0
    if args.threads:
        torch.set_num_threads(args.threads)
    devices = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    if "cuda" in devices and not torch.cuda.is_available():
        ap.error("--devices cuda: no CUDA device is available")
    report = {"torch": torch.__version__, "cpu_threads": torch.get_num_threads(), "samples": f"B=1 x G={G} x N={N}",
              "results": []}
    if torch.cuda.is_available():
        report["cuda_device"] = torch.cuda.get_device_name(0)
    for dev_name in devices:
        device = torch.device(dev_name)
        sam = args.sam or ("tiny" if dev_name == "cpu" else "mobilesam")
        cfg = ModelConfig(sam_encoder=sam, sam_checkpoint=args.sam_checkpoint if sam == "mobilesam" else None)
        torch.manual_seed(0)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="MobileSAMEncoder without sam_checkpoint")
            model = SemiSMD(cfg).to(device)
        report.setdefault("config", {})[dev_name] = cfg.to_dict()
        report.setdefault("params", {})[dev_name] = param_counts(model)  # the SAM choice changes the frozen part
        for h, w in args.sizes:
            r = bench_one(model, device, h, w, args.repeats, args.warmup)
            r["sam"] = sam
            report["results"].append(r)
            print(f"done {dev_name} {h}x{w}", file=sys.stderr, flush=True)
        del model
        if device.type == "cuda":
            torch.cuda.empty_cache()
    print(format_table(report))
    if args.json:
        write_atomic(args.json, json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
