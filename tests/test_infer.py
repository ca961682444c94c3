"""Inference (jobs/infer.py, pipeline/infer.py): pictures of the input size, and fused point clouds
that are where the cameras saw them.

Independent references: OpenCV's ``projectPoints`` (re-projection of the written cloud into each
camera, with the extrinsics read from the shards by the schema decoder), ``plyfile`` reading the
PLY back, the real DDAD sample in ../shared/data/real, and the synthetic world's exact depth and
its LiDAR (a separate ray cast of the same surfaces) for the geometry of the cloud.
"""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from pipeline.schema import CAMERA_RINGS, decode_sample
from pipeline.train.config import load_config, to_yaml
from pipeline.writer import iter_shard_samples
from shared_data import require

REPO = Path(__file__).resolve().parents[1]
DDAD_ROOT = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "ddad_dgp"
SMALL_MODEL = {"sam_encoder": "tiny", "sam_checkpoint": None, "resnet_weights": None, "stst_channels": 32,
               "stst_height": 4, "stst_width": 6, "stst_heads": 2, "pose_channels": 16}


def _job(name):
    spec = importlib.util.spec_from_file_location(f"job_{name}", REPO / "jobs" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def write_checkpoint(run_dir: Path, recipe: str, model_over: dict, step: int = 1) -> Path:
    """A complete checkpoint folder as the trainer lays it out (weights, config, train state, marker),
    of a randomly initialised network: inference needs weights, not a trained model."""
    from safetensors.torch import save_file

    from semismd.model import SemiSMD

    cfg = load_config(REPO / "jobs" / "configs" / recipe, {"model": {**SMALL_MODEL, **model_over}})
    torch.manual_seed(0)
    model = SemiSMD(cfg.model)
    ckpt = run_dir / "checkpoints" / f"step-{step:08d}"
    ckpt.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(ckpt / "model.safetensors"))
    (ckpt / "config.yaml").write_text(to_yaml(cfg))
    (ckpt / "train_state.json").write_text(json.dumps({"step": step, "mlflow_run_id": None, "tracking_uri": None}))
    (ckpt / "COMPLETE").write_text(f"{step}\n")
    return ckpt


def read_ply(path: Path) -> dict[str, np.ndarray]:
    from plyfile import PlyData

    v = PlyData.read(str(path))["vertex"]
    return {name: np.asarray(v[name]) for name in ("x", "y", "z", "red", "green", "blue", "camera")}


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(2)


@pytest.fixture(scope="module")
def ddad_shards(tmp_path_factory):
    """scene_02 of the real DDAD sample at 192x352 (a small multiple of 32, to keep the CPU forward short)
    with self-occlusion masks (the bottom rows are vehicle body)."""
    require(DDAD_ROOT)
    root = tmp_path_factory.mktemp("ddad_infer")
    masks = root / "mask"
    for cam in CAMERA_RINGS["ddad"]:
        m = np.zeros((1216, 1936, 3), np.uint8)
        m[1000:] = 255
        (masks / cam / "scene_02").mkdir(parents=True)
        cv2.imwrite(str(masks / cam / "scene_02" / "mask.png"), m)
    out = root / "train"  # scene_02 is in the sample's train split
    rc = _job("build_shards").main(["ddad", "--dataroot", str(DDAD_ROOT), "--split", "train", "--scenes", "scene_02",
                                    "--out", str(out), "--mask-dir", str(masks), "--samples-per-shard", "1",
                                    "--height", "192", "--width", "352", "--no-progress"])
    assert rc == 0
    return out


