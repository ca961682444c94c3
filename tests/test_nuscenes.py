"""nuScenes source (pipeline/sources/nuscenes.py) on the real keyframe in ../shared/data/real/nuscenes_kf.

The fixture is built in a temporary directory: the v1.0 tables (copied, so a
test can edit them), an empty sample_annotation.json, a blank PNG at every
map.json filename (the devkit insists on both), the sensor files symlinked.

The real extract has no sweeps, so the builder must skip its keyframe and say
why; the LiDAR projection is tested on the keyframe itself against the
devkit's NuScenesExplorer.map_pointcloud_to_image (the same chain: LiDAR ->
ego at LiDAR time -> global -> ego at camera time -> camera).  To exercise a
whole frame pair, one variant of the fixture adds a synthetic previous sweep
per sensor (same files, an ego pose moved back along the ego x axis).
"""
from __future__ import annotations

import importlib.util
import json
import os
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from pyquaternion import Quaternion

from pipeline.imageops import MissingInputError
from pipeline.schema import CAMERA_RINGS, decode_sample, encode_sample
from pipeline.sources.nuscenes import NuScenesFormatError, NuScenesSource, ego_motion_aggressiveness
from shared_data import needs

REPO = Path(__file__).resolve().parents[1]
KF = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "nuscenes_kf"
RING = CAMERA_RINGS["nuscenes"]
VERSION = "v1.0-test"
pytestmark = needs(KF)


def make_fixture(dst: Path, sweep_shift: float | None = None, drop_channel: str | None = None,
                 swap_ring: bool = False, drop_files: tuple[str, ...] = ()) -> Path:
    """A devkit-loadable copy of the keyframe extract.

    sweep_shift   add a previous sweep per sensor, 83 ms (cameras) / 50 ms (LiDAR) earlier, whose ego pose
                  is the keyframe's moved ``sweep_shift`` metres backwards along the ego x axis
    drop_channel  remove that channel's sample_data record
    swap_ring     swap the CAM_FRONT_LEFT and CAM_FRONT_RIGHT calibrations (no longer a clockwise ring)
    drop_files    sensor files (relative to dataroot) not linked
    """
    tables = dst / VERSION
    tables.mkdir(parents=True)
    for f in (KF / VERSION).glob("*.json"):
        (tables / f.name).write_text(f.read_text())
    (tables / "sample_annotation.json").write_text("[]")
    for m in json.loads((KF / VERSION / "map.json").read_text()):
        (dst / m["filename"]).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(dst / m["filename"]), np.zeros((2, 2), np.uint8))
    for f in (KF / "samples").rglob("*"):
        rel = f.relative_to(KF)
        if f.is_file() and str(rel) not in drop_files:
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            os.symlink(f, dst / rel)

    sd = json.loads((tables / "sample_data.json").read_text())
    ego = {e["token"]: e for e in json.loads((tables / "ego_pose.json").read_text())}
    sensors = {s["token"]: s["channel"] for s in json.loads((tables / "sensor.json").read_text())}
    cs = json.loads((tables / "calibrated_sensor.json").read_text())
    channel_of = {c["token"]: sensors[c["sensor_token"]] for c in cs}
    if drop_channel:
        sd = [r for r in sd if channel_of[r["calibrated_sensor_token"]] != drop_channel]
    if swap_ring:
        by_ch = {channel_of[c["token"]]: c for c in cs}
        a, b = by_ch["CAM_FRONT_LEFT"], by_ch["CAM_FRONT_RIGHT"]
        a["rotation"], b["rotation"] = b["rotation"], a["rotation"]
        a["translation"], b["translation"] = b["translation"], a["translation"]
        (tables / "calibrated_sensor.json").write_text(json.dumps(cs))
    if sweep_shift is not None:
        for r in list(sd):
            e = ego[r["ego_pose_token"]]
            back = Quaternion(e["rotation"]).rotate([-sweep_shift, 0.0, 0.0])
            dt = 50_000 if channel_of[r["calibrated_sensor_token"]] == "LIDAR_TOP" else 83_000
            prev = {**r, "token": "prev" + r["token"][4:], "ego_pose_token": "prev" + e["token"][4:],
                    "timestamp": r["timestamp"] - dt, "is_key_frame": False, "prev": "", "next": r["token"]}
            ego[prev["ego_pose_token"]] = {**e, "token": prev["ego_pose_token"], "timestamp": prev["timestamp"],
                                           "translation": list(np.add(e["translation"], back))}
            r["prev"], r["next"] = prev["token"], ""
            sd.append(prev)
    (tables / "sample_data.json").write_text(json.dumps(sd))
    (tables / "ego_pose.json").write_text(json.dumps(list(ego.values())))
    return dst


