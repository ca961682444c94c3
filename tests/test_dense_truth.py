"""The exact dense depth of the synthetic world (issue 18): the optional ``dense`` member, its path
through shards and the loader, and the dense metrics of the evaluation beside the LiDAR ones.

Independent references: the world's own render (``SyntheticWorld.render().depth``, the ray-cast
z-depth the images were made from), quantised here in numpy to the member's 1/256 m steps; the
member's bytes parsed with the zstd library and numpy directly; metrics in closed form (an oracle at
a known scale scores AbsRel = |scale - 1|, the exact depth scores 0).
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline import schema
from pipeline.loader import LoaderConfig, batch_to_device, build_loader
from pipeline.schema import zstd
from pipeline.sources.synthetic import SyntheticWorld
from pipeline.train.evaluate import EvalSpec, evaluate
from pipeline.writer import read_manifest, rebuild_command, write_shards

REPO = Path(__file__).resolve().parents[1]
H, W = 64, 96
CAMS = schema.CAMERA_RINGS["synthetic"]


def quantised(depth: np.ndarray) -> np.ndarray:
    """numpy: the render's z-depth (inf = sky) in the member's steps: round(d * 256) / 256, 0 = sky/none."""
    d = np.where(np.isfinite(depth) & (depth <= 65535 / 256), depth, 0.0)
    return (np.round(d * 256.0) / 256.0).astype(np.float32)


@pytest.fixture(scope="module")
def world():
    return SyntheticWorld(1, 3, H, W, seed=5, split="val")


def test_validation_worlds_carry_the_exact_depth_and_training_worlds_do_not():
    """Catches the default flipped (training reading evaluation truth) or the flag ignored."""
    assert SyntheticWorld(1, 2, H, W, split="val").dense_depth
    assert SyntheticWorld(1, 2, H, W, split="test").dense_depth
    assert not SyntheticWorld(1, 2, H, W, split="train").dense_depth
    spec = SyntheticWorld(1, 2, H, W, split="train").specs()[0]
    assert SyntheticWorld(1, 2, H, W, split="train").build(spec).dense is None
    assert SyntheticWorld(1, 2, H, W, split="train", dense_depth=True).build(spec).dense is not None
    assert SyntheticWorld(1, 2, H, W, split="val", dense_depth=False).build(spec).dense is None


def test_the_member_holds_the_render_depth_in_its_documented_layout(world):
    """The bytes parsed by hand (zstd, then the low bytes then the high bytes of uint16 metres x 256)
    equal the render's depth, both frames, every camera.  Catches frames or cameras swapped, sky
    stored as a huge depth, the wrong scale, the byte planes in the other order."""
    spec = world.specs()[1]
    truth = world.render(spec).depth  # [G,N,H,W] metres, inf = sky
    raw = schema.encode_sample(world.build(spec))
    for g in range(2):
        for n in range(6):
            planes = np.frombuffer(zstd.decompress(raw[f"f{g}.{n}.dense.zst"]), np.uint8).reshape(2, H * W)
            q = (planes[0].astype(np.uint16) | (planes[1].astype(np.uint16) << 8)).reshape(H, W)
            np.testing.assert_array_equal(q.astype(np.float32) / 256.0, quantised(truth[g, n]), err_msg=f"f{g}.{n}")
    assert "dense" in json.loads(raw["json"])["members"]
    decoded = schema.decode_sample(raw)
    np.testing.assert_array_equal(decoded.dense, quantised(truth))
    # sky is 0 (= no truth), never inf or a huge number
    assert np.isfinite(decoded.dense).all() and (decoded.dense[~np.isfinite(truth)] == 0).all()


def test_a_flipped_byte_in_the_member_is_a_checksum_error(world):
    raw = schema.encode_sample(world.build(world.specs()[0]))
    b = bytearray(raw["f0.2.dense.zst"])
    b[len(b) // 2] ^= 0x10
    raw["f0.2.dense.zst"] = bytes(b)
    with pytest.raises(schema.ShardChecksumError, match="f0.2.dense.zst"):
        schema.decode_header(raw)


def test_the_loader_delivers_it_beside_the_lidar(world, tmp_path):
    """Shards -> the streaming loader's compact batch -> the float batch: ``dense`` [B,G,N,1,H,W] equals
    the render's depth; ``has_dense`` set.  Catches the kind dropped on the way or decoded with the
    prior's scale (/65535 instead of /256)."""
    write_shards(world, tmp_path / "val", samples_per_shard=3, progress=False)
    loader = build_loader(LoaderConfig(shards=str(tmp_path / "val"), batch_size=3, num_workers=0, train=False))
    (batch,) = list(loader)
    batch = batch_to_device(batch, "cpu")
    assert batch["has_dense"].all()
    by_key = {world.render(s).pair.key: world.render(s).depth for s in world.specs()}
    for b, key in enumerate(batch["key"]):
        np.testing.assert_array_equal(batch["dense"][b, :, :, 0].numpy(), quantised(by_key[key]))


