"""Warm-up + cosine learning-rate schedule (pipeline/train/schedule.py)."""
import math

import pytest
import torch

from pipeline.train.schedule import WarmupCosine, build_schedule, set_lr


def test_paper_recipe_values_at_chosen_steps():
    # 100 epochs of 10 steps, 5 warm-up epochs = 50 warm-up steps, 950 decay steps.
    s = build_schedule(1e-4, steps_per_epoch=10, epochs=100, warmup_epochs=5)
    assert (s.total_steps, s.warmup_steps) == (1000, 50)
    assert s(0) == pytest.approx(1e-4 / 50, rel=1e-12)          # first step: 1/50 of the lr
    assert s(24) == pytest.approx(1e-4 * 25 / 50, rel=1e-12)     # linear
    assert s(49) == pytest.approx(1e-4, rel=1e-12)               # last warm-up step reaches lr
    assert s(50) == pytest.approx(1e-4, rel=1e-12)               # decay starts at lr
    assert s(50 + 475) == pytest.approx(0.5e-4, rel=1e-12)       # half-way through the cosine
    assert s(999) == pytest.approx(1e-4 * 0.5 * (1 + math.cos(math.pi * 949 / 950)), rel=1e-12)
    assert s(999) < 1e-9 and s(5000) == s(1000)                  # past the end: the final value
    # monotone: up during warm-up, down after
    vals = [s(i) for i in range(1000)]
    assert all(a < b for a, b in zip(vals[:49], vals[1:50]))
    assert all(a >= b for a, b in zip(vals[50:-1], vals[51:]))


def test_decay_matches_torch_cosine_annealing():
    """The decay phase equals torch's CosineAnnealingLR (an independent implementation), min ratio included."""
    s = WarmupCosine(base_lr=2e-4, total_steps=130, warmup_steps=30, min_lr_ratio=0.1)
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.SGD([p], lr=2e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=100, eta_min=2e-5)
    for t in range(100):
        assert s(30 + t) == pytest.approx(opt.param_groups[0]["lr"], rel=1e-9), t
        opt.step()
        sched.step()


def test_warmup_start_ratio_and_no_warmup():
    s = WarmupCosine(base_lr=1.0, total_steps=20, warmup_steps=10, start_ratio=0.5)
    assert s(0) == pytest.approx(0.5 + 0.5 / 10)
    assert s(9) == pytest.approx(1.0)
    s0 = WarmupCosine(base_lr=1.0, total_steps=20, warmup_steps=0)
    assert s0(0) == 1.0 and s0(10) == pytest.approx(0.5)


def test_warmup_floor_in_steps():
    """schedule.warmup_min_steps: a short warm-up (a quarter of 16 steps = 4) is lengthened to the floor
    (32), capped at the run's length (20 steps in all), and a warm-up of 0 stays 0 (no warm-up asked)."""
    s = build_schedule(1.0, steps_per_epoch=16, epochs=10, warmup_epochs=0.25, warmup_min_steps=32)
    assert s.warmup_steps == 32 and s(0) == pytest.approx(1 / 32) and s(31) == pytest.approx(1.0)
    assert build_schedule(1.0, 16, 10, 0.25).warmup_steps == 4                       # no floor: a quarter
    assert build_schedule(1.0, 16, 10, 5, warmup_min_steps=32).warmup_steps == 80     # above the floor: as asked
    assert build_schedule(1.0, 10, 2, 0.5, warmup_min_steps=32).warmup_steps == 20    # capped at the total
    assert build_schedule(1.0, 16, 10, 0, warmup_min_steps=32).warmup_steps == 0      # none asked: none
    with pytest.raises(ValueError, match="warmup_min_steps"):
        build_schedule(1.0, 16, 10, 0.25, warmup_min_steps=-1)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="warmup_steps"):
        WarmupCosine(base_lr=1.0, total_steps=10, warmup_steps=11)
    with pytest.raises(ValueError, match="step"):
        WarmupCosine(base_lr=1.0, total_steps=10, warmup_steps=1)(-1)
    with pytest.raises(ValueError, match="steps_per_epoch"):
        build_schedule(1e-4, steps_per_epoch=0, epochs=1, warmup_epochs=0)


def test_set_lr_writes_every_group():
    a, b = torch.nn.Parameter(torch.zeros(1)), torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.Adam([{"params": [a]}, {"params": [b], "lr": 5.0}], lr=1.0)
    set_lr(opt, 0.25)
    assert [g["lr"] for g in opt.param_groups] == [0.25, 0.25]
