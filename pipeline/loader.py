"""Streaming loader: WebDataset frame-pair shards -> batches of tensors.

The pipeline, as named stages (each a small function or class, testable alone):

main process, per epoch (``EpochPlan``, pure and deterministic):
  1. ``read_shard_list``   manifest.json of a folder, ``s3://`` or ``https://`` prefix (or explicit
                           (path, samples) pairs) -> [ShardInfo]
  2. ``shuffle_shards``    permutation seeded by (seed, epoch), identical on every rank
  3. ``split_by_rank``     shards[rank::world_size]
  4. ``split_by_worker``   rank_shards[worker::num_workers]
  5. ``batch_quotas``      how many batches each worker of each rank yields (train mode)

worker process (``FramePairStream``, a torch IterableDataset):
  6. ``TarToSamples``      each shard streamed (``pipeline.storage.open_stream``: a local file,
                           or a remote object read with resumed range requests and an optional
                           local cache) and split into samples; a broken shard (truncated, corrupt,
                           gone) is ONE read error, logged and counted, never fatal; a shard that
                           yields fewer samples than its manifest entry is counted too
  7. ``shuffle_samples``   seeded sample shuffle buffer (raw bytes, before decoding)
  8. ``DecodeSamples``     ``pipeline.schema.decode_sample`` per sample: every member's CRC-32
                           checked first, then explicit per-member decoding, nothing is ever
                           unpickled (WebDataset's default decoders are not used); a sample that
                           fails (damaged bytes, decoding, validation) is logged naming its shard
                           and key, counted, and skipped, never fatal
  9. ``CompactBatchAssembler`` (the default, compact batches) decodes each sample straight into
                           its slot of the batch's shared-memory tensors, in the shards' own
                           codes; ``collate`` (``compact=False``) turns FramePairs into the float
                           batch of docs/ARCHITECTURE.md in shared memory.  Either way the main
                           process receives tensors, and a kind (depth/prior/sky/occ) that no
                           sample of the batch has is sent as ``DeferredZeros`` and made (zeros)
                           by ``StreamingLoader`` instead
 10. ``ColorJitter``       optional photometric augmentation (pipeline/augment.py), images only

Batching happens in the workers (9-10); the main process only forwards
batches and adds up their ``stats``.  By default (``LoaderConfig.compact``)
batches carry images as uint8 channels-last and masks as bool (a quarter of
their bytes through shared memory and to the GPU); the consumer calls
``batch_to_device`` (a non-blocking copy, then ``to_float_batch`` on the
device), which gives the float batch of docs/ARCHITECTURE.md
(jobs/benchmark_data.py measures both forms).

Equal batches on every rank (train mode)
----------------------------------------
Uneven shards make DDP hang at the end of an epoch.  Every rank computes the
whole epoch's assignment (steps 2-4 are pure functions of seed, epoch, world
size and worker count), so it knows each worker's sample count ``S[r][w]``
from the manifest.  A worker can yield ``floor(S[r][w] / B)`` full batches;
the epoch length is ``n = min over ranks r of sum_w floor(S[r][w] / B)``, and
each rank hands its workers quotas that add up to exactly ``n``
(``batch_quotas``).  A worker stops at its quota; if skipped (corrupt) samples
leave it short, it reads its shards again (another shuffle) until the quota is
filled, counting the re-used samples in ``stats["repeated_samples"]``, so the
batch count per rank never depends on data errors.  When every worker's count
is the same multiple of B, every sample is seen exactly once per epoch.

Evaluation mode
---------------
No shuffle, no augmentation, no quota, partial final batches kept: shards are
split over ranks and workers in manifest order and every sample is read
exactly once across ranks.  Ranks may get DIFFERENT batch counts; the
evaluation loop must accumulate sums and counts locally and all-reduce once at
the end (no per-batch collectives).  Fewer shards than ranks x workers is
allowed here: the surplus workers simply get nothing.

Error counters
--------------
Each batch carries ``batch["stats"]``: a dict of counts of what happened in its
worker since that worker's previous batch (``STAT_KEYS``).  ``StreamingLoader``
adds them up in ``loader.stats`` (this epoch) and ``loader.stats_total`` (since
construction), so the trainer can log "samples skipped".
"""
from __future__ import annotations

import atexit
import functools
import itertools
import logging
import math
import os
import random
import weakref
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import webdataset as wds
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from pipeline import schema, storage
from pipeline.augment import ColorJitter
from pipeline.schema import (G, N, OPTIONAL_KINDS, FramePair, SampleSlots, ShardChecksumError, ShardSchemaError,
                             decode_header, decode_pixels, decode_sample, mask_bytes)
from pipeline.procs import die_with_parent
from pipeline.writer import ShardReadError, group_samples, iter_tar_stream, read_manifest

log = logging.getLogger(__name__)

STAT_KEYS = (
    "samples",           # samples decoded and delivered in batches
    "read_errors",       # shards that could not be read to the end (truncated, corrupt, missing), one each
    "short_shards",      # shards that yielded fewer samples than their manifest entry
    "missing_samples",   # samples a short shard did not yield (manifest count - samples found)
    "bad_samples",       # samples skipped: damaged bytes, failed decoding or validation
    "corrupt_samples",   # of those, samples whose bytes fail their build-time CRC-32 (storage corruption)
    "repeated_samples",  # samples re-read to fill a worker's quota after skips (train mode)
)
STATS_ONLY = "__stats_only__"  # marks a worker's final message that carries counters but no batch


# ----------------------------------------------------------------------------- config