def test_infer_on_real_ddad_writes_input_size_pictures_and_a_cloud_on_valid_pixels(tmp_path, ddad_shards):
    run = tmp_path / "runs" / "ddad" / "r"
    write_checkpoint(run, "ddad.yaml", {})
    out = tmp_path / "out"
    stride = 4
    rc = _job("infer").main(["--run", str(run), "--shards", str(ddad_shards), "--limit", "1", "--out", str(out),
                             "--cloud-stride", str(stride), "--num-workers", "0", "--no-progress"])
    assert rc == 0
    raw = next(iter_shard_samples(sorted(ddad_shards.glob("shard-*.tar"))[0]))
    pair = decode_sample(raw)  # the schema's own decoder, independent of the loader and the job
    frame = out / pair.key
    index = json.loads((out / "frames.json").read_text())
    assert [f["key"] for f in index["frames"]] == [pair.key]
    H, W = pair.image_size
    assert (H, W) == (192, 352)
    assert pair.occ[:, -1].all() and not pair.occ[:, 0].any()  # the masks are there to be respected
    depth16 = {}
    for cam in CAMERA_RINGS["ddad"]:
        d16 = cv2.imread(str(frame / f"{cam}_depth16.png"), cv2.IMREAD_UNCHANGED)
        assert d16.dtype == np.uint16 and d16.shape == (H, W)
        depth16[cam] = d16.astype(np.float64) / 256.0
        col = cv2.imread(str(frame / f"{cam}_depth.png"))
        assert col.shape[1] == W and col.shape[0] > H  # the input size, plus its colour bar underneath
        assert (depth16[cam] > 0).all()  # a prediction at every pixel, in [D_min, D_max]
    mosaic = cv2.imread(str(frame / "mosaic.png"))
    # images, depth and LiDAR error rows + bars, camera names above and row names left of them
    assert mosaic.shape[1] > 6 * W and mosaic.shape[0] > 3 * H

    cloud = read_ply(frame / "cloud.ply")
    pts = np.stack([cloud["x"], cloud["y"], cloud["z"]], 1).astype(np.float64)
    cloud_max = 0.99 * 200.0
    for n, cam in enumerate(CAMERA_RINGS["ddad"]):
        mine = cloud["camera"] == n
        E = np.asarray(pair.E[n], np.float64)  # T_ego_cam
        X = (np.linalg.inv(E) @ np.c_[pts[mine], np.ones(mine.sum())].T)[:3].T
        uv, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), np.asarray(pair.K[0, n], np.float64), None)
        uv = uv.reshape(-1, 2)
        # every point of camera n lands on a pixel centre of its sampling grid (float32 storage: 1e-2 px) ...
        iu, iv = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        assert np.abs(uv - np.c_[iu, iv]).max() < 1e-2, cam
        assert ((iu % stride == 0) & (iv % stride == 0)).all() and (iu >= 0).all() and (iu < W).all() \
            and (iv >= 0).all() and (iv < H).all(), cam
        # ... that is valid: not on the vehicle body (the mask's bottom rows), depth below the cloud's limit,
        # and at the depth written for that pixel
        assert not pair.occ[n][iv, iu].any(), cam
        assert np.abs(X[:, 2] - depth16[cam][iv, iu]).max() < 1 / 512 + 1e-3 * X[:, 2].max(), cam
        grid = np.zeros((H, W), bool)
        grid[::stride, ::stride] = True
        expected = grid & ~pair.occ[n] & (depth16[cam] < cloud_max - 1e-2)
        assert abs(int(mine.sum()) - int(expected.sum())) <= int(0.001 * expected.sum()) + 2, cam


def test_fused_cloud_of_exact_depth_matches_the_synthetic_world(tmp_path, monkeypatch):
    """The job's whole path (shards -> frame -> cloud -> PLY) with the world's exact depth as the
    prediction: every point of the fused cloud lies on the world's geometry (ground or a box face)."""
    from pipeline.sources.synthetic import SyntheticWorld
    from pipeline.writer import write_shards

    import pipeline.infer as infer_mod

    world = SyntheticWorld(scenes=1, frames_per_scene=2, height=128, width=192, seed=3, split="val")
    write_shards(world, tmp_path / "val", samples_per_shard=2, progress=False)
    exact = {r.pair.key: r for r in (world.render(s) for s in world.specs())}
    run = tmp_path / "runs" / "synthetic" / "r"
    write_checkpoint(run, "synthetic.yaml", {})

    order = [world.render(s) for s in world.specs()]  # one shard, no workers: the loader's order

    def exact_depth(model, images, K, E, autocast=None):
        r = order.pop(0)
        assert np.abs(r.pair.images[0].astype(np.float32) / 255
                      - images[0, 0].permute(0, 2, 3, 1).cpu().numpy()).mean() < 0.02  # the same frame (JPEG'd)
        return torch.from_numpy(np.where(np.isfinite(r.depth[0]), r.depth[0], 0.0).astype(np.float32))[None]

    monkeypatch.setattr(infer_mod, "predict_depth", exact_depth)
    out = tmp_path / "out"
    assert _job("infer").main(["--run", str(run), "--shards", str(tmp_path / "val"), "--out", str(out),
                               "--cloud-stride", "1", "--num-workers", "0", "--no-progress"]) == 0
    for key, r in exact.items():
        cloud = read_ply(out / key / "cloud.ply")
        pts = np.stack([cloud["x"], cloud["y"], cloud["z"]], 1).astype(np.float64)
        T_world_ego = r.pair.T_world_ego[0]
        world_pts = (T_world_ego @ np.c_[pts, np.ones(len(pts))].T)[:3].T
        # every point lies on a surface of the world: the ground (z = 0) or a face of one of its boxes
        # (closed-form distance to each box's surface, from the scene's own box parameters)
        scene = world.scene(0)
        dist = np.abs(world_pts[:, 2])
        for c0, h, cs, sn in zip(scene.box_centre, scene.box_half, scene.box_cos, scene.box_sin):
            o = world_pts - c0
            local = np.abs(np.stack([cs * o[:, 0] + sn * o[:, 1], -sn * o[:, 0] + cs * o[:, 1], o[:, 2]], 1))
            q = local - h
            sdf = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
            dist = np.minimum(dist, np.abs(sdf))
        rng = np.linalg.norm(pts, axis=1)
        assert np.all(dist < 2e-3 + 2e-5 * rng), np.percentile(dist, [50, 99, 100])
        # and all six cameras contribute every finite (non-sky) pixel
        for n in range(6):
            d = r.depth[0, n]
            expected = np.isfinite(d) & (d < 0.99 * 80.0) & ~r.pair.sky[0, n]
            assert int((cloud["camera"] == n).sum()) == int(expected.sum()) > 0, n