@pytest.fixture(scope="module")
def keyframe(tmp_path_factory):
    from nuscenes.nuscenes import NuScenes

    root = make_fixture(tmp_path_factory.mktemp("nusc") / "kf")
    return root, NuScenes(version=VERSION, dataroot=str(root), verbose=False)


def devkit_depth(nusc, lidar_token: str, cam_token: str, size_hw: tuple[int, int]) -> np.ndarray:
    """Nearest-point depth image at ``size_hw`` from the devkit's own projection at 1600x900.

    Full-resolution point (u, v) -> output pixel centre (u + 0.5) * s - 0.5 per axis (OpenCV's resize grid).
    """
    from nuscenes.nuscenes import NuScenesExplorer

    pts, depth, im = NuScenesExplorer(nusc).map_pointcloud_to_image(lidar_token, cam_token, min_dist=0.1)
    h, w = size_hw
    u = np.floor((pts[0] + 0.5) * w / im.size[0] - 0.5 + 0.5).astype(int)
    v = np.floor((pts[1] + 0.5) * h / im.size[1] - 0.5 + 0.5).astype(int)
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    ref = np.full((h, w), np.inf)
    np.minimum.at(ref, (v[ok], u[ok]), depth[ok])
    ref[~np.isfinite(ref)] = 0
    return ref


def agreement(ours: np.ndarray, ref: np.ndarray) -> float:
    """Share of the pixels the devkit covers where our depth is the same (1 mm)."""
    covered = ref > 0
    return float((np.abs(ours[covered] - ref[covered]) < 1e-3).mean())


def test_keyframe_without_sweeps_is_skipped_with_the_reason(keyframe):
    root, nusc = keyframe
    src = NuScenesSource(str(root), version=VERSION, split="train", nusc=nusc)
    assert src.specs() == [] and src.scene_names == ["scene-0061"]
    assert src.skipped == [(nusc.sample[0]["token"],
                            "scene scene-0061: no adjacent camera sweep (previous or next) for all six cameras")]


