"""Shard writer, manifest and verification (DESIGN.md §3, issues 2, 13 and 15).

A shard set is a folder (or an S3 prefix, ``s3://bucket/prefix``) of
``shard-%06d.tar`` WebDataset tars, each holding a fixed number of frame pairs
(the last may hold fewer), and ``manifest.json``::

    {
      "manifest_version": 1, "schema_version": 2,
      "source": {"name": "synthetic", "version": "..."},
      "build_args": {...},              # what determines the bytes (not workers, not progress)
      "samples_per_shard": 16, "shards_expected": 3, "samples_expected": 40,
      "complete": true,                 # every expected shard is listed
      "total_samples": 40,              # sum over the listed shards
      "created": "...", "updated": "...",   # ISO-8601 UTC
      "shards": [{"name": "shard-000000.tar", "samples": 16, "members": 816, "bytes": 123,
                  "sha256": "...", "keys": ["synthetic-...", ...]}, ...]
    }

The manifest lists only published shards and is rewritten (atomically: a
rename on disk, one PUT on S3) after each one is published, so an
interrupted build leaves a consistent set; running the same build again
skips listed shards whose bytes still match and rebuilds the rest.  A build
with different arguments into the same place is refused rather than mixing
two worlds; a set of an older schema is refused with the exact command that
rebuilds it (``rebuild_command``).

Publishing: workers build each shard into a temporary file (in the output
folder, or a local staging folder for S3) and return; only the parent
process publishes it (a rename, or an upload of the finished file with its
sha256 as object metadata) and then the manifest that lists it.  Workers die
with the parent (``PR_SET_PDEATHSIG``), so a killed build leaves no process
behind and nothing is published after its parent is gone.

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
import shlex
import shutil
import tarfile
import tempfile
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, BinaryIO, Iterator

import webdataset as wds
from tqdm import tqdm

from pipeline import schema, storage
from pipeline.fileio import TMP_MARK, write_atomic
from pipeline.procs import die_with_parent
from pipeline.sources.base import ShardSource

MANIFEST_NAME = "manifest.json"
MANIFEST_VERSION = 1
SHARD_RE = re.compile(r"^shard-(\d{6})\.tar$")
SCHEMA_CHANGES = {2: "depth, prior and masks re-encoded (sparse depth, zstd), per-member CRC-32 checksums"}


class ManifestError(ValueError):
    """manifest.json is missing or does not describe a shard set; the message names the file and field."""


class ShardSetMismatchError(ValueError):
    """An output directory already holds shards built with different arguments."""


class ShardSetBusyError(ValueError):
    """Another build is writing the same shard set folder now."""


#: the lock file a build holds in a local shard set folder (``flock``; released at the end of the
#: build, or by the kernel when the builder dies, kill -9 included)
BUILD_LOCK = ".build.lock"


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


def _manifest_text(manifest: dict) -> str:
    return json.dumps(manifest, indent=1, sort_keys=True) + "\n"


# ----------------------------------------------------------------------------- the rebuild command

# build_args key -> command-line flag of jobs/build_shards.py, per source.  A set built with a key not
# listed here cannot be rebuilt from the command line (refused, naming the key).
_FLAGS = {
    "synthetic": (("scenes", "--scenes"), ("frames_per_scene", "--frames-per-scene"), ("height", "--height"),
                  ("width", "--width"), ("seed", "--seed"), ("split", "--split"), ("lidar_beams", "--lidar-beams"),
                  ("lidar_azimuth_steps", "--lidar-azimuth-steps")),
    "nuscenes": (("dataroot", "--dataroot"), ("version", "--version"), ("split", "--split"),
                 ("source_frame", "--source-frame"), ("static_threshold", "--static-threshold"),
                 ("top_aggressive", "--top-aggressive")),
    "ddad": (("dataroot", "--dataroot"), ("dataset_json", "--dataset-json"), ("split", "--split"),
             ("mask_dir", "--mask-dir"), ("static_threshold", "--static-threshold")),
}
_DERIVED = {"nuscenes": {"scenes"}}  # recomputed by the source from the other arguments


def rebuild_command(manifest: dict, where: str) -> str:
    """The ``jobs/build_shards.py`` command line that rebuilds the set ``manifest`` describes into ``where``
    with this code (``--replace-older-schema``: the old set there is replaced).  Raises ValueError naming
    the argument when the set was built in a way the command line cannot express."""
    name = (manifest.get("source") or {}).get("name")
    args = manifest.get("build_args") or {}
    if name not in _FLAGS:
        raise ValueError(f"source {name!r} has no command line in jobs/build_shards.py")
    cmd = ["python", "jobs/build_shards.py", name, "--out", str(where)]
    known = {k for k, _ in _FLAGS[name]} | _DERIVED.get(name, set())
    known |= {"image_size", "depth_range", "skip_static", "priors", "scenes", "dense_depth"}
    unknown = sorted(set(args) - known)
    if unknown:
        raise ValueError(f"build arguments {unknown} have no command-line flag (built through the Python API)")
    for k, flag in _FLAGS[name]:
        if args.get(k) is not None:
            cmd += [flag, str(args[k])]
    if "image_size" in args:
        cmd += ["--height", str(args["image_size"][0]), "--width", str(args["image_size"][1])]
    if "depth_range" in args:
        cmd += ["--depth-min", repr(float(args["depth_range"][0])), "--depth-max", repr(float(args["depth_range"][1]))]
    if args.get("skip_static"):
        cmd.append("--skip-static")
    if "dense_depth" in args:
        cmd.append("--dense-depth" if args["dense_depth"] else "--no-dense-depth")
    if name == "ddad" and args.get("scenes"):
        cmd += ["--scenes", *map(str, args["scenes"])]
    if args.get("priors"):
        cmd += ["--priors", "--depth-model", str(args["priors"]["depth_model"]), "--sky-model",
                str(args["priors"]["sky_model"])]
    cmd += ["--samples-per-shard", str(manifest.get("samples_per_shard", 16)), "--replace-older-schema"]
    return " ".join(shlex.quote(c) for c in cmd)


def _older_schema_message(path: str, m: dict, where: str) -> str:
    v = m.get("schema_version")
    what = "; ".join(f"schema {k}: {SCHEMA_CHANGES[k]}" for k in sorted(SCHEMA_CHANGES) if isinstance(v, int) and k > v)
    try:
        how = f"rebuild it with:\n  {rebuild_command(m, where)}"
    except ValueError as e:
        how = f"rebuild it the way it was built ({e}; build arguments {json.dumps(m.get('build_args'))})"
    return (f"{path}: schema_version {v}, but this code reads schema {schema.SCHEMA_VERSION}"
            + (f" ({what})" if what else "") + f"; {how}")


# ----------------------------------------------------------------------------- manifest


def _load_manifest_json(shard_dir: str | os.PathLike) -> tuple[str, dict]:
    """(path, parsed JSON) of a shard set's manifest; ManifestError if absent or not JSON."""
    where = str(shard_dir)
    path = storage.join(where, MANIFEST_NAME)
    if storage.is_url(where):
        try:
            text = storage.read_bytes(path)
        except FileNotFoundError:
            raise ManifestError(f"{path}: missing; not a shard set (build one with jobs/build_shards.py)") from None
        except OSError as e:
            raise ManifestError(f"{path}: cannot be read ({e})") from None
    else:
        if not Path(where).is_dir():
            raise ManifestError(f"{where}: not a directory (expected a shard set with {MANIFEST_NAME})")
        if not Path(path).is_file():
            raise ManifestError(f"{path}: missing; not a shard set (build one with jobs/build_shards.py)")
        text = Path(path).read_bytes()
    try:
        m = json.loads(text)
    except (ValueError, UnicodeDecodeError) as e:
        raise ManifestError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(m, dict):
        raise ManifestError(f"{path}: top level must be an object")
    return path, m


