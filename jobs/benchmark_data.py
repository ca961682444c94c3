"""Data benchmark: the streaming loader against a per-file Dataset and the decode-only limit.

    python jobs/benchmark_data.py --json bench.json            # 800x448, 1 and 2 workers
    python jobs/benchmark_data.py --quick --json /tmp/q.json   # tiny smoke run

What is measured, all in this one run (ratios are only meaningful within a run):

* ``loader``      pipeline.loader at batch size 1 (one frame pair per GPU, as in
                  training), train mode, no augmentation: tar -> decode -> collate
                  in the workers, tensors to the main process.
* ``loader_compact``  the same with ``compact=True``: images uint8 and masks bool
                  in the batch (the float conversion then happens on the GPU).
* ``per_file``    the same frame pairs as loose files (one directory per sample:
                  meta.json + 12 JPEGs + the PNGs), read the way a typical PyTorch
                  Dataset does: ``__getitem__`` opens and decodes each file with cv2,
                  builds the same tensors, default collate, DataLoader with the same
                  number of workers.
* ``decode_jpeg`` the decode-only limit: the same JPEG bytes, held in memory,
                  decoded with ``cv2.imdecode`` by the same number of processes and
                  nothing else.
* ``decode_all``  the same for every member the loader decodes (JPEGs and the
                  depth/prior/sky/occ PNGs): what any reader of these shards must pay.

Data: ``--unique`` frame pairs are rendered by the synthetic world
(pipeline.sources.synthetic.SyntheticWorld) at the benchmark size, and
``--samples`` samples are made from them under new keys (decoding cost depends
on the bytes, not on the key, and rendering hundreds of 800x448 frames would
dominate the run), written by pipeline.writer.write_shards, and copied member
by member into the per-file directory.  Everything is read from the page cache
(the files were just written), so the per-file baseline does not pay for slow
storage here; on network file systems it would.  Rates depend on the load
other processes put on the machine; ``cpu_ms_per_sample`` (CPU time of all
processes involved) much less so.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import platform
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable as a script from anywhere

from pipeline import loader as L  # noqa: E402
from pipeline.fileio import write_atomic  # noqa: E402
from pipeline.schema import (  # noqa: E402
    DEPTH_SCALE, PRIOR_SCALE, G, N, make_key, image_member, depth_member, prior_member, sky_member, occ_member,
)
from pipeline.sources.synthetic import SyntheticWorld  # noqa: E402
from pipeline.writer import iter_shard_samples, write_shards  # noqa: E402

IMAGES_PER_SAMPLE = G * N
METHODS = ("loader", "loader_compact", "per_file", "decode_jpeg", "decode_all")


# ----------------------------------------------------------------------------- data


class ReplicatedFrames:
    """A ShardSource that serves ``samples`` frame pairs made of a few rendered ones, under new keys.

    Decoding cost depends on the bytes, not on the key, and rendering hundreds
    of 800x448 frames would dominate the benchmark; the shards themselves are
    written by the project's writer (pipeline.writer.write_shards), so they have
    exactly the layout of real shard sets.
    """

    name = "synthetic"

    def __init__(self, pairs: list, samples: int, version: str):
        self.pairs, self.samples, self.version = pairs, samples, version

    def specs(self) -> list[int]:
        return list(range(self.samples))

    def build(self, i: int):
        u = len(self.pairs)
        return dataclasses.replace(self.pairs[i % u], key=make_key("synthetic", f"bench{i // u}", i % u),
                                   scene=f"bench{i // u}")


def build_data(workdir: Path, height: int, width: int, unique: int, samples: int, samples_per_shard: int,
               seed: int, images_only: bool = False) -> dict:
    """Render ``unique`` frame pairs; write ``samples`` samples as shards and as loose files (same bytes)."""
    world = SyntheticWorld(scenes=1, frames_per_scene=max(2, unique), height=height, width=width, seed=seed)
    t0 = time.perf_counter()
    pairs = [world.build(spec) for spec in world.specs()[:unique]]
    if images_only:  # JSON + JPEGs only: the loader's work is then comparable with the JPEG-only limit
        pairs = [dataclasses.replace(p, depth=None, prior=None, sky=None, occ=None) for p in pairs]
    render_s = time.perf_counter() - t0
    shard_dir, file_dir = workdir / "shards", workdir / "files"
    for d in (shard_dir, file_dir):
        if d.exists():
            shutil.rmtree(d)
        d.mkdir(parents=True)
    source = ReplicatedFrames(pairs, samples, world.version)
    manifest = write_shards(source, shard_dir, samples_per_shard=samples_per_shard, workers=1, progress=False,
                            build_args={**world.config, "benchmark_samples": samples, "unique": unique})
    jpeg, every, kinds, nbytes = [], [], set(), 0
    for entry in manifest["shards"]:
        for sample in iter_shard_samples(shard_dir / entry["name"]):
            sd = file_dir / sample["__key__"]
            sd.mkdir()
            for member, data in sample.items():
                if member == "__key__":
                    continue
                (sd / ("meta.json" if member == "json" else member)).write_bytes(data)
                nbytes += len(data)
                kinds.add(member.split(".", 2)[-1] if member != "json" else "json")
                if member.endswith(".jpg"):
                    jpeg.append(data)
                    every.append((data, cv2.IMREAD_COLOR))
                elif member.endswith(".png"):
                    every.append((data, cv2.IMREAD_UNCHANGED))
    return {"shard_dir": shard_dir, "file_dir": file_dir, "jpeg": jpeg, "every": every, "render_s": render_s,
            "bytes_per_sample": nbytes / samples, "members": sorted(kinds)}


# ----------------------------------------------------------------------------- per-file baseline


class PerFileFramePairs(Dataset):
    """A typical map-style Dataset: one directory per sample, every file opened and decoded in __getitem__."""

    def __init__(self, root: Path):
        self.dirs = sorted(p for p in Path(root).iterdir() if p.is_dir())

    def __len__(self):
        return len(self.dirs)

    def __getitem__(self, i):
        d = self.dirs[i]
        meta = json.loads((d / "meta.json").read_text())
        h, w = meta["image_size"]
        present = set(meta["members"])
        images = torch.empty(G, N, 3, h, w)
        depth = torch.zeros(G, N, 1, h, w)
        prior = torch.zeros(G, N, 1, h, w)
        sky = torch.zeros(G, N, 1, h, w)
        occ = torch.zeros(N, 1, h, w)
        for g in range(G):
            for n in range(N):
                bgr = cv2.imread(str(d / image_member(g, n)), cv2.IMREAD_COLOR)
                images[g, n] = torch.from_numpy(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)).permute(2, 0, 1).float() / 255
                if "depth" in present:
                    a = cv2.imread(str(d / depth_member(g, n)), cv2.IMREAD_UNCHANGED)
                    depth[g, n, 0] = torch.from_numpy(a.astype(np.float32) / DEPTH_SCALE)
                if "prior" in present:
                    a = cv2.imread(str(d / prior_member(g, n)), cv2.IMREAD_UNCHANGED)
                    prior[g, n, 0] = torch.from_numpy(a.astype(np.float32) / PRIOR_SCALE)
                if "sky" in present:
                    a = cv2.imread(str(d / sky_member(g, n)), cv2.IMREAD_UNCHANGED)
                    sky[g, n, 0] = torch.from_numpy(a > 127)
        if "occ" in present:
            for n in range(N):
                occ[n, 0] = torch.from_numpy(cv2.imread(str(d / occ_member(n)), cv2.IMREAD_UNCHANGED) > 127)
        return {
            "images": images, "K": torch.tensor(meta["K"], dtype=torch.float32),
            "E": torch.tensor(meta["E"], dtype=torch.float32),
            "T_world_ego": torch.tensor(meta["T_world_ego"], dtype=torch.float32),
            "depth": depth, "prior": prior, "sky": sky, "occ": occ,
            "has_depth": "depth" in present, "has_prior": "prior" in present, "has_sky": "sky" in present,
            "has_occ": "occ" in present, "depth_range": torch.tensor(meta["depth_range"], dtype=torch.float32),
            "key": meta["key"],
        }


def _worker_init(_):
    cv2.setNumThreads(1)


def cpu_seconds() -> float:
    """CPU time of this process and of its finished (joined) children, user + system."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def result(n: int, seconds: float, cpu: float) -> dict:
    # cpu_ms_per_sample is what the work costs regardless of other load on the
    # machine; samples_per_s is what a trainer sees, and depends on that load
    return {"samples": n, "seconds": seconds, "samples_per_s": n / seconds,
            "images_per_s": n * IMAGES_PER_SAMPLE / seconds, "cpu_ms_per_sample": 1000 * cpu / n}


