"""What the shard writer needs from a dataset source."""
from __future__ import annotations

from typing import Any, Protocol

from pipeline.schema import FramePair


class ShardSource(Protocol):
    """A dataset as a list of cheap, picklable sample specs and a builder.

    The writer splits ``specs()`` into shards of a fixed size and calls
    ``build(spec)`` in worker processes, so a source must be picklable and
    ``build`` must be deterministic for a given spec.
    """

    name: str  # dataset name as in schema.CAMERA_RINGS ("synthetic", "nuscenes", "ddad")
    version: str  # dataset version recorded in the manifest (e.g. "v1.0-trainval")

    def specs(self) -> list[Any]:
        """One entry per frame pair, in a deterministic order."""
        ...

    def build(self, spec: Any) -> FramePair:
        """Load/render one frame pair at training resolution."""
        ...
