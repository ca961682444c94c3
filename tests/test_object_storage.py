"""Shards in object storage (issue 15.4), against a real S3-compatible server this test starts on 127.0.0.1.

moto's standalone server (a dev dependency) serves the S3 API; a fault proxy
(tests/s3_server.py) in front of it logs every request and injects the faults
object storage has: a request refused once (503 SlowDown), a connection that
drops mid-object, an object deleted while an epoch runs.  The reference for
"the same samples" is always the same shard set read from a local folder.
"""
from __future__ import annotations

import hashlib
import json
import logging
import uuid
from pathlib import Path

import boto3
import numpy as np
import pytest
import torch

from pipeline import loader as L
from pipeline import storage
from pipeline.writer import read_manifest, verify, write_shards
from s3_server import FaultProxy, MotoServer
from test_loader import RandomPairs

SAMPLES, PER_SHARD = 10, 2  # 5 shards


@pytest.fixture(scope="module")
def moto():
    server = MotoServer()
    yield server
    server.stop()


@pytest.fixture
def s3(moto, monkeypatch, tmp_path):
    """(bucket, proxy): a fresh bucket; boto3 (this process and loader workers) talks to the proxy."""
    proxy = FaultProxy(moto.url)
    for k, v in {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
                 "AWS_DEFAULT_REGION": "us-east-1", "AWS_ENDPOINT_URL": proxy.url}.items():
        monkeypatch.setenv(k, v)
    monkeypatch.delenv("AWS_PROFILE", raising=False)
    monkeypatch.setenv("AWS_CONFIG_FILE", str(tmp_path / "no-aws-config"))  # nothing from ~/.aws
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", str(tmp_path / "no-aws-credentials"))
    monkeypatch.setattr(storage, "BACKOFF_S", 0.01)
    bucket = f"shards-{uuid.uuid4().hex[:12]}"
    boto3.client("s3", endpoint_url=moto.url).create_bucket(Bucket=bucket)
    yield bucket, proxy
    proxy.close()


