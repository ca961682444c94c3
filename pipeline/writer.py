"""Shard writer, manifest and verification (DESIGN.md §3, issue 2).

A shard set is a directory of ``shard-%06d.tar`` WebDataset tars, each holding a
fixed number of frame pairs (the last may hold fewer), and ``manifest.json``::

    {
      "manifest_version": 1, "schema_version": 1,
      "source": {"name": "synthetic", "version": "..."},
      "build_args": {...},              # what determines the bytes (not workers, not progress)
      "samples_per_shard": 16, "shards_expected": 3, "samples_expected": 40,
      "complete": true,                 # every expected shard is listed
      "total_samples": 40,              # sum over the listed shards
      "created": "...", "updated": "...",   # ISO-8601 UTC
      "shards": [{"name": "shard-000000.tar", "samples": 16, "members": 544, "bytes": 123,
                  "sha256": "...", "keys": ["synthetic-...", ...]}, ...]
    }

The manifest lists only complete shards and is rewritten atomically after
each one, so an interrupted build leaves a consistent set; running the same
build again skips listed shards whose file still matches its sha256 and
rebuilds the rest.  A build with different arguments into the same directory
is refused rather than mixing two worlds.

Tars are byte-deterministic: members in sample order and, within a sample,
sorted by name (``webdataset.TarWriter``), mtime 0, empty owner names, mode 0444.
"""
from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import multiprocessing as mp
import os
import re
import tarfile
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

import webdataset as wds
from tqdm import tqdm

from pipeline import schema
from pipeline.fileio import TMP_MARK, write_atomic
from pipeline.sources.base import ShardSource

MANIFEST_NAME = "manifest.json"
MANIFEST_VERSION = 1
SHARD_RE = re.compile(r"^shard-(\d{6})\.tar$")


class ManifestError(ValueError):
    """manifest.json is missing or does not describe a shard set; the message names the file and field."""


class ShardSetMismatchError(ValueError):
    """An output directory already holds shards built with different arguments."""


def shard_name(index: int) -> str:
    return f"shard-{index:06d}.tar"


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _write_manifest(out_dir: Path, manifest: dict) -> None:
    write_atomic(out_dir / MANIFEST_NAME, json.dumps(manifest, indent=1, sort_keys=True) + "\n")


# ----------------------------------------------------------------------------- manifest


def read_manifest(shard_dir: str | os.PathLike) -> dict:
    """Load and check ``<shard_dir>/manifest.json``; raise ManifestError naming the file and field."""
    path = Path(shard_dir) / MANIFEST_NAME
    if not Path(shard_dir).is_dir():
        raise ManifestError(f"{shard_dir}: not a directory (expected a shard set with {MANIFEST_NAME})")
    if not path.is_file():
        raise ManifestError(f"{path}: missing; not a shard set (build one with jobs/build_shards.py)")
    try:
        m = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise ManifestError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(m, dict):
        raise ManifestError(f"{path}: top level must be an object")
    types = {"manifest_version": int, "schema_version": int, "source": dict, "build_args": dict,
             "samples_per_shard": int, "shards_expected": int, "samples_expected": int, "complete": bool,
             "total_samples": int, "shards": list}
    for name, typ in types.items():
        if name not in m:
            raise ManifestError(f"{path}: field {name!r} missing")
        if not isinstance(m[name], typ) or (typ is int and isinstance(m[name], bool)):
            raise ManifestError(f"{path}: field {name!r} must be {typ.__name__}, got {type(m[name]).__name__}")
    if m["manifest_version"] != MANIFEST_VERSION:
        raise ManifestError(f"{path}: manifest_version {m['manifest_version']} != supported {MANIFEST_VERSION}")
    if m["schema_version"] != schema.SCHEMA_VERSION:
        raise ManifestError(f"{path}: schema_version {m['schema_version']} != supported {schema.SCHEMA_VERSION}")
    for f in ("name", "version"):
        if not isinstance(m["source"].get(f), str):
            raise ManifestError(f"{path}: field 'source.{f}' missing or not a string")
    names = set()
    for i, s in enumerate(m["shards"]):
        where = f"{path}: shards[{i}]"
        if not isinstance(s, dict):
            raise ManifestError(f"{where} must be an object")
        if not isinstance(s.get("name"), str) or not SHARD_RE.match(s["name"]):
            raise ManifestError(f"{where}.name must look like shard-000000.tar, got {s.get('name')!r}")
        if s["name"] in names:
            raise ManifestError(f"{where}.name {s['name']} listed twice")
        names.add(s["name"])
        if not isinstance(s.get("samples"), int) or s["samples"] < 0:
            raise ManifestError(f"{where} ({s['name']}).samples must be an integer >= 0")
        if not isinstance(s.get("sha256"), str) or not re.fullmatch(r"[0-9a-f]{64}", s["sha256"]):
            raise ManifestError(f"{where} ({s['name']}).sha256 must be 64 hex digits")
        keys = s.get("keys")
        if not isinstance(keys, list) or len(keys) != s["samples"]:
            raise ManifestError(f"{where} ({s['name']}).keys must list exactly 'samples' keys")
    total = sum(s["samples"] for s in m["shards"])
    if total != m["total_samples"]:
        raise ManifestError(f"{path}: total_samples {m['total_samples']} != sum of shard samples {total}")
    return m


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, sort_keys=True))


