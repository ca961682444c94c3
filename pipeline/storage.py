"""Where shard sets live: a local folder, an S3 prefix (``s3://bucket/prefix``) or an HTTP(S) prefix.

One small interface for the writer (``pipeline.writer``) and the loader
(``pipeline.loader``), so both take the same ``--shards`` / ``--out`` strings:

* ``is_url(s)``, ``join(base, name)``: ``s3://b/p`` + ``train`` -> ``s3://b/p/train``; paths stay paths.
* ``read_bytes(url_or_path)``: a whole small object (``manifest.json``), with retries.
* ``open_stream(url_or_path, ...)``: a read-only binary stream that starts returning bytes at
  once (never a full download first).  A read that fails half-way through a
  remote object (connection reset, timeout, a short body) is resumed where it
  stopped with an HTTP ``Range`` request, up to ``RETRIES`` times with
  exponential back-off; a refused request (5xx, throttling, connection refused)
  is retried the same way.  A missing object (404) raises ``FileNotFoundError``
  at once, naming the URL: it is not transient.  With ``cache_dir`` the bytes
  are also written to ``<cache_dir>/<sha256>.tar`` while they stream, and the
  file is renamed into place only when the whole object arrived and its
  sha256 is the manifest's; later reads of that shard come from the file.
* ``s3_put_file`` / ``s3_put_bytes``: uploads for the shard builder.

Credentials and endpoint come from boto3's standard sources, never from a
project config file: ``AWS_ACCESS_KEY_ID`` / ``AWS_SECRET_ACCESS_KEY`` /
``AWS_SESSION_TOKEN`` (or the instance's role), ``AWS_DEFAULT_REGION``, and
``AWS_ENDPOINT_URL`` for an S3-compatible server (MinIO, Ceph, moto...).
HTTP(S) prefixes are read-only and public (plain GET with ``Range``).
"""
from __future__ import annotations

import hashlib
import http.client
import io
import logging
import os
import random
import socket
import time
import urllib.error
import urllib.request
from pathlib import Path

from pipeline.fileio import TMP_MARK

log = logging.getLogger(__name__)

SCHEMES = ("s3://", "http://", "https://")
RETRIES = 5  # per object, on top of botocore's own request retries
BACKOFF_S = 0.2  # first back-off; doubles each retry, with jitter
TIMEOUT_S = 60.0  # connect / read timeout of one request
BLOCK = 1 << 20  # bytes per read from a remote object


class ObjectStoreError(OSError):
    """A remote object cannot be read or written (after retries); the message names the URL."""


def is_url(s) -> bool:
    return isinstance(s, str) and s.startswith(SCHEMES)


def join(base, name: str) -> str:
    """``base`` + ``/`` + ``name`` for URLs (no doubled slash), ``Path(base) / name`` as a str for paths."""
    if is_url(base):
        return base.rstrip("/") + "/" + name
    return str(Path(base) / name)


def split_s3(url: str) -> tuple[str, str]:
    """``s3://bucket/key/parts`` -> (bucket, ``key/parts``); ValueError naming the URL if there is no bucket."""
    rest = url[len("s3://"):]
    bucket, _, key = rest.partition("/")
    if not bucket:
        raise ValueError(f"{url}: an S3 URL needs a bucket (s3://bucket/prefix)")
    return bucket, key


# ----------------------------------------------------------------------------- S3 client

_CLIENTS: dict[tuple, object] = {}


def s3_client():
    """A boto3 S3 client of this process (boto3 clients must not cross a fork, so one per PID).

    Endpoint, region and credentials from the environment (boto3's standard
    chain); botocore's "standard" retry mode retries refused and throttled
    requests and connection errors before anything here sees them.
    """
    key = (os.getpid(), os.environ.get("AWS_ENDPOINT_URL"), os.environ.get("AWS_ENDPOINT_URL_S3"))
    client = _CLIENTS.get(key)
    if client is None:
        try:
            import boto3
            from botocore.config import Config
        except ImportError as e:  # pragma: no cover - boto3 is a pinned dependency
            raise ObjectStoreError(f"s3:// needs boto3 ({e})") from None
        cfg = Config(retries={"max_attempts": RETRIES, "mode": "standard"}, connect_timeout=TIMEOUT_S,
                     read_timeout=TIMEOUT_S, signature_version="s3v4")
        client = boto3.session.Session().client("s3", config=cfg)
        _CLIENTS[key] = client
    return client


