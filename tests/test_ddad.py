"""DDAD source (pipeline/sources/ddad.py) on the real DGP-format sample in ../shared/data/real/ddad_dgp.

scene_02: six cameras at 1936x1216, LiDAR, three consecutive samples with world poses.
scene_01: three cameras only -> must be refused naming what is missing.

Independent references: the DGP JSON parsed here with scipy's quaternions, a
LiDAR projection done here straight from the sensor poses (no ego frame), and
OpenCV's own resize for where a full-resolution point lands at 800x448.
"""
from __future__ import annotations

import importlib.util
import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.imageops import MissingInputError
from pipeline.schema import CAMERA_RINGS, decode_sample, optical_axis_yaw
from pipeline.sources.ddad import CROP_HW, DDADFormatError, DDADSource, parse_timestamp_us, pose_matrix
from pipeline.writer import iter_shard_samples, read_manifest, verify
from shared_data import needs

REPO = Path(__file__).resolve().parents[1]
DDAD_ROOT = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "ddad_dgp"
SCENE02 = DDAD_ROOT / "scene_02"
pytestmark = needs(DDAD_ROOT)
RING = CAMERA_RINGS["ddad"]


def build_shards_main(argv: list[str]) -> int:
    spec = importlib.util.spec_from_file_location("build_shards", REPO / "jobs" / "build_shards.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main(argv)


def dgp_pose(p: dict) -> np.ndarray:
    """DGP pose JSON -> [4,4] via scipy (independent of the source's quaternion code)."""
    q, t = p["rotation"], p["translation"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q["qx"], q["qy"], q["qz"], q["qw"]]).as_matrix()
    T[:3, 3] = [t["x"], t["y"], t["z"]]
    return T


def raw_scene02():
    """(calibration dict name -> (K_full, T_vehicle_sensor)), samples as {name: datum}, in file order."""
    scene = json.loads(next(SCENE02.glob("scene_*.json")).read_text())
    data = {d["key"]: d for d in scene["data"]}
    calib_key = scene["samples"][0]["calibration_key"]
    c = json.loads((SCENE02 / "calibration" / f"{calib_key}.json").read_text())
    calib = {}
    for name, intr, extr in zip(c["names"], c["intrinsics"], c["extrinsics"]):
        K = np.array([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1.0]])
        calib[name] = (K, dgp_pose(extr))
    samples = [{data[k]["id"]["name"]: data[k] for k in s["datum_keys"]} for s in scene["samples"]]
    return calib, samples


@pytest.fixture(scope="module")
def shard_set(tmp_path_factory):
    """scene_02 built through the command line at the default size 448x800, one pair per shard."""
    out = tmp_path_factory.mktemp("ddad") / "train"
    rc = build_shards_main(["ddad", "--dataroot", str(DDAD_ROOT), "--split", "train", "--scenes", "scene_02",
                            "--out", str(out), "--samples-per-shard", "1", "--no-progress"])
    assert rc == 0
    pairs = [decode_sample(raw) for p in sorted(out.glob("shard-*.tar")) for raw in iter_shard_samples(p)]
    return out, pairs


def test_scene02_gives_three_pairs_in_ring_order_and_verifies(shard_set):
    out, pairs = shard_set
    assert verify(out).ok, verify(out).summary()
    manifest = read_manifest(out)
    assert manifest["total_samples"] == 3 and manifest["complete"]
    assert manifest["source"] == {"name": "ddad", "version": "unittest_scene_dataset-v1"}
    _, samples = raw_scene02()
    stamps = [parse_timestamp_us(s["CAMERA_01"]["id"]["timestamp"], "t") for s in samples]
    # target i with source i-1, and sample 0 with the next one (scene start)
    assert [p.timestamps for p in pairs] == [(stamps[0], stamps[1]), (stamps[1], stamps[0]), (stamps[2], stamps[1])]
    assert [p.key for p in pairs] == [f"ddad-scene_02-{t}" for t in stamps]
    for p in pairs:
        assert p.cameras == RING and p.image_size == (448, 800)
        yaw = np.degrees(optical_axis_yaw(p.E))  # clockwise from above: front, front-right, ..., front-left
        assert abs(yaw[0]) < 10 and -70 < yaw[1] < -40 and -140 < yaw[2] < -110
        assert abs(abs(yaw[3]) - 180) < 10 and 110 < yaw[4] < 140 and 40 < yaw[5] < 70
        assert p.depth is not None and p.occ is None and p.prior is None and p.depth_range == (0.1, 200.0)