def read_manifest(shard_dir: str | os.PathLike) -> dict:
    """Load and check ``<shard_dir>/manifest.json`` (a folder or a URL prefix); raise ManifestError naming the
    file and field, and for a set of another schema version the command that rebuilds it."""
    path, m = _load_manifest_json(shard_dir)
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
        raise ManifestError(_older_schema_message(path, m, str(shard_dir)))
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


# ----------------------------------------------------------------------------- where a build writes


class _LocalOutput:
    """A shard set folder: shards are built in it under temporary names and renamed into place."""

    def __init__(self, where: str):
        self.where = where
        self.dir = Path(where)

    def prepare(self) -> None:
        """Create the folder and take its build lock: two builds of one folder at the same moment
        would remove each other's temporary files (the sweep of an interrupted run's leftovers)."""
        import fcntl

        self.dir.mkdir(parents=True, exist_ok=True)
        path = self.dir / BUILD_LOCK
        try:
            fh = open(path, "a+")
        except OSError:  # a read-only set (complete, or the build fails at its first write): nothing to guard
            self._lock = None
            return
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "unknown"
            fh.close()
            raise ShardSetBusyError(f"{self.dir}: another build is writing this shard set now (pid {holder}, "
                                    f"lock {path}); wait for it to finish, or stop it, then run this again")
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        self._lock = fh

    @property
    def staging(self) -> Path:
        return self.dir

    def manifest_json(self) -> dict | None:
        return _load_manifest_json(self.dir)[1] if (self.dir / MANIFEST_NAME).exists() else None

    def write_manifest(self, manifest: dict) -> None:
        write_atomic(self.dir / MANIFEST_NAME, _manifest_text(manifest))

    def has(self, entry: dict) -> bool:
        p = self.dir / entry["name"]
        return p.is_file() and p.stat().st_size == entry.get("bytes", -1) and sha256_file(p) == entry["sha256"]

    def publish(self, tmp: Path, entry: dict) -> None:
        os.replace(tmp, self.dir / entry["name"])

    def remove(self, name: str) -> None:
        (self.dir / name).unlink(missing_ok=True)

    def sweep(self) -> None:
        for stale in self.dir.glob(f"*{TMP_MARK}*"):  # leftovers of an interrupted run
            stale.unlink()

    def close(self) -> None:
        lock = getattr(self, "_lock", None)
        if lock is not None:  # the file stays (unlinking it would let a waiting opener lock a dead inode)
            lock.close()
            self._lock = None