@dataclass
class LoaderConfig:
    """How to stream one shard set.

    shards          shard set with manifest.json: a folder, ``s3://bucket/prefix`` or ``https://host/prefix``
                    (pipeline/storage.py), or a list of (tar path or URL, sample count)
    batch_size      samples per batch per rank (B)
    num_workers     DataLoader worker processes per rank (0 = decode in the calling process)
    seed            seeds shard order, sample shuffle and augmentation, together with the epoch
    shuffle_buffer  samples held by each worker's shuffle buffer (train mode; 0 or 1 = no shuffle);
                    it holds encoded samples, about 6 MB each at 800x448 with all members
    augment         photometric augmentation (train mode only)
    train           True: shuffled, equal batches per rank, partial batches dropped;
                    False: evaluation (ordered, each sample once across ranks, partial kept)
    jitter          colour-jitter ranges used when augment is on
    prefetch_factor batches each worker prepares ahead (ignored with num_workers=0)
    pin_memory      pin batches in page-locked memory (for fast host-to-GPU copies)
    compact         (default) batches carry images as uint8 [0,255] channels-last [B,G,N,H,W,3]
                    (as decoded) and sky/occ as bool: a quarter of their bytes between
                    processes and to the GPU, no layout pass on the CPU; ``batch_to_device``
                    gives the documented float32 batch on the device.  False: float32 batches
                    straight from the workers
    cache_dir       remote shards (s3://, https://) are also kept here, named by their sha256,
                    and read from here once complete (None: streamed every epoch)
    """

    shards: str | Sequence[tuple[str, int]]
    batch_size: int = 1
    num_workers: int = 2
    seed: int = 0
    shuffle_buffer: int = 16
    augment: bool = False
    train: bool = True
    jitter: ColorJitter = field(default_factory=ColorJitter)
    prefetch_factor: int = 2
    pin_memory: bool = False
    compact: bool = True
    cache_dir: str | None = None

    def __post_init__(self):
        if int(self.batch_size) < 1:
            raise ValueError(f"LoaderConfig.batch_size must be >= 1, got {self.batch_size}")
        if int(self.num_workers) < 0:
            raise ValueError(f"LoaderConfig.num_workers must be >= 0, got {self.num_workers}")
        if int(self.shuffle_buffer) < 0:
            raise ValueError(f"LoaderConfig.shuffle_buffer must be >= 0, got {self.shuffle_buffer}")
        if int(self.prefetch_factor) < 1:
            raise ValueError(f"LoaderConfig.prefetch_factor must be >= 1, got {self.prefetch_factor}")
        if isinstance(self.jitter, dict):
            self.jitter = ColorJitter(**self.jitter)


# ----------------------------------------------------------------------------- stages 1-5: the epoch plan


@dataclass(frozen=True)
class ShardInfo:
    """One tar shard: its path or URL, the number of samples the manifest promises, its sha256 (if known)."""

    path: str
    samples: int
    sha256: str | None = None


def read_shard_list(shards: str | Path | Sequence[tuple[str, int]]) -> list[ShardInfo]:
    """Stage 1: the shard list, in manifest order.

    ``shards`` is a shard set (a folder, or an ``s3://`` / ``https://`` prefix:
    its ``manifest.json`` is read from the same place and checked by
    ``pipeline.writer.read_manifest``; an incomplete build is refused), or a
    list of (tar path or URL, sample count).
    """
    if isinstance(shards, (str, Path)):
        where = str(shards)
        manifest = read_manifest(where)  # raises ManifestError naming the file and field
        path = storage.join(where, "manifest.json")
        if not manifest["complete"]:
            raise ValueError(f"{path}: incomplete build ({len(manifest['shards'])} of "
                             f"{manifest['shards_expected']} shards); finish it with jobs/build_shards.py "
                             "before training on it")
        if not manifest["shards"]:
            raise ValueError(f"{path}: the shard set lists no shards")
        out = [ShardInfo(storage.join(where, e["name"]), int(e["samples"]), e["sha256"]) for e in manifest["shards"]]
    else:
        out = []
        for i, item in enumerate(shards):
            try:
                path, count = item
            except (TypeError, ValueError):
                raise ValueError(f"shards[{i}]: expected (tar path, sample count), got {item!r}") from None
            if int(count) < 0:
                raise ValueError(f"{path}: negative sample count {count} in the shard list")
            out.append(ShardInfo(str(path), int(count)))
        if not out:
            raise ValueError("shard list is empty")
    return out


def shuffle_shards(shards: Sequence[ShardInfo], seed: int, epoch: int) -> list[ShardInfo]:
    """Stage 2: a permutation that depends only on (seed, epoch), so every rank computes the same one."""
    order = np.random.default_rng([int(seed), int(epoch)]).permutation(len(shards))
    return [shards[i] for i in order]


def split_by_rank(shards: Sequence[ShardInfo], rank: int, world_size: int) -> list[ShardInfo]:
    """Stage 3: this rank's shards (round robin over the epoch's order)."""
    if not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} is not in [0, world_size={world_size})")
    return list(shards[rank::world_size])


def split_by_worker(shards: Sequence[ShardInfo], worker: int, num_workers: int) -> list[ShardInfo]:
    """Stage 4: one worker's shards among this rank's."""
    if not 0 <= worker < num_workers:
        raise ValueError(f"worker {worker} is not in [0, num_workers={num_workers})")
    return list(shards[worker::num_workers])


def batch_quotas(full_batches: Sequence[Sequence[int]], rank: int) -> tuple[int, list[int]]:
    """Stage 5: (batches per rank, this rank's per-worker quotas).

    full_batches[r][w] = floor(samples of worker w of rank r / B).  The epoch
    length is the minimum over ranks of their sum; this rank's surplus is taken
    off its largest workers first (ties: lowest worker index), so quotas never
    exceed what a worker's shards hold and always add up to the epoch length.
    """
    n = min(sum(r) for r in full_batches)
    quotas = list(full_batches[rank])
    surplus = sum(quotas) - n
    while surplus > 0:
        w = max(range(len(quotas)), key=lambda i: (quotas[i], -i))
        quotas[w] -= 1
        surplus -= 1
    return n, quotas


@dataclass(frozen=True)
class EpochPlan:
    """Which shards each worker of this rank reads in one epoch, and how many batches it yields.

    worker_shards[w]  shard list of worker w of this rank, in reading order
    quotas[w]         batches worker w yields (train); None in evaluation mode
    n_batches         batches this rank yields in the epoch (== sum(quotas) in train mode;
                      in evaluation mode sum over workers of ceil(samples / B))
    n_samples         samples this rank yields in the epoch
    """

    epoch: int
    rank: int
    world_size: int
    num_workers: int
    worker_shards: tuple[tuple[ShardInfo, ...], ...]
    quotas: tuple[int, ...] | None
    n_batches: int
    n_samples: int