# ----------------------------------------------------------------------------- writing


def _build_shard(source: ShardSource, index: int, specs: list, out_dir: str) -> dict:
    """Build one shard to a temporary file, then rename it into place.  Returns its manifest entry."""
    out = Path(out_dir)
    name = shard_name(index)
    tmp = out / f"{name}{TMP_MARK}{os.getpid()}"
    keys: list[str] = []
    members = 0
    try:
        with open(tmp, "wb") as f:
            tw = wds.TarWriter(f, encoder=False, mtime=0, user="", group="", mode=0o444)
            for spec in specs:
                sample = schema.encode_sample(source.build(spec))
                if sample["__key__"] in keys:
                    raise ValueError(f"{name}: sample key {sample['__key__']!r} built twice (spec {spec!r})")
                keys.append(sample["__key__"])
                members += len(sample) - 1
                tw.write(sample)
            tw.close()
            f.flush()
            os.fsync(f.fileno())
        digest = sha256_file(tmp)
        size = tmp.stat().st_size
        os.replace(tmp, out / name)
    except BaseException:
        if tmp.exists():
            tmp.unlink()
        raise
    return {"name": name, "samples": len(keys), "members": members, "bytes": size, "sha256": digest, "keys": keys}


def _worker_init() -> None:
    # Each worker builds whole shards on its own core; OpenCV's thread pool would oversubscribe.
    import cv2

    cv2.setNumThreads(1)