class _S3Output:
    """An S3 prefix: shards are built in a local staging folder, then uploaded whole, each before the manifest
    that lists it (an S3 PUT is visible whole or not at all, so readers never see a partial object)."""

    def __init__(self, where: str):
        storage.split_s3(where)  # ValueError naming the URL if it has no bucket
        self.where = where.rstrip("/")
        self._staging: Path | None = None

    def prepare(self) -> None:
        self._staging = Path(tempfile.mkdtemp(prefix="build_shards-"))

    @property
    def staging(self) -> Path:
        return self._staging

    def manifest_json(self) -> dict | None:
        if not storage.exists(storage.join(self.where, MANIFEST_NAME)):
            return None
        return _load_manifest_json(self.where)[1]

    def write_manifest(self, manifest: dict) -> None:
        storage.s3_put_bytes(_manifest_text(manifest).encode(), storage.join(self.where, MANIFEST_NAME))

    def has(self, entry: dict) -> bool:
        head = storage.s3_head(storage.join(self.where, entry["name"]))
        return (head is not None and head["size"] == entry.get("bytes", -1)
                and head["metadata"].get("sha256") == entry["sha256"])

    def publish(self, tmp: Path, entry: dict) -> None:
        storage.s3_put_file(tmp, storage.join(self.where, entry["name"]), metadata={"sha256": entry["sha256"]})
        tmp.unlink()

    def remove(self, name: str) -> None:
        storage.s3_delete(storage.join(self.where, name))

    def sweep(self) -> None:
        pass  # nothing partial is ever visible in S3

    def close(self) -> None:
        if self._staging is not None:
            shutil.rmtree(self._staging, ignore_errors=True)


