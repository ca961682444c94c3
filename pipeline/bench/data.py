"""Data benchmark: member decode costs, the loader against its limits, and the shard builder
(the logic of ``jobs/benchmark_data.py``: ``main(argv)``).

    python jobs/benchmark_data.py --json bench/data.json            # 800x448, 1 and 2 workers, everything
    python jobs/benchmark_data.py --quick --json /tmp/q.json        # tiny smoke run
    python jobs/benchmark_data.py --parts loader --json ...         # only one part (members, loader, builder)

Everything is measured in this one run; only ratios within a run mean anything
(other processes on the machine move the absolute rates).  Each method keeps
its best of ``--repeats`` (the one least disturbed by other load).

members   Decode cost per member kind, in one process: schema 1's PNGs (what shards held before,
          made here with OpenCV from the same arrays) against schema 2's members
          (pipeline/schema.py), milliseconds per member and bytes per member; plus the CRC-32
          check of a whole sample.

loader    With every member the trainer reads (JSON, checksums, 12 JPEGs, depth, prior, sky and
          occlusion masks), batch size 1 (one frame pair per GPU), train mode:
  loader          pipeline.loader as the trainer uses it by default: compact batches (uint8
                  images, bool masks) in worker shared memory; their float conversion runs on
                  the GPU (``batch_to_device``), so it is not CPU work here
  loader_float    the same with ``compact=False`` (float32 batches made by the workers)
  per_file        the baseline: the same frames stored the way per-file datasets usually are
                  (one directory per sample: meta.json, 12 JPEGs, 16-bit PNG depth and prior,
                  PNG masks: schema 1's encodings) and read by a typical map-style Dataset
                  (``__getitem__`` opens and decodes every file with cv2, builds float tensors,
                  default collate, a DataLoader with the same number of workers)
  per_file_same   the same Dataset over loose copies of the shards' own schema-2 members
  decode_limit    the decode-only limit: the shards' member bytes, held in memory, decoded by
                  the same number of processes with the members' own decoders (cv2.imdecode for
                  the JPEGs; zstd + unpacking into an array for the rest) and nothing else
  Top-level keys, each the worst over the worker counts measured (goals from issue 15):
  ``loader_vs_decode_limit`` (>= 0.9), ``loader_vs_per_file`` (>= 3), ``scaling_1_to_2_workers``
  (loader at 2 workers / at 1, >= 1.7).

builder   jobs/build_shards.py's writer (pipeline.writer.write_shards) on a source that does what
          the real sources do per frame: decode 1600x900 camera JPEGs (nuScenes' own, from
          ../shared/data/real when present), crop/resize them to the shard size, and encode the
          sample with its depth, prior and masks; against the limit of that decode + resize +
          encode alone in the same number of processes (no tar, no hashing, no process pool, no
          manifest), at 1 and 2 workers, and its scaling from 1 to 2.

Data: ``--unique`` frame pairs rendered by the synthetic world (rendering hundreds of
800x448 frames would dominate the run), replicated under new keys into ``--samples``
samples, written by pipeline.writer.write_shards.  Everything is read from the page
cache (just written), so the per-file baseline does not pay for slow storage here; on
network file systems and object storage it would.  ``cpu_ms_per_sample`` (CPU time of
all processes involved) moves much less with other load than the rates.
"""
from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import multiprocessing as mp
import os
import platform
import resource
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from pipeline import loader as L
from pipeline import schema
from pipeline.bench import end_children_on_signal
from pipeline.procs import die_with_parent
from pipeline.fileio import write_atomic
from pipeline.imageops import crop_resize_image
from pipeline.schema import G, N, image_member, make_key
from pipeline.sources.synthetic import SyntheticWorld
from pipeline.writer import iter_shard_samples, write_shards

REPO = Path(__file__).resolve().parents[2]

IMAGES_PER_SAMPLE = G * N
LOADER_METHODS = ("loader", "loader_float", "per_file", "per_file_same", "decode_limit")
GOALS = {"loader_vs_decode_limit": 0.9, "loader_vs_per_file": 3.0, "scaling_1_to_2_workers": 1.7}
NUSCENES_JPEGS = REPO.parent / "shared" / "data" / "real" / "nuscenes_kf" / "samples"
KINDS = ("depth", "prior", "sky", "occ")