def test_loader_reads_the_ddad_shards_unchanged(shard_set):
    from pipeline.loader import LoaderConfig, batch_to_device, build_loader

    out, _ = shard_set
    batches = [batch_to_device(b, "cpu")  # as the trainer gets them
               for b in build_loader(LoaderConfig(shards=str(out), batch_size=1, num_workers=0, train=False))]
    assert len(batches) == 3
    b = batches[0]
    assert tuple(b["images"].shape) == (1, 2, 6, 3, 448, 800)
    assert tuple(b["depth"].shape) == (1, 2, 6, 1, 448, 800)
    assert bool(b["has_depth"][0]) and not bool(b["has_occ"][0]) and not bool(b["has_sky"][0])


def test_poses_match_the_raw_sensor_poses(shard_set):
    """T_world_ego[g] @ E[n] is every camera's own world pose (the cameras share a timestamp in DDAD)."""
    _, pairs = shard_set
    calib, samples = raw_scene02()
    for p, (t, s) in zip(pairs, [(0, 1), (1, 0), (2, 1)]):
        for g, idx in enumerate((t, s)):
            for n, cam in enumerate(RING):
                T_world_cam = dgp_pose(samples[idx][cam]["datum"]["image"]["pose"])
                # Measured residual over scene_02: 3.0e-4 on the rotation block (0.017 degrees) and 9.6 mm on
                # the translation (the scene's own camera poses against ego pose x extrinsics, both float64);
                # the bounds sit just above.  A camera paired with another's extrinsics, a transposed
                # rotation or the other frame's ego pose is off by metres or by tens of degrees.
                M = p.T_world_ego[g] @ p.E[n]
                np.testing.assert_allclose(M[:3, :3], T_world_cam[:3, :3], atol=1e-3, rtol=0)
                np.testing.assert_allclose(M[:3, 3], T_world_cam[:3, 3], atol=0.015, rtol=0)
                np.testing.assert_array_equal(M[3], [0, 0, 0, 1])
        for n, cam in enumerate(RING):
            np.testing.assert_allclose(p.E[n], calib[cam][1], atol=1e-9)


def test_intrinsics_follow_the_crop_and_resize(shard_set):
    """A LiDAR point projected at full resolution, drawn as a blob and resized by OpenCV, lands where the
    shard's K projects it at 800x448."""
    _, pairs = shard_set
    calib, samples = raw_scene02()
    pts = np.load(SCENE02 / samples[0]["LIDAR"]["datum"]["point_cloud"]["filename"])["data"][:, :3]
    T_world_lidar = dgp_pose(samples[0]["LIDAR"]["datum"]["point_cloud"]["pose"])
    rng = np.random.default_rng(0)
    for n in (0, 1, 3):  # CAMERA_01 (fx ~2180), CAMERA_06 and CAMERA_09 (fx ~1060)
        cam = RING[n]
        K_full = calib[cam][0]
        T_cam_lidar = np.linalg.inv(dgp_pose(samples[0][cam]["datum"]["image"]["pose"])) @ T_world_lidar
        pc = pts @ T_cam_lidar[:3, :3].T + T_cam_lidar[:3, 3]
        pc = pc[pc[:, 2] > 1.0]
        uv = pc @ K_full.T
        uv = uv[:, :2] / uv[:, 2:]
        inside = (uv[:, 0] > 60) & (uv[:, 0] < CROP_HW[1] - 60) & (uv[:, 1] > 60) & (uv[:, 1] < CROP_HW[0] - 60)
        for i in rng.choice(np.nonzero(inside)[0], size=3, replace=False):
            u, v = uv[i]
            yy, xx = np.mgrid[0:1216, 0:1936].astype(np.float32)
            blob = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 8.0 ** 2))
            small = cv2.resize(blob[:CROP_HW[0], :CROP_HW[1]], (800, 448), interpolation=cv2.INTER_AREA)
            ys, xs = np.mgrid[0:448, 0:800]
            centroid = np.array([(small * xs).sum(), (small * ys).sum()]) / small.sum()
            q = pairs[0].K[0, n] @ pc[i]
            np.testing.assert_allclose(q[:2] / q[2], centroid, atol=0.05)


