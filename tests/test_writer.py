"""pipeline.writer and jobs/build_shards.py: manifest, determinism, resume, verify, round trip."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np
import pytest
import webdataset as wds

from pipeline import schema
from pipeline.sources.synthetic import SyntheticWorld
from pipeline.writer import (ManifestError, ShardSetMismatchError, iter_shard_samples, read_manifest, verify,
                             write_shards)

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "jobs"))
import build_shards  # noqa: E402

TINY = dict(scenes=1, frames_per_scene=5, height=32, width=48, seed=0)


class CountingWorld(SyntheticWorld):
    """Counts build() calls (in-process writes only)."""

    builds = 0

    def build(self, spec):
        type(self).builds += 1
        return super().build(spec)


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _shas(d: Path) -> dict:
    return {p.name: _sha(p) for p in sorted(d.glob("shard-*.tar"))}


# ----------------------------------------------------------------------------- manifest and round trip


def test_manifest_describes_the_shards(synthetic_shards, synthetic_world_small):
    m = read_manifest(synthetic_shards)
    assert m["complete"] and m["total_samples"] == 6 and m["samples_expected"] == 6
    assert [s["name"] for s in m["shards"]] == ["shard-000000.tar", "shard-000001.tar", "shard-000002.tar"]
    assert [s["samples"] for s in m["shards"]] == [2, 2, 2]
    assert m["source"] == {"name": "synthetic", "version": synthetic_world_small.version}
    assert m["build_args"] == synthetic_world_small.config
    for s in m["shards"]:
        assert s["sha256"] == _sha(synthetic_shards / s["name"])
        assert s["bytes"] == (synthetic_shards / s["name"]).stat().st_size
    expected_keys = [synthetic_world_small.build(sp).key for sp in synthetic_world_small.specs()]
    assert [k for s in m["shards"] for k in s["keys"]] == expected_keys
    assert not list(synthetic_shards.glob("*.tmp-*"))


def test_round_trip_write_read(synthetic_shards, synthetic_world_small):
    specs = synthetic_world_small.specs()
    read = [raw for p in sorted(synthetic_shards.glob("shard-*.tar")) for raw in iter_shard_samples(p)]
    assert len(read) == len(specs)
    for raw, spec in zip(read, specs):
        want = synthetic_world_small.build(spec)
        got = schema.decode_sample(raw)
        assert got.key == want.key
        np.testing.assert_array_equal(got.K, want.K)
        np.testing.assert_array_equal(got.E, want.E)
        np.testing.assert_array_equal(got.T_world_ego, want.T_world_ego)
        assert np.abs(got.depth - want.depth).max() <= 0.5 / 256 + 1e-6  # all synthetic LiDAR depth < 100 m
        np.testing.assert_array_equal(got.depth > 0, want.depth > 0)
        np.testing.assert_array_equal(got.sky, want.sky)
        assert np.abs(got.prior - want.prior).max() <= 0.5 / 65535 + 1e-7
        assert np.abs(got.images.astype(int) - want.images.astype(int)).mean() < 3.0  # JPEG
        assert got.occ is None


def test_shards_read_with_webdataset(synthetic_shards):
    """WebDataset itself groups our members into the same samples (no decoding, nothing unpickled)."""
    urls = [str(p) for p in sorted(synthetic_shards.glob("shard-*.tar"))]
    ds = wds.WebDataset(urls, shardshuffle=False, empty_check=False)
    ours = [raw for u in urls for raw in iter_shard_samples(u)]
    theirs = list(ds)
    assert [s["__key__"] for s in theirs] == [s["__key__"] for s in ours]
    for a, b in zip(theirs, ours):
        assert {k for k in a if not k.startswith("__")} == {k for k in b if k != "__key__"}
        assert a["json"] == b["json"] and a["f1.3.jpg"] == b["f1.3.jpg"]


def test_tar_members_are_normalised(synthetic_shards):
    with tarfile.open(synthetic_shards / "shard-000000.tar") as tf:
        infos = tf.getmembers()
    assert all(ti.mtime == 0 and ti.uid == 0 and ti.gid == 0 and ti.uname == "" and ti.gname == "" for ti in infos)
    names = [ti.name for ti in infos]
    key = names[0].split(".")[0]
    first = [n for n in names if n.startswith(key + ".")]
    assert first == sorted(first) and len(first) == 2 + 12 * 4  # json, crc.json, jpg, depth, prior, sky


# ----------------------------------------------------------------------------- determinism


def test_same_seed_byte_identical_any_worker_count(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    write_shards(SyntheticWorld(**TINY), a, samples_per_shard=2, workers=1, progress=False)
    write_shards(SyntheticWorld(**TINY), b, samples_per_shard=2, workers=2, progress=False)  # spawned processes
    assert len(_shas(a)) == 3 and _shas(a) == _shas(b)
    write_shards(SyntheticWorld(**{**TINY, "seed": 1}), c, samples_per_shard=2, workers=1, progress=False)
    assert set(_shas(a).values()).isdisjoint(_shas(c).values())


# ----------------------------------------------------------------------------- resume


def test_resume_rebuilds_only_partial_and_missing_shards(tmp_path):
    out = tmp_path / "set"
    CountingWorld.builds = 0
    m1 = write_shards(CountingWorld(**TINY), out, samples_per_shard=2, progress=False)
    assert CountingWorld.builds == 5
    before = _shas(out)
    mtimes = {n: (out / n).stat().st_mtime_ns for n in before}

    # An interrupted run: shard 1 finished but never made it into the manifest, shard 2 is truncated
    # on disk, and a half-written temporary file lies around.
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["shards"] = [s for s in manifest["shards"] if s["name"] != "shard-000001.tar"]
    manifest["total_samples"] = sum(s["samples"] for s in manifest["shards"])
    manifest["complete"] = False
    (out / "manifest.json").write_text(json.dumps(manifest))
    data = (out / "shard-000002.tar").read_bytes()
    (out / "shard-000002.tar").write_bytes(data[: len(data) // 2])
    (out / "shard-000003.tar.tmp-12345").write_bytes(b"partial")
    assert not verify(out).ok

    CountingWorld.builds = 0
    m2 = write_shards(CountingWorld(**TINY), out, samples_per_shard=2, progress=False)
    assert CountingWorld.builds == 2 + 1  # shard 1 (2 samples) and shard 2 (the last, 1 sample)
    assert (out / "shard-000000.tar").stat().st_mtime_ns == mtimes["shard-000000.tar"]  # skipped
    assert _shas(out) == before
    assert not list(out.glob("*.tmp-*"))
    assert m2["complete"] and m2["shards"] == m1["shards"]
    assert verify(out).ok

    CountingWorld.builds = 0
    write_shards(CountingWorld(**TINY), out, samples_per_shard=2, progress=False)
    assert CountingWorld.builds == 0  # everything complete: nothing rebuilt


def test_different_build_arguments_are_refused(tmp_path):
    out = tmp_path / "set"
    write_shards(SyntheticWorld(**TINY), out, samples_per_shard=2, progress=False)
    with pytest.raises(ShardSetMismatchError, match=r"build_args\.seed: existing 0 vs requested 3"):
        write_shards(SyntheticWorld(**{**TINY, "seed": 3}), out, samples_per_shard=2, progress=False)
    with pytest.raises(ShardSetMismatchError, match="samples_per_shard"):
        write_shards(SyntheticWorld(**TINY), out, samples_per_shard=3, progress=False)
    assert verify(out).ok  # the refused runs did not touch the set


# ----------------------------------------------------------------------------- verify


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _member_offset(tar: Path, member_suffix: str) -> tuple[int, str]:
    with tarfile.open(tar) as tf:
        for ti in tf.getmembers():
            if ti.name.endswith(member_suffix):
                return ti.offset_data, ti.name
    raise AssertionError(member_suffix)


def test_verify_passes_a_good_set(synthetic_shards):
    rep = verify(synthetic_shards)
    assert rep.ok, rep.summary()
    assert rep.shards == 3 and rep.samples == 6 and rep.members == 6 * 50


def test_verify_catches_a_flipped_byte(synthetic_shards, tmp_path):
    d = _copy(synthetic_shards, tmp_path / "flip")
    tar = d / "shard-000001.tar"
    off, name = _member_offset(tar, "0.json")  # the metadata, not the checksum member "...crc.json"
    data = bytearray(tar.read_bytes())
    data[off + 1] ^= 0x20  # inside the JSON text: '"' -> '\x02'
    tar.write_bytes(bytes(data))
    rep = verify(d)
    assert not rep.ok
    text = "\n".join(rep.problems)
    assert "shard-000001.tar: sha256" in text
    key = name.split(".")[0]
    assert any(p.startswith("shard-000001.tar") and key in p and "'json'" in p for p in rep.problems), text
    assert all("shard-000000" not in p and "shard-000002" not in p for p in rep.problems)


def test_verify_names_missing_truncated_and_unlisted_shards(synthetic_shards, tmp_path):
    d = _copy(synthetic_shards, tmp_path / "damaged")
    (d / "shard-000000.tar").unlink()
    data = (d / "shard-000002.tar").read_bytes()
    (d / "shard-000002.tar").write_bytes(data[: len(data) // 3])
    shutil.copy(d / "shard-000001.tar", d / "shard-000007.tar")
    problems = "\n".join(verify(d).problems)
    assert "shard-000000.tar: listed in manifest.json but missing" in problems
    assert "shard-000002.tar: unreadable tar" in problems or "shard-000002.tar: holds" in problems
    assert "shard-000007.tar: on disk but not listed" in problems


def test_verify_names_a_missing_member(synthetic_shards, tmp_path):
    d = tmp_path / "missing_member"
    d.mkdir()
    samples = list(iter_shard_samples(synthetic_shards / "shard-000000.tar"))
    del samples[1]["f1.2.sky.zst"]
    with open(d / "shard-000000.tar", "wb") as f:
        tw = wds.TarWriter(f, encoder=False)
        for s in samples:
            tw.write(s)
        tw.close()
    m = read_manifest(synthetic_shards)
    entry = dict(m["shards"][0], sha256=_sha(d / "shard-000000.tar"), bytes=(d / "shard-000000.tar").stat().st_size)
    m.update(shards=[entry], total_samples=2, shards_expected=1, samples_expected=2)
    (d / "manifest.json").write_text(json.dumps(m))
    rep = verify(d)
    assert len(rep.problems) == 1, rep.problems
    assert samples[1]["__key__"] in rep.problems[0] and "'f1.2.sky.zst'" in rep.problems[0]


def test_read_manifest_errors_name_file_and_field(tmp_path):
    with pytest.raises(ManifestError, match="manifest.json: missing"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text("{")
    with pytest.raises(ManifestError, match="not valid JSON"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"manifest_version": 1}))
    with pytest.raises(ManifestError, match="'schema_version' missing"):
        read_manifest(tmp_path)


# ----------------------------------------------------------------------------- the job


def test_build_shards_job(tmp_path, capsys):
    args = ["--scenes", "1", "--frames-per-scene", "3", "--height", "64", "--width", "64", "--samples-per-shard",
            "2", "--no-progress"]
    train, val = tmp_path / "train", tmp_path / "val"
    assert build_shards.main(["synthetic", "--out", str(train), *args]) == 0
    assert build_shards.main(["synthetic", "--out", str(val), "--split", "val", *args]) == 0
    assert build_shards.main(["verify", str(train)]) == 0
    assert "2 shards, 3 samples" in capsys.readouterr().out
    keys = lambda d: {k for s in read_manifest(d)["shards"] for k in s["keys"]}  # noqa: E731
    assert keys(train).isdisjoint(keys(val))
    assert build_shards.main(["synthetic", "--out", str(train), *args, "--seed", "9"]) == 2
    assert "different arguments" in capsys.readouterr().err
    # As a script from the repository root, exit status non-zero on a problem, naming it.
    tar = train / "shard-000001.tar"
    data = bytearray(tar.read_bytes())
    data[len(data) // 2] ^= 0xFF
    tar.write_bytes(bytes(data))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    res = subprocess.run([sys.executable, "jobs/build_shards.py", "verify", str(train)], cwd=REPO,
                         capture_output=True, text=True, env=env, timeout=120)
    assert res.returncode == 1, res.stdout + res.stderr
    assert "shard-000001.tar: sha256" in res.stdout


# ----------------------------------------------------------------------------- issue 13: faults and bad input


def test_verify_reports_what_a_truncated_shard_holds(synthetic_shards, tmp_path):
    """Issue 13.10: a tar cut inside the first member of its second sample still holds the first sample."""
    d = _copy(synthetic_shards, tmp_path / "cut")
    tar = d / "shard-000001.tar"
    with tarfile.open(tar) as tf:
        infos = tf.getmembers()
    second = infos[len(infos) // 2]  # 2 samples of 50 members: the first member of the second sample
    assert second.name.split(".")[0] != infos[0].name.split(".")[0]
    tar.write_bytes(tar.read_bytes()[: second.offset_data + second.size // 2])
    rep = verify(d)
    text = "\n".join(rep.problems)
    first, second_key = read_manifest(d)["shards"][1]["keys"]
    assert "shard-000001.tar: holds 1 samples (1 intact), manifest lists 2" in text, text
    assert second_key in text and rep.samples == 5  # the other shards' 4 and this shard's first
    assert sum("unreadable tar" in p for p in rep.problems) == 1


@pytest.mark.parametrize("command", ["synthetic", "nuscenes", "ddad"])
def test_builder_refuses_sizes_not_multiples_of_32_before_writing(tmp_path, capsys, command):
    """Issue 13.9: a size the network cannot take is refused by name (exit 2) before anything is read or
    written (the dataroot does not even exist: the size check comes first)."""
    out = tmp_path / "out"
    extra = [] if command == "synthetic" else ["--dataroot", str(tmp_path / "nowhere")]
    rc = build_shards.main([command, *extra, "--out", str(out), "--height", "100", "--width", "192",
                            "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "--height 100" in err and "multiples of 32" in err and "--width" not in err.split(":")[1]
    assert not out.exists()
    rc = build_shards.main([command, *extra, "--out", str(out), "--height", "96", "--width", "150",
                            "--no-progress"])
    assert rc == 2 and "--width 150" in capsys.readouterr().err and not out.exists()


def _as_schema_1(d: Path) -> None:
    """Make a shard set's manifest say schema 1 (what every set built before schema 2 says)."""
    m = json.loads((d / "manifest.json").read_text())
    m["schema_version"] = 1
    (d / "manifest.json").write_text(json.dumps(m))