def write_shards(source: ShardSource, out_dir: str | os.PathLike, samples_per_shard: int, workers: int = 1,
                 build_args: dict | None = None, progress: bool = True) -> dict:
    """Write ``source`` as a shard set in ``out_dir`` and return the manifest.

    source             a ShardSource (picklable when workers > 1)
    samples_per_shard  frame pairs per shard (the last shard may hold fewer)
    workers            processes building shards (spawned); 1 = in this process
    build_args         JSON-serialisable arguments that determine the bytes; default
                       ``source.config`` if the source has one, else {}
    progress           show a tqdm bar (samples)

    Re-running with the same arguments skips shards that the manifest lists and
    whose sha256 still matches, and rebuilds missing or partial ones.  Raises
    ShardSetMismatchError if ``out_dir`` holds a set built with other arguments.
    """
    if not isinstance(samples_per_shard, int) or samples_per_shard < 1:
        raise ValueError(f"write_shards: samples_per_shard must be an integer >= 1, got {samples_per_shard!r}")
    if workers < 1:
        raise ValueError(f"write_shards: workers must be >= 1, got {workers}")
    out = Path(out_dir)
    specs = list(source.specs())
    if not specs:
        raise ValueError(f"write_shards: source {source.name!r} has no samples")
    chunks = [specs[i:i + samples_per_shard] for i in range(0, len(specs), samples_per_shard)]
    if build_args is None:
        build_args = dict(getattr(source, "config", {}) or {})
    identity = _jsonable({
        "schema_version": schema.SCHEMA_VERSION,
        "source": {"name": source.name, "version": source.version},
        "build_args": build_args,
        "samples_per_shard": samples_per_shard,
        "shards_expected": len(chunks),
        "samples_expected": len(specs),
    })
    out.mkdir(parents=True, exist_ok=True)

    done: dict[str, dict] = {}
    created = _now()
    if (out / MANIFEST_NAME).exists():
        old = read_manifest(out)
        diff = []
        for k, want in identity.items():
            have = old.get(k)
            if isinstance(want, dict) and isinstance(have, dict):
                diff += [f"{k}.{sk}: existing {have.get(sk)!r} vs requested {want.get(sk)!r}"
                         for sk in sorted(set(want) | set(have)) if have.get(sk) != want.get(sk)]
            elif have != want:
                diff.append(f"{k}: existing {have!r} vs requested {want!r}")
        if diff:
            detail = "; ".join(diff)
            raise ShardSetMismatchError(
                f"{out} already holds a shard set built with different arguments ({detail}); "
                "use another --out directory or delete this one")
        created = old.get("created", created)
        for entry in old["shards"]:
            p = out / entry["name"]
            if p.is_file() and p.stat().st_size == entry.get("bytes", -1) and sha256_file(p) == entry["sha256"]:
                done[entry["name"]] = entry
    # Tars the manifest does not list (or whose bytes changed) cannot be trusted: they are rebuilt.
    for stale in out.glob(f"*{TMP_MARK}*"):  # leftovers of an interrupted run
        stale.unlink()

    def manifest_now() -> dict:
        shards = sorted(done.values(), key=lambda e: e["name"])
        return {**identity, "manifest_version": MANIFEST_VERSION, "complete": len(shards) == len(chunks),
                "total_samples": sum(e["samples"] for e in shards), "created": created, "updated": _now(),
                "shards": shards}

    todo = [(i, c) for i, c in enumerate(chunks) if shard_name(i) not in done]
    _write_manifest(out, manifest_now())
    bar = tqdm(total=len(specs), initial=len(specs) - sum(len(c) for _, c in todo), unit="sample",
               desc=f"shards -> {out}", disable=not progress)
    try:
        if workers == 1 or len(todo) <= 1:
            for i, c in todo:
                entry = _build_shard(source, i, c, str(out))
                done[entry["name"]] = entry
                _write_manifest(out, manifest_now())
                bar.update(entry["samples"])
        else:
            ctx = mp.get_context("spawn")
            with cf.ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx,
                                        initializer=_worker_init) as pool:
                futures = [pool.submit(_build_shard, source, i, c, str(out)) for i, c in todo]
                try:
                    for fut in cf.as_completed(futures):
                        entry = fut.result()
                        done[entry["name"]] = entry
                        _write_manifest(out, manifest_now())
                        bar.update(entry["samples"])
                except BaseException:
                    for fut in futures:
                        fut.cancel()
                    raise
    finally:
        bar.close()
    manifest = manifest_now()
    seen: dict[str, str] = {}
    for e in manifest["shards"]:
        for k in e["keys"]:
            if k in seen:
                raise ValueError(f"write_shards: sample key {k!r} appears in {seen[k]} and {e['name']}")
            seen[k] = e["name"]
    return manifest


# ----------------------------------------------------------------------------- reading and verifying


class ShardReadError(ValueError):
    """A tar cannot be read; the message names the shard and the last member read."""


def iter_tar_members(path: str | os.PathLike) -> Iterator[tuple[str, bytes]]:
    """(member name, bytes) of every regular file in a tar, in order; ShardReadError on a damaged tar."""
    last = "(start)"
    try:
        with tarfile.open(path, mode="r:") as tf:
            for ti in tf:
                if not ti.isfile():
                    continue
                fobj = tf.extractfile(ti)
                data = fobj.read() if fobj is not None else b""
                if len(data) != ti.size:
                    raise tarfile.ReadError(f"member {ti.name} truncated ({len(data)} of {ti.size} bytes)")
                last = ti.name
                yield ti.name, data
    except (tarfile.TarError, EOFError, OSError) as e:
        raise ShardReadError(f"{Path(path).name}: unreadable tar after member {last!r}: {e}") from None


def split_member_name(name: str) -> tuple[str, str]:
    """'<key>.<ext>' -> (key, ext); the key ends at the first dot of the basename (WebDataset's rule)."""
    base = name.rsplit("/", 1)[-1]
    key, _, ext = base.partition(".")
    return key, ext