def time_loader(make_iterable, expected: int) -> dict:
    c0, t0 = cpu_seconds(), time.perf_counter()
    n = 0
    it = make_iterable()
    for batch in it:
        n += len(batch["key"])
    del it  # joins the DataLoader's workers, so their CPU time is counted
    dt, cpu = time.perf_counter() - t0, cpu_seconds() - c0
    if n != expected:
        raise RuntimeError(f"benchmark read {n} samples, expected {expected}")
    return result(n, dt, cpu)


def run_loader(shard_dir: Path, workers: int, samples: int, compact: bool = False) -> dict:
    cfg = L.LoaderConfig(str(shard_dir), batch_size=1, num_workers=workers, shuffle_buffer=4, train=True,
                         compact=compact)
    ld = L.build_loader(cfg)
    return time_loader(lambda: iter(ld), len(ld))


def run_per_file(file_dir: Path, workers: int, samples: int) -> dict:
    ds = PerFileFramePairs(file_dir)
    dl = DataLoader(ds, batch_size=1, shuffle=True, num_workers=workers, persistent_workers=False,
                    worker_init_fn=_worker_init if workers else None,
                    generator=torch.Generator().manual_seed(0))
    return time_loader(lambda: iter(dl), len(ds))


# ----------------------------------------------------------------------------- decode-only limit