# ----------------------------------------------------------------------------- data


def with_occlusion(p: schema.FramePair) -> schema.FramePair:
    """The pair with a self-occlusion mask (the synthetic world has none; DDAD does): a body strip at the
    bottom of every camera, so the benchmark reads every member the trainer reads."""
    h, w = p.image_size
    occ = np.zeros((N, h, w), bool)
    occ[:, int(h * 0.85):, int(w * 0.2):int(w * 0.8)] = True
    return dataclasses.replace(p, occ=occ)


class ReplicatedFrames:
    """A ShardSource that serves ``samples`` frame pairs made of a few rendered ones, under new keys."""

    name = "synthetic"

    def __init__(self, pairs: list, samples: int, version: str):
        self.pairs, self.samples, self.version = pairs, samples, version

    def specs(self) -> list[int]:
        return list(range(self.samples))

    def build(self, i: int):
        u = len(self.pairs)
        return dataclasses.replace(self.pairs[i % u], key=make_key("synthetic", f"bench{i // u}", i % u),
                                   scene=f"bench{i // u}")


def render_pairs(height: int, width: int, unique: int, seed: int) -> tuple[list, float]:
    world = SyntheticWorld(scenes=1, frames_per_scene=max(2, unique), height=height, width=width, seed=seed)
    t0 = time.perf_counter()
    pairs = [with_occlusion(world.build(spec)) for spec in world.specs()[:unique]]
    return pairs, time.perf_counter() - t0