def iter_shard_samples(path: str | os.PathLike) -> Iterator[dict]:
    """Raw samples {'__key__': key, ext: bytes, ...} of one shard, in order (nothing decoded)."""
    current: dict | None = None
    for name, data in iter_tar_members(path):
        key, ext = split_member_name(name)
        if current is not None and current["__key__"] != key:
            yield current
            current = None
        if current is None:
            current = {"__key__": key}
        if ext in current:
            raise ShardReadError(f"{Path(path).name}: sample {key!r} has member {ext!r} twice")
        current[ext] = data
    if current is not None:
        yield current


def expected_members(meta_members: list[str]) -> set[str]:
    """Member extensions a sample must have, given the optional kinds its JSON lists."""
    exp = {"json"} | {schema.image_member(g, n) for g in range(schema.G) for n in range(schema.N)}
    per_frame = {"depth": schema.depth_member, "prior": schema.prior_member, "sky": schema.sky_member}
    for kind in meta_members:
        if kind in per_frame:
            exp |= {per_frame[kind](g, n) for g in range(schema.G) for n in range(schema.N)}
        elif kind == "occ":
            exp |= {schema.occ_member(n) for n in range(schema.N)}
    return exp


@dataclass
class VerifyReport:
    """Outcome of ``verify``: counts and one line per problem (naming shard, sample key, member)."""

    shard_dir: str
    shards: int = 0
    samples: int = 0
    members: int = 0
    bytes: int = 0
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        head = (f"{self.shard_dir}: {self.shards} shards, {self.samples} samples, {self.members} members, "
                f"{self.bytes / 1e6:.1f} MB")
        if self.ok:
            return head + ": OK"
        return head + f": {len(self.problems)} problem(s)\n" + "\n".join("  " + p for p in self.problems)


def verify(shard_dir: str | os.PathLike) -> VerifyReport:
    """Check a shard set: manifest, sha256 of every shard, every tar readable, every member decodable
    and every sample valid (``schema.decode_sample``), sample counts and keys as the manifest says."""
    d = Path(shard_dir)
    rep = VerifyReport(str(d))
    try:
        m = read_manifest(d)
    except ManifestError as e:
        rep.problems.append(str(e))
        return rep
    if not m["complete"]:
        rep.problems.append(f"{MANIFEST_NAME}: incomplete build, {len(m['shards'])} of {m['shards_expected']} shards")
    listed = {s["name"] for s in m["shards"]}
    for p in sorted(d.glob("shard-*.tar")):
        if p.name not in listed:
            rep.problems.append(f"{p.name}: on disk but not listed in {MANIFEST_NAME}")
    for entry in m["shards"]:
        name = entry["name"]
        p = d / name
        if not p.is_file():
            rep.problems.append(f"{name}: listed in {MANIFEST_NAME} but missing")
            continue
        rep.shards += 1
        rep.bytes += p.stat().st_size
        digest = sha256_file(p)
        if digest != entry["sha256"]:
            rep.problems.append(f"{name}: sha256 {digest} does not match the manifest's {entry['sha256']}")
        keys: list[str] = []
        try:
            for raw in iter_shard_samples(p):
                key = raw["__key__"]
                keys.append(key)
                rep.members += len(raw) - 1
                try:
                    s = schema.decode_sample(raw)
                except schema.ShardSchemaError as e:
                    rep.problems.append(f"{name}: {e}")
                    continue
                except Exception as e:  # a decoder failing in an unforeseen way is still this member's problem
                    rep.problems.append(f"{name}: sample {key!r}: {type(e).__name__}: {e}")
                    continue
                extra = set(raw) - {"__key__"} - expected_members(s.meta_json()["members"])
                for ext in sorted(extra):
                    rep.problems.append(f"{name}: sample {key!r}, member {ext!r}: not part of the contract")
                rep.samples += 1
        except ShardReadError as e:
            rep.problems.append(str(e))
        if len(set(keys)) != len(keys):
            dup = sorted({k for k in keys if keys.count(k) > 1})
            rep.problems.append(f"{name}: sample keys appear more than once (members not grouped): {dup}")
        if keys != entry["keys"]:
            missing = [k for k in entry["keys"] if k not in keys]
            rep.problems.append(f"{name}: holds {len(keys)} samples, manifest lists {entry['samples']}"
                                + (f"; missing {missing[:5]}" if missing else "; keys differ"))
    return rep