def _output(where: str):
    if storage.is_url(where):
        if not where.startswith("s3://"):
            raise ValueError(f"{where}: shards can be written to a local folder or an s3:// prefix; "
                             "http(s):// is read-only")
        return _S3Output(where)
    return _LocalOutput(where)


# ----------------------------------------------------------------------------- writing


def _build_shard(source: ShardSource, index: int, specs: list, staging: str) -> tuple[dict, str]:
    """Build one shard into a temporary file in ``staging``.  Returns (its manifest entry, the temp path).

    It does not publish the shard: the parent does (``write_shards``), so a
    worker whose parent is gone never puts anything into the set.
    """
    name = shard_name(index)
    tmp = Path(staging) / f"{name}{TMP_MARK}{os.getpid()}"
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
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return ({"name": name, "samples": len(keys), "members": members, "bytes": size, "sha256": digest,
             "keys": keys}, str(tmp))


def _worker_init(parent_pid: int) -> None:
    die_with_parent(parent_pid)
    # Each worker builds whole shards on its own core; OpenCV's thread pool would oversubscribe.
    import cv2

    cv2.setNumThreads(1)


def write_shards(source: ShardSource, out_dir: str | os.PathLike, samples_per_shard: int, workers: int = 1,
                 build_args: dict | None = None, progress: bool = True, replace_older_schema: bool = False) -> dict:
    """Write ``source`` as a shard set in ``out_dir`` (a folder or ``s3://bucket/prefix``); return the manifest.

    source               a ShardSource (picklable when workers > 1)
    samples_per_shard    frame pairs per shard (the last shard may hold fewer)
    workers              processes building shards (spawned; they die with this process); 1 = in this process
    build_args           JSON-serialisable arguments that determine the bytes; default
                         ``source.config`` if the source has one, else {}
    progress             show a tqdm bar (samples)
    replace_older_schema a set of an older schema version in ``out_dir`` is replaced (else refused,
                         naming the command that replaces it)

    Re-running with the same arguments skips shards that the manifest lists and
    whose bytes still match, and rebuilds missing or partial ones.  Raises
    ShardSetMismatchError if ``out_dir`` holds a set built with other arguments.
    """
    if not isinstance(samples_per_shard, int) or samples_per_shard < 1:
        raise ValueError(f"write_shards: samples_per_shard must be an integer >= 1, got {samples_per_shard!r}")
    if workers < 1:
        raise ValueError(f"write_shards: workers must be >= 1, got {workers}")
    out = _output(str(out_dir))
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
    out.prepare()
    try:
        return _write(source, out, chunks, identity, workers, progress, replace_older_schema)
    finally:
        out.close()