def _png(arr: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", arr)
    assert ok
    return buf.tobytes()


def schema1_members(p: schema.FramePair) -> dict[str, bytes]:
    """The PNG members schema 1 stored for ``p`` (same values as schema 2's), keyed by schema-1 member name."""
    out = {}
    for g in range(G):
        for n in range(N):
            out[f"f{g}.{n}.depth.png"] = _png(schema.encode_depth(p.depth[g, n]))
            out[f"f{g}.{n}.prior.png"] = _png(schema.encode_prior(p.prior[g, n]))
            out[f"f{g}.{n}.sky.png"] = _png(p.sky[g, n].astype(np.uint8) * 255)
    for n in range(N):
        out[f"{n}.occ.png"] = _png(p.occ[n].astype(np.uint8) * 255)
    return out


def kind_of(member: str) -> str:
    """'f0.3.depth.zst' -> 'depth'; 'f0.3.jpg' -> 'jpg'; 'json', 'crc.json' as they are."""
    if member in ("json", schema.CHECKSUM_MEMBER):
        return member
    if member.endswith(".jpg"):
        return "jpg"
    return member.split(".")[-2]


def build_loader_data(workdir: Path, pairs: list, samples: int, samples_per_shard: int, version: str) -> dict:
    """Shards (schema 2) and two per-file copies of the same frames: schema 1's layout and the shards' members."""
    shard_dir, files_typical, files_same = workdir / "shards", workdir / "files_png", workdir / "files_same"
    for d in (shard_dir, files_typical, files_same):
        if d.exists():
            shutil.rmtree(d)
        d.mkdir(parents=True)
    manifest = write_shards(ReplicatedFrames(pairs, samples, version), shard_dir, samples_per_shard=samples_per_shard,
                            workers=1, progress=False, build_args={"benchmark_samples": samples, "unique": len(pairs)})
    png_by_key = {}
    blobs, nbytes = [], 0
    for entry in manifest["shards"]:
        for sample in iter_shard_samples(shard_dir / entry["name"]):
            key = sample["__key__"]
            i = int(key.rsplit("-", 1)[1])
            if i not in png_by_key:
                png_by_key[i] = schema1_members(pairs[i])
            for d, members in ((files_same / key, sample), (files_typical / key, None)):
                d.mkdir()
            for member, data in sample.items():
                if member == "__key__":
                    continue
                nbytes += len(data)
                (files_same / key / ("meta.json" if member == "json" else member)).write_bytes(data)
                if member == "json" or member.endswith(".jpg"):
                    (files_typical / key / ("meta.json" if member == "json" else member)).write_bytes(data)
                if member not in ("json", schema.CHECKSUM_MEMBER):
                    blobs.append((kind_of(member), data))
            for member, data in png_by_key[i].items():
                (files_typical / key / member).write_bytes(data)
    return {"shard_dir": shard_dir, "files_typical": files_typical, "files_same": files_same, "blobs": blobs,
            "bytes_per_sample": nbytes / samples,
            "members": sorted({kind_of(m) for m in sample if m != "__key__"})}


# ----------------------------------------------------------------------------- per-member decode cost


def decode_member(kind: str, data: bytes, out: np.ndarray | None, h: int, w: int):
    """One schema-2 member decoded the way pipeline.schema does it (into ``out`` for the zstd kinds)."""
    if kind == "jpg":
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    raw = schema.zstd.decompress(data)
    if kind == "depth":
        schema.unpack_depth_into(raw, out)
    elif kind == "prior":
        schema.unpack_prior_into(raw, out)
    else:
        schema.unpack_mask_into(raw, out)
    return out


def decode_png_member(kind: str, data: bytes, h: int, w: int):
    """One schema-1 PNG member decoded as schema 1 did (to float32 or bool)."""
    a = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if kind == "depth":
        return a.astype(np.float32) / np.float32(schema.DEPTH_SCALE)
    if kind == "prior":
        return a.astype(np.float32) / np.float32(schema.PRIOR_SCALE)
    return a > 127


def _timed(fn, reps: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps * 1000


def run_members(pairs: list, reps: int) -> dict:
    """Per member kind: bytes and milliseconds per member, schema 1 (PNG) vs schema 2, in one process."""
    p = pairs[0]
    h, w = p.image_size
    new = schema.encode_sample(p)
    old = schema1_members(p)
    out = {}
    for kind, dt in (("depth", np.float32), ("prior", np.float32), ("sky", bool), ("occ", bool)):
        buf = np.empty((h, w), dt)
        olds = [(m, b) for m, b in old.items() if m.split(".")[-2] == kind]
        news = [(m, b) for m, b in new.items() if not m.startswith("__") and kind_of(m) == kind]
        t_old = _timed(lambda: [decode_png_member(kind, b, h, w) for _, b in olds], reps) / len(olds)
        t_new = _timed(lambda: [decode_member(kind, b, buf, h, w) for _, b in news], reps) / len(news)
        out[kind] = {"members_per_sample": len(news),
                     "schema1_png": {"bytes": sum(len(b) for _, b in olds) / len(olds), "decode_ms": t_old},
                     "schema2": {"bytes": sum(len(b) for _, b in news) / len(news), "decode_ms": t_new},
                     "speedup": t_old / t_new}
    jpgs = [b for m, b in new.items() if m.endswith(".jpg")]
    out["jpg"] = {"members_per_sample": len(jpgs), "bytes": sum(map(len, jpgs)) / len(jpgs),
                  "decode_ms": _timed(lambda: [decode_member("jpg", b, None, h, w) for b in jpgs], reps) / len(jpgs)}
    out["checksums"] = {"crc32_ms_per_sample": _timed(lambda: schema.verify_checksums(new), reps)}
    out["sample"] = {"decode_sample_ms": _timed(lambda: schema.decode_sample(new), reps),
                     "schema1_png_members_ms": sum(out[k]["schema1_png"]["decode_ms"] * out[k]["members_per_sample"]
                                                   for k in KINDS),
                     "schema2_members_ms": sum(out[k]["schema2"]["decode_ms"] * out[k]["members_per_sample"]
                                               for k in KINDS),
                     "jpeg_ms": out["jpg"]["decode_ms"] * out["jpg"]["members_per_sample"]}
    return out


# ----------------------------------------------------------------------------- per-file baselines


class PerFileFramePairs(Dataset):
    """A typical map-style Dataset: one directory per sample, every file opened and decoded in __getitem__.

    ``layout="png"``: schema 1's files (16-bit PNG depth and prior, PNG masks); ``"same"``: the shards'
    own schema-2 members as files, decoded with pipeline.schema's unpackers.
    """

    def __init__(self, root: Path, layout: str):
        self.dirs = sorted(p for p in Path(root).iterdir() if p.is_dir())
        self.layout = layout

    def __len__(self):
        return len(self.dirs)

    def _plane(self, d: Path, name: str, kind: str, h: int, w: int) -> np.ndarray:
        if self.layout == "png":
            return decode_png_member(kind, (d / f"{name}.png").read_bytes(), h, w)
        out = np.empty((h, w), np.float32 if kind in ("depth", "prior") else bool)
        return decode_member(kind, (d / f"{name}.zst").read_bytes(), out, h, w)

    def __getitem__(self, i):
        d = self.dirs[i]
        meta = json.loads((d / "meta.json").read_text())
        h, w = meta["image_size"]
        present = set(meta["members"])
        images = torch.empty(G, N, 3, h, w)
        planes = {k: torch.zeros(G, N, 1, h, w) for k in ("depth", "prior", "sky")}
        occ = torch.zeros(N, 1, h, w)
        for g in range(G):
            for n in range(N):
                bgr = cv2.imread(str(d / image_member(g, n)), cv2.IMREAD_COLOR)
                images[g, n] = torch.from_numpy(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)).permute(2, 0, 1).float() / 255
                for kind in ("depth", "prior", "sky"):
                    if kind in present:
                        planes[kind][g, n, 0] = torch.from_numpy(self._plane(d, f"f{g}.{n}.{kind}", kind, h, w))
        if "occ" in present:
            for n in range(N):
                occ[n, 0] = torch.from_numpy(self._plane(d, f"{n}.occ", "occ", h, w))
        return {
            "images": images, "K": torch.tensor(meta["K"], dtype=torch.float32),
            "E": torch.tensor(meta["E"], dtype=torch.float32),
            "T_world_ego": torch.tensor(meta["T_world_ego"], dtype=torch.float32), **planes, "occ": occ,
            **{f"has_{k}": k in present for k in KINDS},
            "depth_range": torch.tensor(meta["depth_range"], dtype=torch.float32), "key": meta["key"],
        }


def _worker_init(_):
    cv2.setNumThreads(1)


def cpu_seconds() -> float:
    """CPU time of this process and of its finished (joined) children, user + system."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def result(n: int, seconds: float, cpu: float) -> dict:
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


def run_loader(shard_dir: Path, workers: int, compact: bool) -> dict:
    cfg = L.LoaderConfig(str(shard_dir), batch_size=1, num_workers=workers, shuffle_buffer=4, train=True,
                         compact=compact)
    ld = L.build_loader(cfg)
    return time_loader(lambda: iter(ld), len(ld))


def run_per_file(file_dir: Path, workers: int, layout: str) -> dict:
    ds = PerFileFramePairs(file_dir, layout)
    dl = DataLoader(ds, batch_size=1, shuffle=True, num_workers=workers, persistent_workers=False,
                    worker_init_fn=_worker_init if workers else None, generator=torch.Generator().manual_seed(0))
    return time_loader(lambda: iter(dl), len(ds))


# ----------------------------------------------------------------------------- decode-only limit

_BLOBS: list = []  # set before forking: children inherit it without copying through a pipe
_HW = (0, 0)


def _decode_worker(indices, start):
    cv2.setNumThreads(1)
    h, w = _HW
    bufs = {"depth": np.empty((h, w), np.float32), "prior": np.empty((h, w), np.float32),
            "sky": np.empty((h, w), bool), "occ": np.empty((h, w), bool)}
    start.wait()
    for i in indices:
        kind, data = _BLOBS[i]
        if decode_member(kind, data, bufs.get(kind), h, w) is None:
            raise RuntimeError(f"blob {i} ({kind}) does not decode")


def _with_parent(parent_pid: int, target, *args) -> None:
    die_with_parent(parent_pid)  # a forked process ends with the benchmark, kill -9 of it included
    target(*args)


def run_forked(target, jobs: int, samples: int, args_of) -> dict:
    """Time ``target(*args_of(p), start)`` in ``jobs`` forked processes released together (daemonic, and
    each dies with this process)."""
    ctx = mp.get_context("fork")
    start = ctx.Event()
    procs = [ctx.Process(target=_with_parent, args=(os.getpid(), target, *args_of(p), start), daemon=True)
             for p in range(jobs)]
    c0 = cpu_seconds()
    for p in procs:
        p.start()
    time.sleep(0.3)  # let the processes reach the start line (their start-up is not the work)
    t0 = time.perf_counter()
    start.set()
    for p in procs:
        p.join()
    dt, cpu = time.perf_counter() - t0, cpu_seconds() - c0
    if any(p.exitcode != 0 for p in procs):
        raise RuntimeError(f"a benchmark process of {target.__name__} failed")
    return result(samples, dt, cpu)


def run_decode_limit(blobs: list, hw: tuple[int, int], processes: int, samples: int) -> dict:
    global _BLOBS, _HW
    _BLOBS, _HW = blobs, hw
    return run_forked(_decode_worker, processes, samples, lambda p: (range(p, len(blobs), processes),))


# ----------------------------------------------------------------------------- shard builder


def camera_jpegs(seed: int) -> list[bytes]:
    """Twelve 1600x900 camera JPEGs: nuScenes' own where ../shared/data/real has them, else synthetic ones."""
    files = sorted(glob.glob(str(NUSCENES_JPEGS / "CAM_*" / "*.jpg")))
    if files:
        return [Path(files[i % len(files)]).read_bytes() for i in range(IMAGES_PER_SAMPLE)]
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, size=(IMAGES_PER_SAMPLE, 90, 160, 3), dtype=np.uint8)
    return [cv2.imencode(".jpg", cv2.resize(im, (1600, 900), interpolation=cv2.INTER_CUBIC))[1].tobytes()
            for im in small]


