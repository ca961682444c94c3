"""Streaming loader (pipeline/loader.py): rank/worker splitting, equal batches, errors, collate, no pickle.

The shards here are written by the test itself (schema.encode_sample +
webdataset.TarWriter + a manifest.json in the writer's format), so the loader
is checked against data whose content is known exactly.
"""
from __future__ import annotations

import hashlib
import json
import math
import pickle
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import webdataset as wds

from pipeline import loader as L
from pipeline.schema import (SCHEMA_VERSION, G, N, FramePair, add_checksums, decode_sample, encode_sample, image_member,
                             pack_mask)

H, W = 16, 24
YAWS_DEG = (0.0, -55.0, -110.0, 180.0, 110.0, 55.0)  # clockwise ring seen from above


def rig() -> np.ndarray:
    """E [N,4,4] T_ego_cam for a clockwise ring (camera z along the yaw, y down)."""
    E = np.zeros((N, 4, 4))
    for n, yd in enumerate(YAWS_DEG):
        y = math.radians(yd)
        z_axis = np.array([math.cos(y), math.sin(y), 0.0])
        x_axis = np.array([math.sin(y), -math.cos(y), 0.0])
        y_axis = np.array([0.0, 0.0, -1.0])
        E[n, :3, :3] = np.stack([x_axis, y_axis, z_axis], axis=1)
        E[n, :3, 3] = (1.0 + 0.1 * n, 0.2 * n, 1.5)
        E[n, 3, 3] = 1.0
    return E


def make_pair(key: str, rng: np.random.Generator, depth=True, prior=True, sky=True, occ=True) -> FramePair:
    """A random but valid FramePair at H x W."""
    images = rng.integers(0, 256, size=(G, N, H, W, 3), dtype=np.uint8)
    K = np.tile(np.array([[20.0, 0, W / 2], [0, 20.0, H / 2], [0, 0, 1]]), (G, N, 1, 1))
    K[..., 0, 0] += rng.uniform(0, 5, size=(G, N))
    T = np.tile(np.eye(4), (G, 1, 1))
    T[:, :3, 3] = rng.uniform(-50, 50, size=(G, 3))
    d = rng.uniform(1, 80, size=(G, N, H, W)).astype(np.float32) * (rng.uniform(size=(G, N, H, W)) < 0.2)
    return FramePair(
        key=key, dataset="synthetic", scene="s", timestamps=(1, 0),
        cameras=("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT"),
        images=images, K=K, E=rig(), T_world_ego=T, depth_range=(0.1, 80.0),
        depth=d if depth else None,
        prior=rng.uniform(size=(G, N, H, W)).astype(np.float32) if prior else None,
        sky=(rng.uniform(size=(G, N, H, W)) < 0.3) if sky else None,
        occ=(rng.uniform(size=(N, H, W)) < 0.1) if occ else None,
    )


def write_shard_set(root: Path, sizes, seed=0, extra_members=None, **kinds) -> dict[str, FramePair]:
    """Shards shard-%06d.tar with the given sample counts + manifest.json.  Returns key -> FramePair."""
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    pairs, entries = {}, []
    for i, size in enumerate(sizes):
        name = f"shard-{i:06d}.tar"
        keys = []
        with wds.TarWriter(str(root / name)) as tw:
            for j in range(size):
                p = make_pair(f"synthetic-s{i}-{j:04d}", rng, **kinds)
                sample = encode_sample(p)
                if extra_members:
                    sample.update(extra_members)
                tw.write(sample)
                pairs[p.key] = p
                keys.append(p.key)
        data = (root / name).read_bytes()
        entries.append({"name": name, "samples": size, "bytes": len(data), "keys": keys,
                        "sha256": hashlib.sha256(data).hexdigest()})
    # pipeline/writer.py's manifest format (uneven shard sizes are what the writer cannot make)
    manifest = {"manifest_version": 1, "schema_version": SCHEMA_VERSION, "source": {"name": "test", "version": "0"},
                "build_args": {"sizes": list(sizes), "seed": seed}, "samples_per_shard": max(sizes),
                "shards_expected": len(sizes), "samples_expected": sum(sizes), "complete": True,
                "total_samples": sum(sizes), "shards": entries}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return pairs


class RandomPairs:
    """A ShardSource of random FramePairs, for the real shard writer."""

    name, version = "synthetic", "test"

    def __init__(self, n):
        self.n = n

    def specs(self):
        return list(range(self.n))

    def build(self, i):
        return make_pair(f"synthetic-w-{i:04d}", np.random.default_rng(i))


def run_epoch(cfg: L.LoaderConfig, rank: int, world_size: int, epoch: int, raw: bool = False):
    """(loader, batches, keys) of one epoch; the batches as the trainer gets them (``batch_to_device``
    on the CPU: the documented float batch) unless ``raw`` (as the loader yields them)."""
    ld = L.build_loader(cfg, rank=rank, world_size=world_size)
    ld.set_epoch(epoch)
    batches = list(ld) if raw else [L.batch_to_device(b, "cpu") for b in ld]
    return ld, batches, [k for b in batches for k in b["key"]]