def _write(source, out, chunks, identity, workers, progress, replace_older_schema) -> dict:
    done: dict[str, dict] = {}
    created = _now()
    replaced: list[str] = []
    old = out.manifest_json()
    if old is not None:
        v = old.get("schema_version")
        if isinstance(v, int) and not isinstance(v, bool) and v < schema.SCHEMA_VERSION:
            if not replace_older_schema:
                raise ShardSetMismatchError(_older_schema_message(storage.join(out.where, MANIFEST_NAME), old,
                                                                  out.where))
            replaced = [e.get("name") for e in old.get("shards", []) if isinstance(e, dict)]
            old = None
    if old is not None:
        old = read_manifest(out.where)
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
                f"{out.where} already holds a shard set built with different arguments ({detail}); "
                "use another --out directory or delete this one")
        created = old.get("created", created)
        for entry in old["shards"]:
            if out.has(entry):
                done[entry["name"]] = entry
    # Tars the manifest does not list (or whose bytes changed) cannot be trusted: they are rebuilt.
    out.sweep()

    def manifest_now() -> dict:
        shards = sorted(done.values(), key=lambda e: e["name"])
        return {**identity, "manifest_version": MANIFEST_VERSION, "complete": len(shards) == len(chunks),
                "total_samples": sum(e["samples"] for e in shards), "created": created, "updated": _now(),
                "shards": shards}

    def publish(entry: dict, tmp: str) -> None:
        out.publish(Path(tmp), entry)  # the shard first ...
        done[entry["name"]] = entry
        out.write_manifest(manifest_now())  # ... then the manifest that lists it
        bar.update(entry["samples"])

    todo = [(i, c) for i, c in enumerate(chunks) if shard_name(i) not in done]
    out.write_manifest(manifest_now())
    n_specs = sum(len(c) for c in chunks)
    bar = tqdm(total=n_specs, initial=n_specs - sum(len(c) for _, c in todo), unit="sample",
               desc=f"shards -> {out.where}", disable=not progress)
    staging = str(out.staging)
    try:
        if workers == 1 or len(todo) <= 1:
            for i, c in todo:
                publish(*_build_shard(source, i, c, staging))
        else:
            ctx = mp.get_context("spawn")
            with cf.ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx,
                                        initializer=_worker_init, initargs=(os.getpid(),)) as pool:
                futures = [pool.submit(_build_shard, source, i, c, staging) for i, c in todo]
                try:
                    for fut in cf.as_completed(futures):
                        publish(*fut.result())
                except BaseException:
                    for fut in futures:
                        fut.cancel()
                    raise
    finally:
        bar.close()
    new_names = {shard_name(i) for i in range(len(chunks))}
    for name in replaced:  # shards of the replaced older set that this build did not overwrite
        if isinstance(name, str) and SHARD_RE.match(name) and name not in new_names:
            out.remove(name)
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


def iter_tar_stream(stream: BinaryIO, name: str) -> Iterator[tuple[str, bytes]]:
    """(member name, bytes) of every regular file of a tar read sequentially from ``stream``.

    A damaged or truncated tar raises ONE ``ShardReadError`` naming ``name`` and
    the last member read.  A tar cut exactly at a member boundary ends
    silently here (tarfile reads that as the end of the archive): callers
    compare the sample count with the manifest.
    """
    last = "(start)"
    try:
        with tarfile.open(fileobj=stream, mode="r|") as tf:
            for ti in tf:
                if not ti.isfile():
                    continue
                fobj = tf.extractfile(ti)
                data = fobj.read() if fobj is not None else b""
                if len(data) != ti.size:
                    raise tarfile.ReadError(f"member {ti.name} truncated ({len(data)} of {ti.size} bytes)")
                last = ti.name
                yield ti.name, data
    except (tarfile.TarError, EOFError, OSError, ValueError) as e:
        raise ShardReadError(f"{name}: unreadable tar after member {last!r}: {type(e).__name__}: {e}") from None


def iter_tar_members(path: str | os.PathLike) -> Iterator[tuple[str, bytes]]:
    """(member name, bytes) of every regular file in a local tar, in order; ShardReadError on a damaged tar."""
    try:
        f = open(path, "rb")
    except OSError as e:
        raise ShardReadError(f"{Path(path).name}: cannot open: {e}") from None
    with f:
        yield from iter_tar_stream(f, Path(path).name)


def split_member_name(name: str) -> tuple[str, str]:
    """'<key>.<ext>' -> (key, ext); the key ends at the first dot of the basename (WebDataset's rule)."""
    base = name.rsplit("/", 1)[-1]
    key, _, ext = base.partition(".")
    return key, ext


def group_samples(members: Iterator[tuple[str, bytes]], name: str) -> Iterator[dict]:
    """Tar members -> raw samples {'__key__': key, ext: bytes, ...}, in order (nothing decoded).

    If the tar breaks (``ShardReadError``), the sample being collected is
    yielded first (it may be complete; decoding tells), then the error is raised.
    """
    current: dict | None = None
    try:
        for member, data in members:
            key, ext = split_member_name(member)
            if current is not None and current["__key__"] != key:
                yield current
                current = None
            if current is None:
                current = {"__key__": key}
            if ext in current:
                raise ShardReadError(f"{name}: sample {key!r} has member {ext!r} twice")
            current[ext] = data
    except ShardReadError:
        if current is not None:
            yield current
        raise
    if current is not None:
        yield current