def test_lidar_depth_matches_a_direct_projection_and_is_plausible(shard_set):
    """The shard depth equals a projection done here from the sensor poses (no ego frame involved), and
    looks like LiDAR on a road: a few % of pixels, metric range, the lowest points on the ground plane."""
    _, pairs = shard_set
    _, samples = raw_scene02()
    p = pairs[0]
    pts = np.load(SCENE02 / samples[0]["LIDAR"]["datum"]["point_cloud"]["filename"])["data"][:, :3]
    T_world_lidar = dgp_pose(samples[0]["LIDAR"]["datum"]["point_cloud"]["pose"])
    for n, cam in enumerate(RING):
        T_cam_lidar = np.linalg.inv(dgp_pose(samples[0][cam]["datum"]["image"]["pose"])) @ T_world_lidar
        pc = pts @ T_cam_lidar[:3, :3].T + T_cam_lidar[:3, 3]
        pc = pc[pc[:, 2] >= 0.1]
        uvw = pc @ p.K[0, n].T
        u = np.floor(uvw[:, 0] / uvw[:, 2] + 0.5).astype(int)
        v = np.floor(uvw[:, 1] / uvw[:, 2] + 0.5).astype(int)
        ok = (u >= 0) & (u < 800) & (v >= 0) & (v < 448)
        ref = np.full((448, 800), np.inf)
        np.minimum.at(ref, (v[ok], u[ok]), pc[ok, 2])
        ref[~np.isfinite(ref)] = 0
        d = p.depth[0, n]
        agree = np.abs(d - np.where(ref <= 255.99, ref, 0)) < 0.01  # PNG stores metres * 256
        assert agree.mean() > 0.999, (cam, agree.mean())

        valid = d > 0
        assert 0.005 < valid.mean() < 0.10, (cam, valid.mean())  # measured 1.3 % .. 3.4 %
        z = d[valid]
        assert z.min() >= 0.1 and 5.0 < np.median(z) < 60.0
        # Back to the ego frame (origin on the ground, cameras ~1.55 m above it): the lowest LiDAR
        # returns seen by each camera are on the road, at ego z ~ 0 (camera height below the camera).
        vv, uu = np.nonzero(valid)
        rays = np.linalg.inv(p.K[0, n]) @ np.stack([uu, vv, np.ones_like(uu)]).astype(np.float64)
        ego = p.E[n, :3, :3] @ (rays * z) + p.E[n, :3, 3:4]
        assert 1.4 < p.E[n, 2, 3] < 1.7
        assert abs(np.percentile(ego[2], 2)) < 0.3, (cam, np.percentile(ego[2], 2))


def test_scene01_with_three_cameras_is_refused():
    with pytest.raises(DDADFormatError, match=r"scene_01.*calibration.*'names' lacks .*CAMERA_07"):
        DDADSource(str(DDAD_ROOT), scenes=["scene_01"])


def test_command_line_refuses_the_split_with_scene01_before_writing(tmp_path, capsys):
    out = tmp_path / "out"
    assert build_shards_main(["ddad", "--dataroot", str(DDAD_ROOT), "--out", str(out), "--no-progress"]) == 2
    assert "CAMERA_08" in capsys.readouterr().err
    assert not out.exists()


def test_pose_and_timestamp_parsing_against_independent_references():
    rng = np.random.default_rng(1)
    for q in rng.normal(size=(5, 4)):
        pose = {"rotation": dict(zip(("qw", "qx", "qy", "qz"), q)), "translation": {"x": 1.0, "y": -2.0, "z": 3.0}}
        np.testing.assert_allclose(pose_matrix(pose, "test"), dgp_pose(pose), atol=1e-12)
    # the DGP sample names its LiDAR files by the same microsecond count
    assert parse_timestamp_us("2464-11-12T01:04:10.027900Z", "t") == 15616458250027900
    assert (SCENE02 / "point_cloud" / "LIDAR" / "15616458250027900.npz").is_file()


# ----------------------------------------------------------------------------- bad input


def copy_tree(dst: Path, drop: tuple[str, ...] = ()) -> Path:
    """The sample with scene_02 only: JSONs copied (editable), images and LiDAR symlinked, ``drop`` left out."""
    dst.mkdir()
    meta = json.loads((DDAD_ROOT / "scene_dataset_v1.0.json").read_text())
    for split in meta["scene_splits"].values():
        split["filenames"] = [f for f in split["filenames"] if f.startswith("scene_02/")]
    (dst / "scene_dataset_v1.0.json").write_text(json.dumps(meta))
    for src in SCENE02.rglob("*"):
        rel = src.relative_to(DDAD_ROOT)
        if src.is_dir() or str(rel) in drop:
            continue
        (dst / rel).parent.mkdir(parents=True, exist_ok=True)
        if src.suffix == ".json":
            shutil.copyfile(src, dst / rel)
        else:
            os.symlink(src, dst / rel)
    return dst