@pytest.fixture(scope="module")
def local_set(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("local") / "train"
    write_shards(RandomPairs(SAMPLES), out, samples_per_shard=PER_SHARD, workers=1, progress=False)
    return out


def upload(local: Path, url: str) -> None:
    """The set's files put as they are (what `aws s3 cp --recursive` would do), manifest last."""
    for p in sorted(local.glob("shard-*.tar")):
        storage.s3_put_file(p, storage.join(url, p.name))
    storage.s3_put_bytes((local / "manifest.json").read_bytes(), storage.join(url, "manifest.json"))


def epoch(shards: str, **kw):
    """(loader, keys, batches as the trainer gets them) of epoch 0."""
    cfg = L.LoaderConfig(shards, **{"batch_size": 1, "num_workers": 2, "seed": 7, "shuffle_buffer": 3, **kw})
    ld = L.build_loader(cfg)
    batches = [L.batch_to_device(b, "cpu") for b in ld]
    return ld, [k for b in batches for k in b["key"]], batches


def test_s3_set_gives_the_same_samples_in_the_same_order_as_a_local_copy(s3, local_set):
    bucket, proxy = s3
    url = f"s3://{bucket}/synthetic/train"
    upload(local_set, url)
    for train in (True, False):
        lo, local_keys, local_batches = epoch(str(local_set), train=train)
        ld, keys, batches = epoch(url, train=train)
        assert keys == local_keys and len(keys) == SAMPLES  # same order for the same seed
        for a, b in zip(local_batches, batches):
            for k, v in a.items():
                if torch.is_tensor(v):
                    assert torch.equal(v, b[k]), k
        assert ld.stats == lo.stats and ld.stats["read_errors"] == 0
    assert read_manifest(url) == read_manifest(local_set)  # the manifest is read from the same place
    gets = proxy.requests("GET", "/shard-")
    assert gets and all(r.range is None and r.status == 200 for r in gets)  # streamed, never re-read
    assert verify(url).ok


def test_builder_uploads_each_shard_before_the_manifest_that_lists_it(s3, local_set):
    import importlib.util
    spec = importlib.util.spec_from_file_location("build_shards", Path(__file__).resolve().parents[1] / "jobs"
                                                  / "build_shards.py")
    build_shards = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(build_shards)

    bucket, proxy = s3
    url = f"s3://{bucket}/synthetic/train"
    args = ["--scenes", "1", "--frames-per-scene", "5", "--height", "64", "--width", "64", "--samples-per-shard", "2",
            "--no-progress"]
    assert build_shards.main(["synthetic", "--out", url, "--workers", "2", *args]) == 0
    puts = proxy.requests("PUT")
    uploaded: set[str] = set()
    manifests = []
    for r in puts:
        name = r.path.split("?")[0].rsplit("/", 1)[1]
        if name == "manifest.json":
            m = json.loads(r.body)
            assert {s["name"] for s in m["shards"]} <= uploaded, "a manifest listed a shard not yet uploaded"
            manifests.append(m)
        else:
            uploaded.add(name)
    assert puts[-1].path.split("?")[0].endswith("/manifest.json")  # the manifest is the last thing written
    assert manifests[-1]["complete"] and len(manifests[-1]["shards"]) == 3 and len(uploaded) == 3
    assert verify(url).ok
    # the same build again: nothing rebuilt or uploaded (resumes from the manifest in the bucket)
    n = len(proxy.requests("PUT", "/shard-"))
    assert build_shards.main(["synthetic", "--out", url, *args]) == 0
    assert len(proxy.requests("PUT", "/shard-")) == n
    # and it holds what a local build of the same arguments holds
    local = Path(str(local_set)).parent / "cli"
    assert build_shards.main(["synthetic", "--out", str(local), *args]) == 0
    assert [s["sha256"] for s in read_manifest(url)["shards"]] == [s["sha256"] for s in read_manifest(local)["shards"]]


def test_a_refused_request_and_a_dropped_connection_are_retried(s3, local_set, caplog):
    bucket, proxy = s3
    url = f"s3://{bucket}/synthetic/train"
    upload(local_set, url)
    _, local_keys, local_batches = epoch(str(local_set), num_workers=0)
    proxy.faults.refuse.add("/shard-000001.tar")  # 503 SlowDown, once
    proxy.faults.cut.add("/shard-000003.tar")  # half the body, then the connection drops, once
    with caplog.at_level(logging.WARNING):
        ld, keys, batches = epoch(url, num_workers=0)
    assert keys == local_keys
    for a, b in zip(local_batches, batches):
        assert torch.equal(a["images"], b["images"]) and torch.equal(a["depth"], b["depth"])
    assert ld.stats["read_errors"] == 0 and ld.stats["bad_samples"] == 0
    assert not proxy.faults.refuse and not proxy.faults.cut  # both faults happened
    refused = proxy.requests("GET", "/shard-000001.tar")
    assert [r.status for r in refused] == [503, 200]  # refused once, then served
    cut = proxy.requests("GET", "/shard-000003.tar")
    size = (local_set / "shard-000003.tar").stat().st_size
    assert len(cut) == 2 and cut[0].sent == size // 2  # the first response broke half-way ...
    assert cut[1].range is not None and cut[1].range.startswith("bytes=") and cut[1].status == 206
    assert 0 < int(cut[1].range[6:].rstrip("-")) <= size // 2  # ... and the read resumed, not restarted
    assert "resuming with a range request" in caplog.text


def test_a_shard_that_disappears_mid_epoch_is_one_read_error(s3, local_set, caplog):
    bucket, proxy = s3
    url = f"s3://{bucket}/synthetic/train"
    upload(local_set, url)
    entries = read_manifest(local_set)["shards"]
    gone = entries[3]
    for train in (False, True):
        upload(local_set, url)
        cfg = L.LoaderConfig(url, batch_size=1, num_workers=0, train=train, seed=1, shuffle_buffer=0)
        ld = L.build_loader(cfg)
        order = [s.path.rsplit("/", 1)[1] for s in ld.plan.worker_shards[0]]
        assert order.index(gone["name"]) > 0  # not the first shard read
        keys = []
        caplog.clear()
        n404 = len([r for r in proxy.requests("GET", "/" + gone["name"]) if r.status == 404])
        with caplog.at_level(logging.WARNING):
            for i, b in enumerate(ld):
                if i == 0:  # the epoch is running: the object goes away
                    storage.s3_delete(storage.join(url, gone["name"]))
                keys += b["key"]
        st = ld.stats
        tries = sum(storage.join(url, gone["name"]) in r.getMessage() and "no such object" in r.getMessage()
                    for r in caplog.records)
        # one read error per attempt to read it (evaluation: one; training may re-read its shards to fill the
        # quota, and each pass tries again), never one per layer of the reader
        assert tries >= 1 and (train or tries == 1)
        assert st["read_errors"] == st["short_shards"] == tries and st["missing_samples"] == tries * gone["samples"]
        assert not set(gone["keys"]) & set(keys)
        if train:
            assert len(keys) == len(ld) == SAMPLES and st["repeated_samples"] == gone["samples"]  # quota kept
        else:
            assert sorted(keys) == sorted(k for e in entries for k in e["keys"] if e is not gone)
        assert len([r for r in proxy.requests("GET", "/" + gone["name"]) if r.status == 404]) == n404 + tries  # no retry


def test_reading_streams_instead_of_downloading_first(s3, tmp_path):
    bucket, proxy = s3
    big = np.random.default_rng(0).bytes(24 << 20)
    url = f"s3://{bucket}/big.bin"
    storage.s3_put_bytes(big, url)
    with storage.open_stream(url) as f:
        head = f.read(1024)
        import time
        time.sleep(0.3)  # let the proxy push whatever the socket buffers take
        sent = proxy.requests("GET", "/big.bin")[0].sent
    assert head == big[:1024]
    assert sent < len(big) // 2, f"{sent} of {len(big)} bytes fetched to read the first KB"


def test_cache_dir_keeps_whole_verified_shards_and_serves_later_epochs(s3, local_set, tmp_path):
    bucket, proxy = s3
    url = f"s3://{bucket}/synthetic/train"
    upload(local_set, url)
    cache = tmp_path / "cache"
    _, keys1, _ = epoch(url, cache_dir=str(cache))
    entries = read_manifest(local_set)["shards"]
    for e in entries:  # content-addressed, byte-identical to the shard
        assert storage.cache_file(cache, e["sha256"]).read_bytes() == (local_set / e["name"]).read_bytes()
    assert not list(cache.glob("*.tmp-*"))
    n = len(proxy.requests("GET", "/shard-"))
    _, keys2, _ = epoch(url, cache_dir=str(cache))
    assert keys2 == keys1 and len(proxy.requests("GET", "/shard-")) == n  # the second epoch reads the cache
    # an object read only part-way (the stream closed early) is not cached, nor one whose sha256 is wrong
    big = np.random.default_rng(1).bytes(8 << 20)
    storage.s3_put_bytes(big, f"s3://{bucket}/big.tar")
    other = tmp_path / "cache2"
    sha = hashlib.sha256(big).hexdigest()
    with storage.open_stream(f"s3://{bucket}/big.tar", sha256=sha, cache_dir=other) as f:
        f.read(100)
    assert not list(other.iterdir())
    with storage.open_stream(f"s3://{bucket}/big.tar", sha256="0" * 64, cache_dir=other) as f:
        assert f.read() == big
    assert not list(other.iterdir())
    with storage.open_stream(f"s3://{bucket}/big.tar", sha256=sha, cache_dir=other) as f:
        assert f.read() == big
    assert storage.cache_file(other, sha).read_bytes() == big


def test_https_prefix_is_read_with_range_requests(s3, local_set, moto):
    """An http(s):// prefix (here moto's path-style URL, public by bucket policy) reads like any other."""
    bucket, proxy = s3
    upload(local_set, f"s3://{bucket}/pub/train")
    policy = {"Version": "2012-10-17", "Statement": [{"Effect": "Allow", "Principal": "*", "Action": "s3:GetObject",
                                                      "Resource": f"arn:aws:s3:::{bucket}/*"}]}
    boto3.client("s3", endpoint_url=moto.url).put_bucket_policy(Bucket=bucket, Policy=json.dumps(policy))
    http_url = f"{proxy.url}/{bucket}/pub/train"
    proxy.faults.cut.add("/shard-000002.tar")
    _, keys, batches = epoch(http_url)
    _, local_keys, local_batches = epoch(str(local_set))
    assert keys == local_keys
    assert all(torch.equal(a["images"], b["images"]) for a, b in zip(local_batches, batches))
    assert any(r.range and r.status == 206 for r in proxy.requests("GET", "/shard-000002.tar"))
    with pytest.raises(ValueError, match="read-only"):
        write_shards(RandomPairs(2), http_url, samples_per_shard=1, progress=False)


@pytest.mark.slow  # two training runs (half a minute): CI's slow tier
def test_training_from_an_s3_prefix_equals_training_from_the_local_copy(s3, synthetic_shards, tmp_path):
    """`--shards s3://bucket/prefix` holding train/ and val/: the trainer reads the manifests, checks the
    image size from the first shard and streams the epoch from the bucket; with the same seed the losses
    and final weights equal a run on the local folder (catches a DataConfig path that drops the URL's
    '//', a check that looks on the local disk, a loader that ignores the prefix)."""
    from pipeline.train.config import load_config
    from pipeline.train.trainer import run

    bucket, _ = s3
    prefix = f"s3://{bucket}/synthetic"
    for split in ("train", "val"):
        upload(synthetic_shards, storage.join(prefix, split))
    local_root = tmp_path / "local"
    for split in ("train", "val"):
        (local_root / split).parent.mkdir(parents=True, exist_ok=True)
        (local_root / split).symlink_to(synthetic_shards)
    results = []
    for name, shards in (("s3", prefix), ("local", str(local_root))):
        cfg = load_config(Path(__file__).resolve().parents[1] / "jobs/configs/synthetic.yaml", [
            "--set", f"data.shards={shards}", "--set", f"runs_dir={tmp_path / 'runs'}", "--run", name,
            "--set", "train.max_steps=2", "--set", "eval.every_steps=0", "--set", "eval.num_vis=0",
            "--set", "tracking.enabled=false", "--set", "train.progress_bar=false", "--set", "data.num_workers=1",
            "--set", "data.val_num_workers=1", "--set", f"data.cache_dir={tmp_path / ('cache-' + name)}"])
        results.append(run(cfg))
    s3_run, local_run = results
    assert s3_run.status == local_run.status == "FINISHED"
    assert s3_run.losses == local_run.losses and s3_run.param_digest == local_run.param_digest
    assert s3_run.eval_metrics == local_run.eval_metrics
    assert list((tmp_path / "cache-s3").glob("*.tar"))  # the bucket's shards were read (and cached)