def _s3_status(e) -> int:
    try:
        return int(e.response.get("ResponseMetadata", {}).get("HTTPStatusCode", 0))
    except Exception:
        return 0


def _s3_missing(e) -> bool:
    code = str(getattr(e, "response", {}).get("Error", {}).get("Code", ""))
    return code in ("NoSuchKey", "NoSuchBucket", "404", "NotFound") or _s3_status(e) == 404


def _transient_exceptions() -> tuple:
    """Exceptions of a read or request that may succeed when tried again."""
    out = [ConnectionError, TimeoutError, socket.timeout, http.client.IncompleteRead, http.client.HTTPException,
           urllib.error.URLError]
    try:
        import botocore.exceptions as be
        import urllib3.exceptions as ue

        out += [be.ConnectionError, be.ReadTimeoutError, be.ResponseStreamingError, be.IncompleteReadError,
                be.ConnectionClosedError, ue.ProtocolError, ue.ReadTimeoutError]
    except ImportError:  # pragma: no cover
        pass
    return tuple(out)


# ----------------------------------------------------------------------------- reading


def _backoff(attempt: int) -> None:
    time.sleep(BACKOFF_S * (2 ** attempt) * (0.5 + random.random()))


class _Remote:
    """Opens one remote object from a byte offset: ``open(offset) -> (body, total size)``."""

    def __init__(self, url: str):
        self.url = url

    def open(self, offset: int):
        if self.url.startswith("s3://"):
            from botocore.exceptions import ClientError

            bucket, key = split_s3(self.url)
            try:
                kw = {"Range": f"bytes={offset}-"} if offset else {}
                r = s3_client().get_object(Bucket=bucket, Key=key, **kw)
            except ClientError as e:
                if _s3_missing(e):
                    raise FileNotFoundError(f"{self.url}: no such object") from None
                if _s3_status(e) == 416:  # range beyond the end: the object is shorter than we read
                    raise ObjectStoreError(f"{self.url}: object shorter than {offset} bytes (changed while "
                                           "being read?)") from None
                if _s3_status(e) in (401, 403):
                    raise PermissionError(f"{self.url}: access denied ({e}); check AWS_ACCESS_KEY_ID, "
                                          "AWS_SECRET_ACCESS_KEY and AWS_ENDPOINT_URL") from None
                raise ObjectStoreError(f"{self.url}: {e}") from None
            rng = r.get("ContentRange")  # "bytes 100-999/1000"
            total = int(rng.rsplit("/", 1)[1]) if rng else int(r["ContentLength"])
            return r["Body"], total
        req = urllib.request.Request(self.url, headers={"Range": f"bytes={offset}-"} if offset else {})
        try:
            resp = urllib.request.urlopen(req, timeout=TIMEOUT_S)
        except urllib.error.HTTPError as e:
            if e.code == 404:
                raise FileNotFoundError(f"{self.url}: HTTP 404, no such object") from None
            if e.code in (401, 403):
                raise PermissionError(f"{self.url}: HTTP {e.code}") from None
            if e.code == 429 or e.code >= 500:
                raise ConnectionError(f"{self.url}: HTTP {e.code} {e.reason}") from None
            raise ObjectStoreError(f"{self.url}: HTTP {e.code} {e.reason}") from None
        if offset and resp.status != 206:
            resp.close()
            raise ObjectStoreError(f"{self.url}: the server ignores Range requests, so a broken read cannot resume")
        rng = resp.headers.get("Content-Range")
        length = resp.headers.get("Content-Length")
        total = int(rng.rsplit("/", 1)[1]) if rng else (int(length) if length is not None else -1)
        return resp, total


