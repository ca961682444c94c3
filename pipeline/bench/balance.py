"""How much the loss balance's multipliers swing from step to step (issue 18.3).

Trains the synthetic recipe's model with the full loss on rendered training pairs, once per
``balance_momentum``, from the same initial weights on the same batches, and records every step's
multipliers ``weight/<loss>`` (``lambda_i |L_d| / |L_i|``).  Reported per momentum: the median, the
5th-95th percentile range and the ratio of the largest to the smallest multiplier of each term over
the steps, and the mean step-to-step change relative to the median.
"""
from __future__ import annotations

import numpy as np
import torch

from pipeline.bench.pose_alone import render_pairs
from pipeline.loader import collate
from semismd.losses import LOSS_NAMES, LossConfig, SemiSMDLoss
from semismd.model import ModelConfig, SemiSMD


def measure(model_cfg: dict, momenta=(0.0, 0.9, 0.99), steps: int = 60, batch_size: int = 1, lr: float = 5e-4,
            height: int = 64, width: int = 96, scenes: int = 4, frames: int = 8, seed: int = 0, log=print) -> dict:
    pairs = render_pairs(scenes, frames, height, width, seed, "train")
    order = np.random.default_rng(seed).choice(len(pairs), size=(steps, batch_size))
    out = {}
    for m in momenta:
        torch.manual_seed(seed)
        model = SemiSMD(ModelConfig(**model_cfg)).train()
        opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=lr)
        loss_fn = SemiSMDLoss(LossConfig(balance_momentum=m))
        rows = []
        for idx in order:
            batch = collate([pairs[i] for i in idx])
            outputs = model(batch["images"], batch["K"], batch["E"])
            total, terms = loss_fn(outputs, batch, model.sam_features)
            opt.zero_grad(set_to_none=True)
            total.backward()
            opt.step()
            rows.append({k: float(terms[f"weight/{k}"]) for k in LOSS_NAMES if f"weight/{k}" in terms})
        stats = {}
        for k in rows[0]:
            v = np.array([r[k] for r in rows])
            med = float(np.median(v))
            stats[k] = {"median": med, "p5": float(np.percentile(v, 5)), "p95": float(np.percentile(v, 95)),
                        "max_over_min": float(v.max() / max(v.min(), 1e-12)),
                        "step_change": float(np.mean(np.abs(np.diff(v))) / max(med, 1e-12))}
        out[str(m)] = {"stats": stats, "per_step": rows}
        log(f"momentum {m}: " + "; ".join(f"{k} median {s['median']:.2f} [{s['p5']:.2f}, {s['p95']:.2f}] "
                                          f"max/min {s['max_over_min']:.1f} step change {s['step_change']:.2f}"
                                          for k, s in stats.items() if k != "depth"))
    return out