class CameraFrames:
    """A ShardSource doing a real source's per-frame image work: decode each 1600x900 camera JPEG, crop and
    resize it to the shard size; depth, prior and masks come from a rendered pair (their production,
    LiDAR projection or a prior network, is the dataset's own cost, not the builder's)."""

    name = "synthetic"

    def __init__(self, jpegs: list[bytes], template: schema.FramePair, samples: int, version: str):
        self.jpegs, self.template, self.samples, self.version = jpegs, template, samples, version

    def specs(self) -> list[int]:
        return list(range(self.samples))

    def build(self, i: int) -> schema.FramePair:
        h, w = self.template.image_size
        images = np.empty((G, N, h, w, 3), np.uint8)
        for j, buf in enumerate(self.jpegs):
            rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            images[j // N, j % N] = crop_resize_image(rgb, (0, 0), rgb.shape[:2], (h, w))
        return dataclasses.replace(self.template, images=images, key=make_key("synthetic", "build", i))


_SOURCE: CameraFrames | None = None


def _encode_worker(indices, start):
    cv2.setNumThreads(1)
    start.wait()
    for i in indices:
        schema.encode_sample(_SOURCE.build(i))


def run_builder(source: CameraFrames, workdir: Path, workers: int, samples_per_shard: int) -> dict:
    out = workdir / f"build-{workers}"
    if out.exists():
        shutil.rmtree(out)
    c0, t0 = cpu_seconds(), time.perf_counter()
    write_shards(source, out, samples_per_shard=samples_per_shard, workers=workers, progress=False,
                 build_args={"benchmark": True})
    dt, cpu = time.perf_counter() - t0, cpu_seconds() - c0
    shutil.rmtree(out)
    return result(source.samples, dt, cpu)


def run_encode_limit(source: CameraFrames, processes: int) -> dict:
    global _SOURCE
    _SOURCE = source
    return run_forked(_encode_worker, processes, source.samples, lambda p: (range(p, source.samples, processes),))


# ----------------------------------------------------------------------------- main


def _best(store: dict, name: str, w: int, r: dict) -> None:
    best = store[name].get(str(w))
    if best is None or r["samples_per_s"] > best["samples_per_s"]:
        store[name][str(w)] = r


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
    report = {"config": {"height": args.height, "width": args.width, "samples": args.samples, "unique": args.unique,
                         "samples_per_shard": args.samples_per_shard, "workers": args.workers,
                         "repeats": args.repeats, "batch_size": 1, "quick": bool(args.quick), "parts": args.parts,
                         "builder_samples": args.builder_samples},
              "machine": {"cpu_count": os.cpu_count(), "loadavg_1min_at_start": os.getloadavg()[0],
                          "python": platform.python_version(), "torch": torch.__version__, "opencv": cv2.__version__},
              "goals": GOALS}
    try:
        world_version = SyntheticWorld.version
        pairs, render_s = render_pairs(args.height, args.width, args.unique, args.seed)
        report["data"] = {"source": "pipeline.sources.synthetic.SyntheticWorld + an occlusion mask",
                          "render_seconds": render_s}
        if "members" in args.parts:
            report["members"] = run_members(pairs, reps=3 if args.quick else 20)
        if "loader" in args.parts:
            data = build_loader_data(workdir, pairs, args.samples, args.samples_per_shard, world_version)
            report["data"].update(members=data["members"], bytes_per_sample=data["bytes_per_sample"])
            results = {name: {} for name in LOADER_METHODS}
            for w in args.workers:
                for _ in range(args.repeats):
                    _best(results, "loader", w, run_loader(data["shard_dir"], w, compact=True))
                    _best(results, "loader_float", w, run_loader(data["shard_dir"], w, compact=False))
                    _best(results, "per_file", w, run_per_file(data["files_typical"], w, "png"))
                    _best(results, "per_file_same", w, run_per_file(data["files_same"], w, "same"))
                    _best(results, "decode_limit", w, run_decode_limit(data["blobs"], (args.height, args.width),
                                                                       max(1, w), args.samples))
            ratios = {}
            for w in map(str, args.workers):
                rate = {name: results[name][w]["samples_per_s"] for name in LOADER_METHODS}
                cpu = {name: results[name][w]["cpu_ms_per_sample"] for name in LOADER_METHODS}
                ratios[w] = {f"{a}_vs_{b}": rate[a] / rate[b] for a in ("loader", "loader_float")
                             for b in ("per_file", "per_file_same", "decode_limit")}
                ratios[w].update({f"{a}_vs_{b}_cpu": cpu[b] / cpu[a] for a in ("loader", "loader_float")
                                  for b in ("per_file", "per_file_same", "decode_limit")})
            report["loader"] = {"results": results, "ratios": ratios}
            measured = [str(w) for w in args.workers if w >= 1]
            if measured:
                report["loader_vs_decode_limit"] = min(ratios[w]["loader_vs_decode_limit"] for w in measured)
                report["loader_vs_per_file"] = min(ratios[w]["loader_vs_per_file"] for w in measured)
            if "1" in results["loader"] and "2" in results["loader"]:
                report["scaling_1_to_2_workers"] = (results["loader"]["2"]["samples_per_s"]
                                                    / results["loader"]["1"]["samples_per_s"])
        if "builder" in args.parts:
            source = CameraFrames(camera_jpegs(args.seed), pairs[0], args.builder_samples, world_version)
            res = {"builder": {}, "encode_limit": {}}
            bw = [w for w in args.workers if w >= 1]
            for w in bw:
                for _ in range(args.repeats):
                    _best(res, "builder", w, run_builder(source, workdir, w, args.builder_samples_per_shard))
                    _best(res, "encode_limit", w, run_encode_limit(source, w))
            b = {"source_images": "nuScenes 1600x900" if NUSCENES_JPEGS.is_dir() else "synthetic 1600x900",
                 "results": res,
                 "ratios": {str(w): {"builder_vs_encode_limit": res["builder"][str(w)]["samples_per_s"]
                                     / res["encode_limit"][str(w)]["samples_per_s"]} for w in bw}}
            if 1 in bw and 2 in bw:
                b["scaling_1_to_2_workers"] = res["builder"]["2"]["samples_per_s"] / res["builder"]["1"]["samples_per_s"]
                b["limit_scaling_1_to_2_workers"] = (res["encode_limit"]["2"]["samples_per_s"]
                                                     / res["encode_limit"]["1"]["samples_per_s"])
            report["builder"] = b
        report["machine"]["loadavg_1min_at_end"] = os.getloadavg()[0]
    finally:
        if tmp is not None:
            tmp.cleanup()
    return report


def print_table(report: dict) -> None:
    c = report["config"]
    m = report["machine"]
    print(f"data benchmark: {c['width']}x{c['height']}, batch 1, best of {c['repeats']}; load "
          f"{m['loadavg_1min_at_start']:.1f} -> {m.get('loadavg_1min_at_end', float('nan')):.1f} on {m['cpu_count']} CPUs")
    if "members" in report:
        mem = report["members"]
        print(f"\nmember decode, one process, ms per member (bytes per member): JPEG {mem['jpg']['decode_ms']:.2f} ms "
              f"({mem['jpg']['bytes'] / 1e3:.0f} kB)")
        for kind in KINDS:
            r = mem[kind]
            print(f"  {kind:<6} schema 1 PNG {r['schema1_png']['decode_ms']:6.2f} ms ({r['schema1_png']['bytes'] / 1e3:6.1f} kB)"
                  f"   schema 2 {r['schema2']['decode_ms']:6.3f} ms ({r['schema2']['bytes'] / 1e3:6.1f} kB)"
                  f"   {r['speedup']:5.1f}x faster")
        s = mem["sample"]
        print(f"  per sample: JPEGs {s['jpeg_ms']:.1f} ms; other members {s['schema1_png_members_ms']:.1f} ms (schema 1) "
              f"-> {s['schema2_members_ms']:.1f} ms (schema 2); CRC-32 check "
              f"{mem['checksums']['crc32_ms_per_sample']:.2f} ms; decode_sample {s['decode_sample_ms']:.1f} ms")
    if "loader" in report:
        d = report["data"]
        print(f"\nloader, {c['samples']} samples ({d['bytes_per_sample'] / 1e6:.2f} MB each: {', '.join(d['members'])})")
        print(f"{'method':<16}{'workers':>8}{'samples/s':>11}{'vs per-file':>13}{'vs decode-limit':>17}"
              f"{'CPU ms/sample':>15}")
        res = report["loader"]["results"]
        for w in map(str, c["workers"]):
            for name in LOADER_METHODS:
                r = res[name][w]
                print(f"{name:<16}{w:>8}{r['samples_per_s']:>11.2f}"
                      f"{r['samples_per_s'] / res['per_file'][w]['samples_per_s']:>12.2f}x"
                      f"{r['samples_per_s'] / res['decode_limit'][w]['samples_per_s']:>16.2f}x"
                      f"{r['cpu_ms_per_sample']:>15.1f}")
        for k, goal in GOALS.items():
            if k in report:
                print(f"  {k}: {report[k]:.2f} (goal >= {goal})")
    if "builder" in report:
        b = report["builder"]
        print(f"\nshard builder, {c['builder_samples']} samples from {b['source_images']} camera JPEGs")
        for w, r in b["ratios"].items():
            res = b["results"]
            print(f"  {w} worker(s): {res['builder'][w]['samples_per_s']:.2f} samples/s, limit (decode + resize + "
                  f"encode) {res['encode_limit'][w]['samples_per_s']:.2f}: {r['builder_vs_encode_limit']:.2f}x")
        if "scaling_1_to_2_workers" in b:
            print(f"  scaling 1 -> 2 workers: {b['scaling_1_to_2_workers']:.2f}x (the limit's own: "
                  f"{b['limit_scaling_1_to_2_workers']:.2f}x)")


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the results here (atomically)")
    ap.add_argument("--workdir", help="where to write the benchmark shards and files (default: a temp dir)")
    ap.add_argument("--parts", nargs="+", choices=("members", "loader", "builder"),
                    default=["members", "loader", "builder"])
    ap.add_argument("--height", type=int, default=448)
    ap.add_argument("--width", type=int, default=800)
    ap.add_argument("--unique", type=int, default=4, help="distinct frame pairs rendered")
    ap.add_argument("--samples", type=int, default=48, help="samples read per loader measurement")
    ap.add_argument("--samples-per-shard", type=int, default=4)
    ap.add_argument("--builder-samples", type=int, default=48, help="samples built per builder measurement")
    ap.add_argument("--builder-samples-per-shard", type=int, default=2)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="tiny smoke run (64x96, 8 samples, 1 repeat)")
    args = ap.parse_args(argv)
    if args.quick:
        args.height, args.width, args.unique, args.samples, args.samples_per_shard, args.repeats = 64, 96, 2, 8, 2, 1
        args.builder_samples, args.builder_samples_per_shard = 4, 1
    if min(args.workers) < 0 or args.samples < 1 or args.unique < 1:
        ap.error("--workers must be >= 0, --samples and --unique >= 1")
    if -(-args.samples // args.samples_per_shard) < max(args.workers):
        ap.error(f"{args.samples} samples in shards of {args.samples_per_shard} are too few shards for "
                 f"{max(args.workers)} workers")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    if argv is None:  # the job: SIGTERM / Ctrl-C end its processes (and clean its temporary folder) first
        end_children_on_signal()
    report = run(args)
    print_table(report)
    if args.json:
        write_atomic(args.json, json.dumps(report, indent=1) + "\n")
    return report


if __name__ == "__main__":
    main()
