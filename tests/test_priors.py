"""World-model priors (pipeline/priors.py) with tiny random-initialised checkpoints built here, on real images.

Independent references: the checkpoint's own image processor + network run by
hand with an OpenCV resize (the prior), a classifier bias that forces one class
everywhere (the sky label taken from id2label, not a hard-coded id).
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from pipeline.priors import PriorCheckpointError, SourceWithPriors, WorldModelPriors
from pipeline.schema import decode_sample, encode_sample
from shared_data import needs, require

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
DDAD_ROOT = REAL / "ddad_dgp"
CITYSCAPES = ["road", "sidewalk", "building", "wall", "fence", "pole", "traffic light", "traffic sign", "vegetation",
              "terrain", "sky", "person", "rider", "car", "truck", "bus", "train", "motorcycle", "bicycle"]


def save_tiny_depth_anything(path: Path) -> Path:
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, DPTImageProcessorPil

    torch.manual_seed(0)
    backbone = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                            patch_size=14, image_size=518, out_features=["stage1", "stage2", "stage3", "stage4"],
                            reshape_hidden_states=False)
    cfg = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 32, 32],
                              fusion_hidden_size=16, head_hidden_size=8)
    DepthAnythingForDepthEstimation(cfg).save_pretrained(path)
    # Depth Anything V2's processor settings, at a small size to keep the test fast.
    DPTImageProcessorPil(size={"height": 140, "width": 140}, keep_aspect_ratio=True, ensure_multiple_of=14,
                         resample=3, image_mean=[0.485, 0.456, 0.406],
                         image_std=[0.229, 0.224, 0.225]).save_pretrained(path)
    return path


def save_tiny_segformer(path: Path, labels=CITYSCAPES, force: str | None = None) -> Path:
    """Tiny SegFormer; ``force='<label>'`` biases the classifier so that label wins at every pixel."""
    from transformers import SegformerConfig, SegformerForSemanticSegmentation, SegformerImageProcessorPil

    torch.manual_seed(0)
    cfg = SegformerConfig(num_encoder_blocks=4, depths=[1, 1, 1, 1], sr_ratios=[8, 4, 2, 1],
                          hidden_sizes=[8, 16, 24, 32], num_attention_heads=[1, 1, 1, 1], decoder_hidden_size=16,
                          num_labels=len(labels), id2label=dict(enumerate(labels)),
                          label2id={n: i for i, n in enumerate(labels)})
    model = SegformerForSemanticSegmentation(cfg)
    if force is not None:
        with torch.no_grad():
            model.decode_head.classifier.bias.fill_(-100.0)
            model.decode_head.classifier.bias[labels.index(force)] = 100.0
    model.save_pretrained(path)
    SegformerImageProcessorPil(size={"height": 64, "width": 64}).save_pretrained(path)
    return path


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Tiny networks: threads only add contention on a shared CPU."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    base = tmp_path_factory.mktemp("ckpt")
    return save_tiny_depth_anything(base / "da"), save_tiny_segformer(base / "sf")


@pytest.fixture(scope="module")
def real_images():
    """Four real DDAD camera images [4,96,160,3] uint8 RGB."""
    require(DDAD_ROOT)
    files = sorted((DDAD_ROOT / "scene_02" / "rgb").glob("CAMERA_0[1-6]/*.jpg"))[:4]
    imgs = [cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB) for f in files]
    return np.stack([cv2.resize(im[:1084], (160, 96), interpolation=cv2.INTER_AREA) for im in imgs])


def test_prior_matches_the_checkpoint_run_by_hand(checkpoints, real_images):
    da, sf = checkpoints
    priors = WorldModelPriors(str(da), str(sf), device="cpu", batch_size=3)  # 4 images: batches of 3 and 1
    prior, sky = priors(real_images)
    assert prior.shape == (4, 96, 160) and prior.dtype == np.float32
    assert sky.shape == (4, 96, 160) and sky.dtype == bool
    np.testing.assert_allclose(prior.reshape(4, -1).min(1), 0.0, atol=1e-6)
    np.testing.assert_allclose(prior.reshape(4, -1).max(1), 1.0, atol=1e-6)

    from transformers import AutoImageProcessor, AutoModelForDepthEstimation
    proc = AutoImageProcessor.from_pretrained(str(da), local_files_only=True)
    net = AutoModelForDepthEstimation.from_pretrained(str(da), local_files_only=True).eval()
    for i in range(4):
        with torch.no_grad():
            out = net(**proc(images=real_images[i], return_tensors="pt")).predicted_depth[0].numpy()
        ref = cv2.resize(out, (160, 96), interpolation=cv2.INTER_LINEAR)
        ref = (ref - ref.min()) / (ref.max() - ref.min())
        assert np.abs(ref - prior[i]).max() < 1e-3, i


def test_batch_size_does_not_change_results(checkpoints, real_images):
    da, sf = checkpoints
    p1, s1 = WorldModelPriors(str(da), str(sf), device="cpu", batch_size=1)(real_images)
    p4, s4 = WorldModelPriors(str(da), str(sf), device="cpu", batch_size=4)(real_images)
    np.testing.assert_allclose(p1, p4, atol=1e-4)
    assert (s1 == s4).mean() > 0.999


def test_sky_id_comes_from_id2label(tmp_path, checkpoints, real_images):
    da, _ = checkpoints
    labels = ["road", "car", "building", "sky", "person"]  # sky is id 3 here, not Cityscapes' 10
    sky_everywhere = save_tiny_segformer(tmp_path / "sky", labels=labels, force="sky")
    road_everywhere = save_tiny_segformer(tmp_path / "road", labels=labels, force="road")
    assert WorldModelPriors(str(da), str(sky_everywhere), device="cpu").sky_id == 3
    assert WorldModelPriors(str(da), str(sky_everywhere), device="cpu")(real_images[:2])[1].all()
    assert not WorldModelPriors(str(da), str(road_everywhere), device="cpu")(real_images[:2])[1].any()


def test_bad_checkpoints_fail_before_any_work(tmp_path, checkpoints):
    da, sf = checkpoints
    with pytest.raises(PriorCheckpointError, match="--depth-model .*nowhere.*not a directory"):
        WorldModelPriors(str(tmp_path / "nowhere"), str(sf))
    with pytest.raises(PriorCheckpointError, match="model_type is 'segformer', --depth-model needs 'depth_anything'"):
        WorldModelPriors(str(sf), str(da))
    no_proc = tmp_path / "no_proc"
    shutil.copytree(sf, no_proc)
    os.remove(no_proc / "preprocessor_config.json")
    with pytest.raises(PriorCheckpointError, match="preprocessor_config.json"):
        WorldModelPriors(str(da), str(no_proc))
    no_weights = tmp_path / "no_weights"
    shutil.copytree(da, no_weights)
    os.remove(no_weights / "model.safetensors")
    with pytest.raises(PriorCheckpointError, match="no weights file"):
        WorldModelPriors(str(no_weights), str(sf))
    no_sky = tmp_path / "no_sky"
    shutil.copytree(sf, no_sky)
    cfg = json.loads((no_sky / "config.json").read_text())
    cfg["id2label"] = {str(i): n for i, n in enumerate(CITYSCAPES) if n != "sky"}
    (no_sky / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(PriorCheckpointError, match="'sky'"):
        WorldModelPriors(str(da), str(no_sky))


@needs(DDAD_ROOT)
def test_source_with_priors_round_trips_through_the_shard_contract(checkpoints):
    from pipeline.sources.ddad import DDADSource

    da, sf = checkpoints
    src = SourceWithPriors(DDADSource(str(DDAD_ROOT), scenes=["scene_02"], image_size=(56, 100)),
                           WorldModelPriors(str(da), str(sf), device="cpu"))
    assert (src.name, src.version) == ("ddad", src.source.version)
    pair = src.build(src.specs()[0])
    assert pair.prior.shape == (2, 6, 56, 100) and pair.sky.shape == (2, 6, 56, 100)
    back = decode_sample(encode_sample(pair))
    np.testing.assert_allclose(back.prior, pair.prior, atol=1 / 65535 + 1e-7)
    assert np.array_equal(back.sky, pair.sky)


def build_shards_main(argv: list[str]) -> int:
    import importlib.util

    spec = importlib.util.spec_from_file_location("build_shards", Path(__file__).resolve().parents[1] / "jobs"
                                                  / "build_shards.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main(argv)


@needs(DDAD_ROOT)
def test_command_line_with_priors_writes_shards_the_loader_reads(checkpoints, tmp_path):
    from pipeline.loader import LoaderConfig, build_loader
    from pipeline.writer import read_manifest, verify

    da, sf = checkpoints
    out = tmp_path / "out"
    rc = build_shards_main(["ddad", "--dataroot", str(DDAD_ROOT), "--scenes", "scene_02", "--out", str(out),
                            "--height", "64", "--width", "96", "--priors", "--depth-model", str(da),
                            "--sky-model", str(sf), "--device", "cpu", "--no-progress"])
    assert rc == 0 and verify(out).ok
    assert read_manifest(out)["build_args"]["priors"] == {"depth_model": str(da), "sky_model": str(sf)}
    batch = next(iter(build_loader(LoaderConfig(shards=str(out), batch_size=1, num_workers=0, train=False))))
    assert bool(batch["has_prior"][0]) and bool(batch["has_sky"][0])
    prior = batch["prior"][0].reshape(12, -1)
    assert float(prior.min(1).values.max()) < 1e-4 and float(prior.max(1).values.min()) > 1 - 1e-4


@needs(DDAD_ROOT)
def test_command_line_refuses_a_bad_checkpoint_before_any_work(checkpoints, tmp_path, capsys):
    da, _ = checkpoints
    out = tmp_path / "out"
    rc = build_shards_main(["ddad", "--dataroot", str(DDAD_ROOT), "--scenes", "scene_02", "--out", str(out),
                            "--priors", "--depth-model", str(da), "--sky-model", str(da), "--no-progress"])
    assert rc == 2 and "--sky-model needs 'segformer'" in capsys.readouterr().err
    assert not out.exists()
    rc = build_shards_main(["ddad", "--dataroot", str(DDAD_ROOT), "--scenes", "scene_02", "--out", str(out),
                            "--priors", "--depth-model", str(da), "--no-progress"])
    assert rc == 2 and "--sky-model: no checkpoint directory given" in capsys.readouterr().err