class RemoteReader(io.RawIOBase):
    """A remote object as a sequential stream that resumes broken reads (see the module docstring).

    ``sha256`` / ``cache_path``: the bytes are hashed as they pass and, when
    ``cache_path`` is given, written next to it under a temporary name that is
    renamed to ``cache_path`` once the whole object arrived with that sha256.
    """

    def __init__(self, url: str, sha256: str | None = None, cache_path: str | Path | None = None):
        super().__init__()
        self.url = url
        self._remote = _Remote(url)
        self._transient = _transient_exceptions()
        self.pos = 0
        self.size = -1
        self.retries = 0  # resumed or re-sent requests of this object (a test and the log read it)
        self._body = None
        self._sha = hashlib.sha256() if (sha256 and cache_path) else None
        self._want_sha = sha256
        self._cache_path = Path(cache_path) if (cache_path and sha256) else None
        self._cache_tmp = None
        self._cache_file = None
        if self._cache_path is not None:
            self._cache_path.parent.mkdir(parents=True, exist_ok=True)
            self._cache_tmp = self._cache_path.with_name(f"{self._cache_path.name}{TMP_MARK}{os.getpid()}-"
                                                         f"{random.randrange(1 << 30)}")
            self._cache_file = open(self._cache_tmp, "wb")
        try:
            self._connect()
        except BaseException:
            self.close()
            raise

    def readable(self) -> bool:
        return True

    def _connect(self) -> None:
        for attempt in range(RETRIES + 1):
            try:
                self._body, size = self._remote.open(self.pos)
                if self.size < 0:
                    self.size = size
                return
            except self._transient as e:
                if attempt == RETRIES:
                    raise ObjectStoreError(f"{self.url}: giving up after {RETRIES + 1} tries: "
                                           f"{type(e).__name__}: {e}") from None
                self.retries += 1
                log.warning("%s: request failed at byte %d (%s: %s); retrying", self.url, self.pos,
                            type(e).__name__, e)
                _backoff(attempt)

    def readinto(self, b) -> int:
        want = len(b)
        if want == 0 or (self.size >= 0 and self.pos >= self.size):
            return 0
        for attempt in range(RETRIES + 1):
            try:
                data = self._body.read(min(want, BLOCK))
            except self._transient as e:
                data, err = None, e
            else:
                if data or self.size < 0 or self.pos >= self.size:
                    n = len(data)
                    b[:n] = data
                    self.pos += n
                    if self._sha is not None:
                        self._sha.update(data)
                    if self._cache_file is not None:
                        self._cache_file.write(data)
                    if n == 0 or (self.size >= 0 and self.pos >= self.size):
                        self._finish_cache()
                    return n
                err = ConnectionError(f"body ended at byte {self.pos} of {self.size}")
            if attempt == RETRIES:
                raise ObjectStoreError(f"{self.url}: read failed at byte {self.pos} after {RETRIES + 1} tries: "
                                       f"{type(err).__name__}: {err}") from None
            self.retries += 1
            log.warning("%s: read failed at byte %d of %d (%s: %s); resuming with a range request", self.url,
                        self.pos, self.size, type(err).__name__, err)
            self._close_body()
            _backoff(attempt)
            self._connect()
        return 0  # unreachable

    def _finish_cache(self) -> None:
        if self._cache_file is None:
            return
        f, self._cache_file = self._cache_file, None
        f.flush()
        os.fsync(f.fileno())
        f.close()
        if self._sha.hexdigest() == self._want_sha:
            os.chmod(self._cache_tmp, 0o644)
            os.replace(self._cache_tmp, self._cache_path)
        else:
            log.warning("%s: sha256 %s is not the manifest's %s; not cached", self.url, self._sha.hexdigest(),
                        self._want_sha)
            Path(self._cache_tmp).unlink(missing_ok=True)

    def _close_body(self) -> None:
        body, self._body = self._body, None
        if body is not None:
            try:
                body.close()
            except Exception:
                pass

    def close(self) -> None:
        if not self.closed:
            self._close_body()
            if self._cache_file is not None:  # not read to the end: the partial copy is worthless
                self._cache_file.close()
                self._cache_file = None
                Path(self._cache_tmp).unlink(missing_ok=True)
        super().close()


def cache_file(cache_dir: str | Path, sha256: str) -> Path:
    """Where a shard with this sha256 is cached (content-addressed: a rebuilt shard never hits a stale copy)."""
    return Path(cache_dir) / f"{sha256}.tar"


