"""Small synthetic shard sets for the tests that train or evaluate (the synthetic world at 64x96)."""
from __future__ import annotations

from pathlib import Path

H, W = 64, 96


def build_shards(root: Path, split: str, scenes: int, frames: int, per_shard: int, limit: int = 0) -> Path:
    """``root/split``: the seed-0 synthetic world of ``scenes`` x ``frames`` pairs (the first ``limit``
    of them when given), ``per_shard`` samples to a shard.  Returns the folder."""
    from pipeline.sources.synthetic import SyntheticWorld
    from pipeline.writer import write_shards

    class Limited(SyntheticWorld):
        def specs(self):
            return super().specs()[:limit] if limit else super().specs()

    write_shards(Limited(scenes=scenes, frames_per_scene=frames, height=H, width=W, seed=0, split=split),
                 root / split, samples_per_shard=per_shard, progress=False)
    return root / split