def test_depth_only_forward_gives_the_full_forward_depth_without_the_pose_head():
    from pipeline.infer import predict_depth
    from semismd.model import ModelConfig, SemiSMD

    torch.manual_seed(0)
    model = SemiSMD(ModelConfig(**{k: v for k, v in SMALL_MODEL.items()})).eval()
    x = torch.rand(1, 2, 6, 3, 64, 96)
    K = torch.tensor([[60.0, 0, 47.5], [0, 60.0, 31.5], [0, 0, 1]]).expand(1, 2, 6, 3, 3).clone()
    E = torch.eye(4).expand(1, 6, 4, 4).clone()
    calls = []
    hook = model.pose.register_forward_hook(lambda *a: calls.append(1))
    with torch.no_grad():
        full = model(x, K, E)["depth"][0][:, 0, :, 0]
    assert calls == [1]
    fast = predict_depth(model, x, K, E)
    assert calls == [1]  # the pose network did not run
    assert torch.equal(full, fast)
    hook.remove()


def _image_folder(tmp_path: Path, world_size=(64, 96), with_prev=True) -> tuple[Path, object]:
    """Six PNG images + calibration.json from a synthetic frame (the README's format)."""
    from pipeline.sources.synthetic import SyntheticWorld

    world = SyntheticWorld(scenes=1, frames_per_scene=2, height=world_size[0], width=world_size[1], seed=1, split="val")
    pair = world.render(world.specs()[1]).pair
    folder = tmp_path / "frame"
    (folder / "prev").mkdir(parents=True)
    cams = []
    for n, name in enumerate(pair.cameras):
        cv2.imwrite(str(folder / f"{name}.png"), cv2.cvtColor(pair.images[0, n], cv2.COLOR_RGB2BGR))
        entry = {"name": name, "image": f"{name}.png", "K": pair.K[0, n].tolist(), "T_ego_cam": pair.E[n].tolist()}
        if with_prev:
            cv2.imwrite(str(folder / "prev" / f"{name}.png"), cv2.cvtColor(pair.images[1, n], cv2.COLOR_RGB2BGR))
            entry["prev_image"] = f"prev/{name}.png"
        cams.append(entry)
    (folder / "calibration.json").write_text(json.dumps({"dataset": "synthetic", "cameras": cams[::-1]}))
    return folder, pair


def test_infer_on_an_image_folder_and_its_bad_input(tmp_path):
    run = tmp_path / "runs" / "synthetic" / "r"
    write_checkpoint(run, "synthetic.yaml", {})
    folder, pair = _image_folder(tmp_path, world_size=(60, 90))  # not multiples of 32: resized for the network
    infer = _job("infer")
    out = tmp_path / "out"
    assert infer.main(["--run", str(run), "--images", str(folder), "--size", "64x96", "--out", str(out),
                       "--no-progress"]) == 0
    frame = out / "frame"
    d16 = cv2.imread(str(frame / "CAM_FRONT_depth16.png"), cv2.IMREAD_UNCHANGED)
    assert d16.shape == (60, 90)  # back at the input size
    assert (frame / "cloud.ply").is_file() and len(read_ply(frame / "cloud.ply")["x"]) > 100

    # bad input: exit 2, a message naming what is wrong, nothing written
    bad_out = tmp_path / "bad"
    cal = json.loads((folder / "calibration.json").read_text())
    cases = [
        ({**cal, "cameras": cal["cameras"][1:]}, "no entry for camera"),
        ({**cal, "cameras": [{**cal["cameras"][0], "K": [[1, 0], [0, 1]]}] + cal["cameras"][1:]}, "K: must be a finite 3x3"),
        ({**cal, "dataset": "ddad"}, "trained on 'synthetic'"),
        ({**cal, "cameras": [{**cal["cameras"][0], "image": "nope.png"}] + cal["cameras"][1:]}, "does not exist"),
    ]
    for doc, message in cases:
        (folder / "calibration.json").write_text(json.dumps(doc))
        rc = infer.main(["--run", str(run), "--images", str(folder), "--size", "64x96", "--out", str(bad_out),
                         "--no-progress"])
        assert rc == 2 and not bad_out.exists(), message
    (folder / "calibration.json").write_text(json.dumps(cal))
    assert infer.main(["--run", str(run), "--images", str(folder), "--out", str(bad_out)]) == 2  # 60x90: needs --size
    assert infer.main(["--run", str(tmp_path / "runs" / "synthetic" / "nope"), "--images", str(folder),
                       "--size", "64x96", "--out", str(bad_out)]) == 2
    assert not bad_out.exists()


