"""The weight average (train.ema_decay, pipeline/train/ema.py): its recurrence, its place in the
checkpoint (exact resume), and that every evaluation and export uses it while training never does."""
import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from synthetic_shards import build_shards
from safetensors.torch import load_file

from pipeline.train import trainer as tr
from pipeline.train.config import ConfigError, load_config
from pipeline.train.ema import WeightAverage

REPO = Path(__file__).resolve().parents[1]
DECAY = 0.15  # with the warm-up min(decay, (1+n)/(10+n)): d = 0.1, 0.15, 0.15, ... (the cap shows from n = 1)


def _job(name):
    spec = importlib.util.spec_from_file_location(f"job_{name}", REPO / "jobs" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def _d(n: int) -> float:
    """TensorFlow's ExponentialMovingAverage decay with num_updates, written out independently."""
    return DECAY if DECAY < (1 + n) / (10 + n) else (1 + n) / (10 + n)


# ----------------------------------------------------------------------------- the average alone


class _Tiny(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(3, 2)
        self.bn = torch.nn.BatchNorm1d(2)
        self.frozen = torch.nn.Parameter(torch.ones(2), requires_grad=False)


def test_the_average_is_the_closed_form_recurrence_over_trainable_weights_and_float_buffers():
    """ema_{n+1} = d_n ema_n + (1 - d_n) w_{n+1} in numpy, five updates.  Bugs caught: d and 1 - d swapped,
    the warm-up left out (d = decay from the start), frozen weights or BatchNorm's counter averaged,
    the running statistics left out."""
    torch.manual_seed(0)
    m = _Tiny()
    ema = WeightAverage(m, DECAY)
    assert set(ema.shadow) == {"lin.weight", "lin.bias", "bn.weight", "bn.bias", "bn.running_mean", "bn.running_var"}
    want = {k: v.detach().double().numpy().copy() for k, v in m.state_dict().items() if k in ema.shadow}
    for n in range(5):
        with torch.no_grad():
            for p in m.parameters():
                if p.requires_grad:
                    p.add_(torch.randn_like(p))
            m.bn.running_mean.add_(torch.randn(2))
            m.bn.running_var.mul_(1.5)
        ema.update(m)
        now = {k: v.detach().double().numpy() for k, v in m.state_dict().items()}
        for k in want:
            want[k] = _d(n) * want[k] + (1 - _d(n)) * now[k]
    assert ema.updates == 5
    for k, v in want.items():
        np.testing.assert_allclose(ema.shadow[k].double().numpy(), v, rtol=1e-6, atol=1e-6, err_msg=k)


def test_applied_holds_the_average_inside_and_restores_the_weights_bit_for_bit_however_it_ends():
    """Bugs caught: the average never copied in (evaluation sees the raw weights), or not copied back
    (training continues from the average), or left in place when the evaluation raises."""
    torch.manual_seed(1)
    m = _Tiny()
    ema = WeightAverage(m, DECAY)
    with torch.no_grad():
        m.lin.weight.add_(1.0)
    before = {k: v.clone() for k, v in m.state_dict().items()}
    with ema.applied(m):
        assert torch.equal(m.lin.weight, ema.shadow["lin.weight"]) and not torch.equal(m.lin.weight, before["lin.weight"])
    assert all(torch.equal(v, before[k]) for k, v in m.state_dict().items())
    with pytest.raises(RuntimeError, match="evaluation failed"):
        with ema.applied(m):
            raise RuntimeError("evaluation failed")
    assert all(torch.equal(v, before[k]) for k, v in m.state_dict().items())


@pytest.mark.parametrize("over,key", [({"train": {"ema_decay": 1.0}}, "train.ema_decay"),
                                      ({"train": {"ema_decay": -0.1}}, "train.ema_decay"),
                                      ({"eval": {"raw_weights_too": True}}, "eval.raw_weights_too")])
def test_a_weight_average_the_config_cannot_have_is_refused_by_name(over, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(REPO / "jobs/configs/synthetic.yaml", over).validate()


# ----------------------------------------------------------------------------- in training


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    """3 training samples in 2 shards, 2 validation samples."""
    root = tmp_path_factory.mktemp("ema-shards")
    build_shards(root, "train", 2, 2, 2, limit=3)
    build_shards(root, "val", 1, 2, 1)
    return root


@pytest.fixture(autouse=True)
def _env(monkeypatch):
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
    torch.set_num_threads(1)


def _cfg(root, shards, run, **over):
    base = {
        "run": run, "runs_dir": str(root / "runs"),
        "data": {"shards": str(shards), "num_workers": 0, "val_num_workers": 0, "shuffle_buffer": 0},
        "model": {"use_sam": False}, "loss": {"use_semantic": False}, "optim": {"lr": 1e-3},
        "schedule": {"warmup_epochs": 0, "min_lr_ratio": 1.0},
        "train": {"epochs": 1, "log_every": 1, "progress_bar": False, "ema_decay": DECAY},
        "eval": {"every_steps": 0, "at_end": False, "num_vis": 0},
        "checkpoint": {"every_steps": 0, "keep_last": 10},
        "tracking": {"enabled": False},
    }
    for section, vals in over.items():
        base.setdefault(section, {}).update(vals)
    return load_config(REPO / "jobs/configs/synthetic.yaml", base)


@pytest.fixture(scope="module")
def ema_run(shards, tmp_path_factory):
    """Three steps with the average, a checkpoint after each, an evaluation after each (the average's
    and the raw weights'), and the same three steps without the average or any evaluation."""
    root = tmp_path_factory.mktemp("ema-runs")
    torch.set_num_threads(1)
    a = tr.run(_cfg(root, shards, "ema", checkpoint={"every_steps": 1},
                    eval={"every_steps": 1, "at_end": True, "raw_weights_too": True}))
    plain = tr.run(_cfg(root, shards, "plain", train={"ema_decay": 0.0}))
    assert a.step == plain.step == 3
    return {"root": root, "ema": a, "plain": plain}


def _averaged(cfg) -> set[str]:
    from semismd.model import SemiSMD

    m = SemiSMD(cfg.model)
    return ({n for n, p in m.named_parameters() if p.requires_grad}
            | {n for n, b in m.named_buffers() if b.is_floating_point()}) & set(m.state_dict())  # persistent ones


def test_training_keeps_the_average_of_the_weights_after_each_applied_step(ema_run):
    """The checkpoint's ema.safetensors equals the recurrence over the raw weights the checkpoints of steps
    0 (the seeded initialisation), 1, 2 and 3 hold.  Bugs caught: the average updated before the optimizer
    step (it would average w_0..w_2), not at all, twice per step, or with another decay; a file the
    checkpoint's marker does not cover (damage would go unseen)."""
    from pipeline.train.checkpoint import read_marker
    from semismd.model import SemiSMD

    run_dir = ema_run["ema"].run_dir
    cfg = load_config(run_dir / "config.yaml")
    torch.manual_seed(cfg.train.seed)  # the trainer's initialisation
    w = {k: v.double() for k, v in SemiSMD(cfg.model).state_dict().items()}
    names = _averaged(cfg)
    want = {k: w[k] for k in names}
    for n, step in enumerate((1, 2, 3)):
        ckpt = run_dir / "checkpoints" / f"step-{step:08d}"
        raw = {k.removeprefix("module."): v.double() for k, v in load_file(str(ckpt / "model.safetensors")).items()}
        want = {k: _d(n) * want[k] + (1 - _d(n)) * raw[k] for k in names}
        got = load_file(str(ckpt / "ema.safetensors"))
        assert set(got) == names
        for k in names:
            torch.testing.assert_close(got[k].double(), want[k], rtol=1e-5, atol=1e-6, msg=f"step {step} {k}")
        assert json.loads((ckpt / "train_state.json").read_text())["ema_updates"] == step
        assert "ema.safetensors" in read_marker(ckpt)["files"]


def test_neither_the_average_nor_the_evaluations_change_what_is_trained(ema_run):
    """Three evaluations of the average (copied into the network and back) in the middle of training, and
    the average's updates, leave the trained weights those of a run with neither.  Bug caught: the
    raw weights not restored after an evaluation (training would go on from the average)."""
    assert ema_run["ema"].param_digest == ema_run["plain"].param_digest
    assert ema_run["ema"].losses == ema_run["plain"].losses


def test_a_skipped_step_does_not_move_the_average(shards, tmp_path, monkeypatch):
    """Bug caught: the average following a step whose update was skipped (a non-finite loss)."""
    real = tr.SemiSMDLoss.__call__
    calls = {"n": 0}

    def fake(self, outputs, batch, sam_encoder=None, **kw):
        total, terms = real(self, outputs, batch, sam_encoder, **kw)
        calls["n"] += 1
        return (total * float("nan") if calls["n"] == 2 else total), terms

    monkeypatch.setattr(tr.SemiSMDLoss, "__call__", fake)
    res = tr.run(_cfg(tmp_path, shards, "skip"))
    assert res.step == 3 and res.nonfinite_skipped == 1
    ckpt = res.checkpoints[-1]
    assert json.loads((ckpt / "train_state.json").read_text())["ema_updates"] == 2


def test_a_resume_continues_the_average_exactly(shards, tmp_path, capsys):
    """Two steps, then a resume to three, hold the average an uninterrupted three-step run holds, bit for
    bit.  Bug caught: a resume that starts the average again from the checkpoint's raw weights, or
    restarts its warm-up count."""
    a = tr.run(_cfg(tmp_path, shards, "split", train={"max_steps": 2}))
    assert a.step == 2
    b = tr.run(_cfg(tmp_path, shards, "split", checkpoint={"resume": "auto"}))
    full = tr.run(_cfg(tmp_path, shards, "full"))
    assert b.step == full.step == 3 and b.param_digest == full.param_digest
    got, want = load_file(str(b.checkpoints[-1] / "ema.safetensors")), load_file(str(full.checkpoints[-1] / "ema.safetensors"))
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in got)
    assert json.loads((b.checkpoints[-1] / "train_state.json").read_text())["ema_updates"] == 3
    # a checkpoint without an average, resumed with one: started from its weights, said so
    c = tr.run(_cfg(tmp_path, shards, "late", train={"max_steps": 2, "ema_decay": 0.0}))
    capsys.readouterr()
    d = tr.run(_cfg(tmp_path, shards, "late", checkpoint={"resume": "auto"}))
    assert "holds no weight average" in capsys.readouterr().out
    assert c.step == 2 and json.loads((d.checkpoints[-1] / "train_state.json").read_text())["ema_updates"] == 1


def _evaluate(run_dir, shards, out, *extra):
    rc = _job("evaluate").main(["--run", str(run_dir), "--shards", str(shards), "--out", str(out),
                                "--num-workers", "0", "--no-mlflow", "--no-progress", *extra])
    assert rc == 0
    return json.loads((out / "metrics.json").read_text())


def test_every_evaluation_reads_the_average_and_the_raw_weights_only_when_asked(ema_run, shards, tmp_path):
    """The in-loop evaluation (the average copied into the network) equals jobs/evaluate.py's (the
    checkpoint's weights with the average's tensors in their place: another code path), and its
    raw_weights figures equal jobs/evaluate.py --weights raw; the two differ.  Bugs caught: the loop
    evaluating the raw weights under the average's name, the job ignoring the average, --weights raw
    ignored."""
    run_dir = ema_run["ema"].run_dir
    in_loop = json.loads((run_dir / "eval" / "step-00000003.json").read_text())
    assert in_loop["weights"] == "ema"
    avg = _evaluate(run_dir, shards, tmp_path / "auto")
    raw = _evaluate(run_dir, shards, tmp_path / "raw", "--weights", "raw")
    assert avg["model"]["weights"] == "ema" and raw["model"]["weights"] == "raw"
    assert avg["metrics"] == in_loop["metrics"]
    assert raw["metrics"] == in_loop["raw_weights"]
    # three steps leave the depth near its floor for both (AbsRel 0.98): the pose output tells them apart
    assert avg["metrics"]["val/pose/trans_err_m"] != raw["metrics"]["val/pose/trans_err_m"]
    assert math.isfinite(avg["metrics"]["val/pose/trans_err_m"])
    plain = _evaluate(ema_run["plain"].run_dir, shards, tmp_path / "plain")  # no average: its raw weights
    assert plain["model"]["weights"] == "raw" and plain["metrics"] == raw["metrics"]


def test_exports_hold_the_weights_asked_for_and_say_which(ema_run, tmp_path, capsys):
    """An export of a checkpoint with an average holds the average (the raw file's other tensors, e.g.
    BatchNorm's counters, as they are); --weights raw the checkpoint's own; each says which, and asking an
    export or a checkpoint for weights it does not hold is a named error (exit 2)."""
    from pipeline.export import ModelSourceError, load_model

    run_dir = ema_run["ema"].run_dir
    ckpt = run_dir / "checkpoints" / "step-00000003"
    raw_file = {k.removeprefix("module."): v for k, v in load_file(str(ckpt / "model.safetensors")).items()}
    avg_file = load_file(str(ckpt / "ema.safetensors"))
    export = _job("export_model")
    assert export.main(["--run", str(run_dir), "--out", str(tmp_path / "avg")]) == 0
    assert export.main(["--run", str(run_dir), "--out", str(tmp_path / "raw"), "--weights", "raw"]) == 0
    for name, src in (("avg", {**raw_file, **avg_file}), ("raw", raw_file)):
        got = load_file(str(tmp_path / name / "model.safetensors"))
        assert got.keys() == src.keys()
        assert all(torch.equal(got[k], src[k].to(got[k].dtype)) for k in got), name
    assert json.loads((tmp_path / "avg" / "export.json").read_text())["weights"] == "ema"
    assert json.loads((tmp_path / "raw" / "export.json").read_text())["weights"] == "raw"
    with pytest.raises(ModelSourceError, match="weight average"):
        load_model(checkpoint=tmp_path / "avg", weights="raw")
    capsys.readouterr()
    assert export.main(["--run", str(ema_run["plain"].run_dir), "--out", str(tmp_path / "none"),
                        "--weights", "ema"]) == 2
    assert "ema.safetensors" in capsys.readouterr().err and not (tmp_path / "none").exists()


def test_the_learning_benchmark_reads_both_weights_of_one_step_and_their_swing(ema_run):
    """The benchmark's points of a run with the average carry the raw weights' figures of the same
    evaluation (from its JSON's raw_weights), and its comparison rows are the closed forms of those
    series.  Bugs caught: the two read swapped, the swing taken over the wrong series or as a signed mean."""
    from pipeline.bench.learning import read_points, weight_average_rows

    run_dir = ema_run["ema"].run_dir
    pts = read_points(run_dir)
    assert [p["step"] for p in pts] == [1, 2, 3] and all(p["weights"] == "ema" for p in pts)
    for p in pts:
        doc = json.loads((run_dir / "eval" / f"step-{p['step']:08d}.json").read_text())
        assert p["dense_abs_rel"] == doc["metrics"]["val_dense/all/abs_rel"]
        assert p["raw"]["dense_abs_rel"] == doc["raw_weights"]["val_dense/all/abs_rel"]
        assert p["raw"]["trans_cm"] == pytest.approx(100 * doc["raw_weights"]["val/pose/trans_err_m"])
    fake = {"variants": {"v": {"points": [
        {"step": 0, "dense_abs_rel": 0.9, "raw": {"dense_abs_rel": 0.9}},
        {"step": 10, "dense_abs_rel": 0.5, "raw": {"dense_abs_rel": 0.6}},
        {"step": 20, "dense_abs_rel": 0.4, "raw": {"dense_abs_rel": 0.2}},
        {"step": 30, "dense_abs_rel": 0.3, "raw": {"dense_abs_rel": 0.5}}]}}}
    r = weight_average_rows(fake)["v"]
    assert r["evals"] == 3  # step 0 left out
    assert r["avg"]["swing"] == pytest.approx(0.1) and r["raw"]["swing"] == pytest.approx((0.4 + 0.3) / 2)
    assert r["avg"]["last3"] == pytest.approx(0.4) and r["raw"]["mean"] == pytest.approx(1.3 / 3)
    assert r["raw"]["end"] == 0.5