# ----------------------------------------------------------------------------- plan (pure)


def test_plan_equal_batches_for_many_shard_layouts():
    """Pure stages 2-5: every rank gets the same count, quotas never exceed a worker's full batches."""
    rng = np.random.default_rng(1)
    for trial in range(40):
        world, workers, bs = int(rng.integers(1, 4)), int(rng.integers(1, 4)), int(rng.integers(1, 4))
        n_shards = world * workers + int(rng.integers(0, 5))
        shards = [L.ShardInfo(f"s{i}", int(rng.integers(bs, 10))) for i in range(n_shards)]
        plans = [L.plan_epoch(shards, seed=3, epoch=trial, rank=r, world_size=world, num_workers=workers,
                              batch_size=bs, train=True) for r in range(world)]
        counts = {p.n_batches for p in plans}
        assert len(counts) == 1, counts
        # independent check of the rule: the smallest rank's total of per-worker full batches
        expected = min(sum(sum(s.samples for s in ws) // bs for ws in p.worker_shards) for p in plans)
        assert plans[0].n_batches == expected
        for p in plans:
            assert sum(p.quotas) == p.n_batches
            for ws, q in zip(p.worker_shards, p.quotas):
                assert 0 <= q <= sum(s.samples for s in ws) // bs
        # the ranks' shards partition the set
        seen = Counter(s.path for p in plans for ws in p.worker_shards for s in ws)
        assert seen == Counter(s.path for s in shards)


def test_too_few_shards_is_a_clear_error(tmp_path):
    write_shard_set(tmp_path, [2, 2, 2])
    with pytest.raises(ValueError, match=r"3 shards are too few for 2 rank\(s\) x 2 worker\(s\) = 4"):
        L.build_loader(L.LoaderConfig(str(tmp_path), batch_size=1, num_workers=2), rank=0, world_size=2)
    # evaluation accepts it (surplus workers get nothing) and still reads every sample once
    keys = []
    for r in range(2):
        keys += run_epoch(L.LoaderConfig(str(tmp_path), batch_size=1, num_workers=2, train=False), r, 2, 0)[2]
    assert sorted(keys) == sorted(f"synthetic-s{i}-{j:04d}" for i in range(3) for j in range(2))


# ----------------------------------------------------------------------------- two ranks x two workers


def test_two_ranks_two_workers_even_shards_each_sample_once(tmp_path):
    pairs = write_shard_set(tmp_path, [4] * 8, prior=False, sky=False, occ=False)
    cfg = L.LoaderConfig(str(tmp_path), batch_size=2, num_workers=2, seed=5, shuffle_buffer=4)
    orders = {}
    for epoch in (0, 1):
        all_keys = []
        for rank in (0, 1):
            ld, batches, keys = run_epoch(cfg, rank, 2, epoch)
            assert len(batches) == len(ld) == 8  # 16 samples per rank / B=2
            assert ld.num_samples == 16
            assert all(b["images"].shape[0] == 2 for b in batches)
            orders[(epoch, rank)] = keys
            all_keys += keys
        assert Counter(all_keys) == Counter(pairs.keys())  # every sample exactly once per epoch
    assert orders[(0, 0)] != orders[(1, 0)] and orders[(0, 1)] != orders[(1, 1)]
    # the shards themselves move between ranks from one epoch to the next (shard shuffle by (seed, epoch))
    shards_of = lambda keys: {k.split("-")[1] for k in keys}  # noqa: E731
    assert shards_of(orders[(0, 0)]) != shards_of(orders[(1, 0)])
    # a rerun with the same seed and epoch gives the same order
    assert run_epoch(cfg, 0, 2, 1)[2] == orders[(1, 0)]
    assert run_epoch(cfg, 1, 2, 0)[2] == orders[(0, 1)]


def test_two_ranks_two_workers_uneven_shards_equal_batches(tmp_path):
    sizes = [3, 5, 2, 4, 6]
    pairs = write_shard_set(tmp_path, sizes, depth=False, prior=False, sky=False, occ=False)
    cfg = L.LoaderConfig(str(tmp_path), batch_size=2, num_workers=2, seed=0, shuffle_buffer=3)
    for epoch in (0, 1):
        results = [run_epoch(cfg, r, 2, epoch) for r in (0, 1)]
        n0, n1 = len(results[0][1]), len(results[1][1])
        assert n0 == n1 == len(results[0][0]) == len(results[1][0]) > 0
        keys = results[0][2] + results[1][2]
        assert len(keys) == len(set(keys)) == 2 * n0 * 2  # no repeats, full batches only
        assert set(keys) <= set(pairs)
        for ld, _, _ in results:
            assert ld.stats["samples"] == n0 * 2 and ld.stats["bad_samples"] == 0


# ----------------------------------------------------------------------------- evaluation mode


def test_eval_mode_counts_every_sample_once_across_ranks(tmp_path):
    sizes = [3, 5, 2, 4, 7]  # odd number of shards, odd sizes: partial batches
    pairs = write_shard_set(tmp_path, sizes, prior=False, sky=False)
    cfg = L.LoaderConfig(str(tmp_path), batch_size=2, num_workers=2, train=False, augment=True)
    keys, n_samples = [], 0
    per_rank_batches = []
    for rank in (0, 1):
        ld, batches, k = run_epoch(cfg, rank, 2, 0)
        assert len(batches) == len(ld)
        per_rank_batches.append(len(batches))
        n_samples += ld.num_samples
        keys += k
        # no augmentation in eval mode even when asked: images are the JPEG decode
        b = batches[0]
        p = pairs[b["key"][0]]
        raw = encode_sample(p)
        img = cv2.cvtColor(cv2.imdecode(np.frombuffer(raw[image_member(1, 3)], np.uint8), cv2.IMREAD_COLOR),
                           cv2.COLOR_BGR2RGB)
        assert torch.equal(b["images"][0, 1, 3], torch.from_numpy(img).permute(2, 0, 1).float() / 255)
    assert Counter(keys) == Counter(pairs.keys())
    assert n_samples == sum(sizes)
    assert any(len(b["key"]) == 1 for b in run_epoch(cfg, 0, 2, 0)[1] + run_epoch(cfg, 1, 2, 0)[1])  # partial kept


# ----------------------------------------------------------------------------- errors


def _truncate_mid_sample(path: Path, sample_index: int, members_per_sample: int):
    """Cut the tar inside the data of the middle member of sample ``sample_index``."""
    import tarfile
    with tarfile.open(path) as tf:
        members = tf.getmembers()
    m = members[sample_index * members_per_sample + members_per_sample // 2]
    data = path.read_bytes()
    path.write_bytes(data[: m.offset_data + m.size // 2])


def test_truncated_tar_and_corrupt_jpeg_are_skipped_and_counted(tmp_path, caplog):
    pairs = write_shard_set(tmp_path, [4, 4, 4], depth=False, prior=False, sky=False, occ=False)
    members_per_sample = 1 + G * N  # json + images
    _truncate_mid_sample(tmp_path / "shard-000001.tar", sample_index=2, members_per_sample=members_per_sample)
    # corrupt one JPEG of sample 1 of shard 2 (rewrite the shard with junk bytes in that member)
    bad_key = "synthetic-s2-0001"
    with wds.TarWriter(str(tmp_path / "shard-000002.tar")) as tw:
        for j in range(4):
            k = f"synthetic-s2-{j:04d}"
            s = encode_sample(pairs[k])
            if k == bad_key:
                s[image_member(0, 2)] = b"\xff\xd8 this is not a jpeg"
            tw.write(s)
    expected = {k for k in pairs if k.startswith("synthetic-s0")} | {"synthetic-s1-0000", "synthetic-s1-0001"} | \
        {f"synthetic-s2-{j:04d}" for j in (0, 2, 3)}

    cfg = L.LoaderConfig(str(tmp_path), batch_size=1, num_workers=2, train=False)
    ld, batches, keys = run_epoch(cfg, 0, 1, 0)
    assert sorted(keys) == sorted(expected)  # the rest of the data still arrives
    st = ld.stats
    assert st["read_errors"] == 1  # one truncated tar is one read error (issue 13.10), not one per layer
    assert st["short_shards"] == 1 and st["missing_samples"] == 1  # sample 3 of shard 1 never arrives
    assert st["bad_samples"] == 2  # the partial sample 2 of shard 1 + the corrupt JPEG
    assert st["samples"] == len(expected)
    assert sum(sum(b["stats"].values()) for b in batches) > st["samples"]  # the counts came with the batches

    # train mode: same data, the quota is still met exactly (skips are topped up by re-reading)
    cfg = L.LoaderConfig(str(tmp_path), batch_size=2, num_workers=1, train=True, shuffle_buffer=2)
    ld, batches, keys = run_epoch(cfg, 0, 1, 0)
    assert len(batches) == len(ld) == 6
    assert ld.stats["bad_samples"] >= 2 and ld.stats["repeated_samples"] >= 1
    assert set(keys) <= expected


def _flip_byte_inside_member(tar: Path, member_name: str, at: float = 0.6) -> None:
    """Flip one bit of the byte at fraction ``at`` of a member's data, in the tar file on disk."""
    import tarfile
    with tarfile.open(tar) as tf:
        m = tf.getmember(member_name)
    data = bytearray(tar.read_bytes())
    data[m.offset_data + int(m.size * at)] ^= 0x04
    tar.write_bytes(bytes(data))


def test_a_flipped_byte_inside_a_jpeg_is_skipped_counted_and_named(tmp_path, caplog):
    """Issue 13.6: the damaged JPEG still decodes (to another image, no error) yet is never trained on."""
    from pipeline.writer import iter_shard_samples, write_shards
    write_shards(RandomPairs(6), tmp_path, samples_per_shard=2, workers=1, progress=False)
    tar = tmp_path / "shard-000001.tar"
    bad_key = "synthetic-w-0003"
    member = f"{bad_key}.{image_member(1, 4)}"
    good = [raw for raw in iter_shard_samples(tar) if raw["__key__"] == bad_key][0][image_member(1, 4)]
    _flip_byte_inside_member(tar, member)
    flipped = [raw for raw in iter_shard_samples(tar) if raw["__key__"] == bad_key][0][image_member(1, 4)]
    # the premise: OpenCV decodes the damaged JPEG without an error, to a different image
    a = cv2.imdecode(np.frombuffer(good, np.uint8), cv2.IMREAD_COLOR)
    b = cv2.imdecode(np.frombuffer(flipped, np.uint8), cv2.IMREAD_COLOR)
    assert b is not None and b.shape == a.shape and not np.array_equal(a, b)
    for train in (False, True):
        caplog.clear()
        cfg = L.LoaderConfig(str(tmp_path), batch_size=1, num_workers=0, train=train, shuffle_buffer=0)
        with caplog.at_level("WARNING", logger="pipeline.loader"):
            ld, batches, keys = run_epoch(cfg, 0, 1, 0)
        assert ld.stats["bad_samples"] == 1 and ld.stats["corrupt_samples"] == 1 and ld.stats["read_errors"] == 0
        assert bad_key not in keys[:5]  # first pass: every other sample, the damaged one skipped
        if not train:
            assert sorted(keys) == sorted(f"synthetic-w-{i:04d}" for i in range(6) if i != 3)
        else:
            assert len(batches) == len(ld) == 6 and ld.stats["repeated_samples"] == 1  # quota topped up
            assert bad_key not in keys
        msgs = [r.getMessage() for r in caplog.records if bad_key in r.getMessage()]
        assert len(msgs) == 1 and str(tar) in msgs[0] and image_member(1, 4) in msgs[0], caplog.text


def test_all_broken_worker_fails_loudly_in_train_mode(tmp_path):
    write_shard_set(tmp_path, [2])
    (tmp_path / "shard-000000.tar").write_bytes(b"garbage" * 100)
    cfg = L.LoaderConfig(str(tmp_path), batch_size=1, num_workers=0, train=True)
    with pytest.raises(RuntimeError, match="gave no usable sample"):
        list(L.build_loader(cfg))


# ----------------------------------------------------------------------------- content


def test_collated_tensors_match_the_frame_pairs(tmp_path):
    pairs = write_shard_set(tmp_path, [3, 2], prior=False, sky=False)
    cfg = L.LoaderConfig(str(tmp_path), batch_size=2, num_workers=1, train=False)
    ld, batches, keys = run_epoch(cfg, 0, 1, 0)
    assert sorted(keys) == sorted(pairs)
    b = batches[0]
    B = 2
    assert b["images"].shape == (B, G, N, 3, H, W) and b["images"].dtype == torch.float32
    assert b["K"].shape == (B, G, N, 3, 3) and b["E"].shape == (B, N, 4, 4) and b["T_world_ego"].shape == (B, G, 4, 4)
    for k in ("depth", "prior", "sky"):
        assert b[k].shape == (B, G, N, 1, H, W)
    assert b["occ"].shape == (B, N, 1, H, W) and b["depth_range"].shape == (B, 2)
    assert b["has_depth"].tolist() == [True, True] and b["has_occ"].tolist() == [True, True]
    assert b["has_prior"].tolist() == [False, False] and b["has_sky"].tolist() == [False, False]
    assert b["prior"].abs().sum() == 0 and b["sky"].abs().sum() == 0
    for i, key in enumerate(b["key"]):
        p = pairs[key]
        raw = encode_sample(p)
        for g in range(G):
            for n in range(N):
                bgr = cv2.imdecode(np.frombuffer(raw[image_member(g, n)], np.uint8), cv2.IMREAD_COLOR)
                ref = torch.from_numpy(bgr[..., ::-1].copy()).permute(2, 0, 1).float() / 255
                assert torch.allclose(b["images"][i, g, n], ref, atol=1e-6)
        assert torch.equal(b["K"][i], torch.from_numpy(p.K).float())
        assert torch.equal(b["E"][i], torch.from_numpy(p.E).float())
        assert torch.equal(b["T_world_ego"][i], torch.from_numpy(p.T_world_ego).float())
        assert np.abs(b["depth"][i, :, :, 0].numpy() - p.depth).max() <= 0.5 / 256 + 1e-6
        assert torch.equal(b["occ"][i, :, 0] > 0.5, torch.from_numpy(p.occ))
        assert b["depth_range"][i].tolist() == pytest.approx(list(p.depth_range))
    assert b["stats"]["samples"] == 2


def test_collate_direct_matches_decode_sample():
    rng = np.random.default_rng(0)
    p = decode_sample(encode_sample(make_pair("synthetic-x-1", rng)))
    out = L.collate([p, p])
    assert torch.equal(out["images"][1], torch.from_numpy(p.images).permute(0, 1, 4, 2, 3).float() / 255)
    assert torch.equal(out["prior"][0, :, :, 0], torch.from_numpy(p.prior))
    assert torch.equal(out["sky"][0, :, :, 0] > 0.5, torch.from_numpy(p.sky))
    assert out["has_prior"].all() and out["has_sky"].all()


class _SetsFlag:
    """Unpickling this creates the file ``path`` (a visible side effect across processes)."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_nothing_in_a_shard_is_unpickled(tmp_path):
    marker = tmp_path / "unpickled.flag"
    payload = pickle.dumps(_SetsFlag(str(marker)))
    # the payload works: unpickling it (what wds' default .pyd/.pickle decoders do) creates the marker
    f = pickle.loads(payload)
    f.close()
    assert marker.exists()
    marker.unlink()
    shards = tmp_path / "shards"
    pairs = write_shard_set(shards, [2, 2], extra_members={"pyd": payload, "pickle": payload})
    # ... and WebDataset's default decoders do unpickle it from the shard
    ds = wds.WebDataset(str(shards / "shard-000000.tar"), shardshuffle=False).decode()
    sample = next(iter(ds))
    sample["pyd"].close(), sample["pickle"].close()
    assert marker.exists()
    marker.unlink()
    for train in (True, False):
        cfg = L.LoaderConfig(str(shards), batch_size=1, num_workers=2, train=train)
        ld, batches, keys = run_epoch(cfg, 0, 1, 0)
        assert sorted(keys) == sorted(pairs)
        assert not marker.exists()
        assert all("pyd" not in b and "pickle" not in b for b in batches)


def test_augmentation_through_the_loader_changes_images_only(tmp_path):
    write_shard_set(tmp_path, [2, 2], sky=False)
    base = dict(shards=str(tmp_path), batch_size=2, num_workers=0, shuffle_buffer=0, seed=1)
    plain = run_epoch(L.LoaderConfig(**base, augment=False), 0, 1, 0)[1]
    aug_cfg = L.LoaderConfig(**base, augment=True, jitter=L.ColorJitter(p=1.0))
    aug = run_epoch(aug_cfg, 0, 1, 0)[1]
    aug2 = run_epoch(aug_cfg, 0, 1, 0)[1]
    other = run_epoch(L.LoaderConfig(**{**base, "seed": 2}, augment=True, jitter=L.ColorJitter(p=1.0)), 0, 1, 0)[1]
    assert [b["key"] for b in plain] == [b["key"] for b in aug]
    for p, a, a2 in zip(plain, aug, aug2):
        for k in ("K", "E", "T_world_ego", "depth", "prior", "sky", "occ", "depth_range",
                  "has_depth", "has_prior", "has_sky", "has_occ"):
            assert torch.equal(p[k], a[k]), k
        assert not torch.equal(p["images"], a["images"])
        assert torch.equal(a["images"], a2["images"])  # deterministic for a seed
        assert 0.0 <= a["images"].min() and a["images"].max() <= 1.0
    # another seed gives other parameters (the shard order is seeded too, so compare by key)
    by_key = {k: b["images"][i] for b in aug for i, k in enumerate(b["key"])}
    other_by_key = {k: b["images"][i] for b in other for i, k in enumerate(b["key"])}
    assert any(not torch.equal(by_key[k], other_by_key[k]) for k in by_key)


def test_reads_the_shard_writers_output(tmp_path):
    from pipeline.writer import write_shards
    write_shards(RandomPairs(7), tmp_path, samples_per_shard=2, workers=1, progress=False)
    shards = L.read_shard_list(str(tmp_path))
    assert [s.samples for s in shards] == [2, 2, 2, 1]
    keys = run_epoch(L.LoaderConfig(str(tmp_path), batch_size=3, num_workers=0, train=False), 0, 1, 0)[2]
    assert sorted(keys) == [f"synthetic-w-{i:04d}" for i in range(7)]


def test_manifest_errors_name_the_file(tmp_path):
    with pytest.raises(ValueError, match="manifest.json"):
        L.read_shard_list(str(tmp_path))
    write_shard_set(tmp_path, [1, 1])
    m = json.loads((tmp_path / "manifest.json").read_text())
    m["complete"] = False
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ValueError, match="manifest.json: incomplete build"):
        L.read_shard_list(str(tmp_path))
    with pytest.raises(ValueError, match=r"shards\[0\]: expected \(tar path, sample count\)"):
        L.read_shard_list(["a.tar"])


def test_compact_batches_convert_to_the_float_batch(tmp_path):
    write_shard_set(tmp_path, [2, 1])
    base = dict(shards=str(tmp_path), batch_size=2, num_workers=1, train=False)
    full = run_epoch(L.LoaderConfig(**base, compact=False), 0, 1, 0, raw=True)[1]
    compact = run_epoch(L.LoaderConfig(**base), 0, 1, 0, raw=True)[1]  # compact is the default
    c0 = compact[0]
    assert c0["images"].dtype == torch.uint8 and c0["images"].shape == (2, G, N, H, W, 3)
    assert c0["depth"].dtype == c0["prior"].dtype == torch.int16 and c0["depth"].shape == (2, G, N, 1, H, W)
    assert c0["sky"].dtype == torch.uint8 and c0["sky"].shape == (2, G, N, 1, H * W // 8)  # packed bits
    assert c0["occ"].shape == (2, N, 1, H * W // 8)
    assert full[0]["images"].dtype == torch.float32
    for f, c in zip(full, compact):
        c = L.batch_to_device(c, "cpu")
        for k in ("images", "K", "E", "T_world_ego", "depth", "prior", "sky", "occ", "depth_range"):
            assert c[k].dtype == torch.float32 and torch.equal(f[k], c[k]), k
        assert f["key"] == c["key"]


def test_benchmark_quick_writes_the_expected_json(tmp_path):
    """Smoke test of jobs/benchmark_data.py at tiny size: fields only, never timings."""
    import importlib.util
    path = Path(__file__).resolve().parents[1] / "jobs" / "benchmark_data.py"
    spec = importlib.util.spec_from_file_location("benchmark_data", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out = tmp_path / "bench.json"
    bench.main(["--quick", "--workers", "1", "--json", str(out), "--workdir", str(tmp_path / "work")])
    report = json.loads(out.read_text())
    assert report["config"]["workers"] == [1] and report["config"]["quick"] is True
    for method in ("loader", "loader_float", "per_file", "per_file_same", "decode_limit"):
        r = report["loader"]["results"][method]["1"]
        assert r["samples"] == report["config"]["samples"]
        assert r["samples_per_s"] > 0 and r["images_per_s"] == pytest.approx(12 * r["samples_per_s"])
    assert set(report["loader"]["ratios"]["1"]) >= {"loader_vs_per_file", "loader_vs_decode_limit"}
    # every member the trainer reads is in the measured shards, and the top-level keys are there
    assert set(report["data"]["members"]) == {"json", "crc.json", "jpg", "depth", "prior", "sky", "occ"}
    assert report["loader_vs_decode_limit"] == report["loader"]["ratios"]["1"]["loader_vs_decode_limit"]
    assert report["loader_vs_per_file"] == report["loader"]["ratios"]["1"]["loader_vs_per_file"]
    for kind in ("depth", "prior", "sky", "occ"):
        assert report["members"][kind]["schema1_png"]["decode_ms"] > 0 and report["members"][kind]["schema2"]["bytes"] > 0
    assert report["builder"]["ratios"]["1"]["builder_vs_encode_limit"] > 0


def test_rank_and_world_size_default_to_torch_distributed(tmp_path, monkeypatch):
    write_shard_set(tmp_path, [1, 1, 1, 1])
    monkeypatch.setattr(torch.distributed, "is_initialized", lambda: True)
    monkeypatch.setattr(torch.distributed, "get_rank", lambda *a, **k: 1)
    monkeypatch.setattr(torch.distributed, "get_world_size", lambda *a, **k: 2)
    ld = L.build_loader(L.LoaderConfig(str(tmp_path), batch_size=1, num_workers=1))
    assert (ld.rank, ld.world_size) == (1, 2) and len(ld) == 2
    assert L.build_loader(L.LoaderConfig(str(tmp_path), batch_size=1, num_workers=1), 0, 1).world_size == 1


def test_compact_augmentation_matches_the_float_path(tmp_path):
    write_shard_set(tmp_path, [2, 2], sky=False)
    base = dict(shards=str(tmp_path), batch_size=2, num_workers=0, seed=3, augment=True,
                jitter=L.ColorJitter(p=1.0))
    full = run_epoch(L.LoaderConfig(**base, compact=False), 0, 1, 0, raw=True)[1]
    compact = run_epoch(L.LoaderConfig(**base, compact=True), 0, 1, 0, raw=True)[1]
    for f, c in zip(full, compact):
        assert f["key"] == c["key"]
        c = L.to_float_batch(c)
        assert (f["images"] - c["images"]).abs().max() <= 0.5 / 255 + 1e-6  # same jitter, rounded to uint8


def test_workers_do_not_deadlock_after_the_parent_used_opencv_threads(synthetic_shards):
    """Regression: forked workers that reconfigure OpenCV's thread pool hang (pthread_cond_destroy)
    once the parent has run a parallel OpenCV call.  Run in a subprocess so a hang is a timeout."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent(f"""
        import cv2, numpy as np
        img = np.random.default_rng(0).random((1500, 1500), dtype=np.float32)
        mx, my = np.meshgrid(np.arange(1500, dtype=np.float32) * 0.7, np.arange(1500, dtype=np.float32) * 0.7)
        for _ in range(3):  # start OpenCV's pool in the parent (parallel_for_ in remap/resize)
            cv2.remap(img, mx, my, cv2.INTER_LINEAR)
            cv2.resize(img, (3000, 3000))
        from pipeline import loader as L
        ld = L.build_loader(L.LoaderConfig(shards={str(synthetic_shards)!r}, num_workers=2, train=False))
        n = sum(len(b["key"]) for b in ld)
        print("samples", n)
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "samples 6" in r.stdout


def test_float_images_are_bit_identical_to_the_torch_division():
    """collate's lookup-table path gives exactly torch's uint8 -> float32 / 255, for every byte value."""
    rng = np.random.default_rng(3)
    p = make_pair("synthetic-lut-1", rng)
    p.images.reshape(-1)[:256] = np.arange(256, dtype=np.uint8)  # every value at least once
    ref = torch.from_numpy(p.images).permute(0, 1, 4, 2, 3).float() / 255
    for shared in (False, True):
        out = L.collate([p, p], shared_memory=shared)
        assert out["images"].dtype == torch.float32 and out["images"].is_contiguous()
        assert torch.equal(out["images"][0], ref) and torch.equal(out["images"][1], ref)
    # images that are not uint8 (not what decode_sample makes) take the general path, same values
    q = FramePair(**{**p.__dict__, "images": p.images.astype(np.float64)})
    assert torch.equal(L.collate([q])["images"][0], ref)
    # a non-contiguous uint8 view is read correctly too
    r = FramePair(**{**p.__dict__, "images": np.ascontiguousarray(p.images[..., ::-1])[..., ::-1]})
    assert not r.images.flags.c_contiguous
    assert torch.equal(L.collate([r])["images"][0], ref)


@pytest.mark.parametrize("compact", [False, True])
def test_worker_batches_equal_in_process_collate_with_absent_kinds(tmp_path, compact):
    """Kinds no sample has are made in the main process (DeferredZeros): the batch is still exactly collate's."""
    pairs = write_shard_set(tmp_path, [2, 2], prior=False, sky=False, occ=False)
    cfg = L.LoaderConfig(str(tmp_path), batch_size=2, num_workers=1, train=False, compact=compact)
    _, batches, keys = run_epoch(cfg, 0, 1, 0, raw=True)
    assert sorted(keys) == sorted(pairs) and len(batches) == 2
    for b in batches:
        ref = L.collate([decode_sample(encode_sample(pairs[k])) for k in b["key"]], compact=compact)
        assert [k for k in b if k != "stats"] == list(ref)
        for k, v in ref.items():
            if k == "key":
                assert b[k] == v
                continue
            assert isinstance(b[k], torch.Tensor) and b[k].dtype == v.dtype and b[k].shape == v.shape, k
            assert torch.equal(b[k], v), k
        assert b["has_prior"].tolist() == [False, False] and b["has_depth"].tolist() == [True, True]
    # the zero tensors are ordinary, writable and independent per batch
    batches[0]["prior"].fill_(1)
    batches[0]["occ"].fill_(1)
    assert batches[1]["prior"].abs().sum() == 0 and batches[1]["occ"].sum() == 0


def test_deferred_zeros_only_for_kinds_no_sample_has():
    rng = np.random.default_rng(5)
    with_sky, without = make_pair("synthetic-a-1", rng, prior=False), make_pair("synthetic-a-2", rng, sky=False,
                                                                                prior=False)
    out = L._collate([with_sky, without], shared_memory=False, compact=False, defer_absent=True)
    assert isinstance(out["prior"], L.DeferredZeros) and out["prior"].shape == (2, G, N, 1, H, W)
    assert isinstance(out["sky"], torch.Tensor)
    assert torch.equal(out["sky"][0, :, :, 0] > 0.5, torch.from_numpy(with_sky.sky))
    assert out["sky"][1].abs().sum() == 0 and out["has_sky"].tolist() == [True, False]
    full = L.materialize_deferred(out, pin=False)
    assert torch.equal(full["prior"], torch.zeros(2, G, N, 1, H, W))


def _write_raw_shard(root: Path, samples: list[dict]) -> None:
    """One shard of the given encoded samples + a manifest in the writer's format."""
    root.mkdir(parents=True, exist_ok=True)
    with wds.TarWriter(str(root / "shard-000000.tar")) as tw:
        for s in samples:
            tw.write(s)
    data = (root / "shard-000000.tar").read_bytes()
    keys = [s["__key__"] for s in samples]
    manifest = {"manifest_version": 1, "schema_version": SCHEMA_VERSION, "source": {"name": "test", "version": "0"},
                "build_args": {}, "samples_per_shard": len(keys), "shards_expected": 1, "samples_expected": len(keys),
                "complete": True, "total_samples": len(keys),
                "shards": [{"name": "shard-000000.tar", "samples": len(keys), "bytes": len(data), "keys": keys,
                            "sha256": hashlib.sha256(data).hexdigest()}]}
    (root / "manifest.json").write_text(json.dumps(manifest))


def test_compact_slots_mixed_kinds_and_a_sample_failing_half_way(tmp_path):
    """The compact assembler decodes into batch slots: a sample that fails after writing part of its slot
    leaves nothing behind for the next one, and kinds that only later samples have are still exact."""
    rng = np.random.default_rng(11)
    a = make_pair("synthetic-m-0000", rng)  # every kind; its sky member will be of the wrong size
    b = make_pair("synthetic-m-0001", rng, prior=False, sky=False, occ=False)
    c = make_pair("synthetic-m-0002", rng, prior=False, sky=False, occ=False)
    d = make_pair("synthetic-m-0003", rng, occ=False)
    bad = encode_sample(a)
    bad["f1.5.sky.zst"] = pack_mask(np.zeros((H, W + 8), bool))
    samples = [add_checksums(bad)] + [encode_sample(p) for p in (b, c, d)]
    _write_raw_shard(tmp_path / "one", samples)
    # batch size 1: slot 0 takes a (fails after its images, depth and prior are written), then b
    ld, batches, keys = run_epoch(L.LoaderConfig(str(tmp_path / "one"), batch_size=1, num_workers=1, train=False),
                                  0, 1, 0, raw=True)
    assert keys == [b.key, c.key, d.key] and ld.stats["bad_samples"] == 1
    for batch, p in zip(batches, (b, c, d)):
        ref = L.collate([decode_sample(encode_sample(p))], compact=True)
        for k, v in ref.items():
            assert (batch[k] == v) if k == "key" else torch.equal(batch[k], v), (p.key, k)
    # batch size 2, [b, c] then [d]: kinds appear only in the last batch; and [c, d] mixes them in one batch
    for order in ((b, c, d), (c, d, b)):
        root = tmp_path / ("two-" + "".join(p.key[-1] for p in order))
        _write_raw_shard(root, [encode_sample(p) for p in order])
        _, batches, _ = run_epoch(L.LoaderConfig(str(root), batch_size=2, num_workers=1, train=False), 0, 1, 0,
                                  raw=True)
        for batch in batches:
            pairs = {p.key: p for p in order}
            ref = L.collate([decode_sample(encode_sample(pairs[k])) for k in batch["key"]], compact=True)
            for k, v in ref.items():
                assert (batch[k] == v) if k == "key" else torch.equal(batch[k], v), (batch["key"], k)


def test_shards_of_an_older_schema_are_refused_with_the_rebuild_command(tmp_path):
    from pipeline.sources.synthetic import SyntheticWorld
    from pipeline.writer import ManifestError, write_shards
    write_shards(SyntheticWorld(scenes=1, frames_per_scene=2, height=32, width=64, seed=2), tmp_path, samples_per_shard=1,
                 progress=False)
    m = json.loads((tmp_path / "manifest.json").read_text())
    m["schema_version"] = 1
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ManifestError) as e:
        L.build_loader(L.LoaderConfig(str(tmp_path), num_workers=0))
    assert str(tmp_path / "manifest.json") in str(e.value) and "schema_version 1" in str(e.value)
    assert (f"python jobs/build_shards.py synthetic --out {tmp_path} --scenes 1 --frames-per-scene 2 --height 32 "
            f"--width 64 --seed 2 --split train --lidar-beams 4 --lidar-azimuth-steps 82 --no-dense-depth --samples-per-shard 1 "
            f"--replace-older-schema") in str(e.value)


def test_augmentation_differs_between_epochs_and_repeats_for_the_same_seed_and_epoch(tmp_path):
    """One shard, one worker, no shuffle buffer: the samples come in the same order every epoch, so a
    difference between epochs can only come from the jitter's seed.  Catches a jitter seeded without the
    epoch (every epoch sees the same colours) or not seeded at all (a rerun differs)."""
    write_shard_set(tmp_path, [3], sky=False)
    cfg = L.LoaderConfig(str(tmp_path), batch_size=1, num_workers=1, shuffle_buffer=0, seed=4, augment=True,
                         jitter=L.ColorJitter(p=1.0))
    def images(epoch):
        _, batches, keys = run_epoch(cfg, 0, 1, epoch)
        return keys, [b["images"] for b in batches]
    k0, e0 = images(0)
    k1, e1 = images(1)
    k1b, e1b = images(1)
    assert k0 == k1 == k1b  # same order: only the augmentation can differ
    assert all(not torch.equal(a, b) for a, b in zip(e0, e1))
    assert all(torch.equal(a, b) for a, b in zip(e1, e1b))