def open_stream(where: str, *, sha256: str | None = None, cache_dir: str | Path | None = None):
    """A buffered binary stream of a local file or a remote object (see the module docstring).

    Local paths open directly (FileNotFoundError if missing).  Remote objects
    come from ``cache_file(cache_dir, sha256)`` when that exists, else stream
    (and are cached on the way when ``cache_dir`` and ``sha256`` are given).
    """
    if not is_url(where):
        return open(where, "rb")
    if cache_dir and sha256:
        cached = cache_file(cache_dir, sha256)
        if cached.is_file():
            return open(cached, "rb")
    return io.BufferedReader(RemoteReader(where, sha256=sha256, cache_path=cache_file(cache_dir, sha256)
                                          if (cache_dir and sha256) else None), buffer_size=BLOCK)


def read_bytes(where: str) -> bytes:
    """The whole content of a small local file or remote object (FileNotFoundError naming it if absent)."""
    if not is_url(where):
        return Path(where).read_bytes()
    with open_stream(where) as f:
        return f.read()


def exists(where: str) -> bool:
    """Whether a local file or remote object exists (errors other than 'missing' propagate)."""
    if not is_url(where):
        return Path(where).is_file()
    if where.startswith("s3://"):
        from botocore.exceptions import ClientError

        bucket, key = split_s3(where)
        try:
            s3_client().head_object(Bucket=bucket, Key=key)
            return True
        except ClientError as e:
            if _s3_missing(e):
                return False
            raise ObjectStoreError(f"{where}: {e}") from None
    try:
        read_head = urllib.request.Request(where, method="HEAD")
        urllib.request.urlopen(read_head, timeout=TIMEOUT_S).close()
        return True
    except urllib.error.HTTPError as e:
        if e.code == 404:
            return False
        raise ObjectStoreError(f"{where}: HTTP {e.code} {e.reason}") from None


# ----------------------------------------------------------------------------- writing (S3 only)


def _s3_only(url: str) -> tuple[str, str]:
    if not url.startswith("s3://"):
        raise ValueError(f"{url}: only s3:// URLs (or local folders) can be written; http(s):// is read-only")
    return split_s3(url)


def s3_put_file(path: str | Path, url: str, metadata: dict[str, str] | None = None) -> None:
    """Upload a local file to ``url`` (multipart for large files, retried by boto3's transfer manager)."""
    bucket, key = _s3_only(url)
    try:
        s3_client().upload_file(str(path), bucket, key, ExtraArgs={"Metadata": metadata or {}})
    except Exception as e:
        raise ObjectStoreError(f"{url}: upload of {path} failed: {type(e).__name__}: {e}") from None


def s3_put_bytes(data: bytes, url: str) -> None:
    """Write a small object in one PUT (S3 makes a PUT visible whole or not at all: an atomic write)."""
    bucket, key = _s3_only(url)
    try:
        s3_client().put_object(Bucket=bucket, Key=key, Body=data)
    except Exception as e:
        raise ObjectStoreError(f"{url}: write failed: {type(e).__name__}: {e}") from None


def s3_head(url: str) -> dict | None:
    """``{"size": int, "metadata": {...}}`` of an object, or None if it does not exist."""
    from botocore.exceptions import ClientError

    bucket, key = _s3_only(url)
    try:
        r = s3_client().head_object(Bucket=bucket, Key=key)
    except ClientError as e:
        if _s3_missing(e):
            return None
        raise ObjectStoreError(f"{url}: {e}") from None
    return {"size": int(r["ContentLength"]), "metadata": dict(r.get("Metadata") or {})}


def s3_list(prefix_url: str) -> list[str]:
    """Names (relative to ``prefix_url/``) of the objects directly under an S3 prefix."""
    bucket, key = _s3_only(prefix_url)
    prefix = key.rstrip("/") + "/" if key else ""
    out = []
    for page in s3_client().get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix, Delimiter="/"):
        out += [o["Key"][len(prefix):] for o in page.get("Contents", [])]
    return out


def s3_delete(url: str) -> None:
    bucket, key = _s3_only(url)
    s3_client().delete_object(Bucket=bucket, Key=key)