def test_an_older_schema_is_refused_with_the_command_that_rebuilds_it(tmp_path, capsys):
    out = tmp_path / "train"
    args = ["--scenes", "1", "--frames-per-scene", "3", "--height", "64", "--width", "64", "--seed", "4",
            "--samples-per-shard", "2", "--no-progress"]
    assert build_shards.main(["synthetic", "--out", str(out), *args]) == 0
    before = read_manifest(out)
    _as_schema_1(out)
    with pytest.raises(ManifestError) as e:
        read_manifest(out)
    msg = str(e.value)
    assert "schema_version 1, but this code reads schema 2" in msg and "CRC-32" in msg
    command = msg.split("rebuild it with:\n  ", 1)[1]
    assert command.startswith(f"python jobs/build_shards.py synthetic --out {out} ")
    # the builder refuses to add to it too, naming the same command
    assert build_shards.main(["synthetic", "--out", str(out), *args]) == 2
    assert command in capsys.readouterr().err
    # and the command, run as it is, rebuilds the same set
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    res = subprocess.run(command.replace("python ", f"{sys.executable} ", 1), shell=True, cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    after = read_manifest(out)
    for k in ("build_args", "source", "samples_per_shard", "shards_expected"):
        assert after[k] == before[k], k
    assert [s["sha256"] for s in after["shards"]] == [s["sha256"] for s in before["shards"]]
    assert verify(out).ok


def test_rebuild_commands_of_real_sources_parse_to_their_build_arguments():
    """The flags rebuild_command writes for nuScenes and DDAD are the builder's own (parsed back here)."""
    from pipeline.writer import rebuild_command

    cases = {
        "nuscenes": {"dataroot": "/data/nuscenes", "version": "v1.0-mini", "split": "mini_train",
                     "source_frame": "next", "image_size": [448, 800], "skip_static": True,
                     "static_threshold": 0.2, "top_aggressive": 30, "scenes": ["scene-0061"],
                     "depth_range": [0.1, 80.0], "priors": {"depth_model": "/m/da", "sky_model": "/m/sf"}},
        "ddad": {"dataroot": "/data/ddad", "dataset_json": "/data/ddad/ddad.json", "split": "val",
                 "scenes": ["000150", "000151"], "image_size": [384, 640], "mask_dir": "/data/masks",
                 "skip_static": False, "static_threshold": 0.1, "depth_range": [0.1, 200.0]},
    }
    for name, ba in cases.items():
        cmd = rebuild_command({"source": {"name": name}, "build_args": ba, "samples_per_shard": 8}, "/out/x")
        argv = __import__("shlex").split(cmd)
        assert argv[:2] == ["python", "jobs/build_shards.py"]
        a = build_shards.build_parser().parse_args(argv[2:])
        assert (a.command, a.out, a.samples_per_shard, a.replace_older_schema) == (name, "/out/x", 8, True)
        assert [a.height, a.width] == ba["image_size"] and [a.depth_min, a.depth_max] == ba["depth_range"]
        assert a.dataroot == ba["dataroot"] and a.split == ba["split"] and a.skip_static == ba["skip_static"]
        assert a.static_threshold == ba["static_threshold"]
        if name == "nuscenes":
            assert (a.version, a.source_frame, a.top_aggressive) == ("v1.0-mini", "next", 30)
            assert (a.priors, a.depth_model, a.sky_model) == (True, "/m/da", "/m/sf")
        else:
            assert (a.dataset_json, a.scenes, a.mask_dir, a.priors) == (ba["dataset_json"], ba["scenes"],
                                                                        ba["mask_dir"], False)
    with pytest.raises(ValueError, match="lidar_vertical_fov"):
        rebuild_command({"source": {"name": "synthetic"}, "build_args": {"lidar_vertical_fov": 30}}, "/o")
    argv = __import__("shlex").split(rebuild_command(
        {"source": {"name": "synthetic"}, "build_args": {"lidar_beams": 8, "lidar_azimuth_steps": 128}}, "/o"))
    a = build_shards.build_parser().parse_args(argv[2:])
    assert (a.lidar_beams, a.lidar_azimuth_steps) == (8, 128)


def _children(pid: int) -> list[int]:
    """PIDs whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")  # a zombie has exited (only its exit status is left for its new parent)


def _published(d: Path) -> dict[str, int]:
    return {p.name: p.stat().st_ino for p in d.glob("shard-*.tar")}


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_builder_workers_die_with_a_killed_parent_and_publish_nothing(tmp_path):
    """Issue 13.8: kill -9 of build_shards.py --workers 2: its workers are gone within seconds, and no shard is
    renamed into the folder after the parent died."""
    import signal
    import time

    out = tmp_path / "out"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.Popen([sys.executable, "jobs/build_shards.py", "synthetic", "--out", str(out), "--scenes", "4",
                             "--frames-per-scene", "4", "--height", "96", "--width", "160", "--samples-per-shard",
                             "1", "--workers", "2", "--no-progress"], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 180
        workers: list[int] = []
        while time.monotonic() < deadline:  # until both workers run and the first shard is published
            workers = _children(proc.pid)
            if len(workers) >= 2 and out.exists() and _published(out):
                break
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.05)
        else:
            pytest.fail("the build never got going")
        workers = _children(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        at_kill = _published(out)
        assert len(at_kill) < 16  # killed mid-build
        gone_by = time.monotonic() + 5
        while any(_alive(w) for w in workers) and time.monotonic() < gone_by:
            time.sleep(0.05)
        assert not [w for w in workers if _alive(w)], "builder workers outlived their parent"
        time.sleep(2.0)  # a surviving worker would have finished a 1-sample shard by now
        assert _published(out) == at_kill, "a shard was published after the parent died"
    finally:  # only what this test started, by PID
        if proc.poll() is None:
            proc.kill()
        for w in workers:
            if _alive(w):
                os.kill(w, signal.SIGKILL)


# jobs/build_shards.py with the synthetic world's build patched to park at its second sample (the
# first shard published, the second's temporary file open) until the test kills it; nothing else patched.
_PARKED_BUILD = """
import os, runpy, sys, time
from pathlib import Path
from pipeline.sources.synthetic import SyntheticWorld
marker, real, calls = Path(sys.argv[1]), SyntheticWorld.build, [0]
def build(self, spec):
    calls[0] += 1
    if calls[0] == 2:
        marker.write_text(str(os.getpid()))
        time.sleep(600)  # parked: the test kills it
    return real(self, spec)
SyntheticWorld.build = build
sys.argv = sys.argv[2:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def test_a_second_build_of_the_same_folder_is_refused_while_the_first_runs(tmp_path):
    """Two launches of one build (an operator's double start, two benchmarks sharing a shard set):
    the second is refused with exit 2 and a message naming the folder and the first build's pid,
    and removes nothing (before, its start-up sweep removed the first's temporary shards
    mid-write).  Then the first is killed with kill -9: the kernel drops its lock, and the next
    build of the folder runs, finishes what the first left and the set verifies.  The first build
    is parked mid-set (``_PARKED_BUILD``), so the second always meets it running, however loaded the
    machine (a first build left to run raced the second's imports and sometimes won)."""
    import signal
    import time

    out, marker = tmp_path / "out", tmp_path / "parked"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    args = [sys.executable, "jobs/build_shards.py", "synthetic", "--out", str(out), "--scenes", "2",
            "--frames-per-scene", "2", "--height", "64", "--width", "96", "--samples-per-shard", "1",
            "--no-progress"]
    first = subprocess.Popen([sys.executable, "-c", _PARKED_BUILD, str(marker), *args[1:]], cwd=REPO, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while not marker.exists():  # the first is building its second sample
            assert first.poll() is None and time.monotonic() < deadline, first.stderr.read()
            time.sleep(0.05)
        assert int(marker.read_text()) == first.pid
        before = sorted(p.name for p in out.iterdir())
        assert len(_published(out)) == 1 and any(".tmp-" in n for n in before), before  # mid-set, mid-shard
        second = subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
        assert first.poll() is None, first.stderr.read()
        assert second.returncode == 2, second.stderr
        assert str(out) in second.stderr and f"pid {first.pid}" in second.stderr, second.stderr
        after = set(p.name for p in out.iterdir())
        lost = [n for n in before if n not in after]
        assert not lost, f"the refused build removed files of the running one: {lost}"
        os.kill(first.pid, signal.SIGKILL)  # the lock must not outlive its holder
        first.wait(timeout=30)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    again = subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    assert verify(out).ok