_BLOBS: list[bytes] = []  # set before forking: children inherit it without copying through a pipe


def _decode_worker(indices, start, flags):
    cv2.setNumThreads(1)
    start.wait()
    for i in indices:
        if cv2.imdecode(np.frombuffer(_BLOBS[i], np.uint8), flags[i]) is None:
            raise RuntimeError(f"blob {i} does not decode")


def run_decode_only(blobs: list[bytes], flags: list[int], processes: int, samples: int) -> dict:
    global _BLOBS
    _BLOBS = blobs
    ctx = mp.get_context("fork")
    start = ctx.Event()
    procs = [ctx.Process(target=_decode_worker, args=(range(p, len(blobs), processes), start, flags))
             for p in range(processes)]
    c0 = cpu_seconds()
    for p in procs:
        p.start()
    time.sleep(0.2)  # let the processes reach the start line (their start-up is not decoding)
    t0 = time.perf_counter()
    start.set()
    for p in procs:
        p.join()
    dt, cpu = time.perf_counter() - t0, cpu_seconds() - c0
    if any(p.exitcode != 0 for p in procs):
        raise RuntimeError("a decode-only process failed")
    return result(samples, dt, cpu)


# ----------------------------------------------------------------------------- main


def run(args) -> dict:
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    tmp = None
    if args.workdir:
        workdir = Path(args.workdir)
        workdir.mkdir(parents=True, exist_ok=True)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="benchmark_data-")
        workdir = Path(tmp.name)
    try:
        data = build_data(workdir, args.height, args.width, args.unique, args.samples, args.samples_per_shard,
                          args.seed, images_only=args.images_only)
        jpeg, every = data["jpeg"], data["every"]  # the decode-only processes decode exactly what the loader reads
        results = {name: {} for name in METHODS}
        for w in args.workers:
            for rep in range(args.repeats):
                trial = {
                    "loader": run_loader(data["shard_dir"], w, args.samples),
                    "loader_compact": run_loader(data["shard_dir"], w, args.samples, compact=True),
                    "per_file": run_per_file(data["file_dir"], w, args.samples),
                    "decode_jpeg": run_decode_only(jpeg, [cv2.IMREAD_COLOR] * len(jpeg), max(1, w), args.samples),
                    "decode_all": run_decode_only([b for b, _ in every], [f for _, f in every], max(1, w),
                                                  args.samples),
                }
                for name, r in trial.items():  # keep each method's best repeat (least disturbed by others)
                    best = results[name].get(str(w))
                    if best is None or r["samples_per_s"] > best["samples_per_s"]:
                        results[name][str(w)] = r
        ratios = {}
        for w in map(str, args.workers):
            ratios[w] = {}
            for name in ("loader", "loader_compact"):
                lo = results[name][w]["samples_per_s"]
                for base in ("per_file", "decode_jpeg", "decode_all"):
                    ratios[w][f"{name}_vs_{base}"] = lo / results[base][w]["samples_per_s"]
                    # the same comparison in CPU cost per sample (robust to other load): base / ours
                    ratios[w][f"{name}_vs_{base}_cpu"] = (results[base][w]["cpu_ms_per_sample"]
                                                          / results[name][w]["cpu_ms_per_sample"])
        report = {
            "config": {"height": args.height, "width": args.width, "samples": args.samples, "unique": args.unique,
                       "samples_per_shard": args.samples_per_shard, "workers": args.workers,
                       "repeats": args.repeats, "batch_size": 1, "quick": bool(args.quick),
                       "images_only": bool(args.images_only)},
            "data": {"source": "pipeline.sources.synthetic.SyntheticWorld", "members": data["members"],
                     "bytes_per_sample": data["bytes_per_sample"], "render_seconds": data["render_s"]},
            "machine": {"cpu_count": os.cpu_count(), "loadavg_1min": os.getloadavg()[0],
                        "python": platform.python_version(), "torch": torch.__version__, "opencv": cv2.__version__},
            "results": results,
            "ratios": ratios,
            "goals": {"loader_vs_per_file": 3.0, "loader_vs_decode_jpeg": 0.9},
        }
    finally:
        if tmp is not None:
            tmp.cleanup()
    return report