def test_command_line_says_why_nothing_was_built(keyframe, tmp_path, capsys):
    root, _ = keyframe
    spec = importlib.util.spec_from_file_location("build_shards", REPO / "jobs" / "build_shards.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rc = mod.main(["nuscenes", "--dataroot", str(root), "--version", VERSION, "--split", "train",
                   "--out", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "skipped 1 keyframe(s)" in err and "no adjacent camera sweep" in err and "no samples" in err
    assert not list((tmp_path / "out").glob("shard-*.tar"))


@pytest.mark.parametrize("size_hw", [(900, 1600), (224, 400)])
def test_keyframe_projection_matches_the_devkit(keyframe, size_hw):
    root, nusc = keyframe
    src = NuScenesSource(str(root), version=VERSION, split="train", image_size=size_hw, nusc=nusc)
    smp = nusc.sample[0]
    depth = src.keyframe_depth(smp["token"])
    assert depth.shape == (6, *size_hw) and depth.dtype == np.float32
    for n, cam in enumerate(RING):
        ref = devkit_depth(nusc, smp["data"]["LIDAR_TOP"], smp["data"][cam], size_hw)
        # the devkit transforms in float32 at global coordinates (~1 km): a few points near pixel borders
        # change pixel, and then another point can be the nearest there
        assert agreement(depth[n], ref) > 0.98, cam
        assert abs(int((depth[n] > 0).sum()) - int((ref > 0).sum())) <= 0.02 * (ref > 0).sum(), cam
        assert 0.0005 < (depth[n] > 0).mean() < 0.2


@pytest.fixture(scope="module")
def with_sweeps(tmp_path_factory):
    from nuscenes.nuscenes import NuScenes

    root = make_fixture(tmp_path_factory.mktemp("nusc") / "sweeps", sweep_shift=0.5)
    return root, NuScenes(version=VERSION, dataroot=str(root), verbose=False)


def test_frame_pair_from_the_previous_sweep_at_the_default_size(with_sweeps):
    root, nusc = with_sweeps
    src = NuScenesSource(str(root), version=VERSION, split="train", nusc=nusc)
    assert src.skipped == [] and len(src.specs()) == 1
    pair = src.build(src.specs()[0])
    smp = nusc.sample[0]
    front = nusc.get("sample_data", smp["data"]["CAM_FRONT"])
    prev_front = nusc.get("sample_data", front["prev"])
    assert pair.key == f"nuscenes-scene-0061-{front['timestamp']}"
    assert pair.timestamps == (front["timestamp"], prev_front["timestamp"])
    assert pair.cameras == RING and pair.image_size == (448, 800)
    for g, rec in enumerate((front, prev_front)):
        ep = nusc.get("ego_pose", rec["ego_pose_token"])
        np.testing.assert_allclose(pair.T_world_ego[g][:3, :3], Quaternion(ep["rotation"]).rotation_matrix, atol=1e-9)
        np.testing.assert_allclose(pair.T_world_ego[g][:3, 3], ep["translation"], atol=1e-9)
    assert np.linalg.norm(pair.T_world_ego[0][:3, 3] - pair.T_world_ego[1][:3, 3]) == pytest.approx(0.5)
    for n, cam in enumerate(RING):
        cs = nusc.get("calibrated_sensor", nusc.get("sample_data", smp["data"][cam])["calibrated_sensor_token"])
        np.testing.assert_allclose(pair.E[n][:3, :3], Quaternion(cs["rotation"]).rotation_matrix, atol=1e-9)
        np.testing.assert_allclose(pair.E[n][:3, 3], cs["translation"], atol=1e-9)
        K = np.asarray(cs["camera_intrinsic"])
        sx, sy = 800 / 1600, 448 / 900  # per axis: 900 -> 448 is not a factor of 0.5
        for g in range(2):
            np.testing.assert_allclose(pair.K[g, n], [[K[0, 0] * sx, 0, (K[0, 2] + 0.5) * sx - 0.5],
                                                      [0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5], [0, 0, 1]])
    img = cv2.cvtColor(cv2.imread(str(root / front["filename"])), cv2.COLOR_BGR2RGB)
    ref = cv2.resize(img, (800, 448), interpolation=cv2.INTER_AREA)
    assert np.abs(pair.images[0, 0].astype(int) - ref).mean() < 1.0
    # the source frame's depth: the previous LiDAR sweep into the previous camera sweeps, as the devkit does it
    lidar_prev = nusc.get("sample_data", smp["data"]["LIDAR_TOP"])["prev"]
    for n in (0, 3):
        cam_prev = nusc.get("sample_data", smp["data"][RING[n]])["prev"]
        assert agreement(pair.depth[1, n], devkit_depth(nusc, lidar_prev, cam_prev, (448, 800))) > 0.98
    assert pair.extra["ego_pose_reference"] == "CAM_FRONT"
    assert len(pair.extra["T_world_ego_per_camera"][1]) == 6
    back = decode_sample(encode_sample(pair))
    np.testing.assert_allclose(back.depth, pair.depth, atol=1 / 256)
    np.testing.assert_allclose(back.K, pair.K)


def test_source_modes_and_static_frames(with_sweeps, tmp_path):
    from nuscenes.nuscenes import NuScenes

    root, nusc = with_sweeps
    # 'next' falls back to the previous sweep; 'keyframe' has no adjacent keyframe here
    nxt = NuScenesSource(str(root), version=VERSION, split="train", source="next", image_size=(56, 100), nusc=nusc)
    assert len(nxt.specs()) == 1 and nxt.specs()[0].cameras[1][0].token.startswith("prev")
    kf = NuScenesSource(str(root), version=VERSION, split="train", source="keyframe", nusc=nusc)
    assert kf.specs() == [] and "no adjacent keyframe" in kf.skipped[0][1]
    assert len(NuScenesSource(str(root), version=VERSION, split="train", skip_static=True, nusc=nusc).specs()) == 1
    slow_root = make_fixture(tmp_path / "slow", sweep_shift=0.05)
    slow = NuScenes(version=VERSION, dataroot=str(slow_root), verbose=False)
    kept = NuScenesSource(str(slow_root), version=VERSION, split="train", nusc=slow)
    dropped = NuScenesSource(str(slow_root), version=VERSION, split="train", skip_static=True, nusc=slow)
    assert len(kept.specs()) == 1 and dropped.specs() == []
    assert dropped.skipped[0][1] == "scene scene-0061: static, ego moved 0.050 m"


def test_aggressiveness_closed_forms():
    def track(t, x, y, yaw):
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
        T[:, 0, 3], T[:, 1, 3] = x, y
        return (t * 1e6).astype(np.int64), T

    t = np.arange(0, 20, 0.5)
    omega, radius = 0.2, 25.0  # steady turn at 5 m/s: yaw rate 0.2 rad/s, no longitudinal acceleration
    ts, T = track(t, radius * np.sin(omega * t), radius * (1 - np.cos(omega * t)), omega * t)
    assert ego_motion_aggressiveness(ts, T) == pytest.approx(omega, rel=1e-3)
    a = 1.5  # straight line, constant acceleration
    ts, T = track(t, 0.5 * a * t ** 2, 0 * t, 0 * t)
    assert ego_motion_aggressiveness(ts, T) == pytest.approx(a, rel=1e-6)
    assert ego_motion_aggressiveness(ts[:1], T[:1]) == 0.0


def test_bad_input_is_refused_naming_the_field(keyframe, tmp_path):
    root, nusc = keyframe
    with pytest.raises(NuScenesFormatError, match="split 'training' is unknown"):
        NuScenesSource(str(root), version=VERSION, split="training", nusc=nusc)
    with pytest.raises(NuScenesFormatError, match="split 'val' selects no scene of v1.0-test"):
        NuScenesSource(str(root), version=VERSION, split="val", nusc=nusc)
    with pytest.raises(NuScenesFormatError, match="top_aggressive must be >= 1"):
        NuScenesSource(str(root), version=VERSION, top_aggressive=0, nusc=nusc)
    assert NuScenesSource(str(root), version=VERSION, top_aggressive=300, nusc=nusc).scene_names == ["scene-0061"]
    with pytest.raises(NuScenesFormatError, match="source 'sweep' is unknown"):
        NuScenesSource(str(root), version=VERSION, source="sweep", nusc=nusc)
    with pytest.raises(NuScenesFormatError, match="v1.0-trainval.*not a directory"):
        NuScenesSource(str(root), version="v1.0-trainval")
    with pytest.raises(NuScenesFormatError, match=r"field 'data' lacks channels \['CAM_BACK'\]"):
        NuScenesSource(str(make_fixture(tmp_path / "nocam", drop_channel="CAM_BACK")), version=VERSION)
    with pytest.raises(NuScenesFormatError, match="not a clockwise ring"):
        NuScenesSource(str(make_fixture(tmp_path / "ring", swap_ring=True)), version=VERSION)


@pytest.mark.parametrize("missing", ["table", "map"])
def test_a_missing_devkit_file_is_named(tmp_path, missing):
    """Issue 13.9: the devkit's own error (FileNotFoundError(2, '...')) does not say which file."""
    root = make_fixture(tmp_path / missing)
    if missing == "table":
        gone = root / VERSION / "calibrated_sensor.json"
    else:
        gone = root / json.loads((root / VERSION / "map.json").read_text())[0]["filename"]
    gone.unlink()
    with pytest.raises(NuScenesFormatError) as e:
        NuScenesSource(str(root), version=VERSION, split="train")
    assert str(gone) in str(e.value)


def test_missing_sensor_files_are_named(tmp_path):
    image = next(p for p in (KF / "samples" / "CAM_BACK").iterdir()).relative_to(KF)
    lidar = next(p for p in (KF / "samples" / "LIDAR_TOP").iterdir()).relative_to(KF)
    for missing, what in ((image, "image file missing"), (lidar, "LiDAR file missing")):
        root = make_fixture(tmp_path / what.split()[0], sweep_shift=0.5, drop_files=(str(missing),))
        src = NuScenesSource(str(root), version=VERSION, split="train", image_size=(56, 100))
        with pytest.raises(MissingInputError, match=f"{what}: .*{re.escape(missing.name)}"):
            src.build(src.specs()[0])


def test_writer_verify_and_loader_work_unchanged_on_nuscenes_pairs(with_sweeps, tmp_path):
    from pipeline.loader import LoaderConfig, batch_to_device, build_loader
    from pipeline.writer import verify, write_shards

    root, nusc = with_sweeps
    src = NuScenesSource(str(root), version=VERSION, split="train", image_size=(56, 100), nusc=nusc)
    manifest = write_shards(src, tmp_path / "out", samples_per_shard=4, build_args={"test": 1}, progress=False)
    assert manifest["source"] == {"name": "nuscenes", "version": VERSION} and manifest["total_samples"] == 1
    assert verify(tmp_path / "out").ok
    batch = next(iter(build_loader(LoaderConfig(shards=str(tmp_path / "out"), num_workers=0, train=False))))
    batch = batch_to_device(batch, "cpu")  # as the trainer gets it
    assert tuple(batch["images"].shape) == (1, 2, 6, 3, 56, 100) and bool(batch["has_depth"][0])
    assert batch["depth_range"][0].tolist() == pytest.approx([0.1, 80.0])
