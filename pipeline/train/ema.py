"""An exponential moving average of the weights (``train.ema_decay``), for evaluation and export.

One run's validation figures swing from one evaluation to the next (issue 18: 0.1-0.5 in a
camera's AbsRel between evaluations a few minutes apart); the average of the recent weights is
the usual remedy (Polyak averaging; timm's ``ModelEmaV3``, TensorFlow's
``ExponentialMovingAverage``).  Training never reads it: the optimizer steps the raw weights, and
the average follows them after every applied step::

    d_n  = min(decay, (1 + n) / (10 + n))      n = updates before this one (TensorFlow's num_updates)
    ema <- d_n * ema + (1 - d_n) * w           every trainable parameter and floating-point buffer

The warm-up term keeps the start from being dominated by the initial weights (d_0 = 0.1).
Frozen weights (MobileSAM, a frozen encoder) and integer buffers (BatchNorm's
``num_batches_tracked``) are not averaged: the live model's are used.

Where it goes: the checkpoint holds it as ``ema.safetensors`` (fp32, the network's state-dict
names) and its update count in ``train_state.json`` (``ema_updates``), so a resume continues it
exactly.  The in-loop evaluation evaluates it (``WeightAverage.applied``), as do
``jobs/evaluate.py``, ``jobs/infer.py`` and ``jobs/export_model.py`` by default
(``pipeline.export.load_model(weights="auto")``): the figures logged during training are those of
the weights a user ships.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path

import torch

EMA_FILE = "ema.safetensors"


def ema_decay_at(decay: float, updates: int) -> float:
    """The decay of update number ``updates`` (0-based): ``min(decay, (1 + n) / (10 + n))``."""
    return min(decay, (1.0 + updates) / (10.0 + updates))


def averaged_names(model: torch.nn.Module) -> list[str]:
    """The state-dict names the average covers: trainable parameters and floating-point buffers,
    in ``state_dict`` order."""
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    buffers = {n for n, b in model.named_buffers() if b.is_floating_point()}
    return [n for n in model.state_dict(keep_vars=True) if n in trainable or n in buffers]


class WeightAverage:
    """The moving average of ``model``'s weights (``model``: the plain module, not a DDP or DeepSpeed
    wrapper; the same on every rank, since every rank's weights are).  ``shadow``: name -> fp32
    tensor on the model's device; ``updates``: how many optimizer steps it has followed."""

    def __init__(self, model: torch.nn.Module, decay: float):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"WeightAverage: decay must be in (0, 1), got {decay}")
        self.decay = float(decay)
        self.names = averaged_names(model)
        buffers = {n for n, _ in model.named_buffers()}
        self.buffer_names = [n for n in self.names if n in buffers]  # BatchNorm's statistics: rank-local under DDP
        live = model.state_dict(keep_vars=True)
        self.shadow = {n: live[n].detach().float().clone() for n in self.names}
        self.updates = 0

    def _live(self, model: torch.nn.Module) -> list[torch.Tensor]:
        live = model.state_dict(keep_vars=True)
        return [live[n].detach() for n in self.names]

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        """Follow one optimizer step of ``model`` (call after each applied step, never after a skipped one)."""
        d = ema_decay_at(self.decay, self.updates)
        shadow = list(self.shadow.values())
        live = [t.float() for t in self._live(model)]  # a no-op for fp32 weights; bf16 ones are widened
        torch._foreach_lerp_(shadow, live, 1.0 - d)
        self.updates += 1

    @contextlib.contextmanager
    def applied(self, model: torch.nn.Module):
        """``model`` holds the average inside the block (for an evaluation), its own weights again after it,
        bit for bit, however the block ends."""
        live = self._live(model)
        saved = [t.clone() for t in live]
        with torch.no_grad():
            for t, n in zip(live, self.names):
                t.copy_(self.shadow[n])
        try:
            yield model
        finally:
            with torch.no_grad():
                for t, s in zip(live, saved):
                    t.copy_(s)

    def save(self, path: str | os.PathLike) -> None:
        """Write the average to ``path`` (safetensors, CPU, contiguous; the decay in its metadata)."""
        from safetensors.torch import save_file

        tensors = {n: t.detach().cpu().contiguous() for n, t in self.shadow.items()}
        save_file(tensors, str(path), metadata={"decay": repr(self.decay), "updates": str(self.updates)})

    def load(self, path: str | os.PathLike, updates: int) -> None:
        """Take the average saved at ``path`` after ``updates`` updates.  ``ValueError`` naming the file
        when its tensors are not this model's (names or shapes)."""
        from safetensors.torch import load_file

        path = Path(path)
        state = load_file(str(path))
        missing, unexpected = sorted(set(self.names) - set(state)), sorted(set(state) - set(self.names))
        if missing or unexpected:
            raise ValueError(f"{str(path)!r}: the weight average does not fit this network: missing "
                             f"{missing[:4]}, unexpected {unexpected[:4]}")
        for n, t in self.shadow.items():
            if state[n].shape != t.shape:
                raise ValueError(f"{str(path)!r}: {n} has shape {tuple(state[n].shape)}, the network's is "
                                 f"{tuple(t.shape)}")
            t.copy_(state[n])
        self.updates = int(updates)