def print_table(report: dict) -> None:
    c = report["config"]
    print(f"data benchmark: {c['width']}x{c['height']}, {c['samples']} samples "
          f"({report['data']['bytes_per_sample'] / 1e6:.2f} MB each: {', '.join(report['data']['members'])}), "
          f"batch 1, best of {c['repeats']}; load {report['machine']['loadavg_1min']:.1f} "
          f"on {report['machine']['cpu_count']} CPUs")
    print(f"{'method':<16}{'workers':>8}{'samples/s':>11}{'images/s':>10}{'vs per-file':>13}{'vs jpeg-only':>14}"
          f"{'vs all-decode':>15}{'CPU ms/sample':>15}")
    for w in map(str, c["workers"]):
        for name in METHODS:
            r = report["results"][name][w]
            rel = [r["samples_per_s"] / report["results"][b][w]["samples_per_s"]
                   for b in ("per_file", "decode_jpeg", "decode_all")]
            print(f"{name:<16}{w:>8}{r['samples_per_s']:>11.2f}{r['images_per_s']:>10.1f}"
                  f"{rel[0]:>12.2f}x{rel[1]:>13.2f}x{rel[2]:>14.2f}x{r['cpu_ms_per_sample']:>15.1f}")


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the results here (atomically)")
    ap.add_argument("--workdir", help="where to write the benchmark shards and files (default: a temp dir)")
    ap.add_argument("--height", type=int, default=448)
    ap.add_argument("--width", type=int, default=800)
    ap.add_argument("--unique", type=int, default=4, help="distinct frame pairs rendered")
    ap.add_argument("--samples", type=int, default=48, help="samples read per measurement")
    ap.add_argument("--samples-per-shard", type=int, default=4)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--images-only", action="store_true",
                    help="shards with JSON + JPEGs only (no depth/prior/sky PNGs)")
    ap.add_argument("--quick", action="store_true", help="tiny smoke run (48x80, 8 samples, 1 repeat)")
    args = ap.parse_args(argv)
    if args.quick:
        args.height, args.width, args.unique, args.samples, args.samples_per_shard, args.repeats = 48, 80, 2, 8, 2, 1
    if min(args.workers) < 0 or args.samples < 1 or args.unique < 1:
        ap.error("--workers must be >= 0, --samples and --unique >= 1")
    if -(-args.samples // args.samples_per_shard) < max(args.workers):
        ap.error(f"{args.samples} samples in shards of {args.samples_per_shard} are too few shards for "
                 f"{max(args.workers)} workers")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    report = run(args)
    print_table(report)
    if args.json:
        write_atomic(args.json, json.dumps(report, indent=1) + "\n")
    return report


if __name__ == "__main__":
    main()