def test_the_builder_flag_and_the_rebuild_command(tmp_path):
    """--no-dense-depth on a validation split leaves the member out; the manifest records the choice and the
    rebuild command repeats it (else a rebuilt set would differ)."""
    out = tmp_path / "val"
    subprocess.run([sys.executable, str(REPO / "jobs" / "build_shards.py"), "synthetic", "--split", "val",
                    "--scenes", "1", "--frames-per-scene", "2", "--height", "64", "--width", "96", "--out", str(out),
                    "--no-dense-depth", "--no-progress"], check=True, capture_output=True, cwd=REPO)
    manifest = read_manifest(out)
    assert manifest["build_args"]["dense_depth"] is False
    assert "--no-dense-depth" in rebuild_command(manifest, str(out))
    loader = build_loader(LoaderConfig(shards=str(out), batch_size=2, num_workers=0, train=False))
    assert not next(iter(loader))["has_dense"].any()


class OneProcess:
    device = torch.device("cpu")
    is_main_process = True
    num_processes = 1


class ListLoader:
    def __init__(self, batches):
        self.batches, self.num_samples = batches, sum(b["images"].shape[0] for b in batches)

    def __iter__(self):
        return iter(self.batches)

    def __len__(self):
        return len(self.batches)


class ScaledTruth(torch.nn.Module):
    """depth = scale x (2 + 150 x mean RGB): the batches below make that the target's exact dense depth."""

    def __init__(self, scale):
        super().__init__()
        self.scale = scale

    def forward(self, images, K, E, with_pose=True, ego_body=None):
        return {"depth": [self.scale * (2.0 + 150.0 * images.mean(dim=3, keepdim=True))],
                "T_src_tgt": torch.eye(4).expand(images.shape[0], 4, 4).clone()}


def _batches(with_dense: bool, B=2, n=2):
    g = torch.Generator().manual_seed(0)
    out = []
    for i in range(n):
        images = torch.rand(B, 2, 6, 3, H, W, generator=g)
        truth = 2.0 + 150.0 * images.mean(dim=3, keepdim=True)  # [B,2,N,1,H,W]
        sky = torch.rand(truth.shape, generator=g) < 0.3
        dense = torch.where(sky, torch.zeros_like(truth), truth)
        lidar = torch.where(torch.rand(truth.shape, generator=g) < 0.02, dense, torch.zeros_like(truth))
        # the LiDAR is off by 10 % here, so a mix-up of the two truths shows in the numbers
        b = {"images": images, "K": torch.eye(3).expand(B, 2, 6, 3, 3).clone(), "E": torch.eye(4).expand(B, 6, 4, 4).clone(),
             "T_world_ego": torch.eye(4).expand(B, 2, 4, 4).clone(), "depth": lidar * 1.1,
             "depth_range": torch.tensor([[0.1, 200.0]] * B), "has_depth": torch.ones(B, dtype=torch.bool),
             "key": [f"s{i}-{j}" for j in range(B)]}
        if with_dense:
            b["dense"], b["has_dense"] = dense, torch.ones(B, dtype=torch.bool)
        out.append(b)
    return out


@pytest.mark.parametrize("scale", [1.0, 0.85, 1.2])
def test_dense_metrics_score_the_closed_form_beside_the_lidar_ones(scale):
    """The exact depth as prediction scores dense AbsRel 0 and δ<1.25 = 1; at a known scale s (< 1.25 either way), AbsRel
    |s - 1| and RMSE log |log s|.  The LiDAR rows stay against the LiDAR (here 1.1 x the truth:
    AbsRel |s/1.1 - 1|).  Catches the dense metrics computed against the LiDAR, the source frame, or
    logged under the LiDAR names."""
    res = evaluate(ScaledTruth(scale), ListLoader(_batches(True)), OneProcess(), EvalSpec(CAMS, max_depths=(200.0,)))
    m = res.metrics
    for cam in CAMS + ("all",):
        assert m[f"val_dense/{cam}/abs_rel"] == pytest.approx(abs(scale - 1), abs=1e-5), cam
        assert m[f"val_dense/{cam}/rmse_log"] == pytest.approx(abs(np.log(scale)), abs=1e-5), cam
        assert m[f"val_dense/{cam}/a1"] == 1.0
        assert m[f"val/{cam}/abs_rel"] == pytest.approx(abs(scale / 1.1 - 1), abs=1e-5), cam
    assert m["val_dense/all/images"] == 4 * 6
    assert res.to_json()["dense_caps"][0]["prefix"] == "val_dense"
    assert "against the exact dense depth" in res.summary() and "val_dense" in res.to_markdown()


def test_without_the_member_there_are_no_dense_metrics():
    res = evaluate(ScaledTruth(1.0), ListLoader(_batches(False)), OneProcess(), EvalSpec(CAMS))
    assert not [k for k in res.metrics if k.startswith("val_dense")]
    assert res.dense == [] and res.to_json()["dense_caps"] == []