def iter_shard_samples(path: str | os.PathLike) -> Iterator[dict]:
    """Raw samples {'__key__': key, ext: bytes, ...} of one local shard, in order (nothing decoded)."""
    yield from group_samples(iter_tar_members(path), Path(path).name)


def expected_members(meta_members: list[str]) -> set[str]:
    """Member extensions a sample must have, given the optional kinds its JSON lists."""
    return set(schema.sample_members(meta_members))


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


class _HashingReader:
    """A read-only stream that hashes (sha256) and counts what passes through it."""

    def __init__(self, f):
        self.f = f
        self.sha = hashlib.sha256()
        self.bytes = 0

    def read(self, n=-1):
        b = self.f.read(n)
        self.sha.update(b)
        self.bytes += len(b)
        return b

    def drain(self) -> None:
        while self.read(1 << 20):
            pass


def _listed_names(where: str) -> list[str] | None:
    """Shard names present at ``where`` (a folder or s3:// prefix); None where listing is impossible (http)."""
    if not storage.is_url(where):
        return sorted(p.name for p in Path(where).glob("shard-*.tar"))
    if where.startswith("s3://"):
        return sorted(n for n in storage.s3_list(where) if SHARD_RE.match(n))
    return None


def verify(shard_dir: str | os.PathLike) -> VerifyReport:
    """Check a shard set (a folder or a URL prefix): manifest, sha256 of every shard, every tar readable,
    every member's checksum, every member decodable and every sample valid (``schema.decode_sample``),
    sample counts and keys as the manifest says."""
    where = str(shard_dir)
    rep = VerifyReport(where)
    try:
        m = read_manifest(where)
    except ManifestError as e:
        rep.problems.append(str(e))
        return rep
    if not m["complete"]:
        rep.problems.append(f"{MANIFEST_NAME}: incomplete build, {len(m['shards'])} of {m['shards_expected']} shards")
    listed = {s["name"] for s in m["shards"]}
    for name in _listed_names(where) or []:
        if name not in listed:
            rep.problems.append(f"{name}: on disk but not listed in {MANIFEST_NAME}")
    for entry in m["shards"]:
        name = entry["name"]
        try:
            f = storage.open_stream(storage.join(where, name))
        except FileNotFoundError:
            rep.problems.append(f"{name}: listed in {MANIFEST_NAME} but missing")
            continue
        except OSError as e:
            rep.problems.append(f"{name}: cannot be opened: {e}")
            continue
        rep.shards += 1
        keys: list[str] = []
        intact: list[str] = []
        with f:
            stream = _HashingReader(f)
            try:
                for raw in group_samples(iter_tar_stream(stream, name), name):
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
                    intact.append(key)
            except ShardReadError as e:
                rep.problems.append(str(e))
            try:
                stream.drain()  # the rest of the file (tar padding, or what follows a break) for the sha256
            except OSError as e:
                rep.problems.append(f"{name}: read failed: {e}")
        rep.bytes += stream.bytes
        digest = stream.sha.hexdigest()
        if digest != entry["sha256"]:
            rep.problems.append(f"{name}: sha256 {digest} does not match the manifest's {entry['sha256']}")
        if len(set(keys)) != len(keys):
            dup = sorted({k for k in keys if keys.count(k) > 1})
            rep.problems.append(f"{name}: sample keys appear more than once (members not grouped): {dup}")
        if keys != entry["keys"]:  # (damaged samples that are there were named above)
            missing = [k for k in entry["keys"] if k not in keys]
            rep.problems.append(f"{name}: holds {len(keys)} samples ({len(intact)} intact), manifest lists "
                                f"{entry['samples']}" + (f"; missing {missing[:5]}" if missing else "; keys differ"))
    return rep
