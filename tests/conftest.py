"""Shared fixtures.

``synthetic_shards``: a tiny shard set of the synthetic world, built once per test session
(2 scenes x 3 frames at 64x96, 2 samples per shard -> 3 shards, 6 samples; seed 0, split train;
the full 32-beam LiDAR).
``synthetic_world_small``: the SyntheticWorld it was built from (render() gives the exact ground truth).
Tests marked ``cuda`` are skipped, with the reason, where torch sees no CUDA device.
"""
from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.sources.synthetic import SyntheticWorld
from pipeline.writer import write_shards

# The full 32-beam LiDAR (not the default one scaled to the image): dense returns at this small size, so the
# tests of the schema, writer and loader handle thousands of LiDAR pixels.
SMALL_WORLD = dict(scenes=2, frames_per_scene=3, height=64, width=96, seed=0, split="train", lidar_beams=32,
                   lidar_azimuth_steps=1024)
SMALL_SAMPLES_PER_SHARD = 2


def _numprocesses_on_command_line(args) -> bool:
    """Whether the command line (not addopts) sets xdist's worker count: -n N, -nN, --numprocesses[=N]."""
    return any(a in ("-n", "--numprocesses") or a.startswith("--numprocesses=")
               or (a.startswith("-n") and a[2:3].isalnum()) for a in map(str, args))


def pytest_configure(config):
    """The slow tier runs one test at a time: a ``-m`` that selects ``slow`` turns off addopts' two
    workers (``-n 2``) unless ``-n`` is given on the command line.  Two of its multi-process training
    runs side by side on two cores take twice as long each and can pass their timeouts.  (Runs
    before xdist's own ``pytest_configure``, which is ``trylast`` and starts the workers.)"""
    expr = config.option.markexpr or ""
    if "slow" not in expr or "not slow" in expr:
        return
    if _numprocesses_on_command_line(config.invocation_params.args):
        return
    if getattr(config.option, "numprocesses", None):
        config.option.numprocesses = 0
        config.option.dist = "no"
        config.option.tx = []


def pytest_collection_modifyitems(config, items):
    cuda_items = [item for item in items if "cuda" in item.keywords]
    if not cuda_items:
        return
    import torch

    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA GPU (run jobs/gpu_check.sh on a machine with one)")
    for item in cuda_items:
        item.add_marker(skip)


@pytest.fixture(scope="session")
def synthetic_world_small() -> SyntheticWorld:
    return SyntheticWorld(**SMALL_WORLD)


@pytest.fixture(scope="session")
def synthetic_shards(tmp_path_factory, synthetic_world_small) -> Path:
    """Directory of the tiny synthetic shard set (manifest.json + shard-00000{0,1,2}.tar). Treat as read-only."""
    out = tmp_path_factory.mktemp("synthetic_shards")
    write_shards(synthetic_world_small, out, samples_per_shard=SMALL_SAMPLES_PER_SHARD, workers=1, progress=False)
    return out