def test_missing_image_mid_build_names_the_file_and_keeps_the_written_shards(tmp_path, capsys):
    # the CAMERA_05 image of sample 2 is gone: pairs 0 and 1 build, pair 2 (target sample 2) fails
    missing = "scene_02/rgb/CAMERA_05/15616458251936472.jpg"
    root = copy_tree(tmp_path / "ddad", drop=(missing,))
    out = tmp_path / "out"
    rc = build_shards_main(["ddad", "--dataroot", str(root), "--out", str(out), "--samples-per-shard", "1",
                            "--height", "64", "--width", "96", "--no-progress"])
    assert rc == 2
    assert f"image file missing: {root / missing}" in capsys.readouterr().err
    manifest = read_manifest(out)
    assert [s["name"] for s in manifest["shards"]] == ["shard-000000.tar", "shard-000001.tar"]
    assert not manifest["complete"]
    report = verify(out)
    assert report.samples == 2 and report.problems == ["manifest.json: incomplete build, 2 of 3 shards"]


def test_missing_lidar_file_names_the_file(tmp_path):
    missing = "scene_02/point_cloud/LIDAR/15616458252028828.npz"  # sample 2's sweep
    src = DDADSource(str(copy_tree(tmp_path / "ddad", drop=(missing,))), image_size=(56, 100))
    src.build(src.specs()[0])  # samples 0 and 1: unaffected
    with pytest.raises(MissingInputError, match="LiDAR file missing: .*15616458252028828.npz"):
        src.build(src.specs()[2])


def test_broken_ring_is_refused_naming_the_calibration(tmp_path):
    root = copy_tree(tmp_path / "ddad")
    path = next((root / "scene_02" / "calibration").glob("*.json"))
    c = json.loads(path.read_text())
    i5, i6 = c["names"].index("CAMERA_05"), c["names"].index("CAMERA_06")
    c["extrinsics"][i5], c["extrinsics"][i6] = c["extrinsics"][i6], c["extrinsics"][i5]  # left and right swapped
    path.write_text(json.dumps(c))
    with pytest.raises(DDADFormatError, match=f"{path.name}.*not a clockwise ring"):
        DDADSource(str(root))


def test_unknown_or_absent_split_is_refused():
    with pytest.raises(DDADFormatError, match="split 'training' is unknown"):
        DDADSource(str(DDAD_ROOT), split="training")
    with pytest.raises(DDADFormatError, match="'scene_splits' has no split 'test'"):
        DDADSource(str(DDAD_ROOT), split="test")
    with pytest.raises(DDADFormatError, match=r"scenes \['scene_99'\] are not in split"):
        DDADSource(str(DDAD_ROOT), scenes=["scene_99"])


def test_self_occlusion_masks_in_surrounddepth_layout(tmp_path):
    """Rows 1000.. of the 1216-row mask are body (255); after the 1084-row crop and INTER_AREA resize to
    448 rows, output row r covers input rows [r, r+1) * 1084/448, so rows >= 413 are body."""
    masks = tmp_path / "mask"
    for n, cam in enumerate(RING):
        m = np.zeros((1216, 1936, 3), np.uint8)
        m[1000:] = 255
        (masks / cam / "scene_02").mkdir(parents=True)
        cv2.imwrite(str(masks / cam / "scene_02" / "mask.png"), m)
    src = DDADSource(str(DDAD_ROOT), scenes=["scene_02"], mask_dir=str(masks))
    occ = src.load_occlusion("scene_02")
    assert occ.shape == (6, 448, 800) and occ.dtype == bool
    assert not occ[:, :413].any() and occ[:, 413:].all()
    assert np.array_equal(src.build(src.specs()[0]).occ, occ)
    os.remove(masks / "CAMERA_09" / "scene_02" / "mask.png")
    with pytest.raises(MissingInputError, match="CAMERA_09/scene_02/mask.png"):
        DDADSource(str(DDAD_ROOT), scenes=["scene_02"], mask_dir=str(masks))


def test_dataset_json_is_found_as_the_ddad_download_names_it(tmp_path):
    from pipeline.sources.ddad import find_dataset_json

    (tmp_path / "ddad_train_val").mkdir()
    (tmp_path / "ddad_train_val" / "ddad.json").write_text("{}")
    assert find_dataset_json(str(tmp_path)) == str(tmp_path / "ddad_train_val" / "ddad.json")
    assert find_dataset_json(str(DDAD_ROOT)) == str(DDAD_ROOT / "scene_dataset_v1.0.json")
    with pytest.raises(DDADFormatError, match="no DGP dataset JSON found"):
        find_dataset_json(str(DDAD_ROOT / "scene_02"))
    with pytest.raises(DDADFormatError, match="nothing: not a directory"):
        find_dataset_json(str(tmp_path / "nothing"))