def plan_epoch(shards: Sequence[ShardInfo], *, seed: int, epoch: int, rank: int, world_size: int,
               num_workers: int, batch_size: int, train: bool) -> EpochPlan:
    """Stages 2-5 for one epoch (``num_workers`` >= 1: an in-process loader counts as one worker)."""
    if world_size < 1 or num_workers < 1:
        raise ValueError(f"world_size ({world_size}) and num_workers ({num_workers}) must be >= 1")
    slots = world_size * num_workers
    if train:
        if len(shards) < slots:
            raise ValueError(
                f"{len(shards)} shards are too few for {world_size} rank(s) x {num_workers} worker(s) = {slots} "
                "readers: every worker needs at least one shard. Write more, smaller shards "
                "(--samples-per-shard) or use fewer workers.")
        ordered = shuffle_shards(shards, seed, epoch)
    else:
        ordered = list(shards)  # evaluation: manifest order, no shuffle

    def per_worker(r):
        mine = split_by_rank(ordered, r, world_size)
        return [split_by_worker(mine, w, num_workers) for w in range(num_workers)]

    mine = per_worker(rank)
    if train:
        full = [[sum(s.samples for s in ws) // batch_size for ws in per_worker(r)] for r in range(world_size)]
        n, quotas = batch_quotas(full, rank)
        if n == 0:
            r_min = min(range(world_size), key=lambda r: sum(full[r]))
            counts = [sum(s.samples for s in ws) for ws in per_worker(r_min)]
            raise ValueError(
                f"batch size {batch_size} leaves rank {r_min} with no full batch in epoch {epoch}: its workers "
                f"get {counts} samples. Use a smaller batch size, fewer workers or more samples.")
        return EpochPlan(epoch, rank, world_size, num_workers, tuple(tuple(ws) for ws in mine), tuple(quotas), n,
                         n * batch_size)
    n_samples = sum(s.samples for ws in mine for s in ws)
    n_batches = sum(math.ceil(sum(s.samples for s in ws) / batch_size) for ws in mine)
    return EpochPlan(epoch, rank, world_size, num_workers, tuple(tuple(ws) for ws in mine), None, n_batches,
                     n_samples)


# ----------------------------------------------------------------------------- stages 6-8: worker side


class StageStats:
    """Counters of one worker's stream (``STAT_KEYS``); ``take()`` returns and clears them."""

    def __init__(self):
        self.counts = dict.fromkeys(STAT_KEYS, 0)

    def add(self, name: str, k: int = 1) -> None:
        self.counts[name] += k

    def take(self) -> dict[str, int]:
        out, self.counts = self.counts, dict.fromkeys(STAT_KEYS, 0)
        return out

    def pending(self) -> bool:
        return any(self.counts.values())


class TarToSamples:
    """Stage 6: shard infos -> raw samples ``{"__key__", "__url__", member: bytes}``.

    Streams each shard (``pipeline.storage.open_stream``: a local file, or a
    remote object whose broken reads are resumed, cached in ``cache_dir`` when
    given) through ``pipeline.writer.iter_tar_stream``.  A shard that cannot be
    opened (missing file or object) or read to its end (truncated, corrupt) is
    one read error, logged with its path, and the stream moves on to the next
    shard; the sample being read when it broke is still passed on (decoding
    decides whether it is whole).  After each shard the samples found are
    compared with the manifest count: tar streams that end cleanly at a member
    boundary look complete to ``tarfile``, so this is what catches a shard cut
    short there.
    """

    def __init__(self, stats: StageStats, cache_dir: str | None = None):
        self.stats = stats
        self.cache_dir = cache_dir

    def _samples(self, shard: ShardInfo) -> Iterator[dict]:
        try:
            stream = storage.open_stream(shard.path, sha256=shard.sha256, cache_dir=self.cache_dir)
        except OSError as e:
            self.stats.add("read_errors")
            log.warning("%s: cannot open the shard (%s: %s); skipping it", shard.path, type(e).__name__, e)
            return
        try:
            for raw in group_samples(iter_tar_stream(stream, shard.path), shard.path):
                raw["__url__"] = shard.path
                yield raw
        except ShardReadError as e:
            self.stats.add("read_errors")
            log.warning("skipping the rest of the shard: %s", e)
        finally:
            stream.close()

    def __call__(self, shards: Iterator[ShardInfo]) -> Iterator[dict]:
        for shard in shards:
            found = 0
            for raw in self._samples(shard):
                found += 1
                yield raw
            if found < shard.samples:
                self.stats.add("short_shards")
                self.stats.add("missing_samples", shard.samples - found)
                log.warning("%s: %d samples found, the manifest says %d", shard.path, found, shard.samples)
            elif found > shard.samples:
                log.warning("%s: %d samples found, more than the manifest's %d (stale manifest?)",
                            shard.path, found, shard.samples)


def shuffle_samples(samples: Iterator[dict], bufsize: int, rng: random.Random) -> Iterator[dict]:
    """Stage 7: WebDataset's shuffle buffer with our own seeded RNG (bufsize <= 1: pass through)."""
    if bufsize <= 1:
        return samples
    return wds.shuffle(bufsize=bufsize, initial=bufsize, rng=rng)(samples)


class DecodeSamples:
    """Stage 8: raw samples -> validated ``FramePair`` via ``pipeline.schema.decode_sample``.

    Only the members the contract names are read, each by its own explicit
    decoder; any other member (``.pyd``, ``.pickle``, ...) is ignored, never
    unpickled.  A sample that fails is logged (key, member, shard) and counted.
    """

    def __init__(self, stats: StageStats):
        self.stats = stats

    def __call__(self, raws: Iterator[dict]) -> Iterator[FramePair]:
        for raw in raws:
            pair = self.guarded(decode_sample, raw)
            if pair is not None:
                yield pair

    def guarded(self, decode, raw: dict):
        """``decode(raw)``, or None after logging and counting why the sample is skipped."""
        try:
            return decode(raw)
        except ShardChecksumError as e:
            self.stats.add("bad_samples")
            self.stats.add("corrupt_samples")
            log.warning("skipping damaged sample of shard %s: %s", raw.get("__url__", "?"), e)
        except ShardSchemaError as e:
            self.stats.add("bad_samples")
            log.warning("skipping sample of shard %s: %s", raw.get("__url__", "?"), e)
        except Exception as e:  # a decoder bug or odd bytes must not kill the epoch either
            self.stats.add("bad_samples")
            log.warning("skipping sample %r from %s: %s: %s", raw.get("__key__", "?"), raw.get("__url__", "?"),
                        type(e).__name__, e)
        return None


class CompactBatchAssembler:
    """Stages 8-9 for compact batches: each sample decoded straight into its slot of the batch's tensors.

    ``add(raw)`` checks the sample (``schema.decode_header``: checksums, then
    metadata) and decodes its members (``schema.decode_pixels``) directly into
    slot ``i`` of tensors that live in shared memory in a worker: no per-sample
    arrays, no copy into the batch (each new page of shared memory costs as
    much as decoding into it, so it is written once).  The compact forms are
    the shard's own codes: uint8 RGB, int16 bit patterns of the uint16 depth
    and prior codes, packed mask bits.  A sample that fails raises (the
    caller counts it) and leaves its slot to the next sample, which overwrites
    it whole.  Kinds that no sample of the batch has stay ``DeferredZeros``.
    """

    def __init__(self, batch_size: int, shared_memory: bool):
        self.b = batch_size
        self.shared = shared_memory
        self._reset()

    def _reset(self) -> None:
        self.out: dict | None = None
        self.hw: tuple[int, int] | None = None
        self.keys: list[str] = []

    def __len__(self) -> int:
        return len(self.keys)

    def add(self, raw: dict) -> bool:
        header = decode_header(raw)
        h, w = header.image_size
        if self.out is None:
            self.hw = (h, w)
            self.out = _batch_tensors(self.b, h, w, True, set(header.kinds), self.shared)
        elif (h, w) != self.hw:
            raise ShardSchemaError(header.key, "images", f"size {(h, w)} differs from {self.hw} of "
                                   f"{self.keys[0]!r} in the same batch")
        out, i = self.out, len(self.keys)
        for kind in OPTIONAL_KINDS:
            t = out[kind]
            if kind in header.kinds and isinstance(t, DeferredZeros):  # the first of the batch to have it
                out[kind] = t = _allocate({kind: (t.shape, t.dtype)}, self.shared)[kind]
            if kind not in header.kinds and not isinstance(t, DeferredZeros):
                t[i].zero_()  # the slot may hold a sample that failed half-way
        view = {k: out[k][i].numpy()[:, :, 0] if k != "occ" else out[k][i].numpy()[:, 0]
                for k in OPTIONAL_KINDS if k in header.kinds}
        decode_pixels(raw, header, SampleSlots(images=out["images"][i].numpy(), **view))
        p = header.pair
        out["K"][i].copy_(torch.from_numpy(p.K))
        out["E"][i].copy_(torch.from_numpy(p.E))
        out["T_world_ego"][i].copy_(torch.from_numpy(p.T_world_ego))
        out["depth_range"][i] = torch.tensor([float(v) for v in p.depth_range])
        for kind in OPTIONAL_KINDS:
            out[f"has_{kind}"][i] = kind in header.kinds
        self.keys.append(header.key)
        return True

    def full(self) -> bool:
        return len(self.keys) == self.b

    def take(self) -> dict:
        """The batch so far (a partial one as views of its first samples); the assembler starts a new one."""
        n, out = len(self.keys), self.out
        if n < self.b:
            out = {k: (v[:n] if torch.is_tensor(v) else DeferredZeros((n, *v.shape[1:]), v.dtype))
                   for k, v in out.items()}
        out["key"] = self.keys
        self._reset()
        return out


# ----------------------------------------------------------------------------- stage 9: collate


def _allocate(specs: dict[str, tuple[tuple[int, ...], torch.dtype]], shared: bool) -> dict[str, torch.Tensor]:
    """Zero-filled tensors ``{name: (shape, dtype)}``; with ``shared``, all carved out of ONE shared-memory block.

    In a worker, building the batch straight in shared memory saves the copy
    DataLoader would otherwise make when it sends the batch to the main
    process, and one block instead of one segment per tensor saves a
    create/map/unmap per tensor (measured: ~2 ms each on this machine, a
    dozen tensors per batch).  A new shared-memory segment is zero-filled by
    the kernel (ftruncate), so absent members cost no writes.
    """
    if not shared:
        return {k: torch.zeros(shape, dtype=dt) for k, (shape, dt) in specs.items()}
    offsets, total = {}, 0
    for k, (shape, dt) in specs.items():
        total = -(-total // 64) * 64  # 64-byte aligned views
        offsets[k] = total
        total += math.prod(shape) * torch.empty(0, dtype=dt).element_size()
    block = torch.UntypedStorage._new_shared(max(total, 1))
    out = {}
    for k, (shape, dt) in specs.items():
        t = torch.empty(0, dtype=dt)
        out[k] = t.set_(block, offsets[k] // t.element_size(), shape)
    return out


# uint8 v -> float32 v / 255, computed by the same torch division the float batch was always made
# with (so values are bit-identical to ``x.float() / 255``); used as a 256-entry lookup table.
_UNIT_LUT = torch.arange(256, dtype=torch.uint8).to(torch.float32).div_(255.0).numpy()


def _unit_planes(images: np.ndarray, out: np.ndarray) -> None:
    """uint8 RGB [G,N,H,W,3] -> float32 [G,N,3,H,W] in [0, 1], written into ``out``.

    Per image: ``cv2.split`` into three contiguous planes, then ``cv2.LUT``
    through ``_UNIT_LUT`` into each output plane.  Both are SIMD passes with
    contiguous writes, about 20x faster than torch's strided HWC -> CHW
    uint8 -> float copy followed by a division pass.
    """
    for g in range(images.shape[0]):
        for n in range(images.shape[1]):
            for c, plane in enumerate(cv2.split(np.ascontiguousarray(images[g, n]))):
                dst = out[g, n, c]
                res = cv2.LUT(plane, _UNIT_LUT, dst=dst)
                if res.ctypes.data != dst.ctypes.data:  # OpenCV reallocated instead of writing in place
                    raise RuntimeError(f"cv2.LUT did not write into the batch plane {dst.shape} {dst.dtype}")


@dataclass(frozen=True)
class DeferredZeros:
    """A batch tensor of zeros that a worker does not build: ``StreamingLoader`` makes it in the main process.

    Used for a kind (depth/prior/sky/occ) that no sample of the batch has.
    In shared memory every byte costs the worker its allocation (PyTorch
    reserves the whole segment up front), then the main process its mapping;
    ``materialize`` instead gives calloc'd pages that cost nothing until read.
    Never reaches a consumer: ``StreamingLoader.__iter__`` replaces it.
    """

    shape: tuple[int, ...]
    dtype: torch.dtype

    def materialize(self, pin: bool) -> torch.Tensor:
        """The zero tensor ``shape`` ``dtype`` (page-locked when ``pin``, like the rest of a pinned batch)."""
        if pin:
            return torch.zeros(self.shape, dtype=self.dtype, pin_memory=True)
        np_dtype = {torch.float32: np.float32, torch.bool: np.bool_, torch.int16: np.int16,
                    torch.uint8: np.uint8}[self.dtype]
        return torch.from_numpy(np.zeros(self.shape, dtype=np_dtype))


def materialize_deferred(batch: dict, pin: bool) -> dict:
    """Replace every ``DeferredZeros`` of a worker's batch by its zero tensor, in place; returns ``batch``."""
    for k, v in batch.items():
        if isinstance(v, DeferredZeros):
            batch[k] = v.materialize(pin)
    return batch


def collate(pairs: Sequence[FramePair], shared_memory: bool = False, compact: bool = False) -> dict:
    """Stage 9: FramePairs -> the batch dict of docs/ARCHITECTURE.md.

    images [B,G,N,3,H,W] float32 in [0,1]; K [B,G,N,3,3]; E [B,N,4,4];
    T_world_ego [B,G,4,4]; depth (metres, 0 = none), prior, sky [B,G,N,1,H,W];
    occ [B,N,1,H,W]; has_depth/has_prior/has_sky/has_occ [B] bool (False: the
    tensor is zeros); depth_range [B,2] metres; key: list of B str.
    All float tensors are float32 (poses too: cast from the shard's float64).

    ``compact=True``: images stay uint8 in [0, 255] in the decoded channels-last
    layout ``[B,G,N,H,W,3]`` and sky/occ stay bool: a quarter of the bytes to
    move between processes and to the GPU, and no strided layout pass on the
    CPU; ``to_float_batch`` turns such a batch into the documented one (on the device).
    ``shared_memory=True`` (in workers) builds the tensors in shared memory;
    they are then views of one block (keeping one alive keeps the block).
    """
    return _collate(pairs, shared_memory, compact, defer_absent=False)


def _collate(pairs: Sequence[FramePair], shared_memory: bool, compact: bool, defer_absent: bool) -> dict:
    """``collate``; with ``defer_absent`` a kind that no pair has is a ``DeferredZeros`` instead of a tensor."""
    if not pairs:
        raise ValueError("collate needs at least one FramePair")
    b = len(pairs)
    h, w = pairs[0].image_size
    for p in pairs:
        if p.image_size != (h, w):
            raise ShardSchemaError(p.key, "images", f"size {p.image_size} differs from {(h, w)} of "
                                   f"{pairs[0].key!r} in the same batch")
    kinds = _kind_specs(h, w, compact)
    present = {kind for kind in kinds if any(getattr(p, kind) is not None for p in pairs)}
    out = _batch_tensors(b, h, w, compact, present if defer_absent else set(kinds), shared_memory)
    images = out["images"]
    for i, p in enumerate(pairs):
        if compact:
            images[i].copy_(torch.from_numpy(p.images))
        elif p.images.dtype == np.uint8:
            _unit_planes(p.images, images[i].numpy())
        else:  # not what decode_sample makes: HWC -> CHW and to float in one strided copy, then to [0, 1]
            images[i].copy_(torch.from_numpy(p.images).permute(0, 1, 4, 2, 3))
            images[i].div_(255.0)
        out["K"][i].copy_(torch.from_numpy(np.asarray(p.K)))
        out["E"][i].copy_(torch.from_numpy(np.asarray(p.E)))
        out["T_world_ego"][i].copy_(torch.from_numpy(np.asarray(p.T_world_ego)))
        out["depth_range"][i] = torch.tensor([float(v) for v in p.depth_range])
        for kind, (shape, _) in kinds.items():
            arr = getattr(p, kind)
            if arr is not None:  # absent: stays zero, has_<kind> stays False
                if compact:
                    arr = _compact_codes(kind, arr)
                out[kind][i].copy_(torch.from_numpy(np.ascontiguousarray(arr)).reshape(shape))
                out[f"has_{kind}"][i] = True
    out["key"] = [p.key for p in pairs]
    return out


def _kind_specs(h: int, w: int, compact: bool) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    """Per optional kind: (shape of one sample, dtype) in the float or the compact batch."""
    if not compact:
        f32 = torch.float32
        return {"depth": ((G, N, 1, h, w), f32), "prior": ((G, N, 1, h, w), f32), "sky": ((G, N, 1, h, w), f32),
                "occ": ((N, 1, h, w), f32), "dense": ((G, N, 1, h, w), f32)}
    nb = mask_bytes(h, w)
    return {"depth": ((G, N, 1, h, w), torch.int16), "prior": ((G, N, 1, h, w), torch.int16),
            "sky": ((G, N, 1, nb), torch.uint8), "occ": ((N, 1, nb), torch.uint8),
            "dense": ((G, N, 1, h, w), torch.int16)}


def _batch_tensors(b: int, h: int, w: int, compact: bool, kinds: set, shared: bool) -> dict:
    """The tensors of a batch of ``b`` samples, zero-filled (one shared-memory block with ``shared``); the
    optional kinds not in ``kinds`` are ``DeferredZeros``.  In the key order batches always had."""
    f32 = torch.float32
    image_spec = ((b, G, N, h, w, 3), torch.uint8) if compact else ((b, G, N, 3, h, w), f32)
    specs = {"images": image_spec, "K": ((b, G, N, 3, 3), f32),
             "E": ((b, N, 4, 4), f32), "T_world_ego": ((b, G, 4, 4), f32), "depth_range": ((b, 2), f32)}
    deferred = {}
    for kind, (shape, dt) in _kind_specs(h, w, compact).items():
        if kind in kinds:
            specs[kind] = ((b, *shape), dt)
        else:
            deferred[kind] = DeferredZeros((b, *shape), dt)
        specs[f"has_{kind}"] = ((b,), torch.bool)
    made = _allocate(specs, shared)
    order = ["images", "K", "E", "T_world_ego", "depth_range"] + [k for kind in OPTIONAL_KINDS
                                                                  for k in (kind, f"has_{kind}")]
    return {k: made[k] if k in made else deferred[k] for k in order}


def _compact_codes(kind: str, arr: np.ndarray) -> np.ndarray:
    """A FramePair's float depth/prior or bool mask -> its compact batch form (the shard's stored codes).

    depth/prior: the uint16 codes (``schema.encode_depth`` / ``encode_prior``) as int16 bit patterns;
    masks: ``np.packbits`` of each image, row-major.
    """
    if kind in ("depth", "dense"):
        return schema.encode_depth(arr).view(np.int16)
    if kind == "prior":
        return schema.encode_prior(arr).view(np.int16)
    lead = arr.shape[:-2]
    flat = np.asarray(arr, dtype=bool).reshape(-1, arr.shape[-2] * arr.shape[-1])
    return np.packbits(flat, axis=1).reshape(*lead, -1)


def to_float_batch(batch: dict) -> dict:
    """A ``compact`` batch -> the documented float32 batch, on whatever device it is (no-op if already float).

    images uint8 [B,G,N,H,W,3] in [0,255] -> float32 [B,G,N,3,H,W] in [0,1];
    depth/prior int16 [...,1,H,W] (uint16 codes) -> float32 codes / 256 (metres) and / 65535, exactly the
    values ``schema.decode_sample`` gives; sky/occ uint8 [...,1,ceil(H*W/8)] packed bits -> float32 {0,1}
    [...,1,H,W] (bool masks, as older compact batches had, -> float32 too).  Returns a new dict.
    """
    out = dict(batch)
    x = out["images"]
    if x.dtype == torch.uint8:
        if x.ndim != 6 or x.shape[-1] != 3:
            raise ValueError(f"compact images must be uint8 [B,G,N,H,W,3], got {tuple(x.shape)}")
        h, w = x.shape[3], x.shape[4]
        out["images"] = x.permute(0, 1, 2, 5, 3, 4).to(torch.float32, memory_format=torch.contiguous_format)
        out["images"].div_(255.0)
    else:
        h, w = x.shape[-2], x.shape[-1]
    for k, scale in (("depth", schema.DEPTH_SCALE), ("prior", schema.PRIOR_SCALE), ("dense", schema.DEPTH_SCALE)):
        if k in out and out[k].dtype == torch.int16:  # int16 holds the uint16 code's bits: widen, mask, then scale
            out[k] = (out[k].to(torch.int32) & 0xFFFF).to(torch.float32).div_(scale)
    for k in ("sky", "occ"):
        m = out.get(k)
        if m is None:
            continue
        if m.dtype == torch.uint8:
            shifts = torch.arange(7, -1, -1, dtype=torch.uint8, device=m.device)
            bits = (m.unsqueeze(-1) >> shifts) & 1  # [..., nbytes, 8], MSB first as np.packbits
            out[k] = bits.reshape(*m.shape[:-1], -1)[..., :h * w].reshape(*m.shape[:-1], h, w).to(torch.float32)
        elif m.dtype == torch.bool:
            out[k] = m.float()
    return out


def batch_to_device(batch: dict, device: torch.device | str) -> dict:
    """A loader batch -> the float32 batch of docs/ARCHITECTURE.md on ``device``; the one place it happens.

    Every tensor is copied with ``non_blocking=True`` (from page-locked memory
    on CUDA the copy overlaps with host work; CUDA's stream order makes later
    kernels wait for it), then a compact batch is converted on the device
    (``to_float_batch``): uint8 images and bool masks cross the bus, not
    float32.  Non-tensor entries (``key``, ``stats``) are passed through.
    """
    moved = {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}
    return to_float_batch(moved)


def _jitter_compact(images: torch.Tensor, jitter: ColorJitter, rng: np.random.Generator) -> None:
    """Colour jitter of compact uint8 images [B,G,N,H,W,3] in place (float in between, rounded back)."""
    x = images.permute(0, 1, 2, 5, 3, 4).to(torch.float32, memory_format=torch.contiguous_format).div_(255.0)
    jitter(x, rng, inplace=True)
    images.copy_(x.mul_(255.0).round_().permute(0, 1, 2, 4, 5, 3))


# ----------------------------------------------------------------------------- the worker stream


def _worker_seed(*parts: int) -> list[int]:
    return [int(p) for p in parts]


class FramePairStream(IterableDataset):
    """Stages 6-10 in one DataLoader worker: yields collated batch dicts (with ``stats``).

    The ``plan`` is set by ``StreamingLoader.set_epoch`` in the main process;
    workers are started per epoch (persistent_workers=False), so each gets a
    fresh copy of it.
    """

    def __init__(self, cfg: LoaderConfig, plan: EpochPlan):
        super().__init__()
        self.cfg = cfg
        self.plan = plan

    def _worker(self) -> tuple[int, bool]:
        info = get_worker_info()
        if info is None:
            return 0, False
        if info.num_workers != self.plan.num_workers:
            raise RuntimeError(f"DataLoader has {info.num_workers} workers but the epoch plan was made for "
                               f"{self.plan.num_workers}")
        return info.id, True

    def _pairs(self, shards: Sequence[ShardInfo], worker: int, stats: StageStats,
               decode=None) -> Iterator[tuple[object, bool]]:
        """Stages 6-8 for this worker: (decoded sample, re-read?) pairs; ``decode(raw)`` returns the decoded
        sample or raises (default ``decode_sample``: FramePairs).

        Evaluation: one pass in plan order.  Train: the first pass in plan
        order, then (only while the consumer still needs samples to fill the
        quota, i.e. after skips) further passes in a new order each.  Each pass
        is its own pipeline, so its shuffle buffer is drained before the next
        starts and "this pass gave nothing usable" is exact.
        """
        cfg, plan = self.cfg, self.plan
        for pass_index in itertools.count():
            seed = _worker_seed(cfg.seed, plan.epoch, plan.rank, worker, pass_index)
            if pass_index == 0:
                order = list(shards)
            else:
                order = [shards[i] for i in np.random.default_rng(seed).permutation(len(shards))]
                log.warning("rank %d worker %d: re-reading its shards (pass %d) to fill its quota of %d batches "
                            "after skipped samples", plan.rank, worker, pass_index + 1, plan.quotas[worker])
            raws = TarToSamples(stats, cfg.cache_dir)(iter(order))
            if cfg.train:
                raws = shuffle_samples(raws, cfg.shuffle_buffer, random.Random(str(seed)))
            good = 0
            guard = DecodeSamples(stats)
            for raw in raws:
                item = guard.guarded(decode or decode_sample, raw)
                if item is None:
                    continue
                good += 1
                yield item, pass_index > 0
            if not cfg.train:
                return
            if good == 0:
                raise RuntimeError(f"rank {plan.rank} worker {worker}: a whole pass over its shards "
                                   f"{[s.path for s in shards]} gave no usable sample (see the warnings above); "
                                   f"cannot fill its quota of {plan.quotas[worker]} batches")

    def __iter__(self) -> Iterator[dict]:
        worker, in_worker = self._worker()
        cfg, plan = self.cfg, self.plan
        shards = plan.worker_shards[worker]
        quota = plan.quotas[worker] if plan.quotas is not None else None
        if not shards or quota == 0:
            return
        stats = StageStats()
        jitter = cfg.jitter if (cfg.augment and cfg.train) else None
        aug_rng = np.random.default_rng(_worker_seed(cfg.seed, plan.epoch, plan.rank, worker, 2**31 - 1))
        if cfg.compact:
            yield from self._compact_batches(shards, worker, in_worker, quota, stats, jitter, aug_rng)
            return
        batch: list[FramePair] = []
        made = 0
        for pair, repeated in self._pairs(shards, worker, stats):
            batch.append(pair)
            if repeated:
                stats.add("repeated_samples")
            if len(batch) == cfg.batch_size:
                yield self._emit(batch, stats, jitter, aug_rng, in_worker, cfg.compact)
                made += 1
                batch = []
                if quota is not None and made >= quota:
                    return
        if batch and not cfg.train:
            yield self._emit(batch, stats, jitter, aug_rng, in_worker, cfg.compact)
        elif stats.pending():
            yield {STATS_ONLY: True, "stats": stats.take()}

    def _compact_batches(self, shards, worker, in_worker, quota, stats, jitter, rng) -> Iterator[dict]:
        asm = CompactBatchAssembler(self.cfg.batch_size, shared_memory=in_worker)
        made = 0

        def emit():
            out = asm.take()
            if jitter is not None:
                _jitter_compact(out["images"], jitter, rng)
            stats.add("samples", len(out["key"]))
            out["stats"] = stats.take()
            return out

        for _, repeated in self._pairs(shards, worker, stats, decode=asm.add):
            if repeated:
                stats.add("repeated_samples")
            if asm.full():
                yield emit()
                made += 1
                if quota is not None and made >= quota:
                    return
        if len(asm) and not self.cfg.train:
            yield emit()
        elif stats.pending():
            yield {STATS_ONLY: True, "stats": stats.take()}

    @staticmethod
    def _emit(batch, stats, jitter, rng, in_worker, compact) -> dict:
        # in a worker, kinds that no sample of the batch has are made by the main process (DeferredZeros)
        out = _collate(batch, shared_memory=in_worker, compact=compact, defer_absent=in_worker)
        if jitter is not None:
            if compact:
                _jitter_compact(out["images"], jitter, rng)
            else:
                jitter(out["images"], rng, inplace=True)
        stats.add("samples", len(batch))
        out["stats"] = stats.take()
        return out


# ----------------------------------------------------------------------------- the loader


def _keep_freed_memory() -> None:
    """In a worker: let glibc's malloc keep freed blocks of up to 64 MB for reuse instead of unmapping them.

    Every sample decodes into fresh arrays of a few to 17 MB (an 800x448 depth or prior plane is 17 MB
    in float32 for the sample's 12 images); by default glibc serves those with mmap and returns them with
    munmap, so each sample pays a page fault per 4 kB again (measured: about a third of a sample's decode
    time on a VM).  Kept, the next sample reuses pages already mapped.  No-op where mallopt is missing.
    """
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
        libc.mallopt(M_MMAP_THRESHOLD, 64 << 20)
        libc.mallopt(M_TRIM_THRESHOLD, 1 << 30)
    except (OSError, AttributeError):
        pass


def _worker_init(_worker_id: int, parent_pid: int | None = None) -> None:
    if parent_pid is not None:
        die_with_parent(parent_pid)
    _keep_freed_memory()


def _stop_workers(it) -> None:
    """End the worker processes of DataLoader iterator ``it`` now (a no-op for an in-process one).

    torch's own shutdown first (done event, a None to each index queue, a bounded join); then
    SIGKILL for any worker still alive: a training job's workers are forked with SIGTERM blocked
    (``trainer.sigterm_deferred``), so the ``terminate()`` that torch and multiprocessing's exit
    handler send them does nothing, and multiprocessing's exit handler then waits for them for
    ever (the hang of issue 20: the worker waiting on its index queue, the parent in waitpid)."""
    workers = list(getattr(it, "_workers", ()))
    if not workers:
        return
    from torch.utils.data import _utils as data_utils

    if data_utils.python_exit_status is not True and data_utils.python_exit_status is not None:
        try:
            it._shutdown_workers()
        except Exception:  # noqa: BLE001 - the workers are killed below whatever went wrong
            pass
    for w in workers:
        if w.is_alive():
            w.kill()
    for w in workers:
        w.join(timeout=5)


# Every StreamingLoader with workers that may still run; ended before multiprocessing's own exit
# handler joins them (atexit runs handlers last-registered first: this module is imported after
# torch and multiprocessing registered theirs).
_LOADERS: "weakref.WeakSet[StreamingLoader]" = weakref.WeakSet()


@atexit.register
def _stop_all_workers() -> None:
    for loader in list(_LOADERS):
        loader.close()


class StreamingLoader:
    """Batches of one rank, epoch by epoch.  ``set_epoch(e)`` before each epoch (default 0).

    ``len(loader)`` batches per epoch on this rank; ``num_samples`` samples per
    epoch on this rank; ``stats`` counters of the current (or last) epoch,
    ``stats_total`` since construction (keys: ``STAT_KEYS``).
    """

    def __init__(self, cfg: LoaderConfig, rank: int = 0, world_size: int = 1):
        self.cfg = cfg
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.shards = read_shard_list(cfg.shards)
        self.stats = dict.fromkeys(STAT_KEYS, 0)
        self.stats_total = dict.fromkeys(STAT_KEYS, 0)
        self._live: "weakref.WeakSet" = weakref.WeakSet()  # DataLoader iterators whose workers may run
        self.set_epoch(0)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        self.plan = plan_epoch(self.shards, seed=self.cfg.seed, epoch=self.epoch, rank=self.rank,
                               world_size=self.world_size, num_workers=max(1, self.cfg.num_workers),
                               batch_size=self.cfg.batch_size, train=self.cfg.train)

    def __len__(self) -> int:
        return self.plan.n_batches

    @property
    def num_samples(self) -> int:
        return self.plan.n_samples

    def _dataloader(self) -> DataLoader:
        nw = self.cfg.num_workers
        if nw > 0:
            # One OpenCV thread, set here in the parent BEFORE the workers fork: the workers are
            # the decoding parallelism.  Calling cv2.setNumThreads inside a forked worker
            # deadlocks (pthread_cond_destroy on the pool the child inherited without its
            # threads) whenever this process has used OpenCV's thread pool before; stopping the
            # pool here, where its threads are alive, leaves the children nothing to tear down.
            cv2.setNumThreads(1)
        return DataLoader(
            FramePairStream(self.cfg, self.plan), batch_size=None, num_workers=nw,
            persistent_workers=False, pin_memory=self.cfg.pin_memory,
            worker_init_fn=functools.partial(_worker_init, parent_pid=os.getpid()) if nw else None,
            prefetch_factor=self.cfg.prefetch_factor if nw > 0 else None,
        )

    def __iter__(self) -> Iterator[dict]:
        self.stats = dict.fromkeys(STAT_KEYS, 0)
        yielded = 0
        it = iter(self._dataloader())
        if self.cfg.num_workers > 0:
            self._live.add(it)
            _LOADERS.add(self)
        try:
            for item in it:
                for k, v in item["stats"].items():
                    self.stats[k] += int(v)
                    self.stats_total[k] += int(v)
                if item.get(STATS_ONLY):
                    continue
                yielded += 1
                # pinned like the rest of the batch when DataLoader pinned it (pin_memory and a GPU present)
                yield materialize_deferred(item, pin=self.cfg.pin_memory and item["images"].is_pinned())
        finally:  # also when the consumer stops early or the generator is collected
            _stop_workers(it)
            self._live.discard(it)
        if self.cfg.train and yielded != self.plan.n_batches:
            # the quotas make this impossible unless a worker died; a silent short
            # epoch would hang the other ranks in DDP, so fail loudly here instead
            raise RuntimeError(f"rank {self.rank} epoch {self.epoch}: {yielded} batches, "
                               f"expected {self.plan.n_batches}")

    def close(self) -> None:
        """End the worker processes of every iteration of this loader still open (an epoch left
        half-way by an exception whose traceback still holds the iterator, a consumer that stopped
        early).  Idempotent; the loader can be iterated again afterwards.  Every job calls it on
        every way out (``trainer._train``, the atexit handler of this module for the rest)."""
        for it in list(self._live):
            _stop_workers(it)
            self._live.discard(it)


def distributed_rank_world() -> tuple[int, int]:
    """(rank, world size) of torch.distributed when it is initialised, else (0, 1)."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def build_loader(cfg: LoaderConfig, rank: int | None = None, world_size: int | None = None) -> StreamingLoader:
    """The loader of one rank.

    Pass ``accelerator.process_index`` / ``accelerator.num_processes``; left
    out (None), they are taken from torch.distributed when it is initialised
    (else 0 and 1), so a DDP run never silently reads the whole set on every
    rank.  Rank splitting happens here, in the pipeline: ``accelerator.prepare``
    does not split this loader (TOOLCHAIN.md).  Call ``set_epoch(e)`` with the
    same e on every rank before each epoch.
    """
    if rank is None or world_size is None:
        d_rank, d_world = distributed_rank_world()
        rank = d_rank if rank is None else rank
        world_size = d_world if world_size is None else world_size
    return StreamingLoader(cfg, rank=rank, world_size=world_size)