def test_shards_root_with_split_reads_the_same_frames_as_the_split_folder(tmp_path, capsys):
    """``--shards ROOT --split val`` (jobs/evaluate.py's form) and ``--shards ROOT/val`` read the same
    frames; a split the root lacks, or --split without --shards, is refused (exit 2, nothing written)."""
    from pipeline.sources.synthetic import SyntheticWorld
    from pipeline.writer import write_shards

    world = SyntheticWorld(scenes=1, frames_per_scene=2, height=64, width=96, seed=3, split="val")
    write_shards(world, tmp_path / "s" / "val", samples_per_shard=1, progress=False)
    keys = sorted(world.render(s).pair.key for s in world.specs())  # the world's own keys
    run = tmp_path / "runs" / "synthetic" / "r"
    write_checkpoint(run, "synthetic.yaml", {})
    common = ["--run", str(run), "--no-cloud", "--num-workers", "0", "--no-progress"]
    for name, shards in (("folder", ["--shards", str(tmp_path / "s" / "val")]),
                         ("root", ["--shards", str(tmp_path / "s"), "--split", "val"]),
                         ("root-default", ["--shards", str(tmp_path / "s")])):  # the run's data.val_split
        out = tmp_path / name
        assert _job("infer").main([*common, *shards, "--out", str(out)]) == 0, name
        assert sorted(p.name for p in out.iterdir() if p.is_dir()) == keys, name
    capsys.readouterr()
    for bad, message in ((["--shards", str(tmp_path / "s"), "--split", "train"], "no shard set"),
                         (["--images", str(tmp_path / "s"), "--split", "val"], "--split goes with --shards")):
        out = tmp_path / "bad"
        assert _job("infer").main([*common, *bad, "--out", str(out)]) == 2, bad
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
        assert not out.exists()


def test_a_labelled_mosaic_names_its_cameras_and_rows_and_keeps_the_pictures():
    """With camera names the mosaic gains a header (one name per column) and a left margin (one name
    per row) around exactly the unlabelled picture; each colour bar writes its top value and unit
    under its right end."""
    from pipeline.vis import depth_colorbar, depth_mosaic, error_colorbar

    rng = np.random.default_rng(0)
    n, h, w = 6, 64, 96
    images = rng.random((n, 3, h, w)).astype(np.float32)
    pred = rng.uniform(1.0, 80.0, (n, h, w)).astype(np.float32)
    gt = np.where(rng.random((n, h, w)) < 0.1, pred + 1.0, 0.0).astype(np.float32)
    plain = depth_mosaic(images, pred, gt, 0.1, 80.0)
    names = list(CAMERA_RINGS["nuscenes"])
    labelled = depth_mosaic(images, pred, gt, 0.1, 80.0, cameras=names)
    top, left = labelled.shape[0] - plain.shape[0], labelled.shape[1] - plain.shape[1]
    assert top > 8 and left > 20
    assert np.array_equal(labelled[top:, left:], plain)  # the pictures themselves unchanged
    header, margin = labelled[:top, left:], labelled[top:, :left]
    for c in range(n):  # every column has its name written above it (dark text on white)
        assert (header[:, c * w:(c + 1) * w] < 128).any(), names[c]
    row_starts = [0, h, 2 * h + depth_colorbar(n * w, 0.1, 80.0).shape[0]]  # image, depth, error rows
    for r0 in row_starts:
        assert (margin[r0:r0 + h] < 128).any(), r0
    with pytest.raises(ValueError, match="5 camera names for 6 cameras"):
        depth_mosaic(images, pred, gt, 0.1, 80.0, cameras=names[:5])
    # the bars' top value: text under the right end of the ramp, where the bar's top colour is
    for bar in (depth_colorbar(600, 0.1, 80.0), error_colorbar(600, 5.0)):
        band = int(np.argmax((bar == 255).all(axis=(1, 2))))  # first all-white row: below the colour band
        assert (bar[band + 3:, -40:] < 100).any()
