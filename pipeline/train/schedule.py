"""Learning-rate schedule: linear warm-up then cosine decay, per optimizer step.

The paper: 100 epochs, the first 5 of them warm-up, then cosine decay.  Both
phases are evaluated per optimizer step (not per epoch), so the lr is a pure
function of the step and a resumed run needs no scheduler state.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class WarmupCosine:
    """lr(step) for step = 0 .. total_steps - 1 (the step about to be taken).

    Warm-up (step < warmup_steps): linear from ``base_lr * start_ratio`` at the
    first step towards ``base_lr``: ``lr = base * (r + (1 - r) * (step + 1) / warmup_steps)``
    so the last warm-up step uses exactly ``base_lr``.
    Decay (step >= warmup_steps): ``lr = base * (m + (1 - m) * (1 + cos(pi * p)) / 2)``
    with ``p = (step - warmup_steps) / (total_steps - warmup_steps)``, so the first
    decay step is ``base_lr`` and the curve approaches ``base * m`` at the end.
    Steps past ``total_steps`` keep the final value.
    """

    base_lr: float
    total_steps: int
    warmup_steps: int
    min_lr_ratio: float = 0.0
    start_ratio: float = 0.0

    def __post_init__(self):
        if self.total_steps < 1:
            raise ValueError(f"WarmupCosine: total_steps must be >= 1, got {self.total_steps}")
        if not 0 <= self.warmup_steps <= self.total_steps:
            raise ValueError(f"WarmupCosine: warmup_steps must be in [0, total_steps={self.total_steps}], got {self.warmup_steps}")
        if self.base_lr <= 0:
            raise ValueError(f"WarmupCosine: base_lr must be > 0, got {self.base_lr}")

    def __call__(self, step: int) -> float:
        if step < 0:
            raise ValueError(f"WarmupCosine: step must be >= 0, got {step}")
        if step < self.warmup_steps:
            r = self.start_ratio
            return self.base_lr * (r + (1.0 - r) * (step + 1) / self.warmup_steps)
        decay_steps = self.total_steps - self.warmup_steps
        if decay_steps <= 0:
            return self.base_lr
        p = min(1.0, (step - self.warmup_steps) / decay_steps)
        m = self.min_lr_ratio
        return self.base_lr * (m + (1.0 - m) * 0.5 * (1.0 + math.cos(math.pi * p)))


def build_schedule(base_lr: float, steps_per_epoch: int, epochs: int, warmup_epochs: float,
                   min_lr_ratio: float = 0.0, start_ratio: float = 0.0,
                   warmup_min_steps: int = 0) -> WarmupCosine:
    """The paper's schedule in steps: ``epochs * steps_per_epoch`` steps, ``round(warmup_epochs * steps_per_epoch)`` of warm-up.

    ``warmup_min_steps``: a warm-up (``warmup_epochs > 0``) lasts at least this many steps, so a
    small dataset's fraction of an epoch still warms up (``warmup_epochs = 0`` keeps no warm-up).
    Both are capped at the run's ``total`` steps.
    """
    if steps_per_epoch < 1:
        raise ValueError(f"build_schedule: steps_per_epoch must be >= 1, got {steps_per_epoch}")
    if warmup_min_steps < 0:
        raise ValueError(f"build_schedule: warmup_min_steps must be >= 0, got {warmup_min_steps}")
    total = epochs * steps_per_epoch
    warmup = int(round(warmup_epochs * steps_per_epoch))
    if warmup_epochs > 0:
        warmup = max(warmup, warmup_min_steps)
    warmup = min(total, warmup)
    return WarmupCosine(base_lr=base_lr, total_steps=total, warmup_steps=warmup,
                        min_lr_ratio=min_lr_ratio, start_ratio=start_ratio)


def set_lr(optimizer, lr: float) -> None:
    """Write ``lr`` into every param group (works for torch, accelerate and DeepSpeed optimizers)."""
    for group in optimizer.param_groups:
        group["lr"] = lr
