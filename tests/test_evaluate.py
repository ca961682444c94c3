"""The evaluation path (pipeline/train/evaluate.py) and jobs/evaluate.py, jobs/export_model.py.

Independent references: the metric formulas written out in numpy here (depth caps, GT clipped at
80 m), the closed-form result of flip post-processing for a model whose output depends only on
the column, the manifest's own key order (fixed mosaics), mlflow's client reading back what was
logged, and one process against two real gloo processes under ``accelerate launch``.
"""
from __future__ import annotations

import importlib.util
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from synthetic_shards import build_shards

from pipeline.train.config import load_config
from pipeline.train.evaluate import EvalSpec, evaluate, flip_post_process
from processes import child_env, free_port, run_launch

REPO = Path(__file__).resolve().parents[1]
H, W = 64, 96
CAMS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")


def _job(name):
    spec = importlib.util.spec_from_file_location(f"job_{name}", REPO / "jobs" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class OneProcess:
    """The part of ``accelerate.Accelerator`` that ``evaluate`` uses, for one process."""

    device = torch.device("cpu")
    is_main_process = True
    num_processes = 1


class ColumnModel(torch.nn.Module):
    """depth = a + b * column index (whatever the image), pose = identity: a closed-form prediction."""

    def __init__(self, a=5.0, b=0.5):
        super().__init__()
        self.a, self.b = a, b

    def forward(self, images, K, E, with_pose=True, ego_body=None):
        B, G, N, _, h, w = images.shape
        u = torch.arange(w, dtype=torch.float32)
        d = (self.a + self.b * u).expand(B, G, N, 1, h, w).clone()
        return {"depth": [d], "T_src_tgt": torch.eye(4).expand(B, 4, 4).clone()}


class ImageModel(torch.nn.Module):
    """depth = 2 + 150 * (mean RGB of the pixel): a prediction a reference can recompute from the batch."""

    def forward(self, images, K, E, with_pose=True, ego_body=None):
        d = 2.0 + 150.0 * images.mean(dim=3, keepdim=True)
        return {"depth": [d], "T_src_tgt": torch.eye(4).expand(images.shape[0], 4, 4).clone()}


class ListLoader:
    def __init__(self, batches, num_samples):
        self.batches, self.num_samples = batches, num_samples

    def __iter__(self):
        return iter(self.batches)

    def __len__(self):
        return len(self.batches)


def _batches(n_batches=3, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(n_batches):
        gt = torch.rand(B, 2, 6, 1, H, W, generator=g) * 230.0  # metres, beyond both caps
        gt[torch.rand(gt.shape, generator=g) < 0.8] = 0.0       # sparse, like LiDAR
        T = torch.eye(4).expand(B, 2, 4, 4).clone()
        T[:, 1, 0, 3] = 1.0
        out.append({"images": torch.rand(B, 2, 6, 3, H, W, generator=g), "K": torch.eye(3).expand(B, 2, 6, 3, 3).clone(),
                    "E": torch.eye(4).expand(B, 6, 4, 4).clone(), "T_world_ego": T, "depth": gt,
                    "depth_range": torch.tensor([[0.1, 200.0]] * B), "has_depth": torch.ones(B, dtype=torch.bool),
                    "key": [f"s{i}-{b}" for b in range(B)]})
    return out


def reference(batches, cap: float, min_depth: float = 0.1) -> dict:
    """numpy: per image on GT clipped to (min_depth, cap) (larger returns removed), pred clamped to
    [min_depth, cap]; mean over images per camera; 'all' = mean of the camera means."""
    per_cam = {c: [] for c in CAMS}
    for b in batches:
        pred = (2.0 + 150.0 * b["images"][:, 0].mean(dim=2)).numpy().astype(np.float64)  # [B,N,H,W]
        gt = b["depth"][:, 0, :, 0].numpy().astype(np.float64)
        gt = np.where(gt < cap, gt, 0.0)  # the separate evaluation: GT clipped at the cap
        for i in range(gt.shape[0]):
            for n, c in enumerate(CAMS):
                m = gt[i, n] > min_depth
                g, p = gt[i, n][m], np.clip(pred[i, n][m], min_depth, cap)
                th = np.maximum(g / p, p / g)
                per_cam[c].append([np.mean(np.abs(g - p) / g), np.mean((g - p) ** 2 / g), np.sqrt(np.mean((g - p) ** 2)),
                                   np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2)), np.mean(th < 1.25),
                                   np.mean(th < 1.25 ** 2), np.mean(th < 1.25 ** 3)])
    means = {c: np.mean(v, axis=0) for c, v in per_cam.items()}
    means["all"] = np.mean([means[c] for c in CAMS], axis=0)
    return means


def test_two_caps_in_one_pass_equal_separate_numpy_evaluations():
    batches = _batches()
    res = evaluate(ImageModel(), ListLoader(batches, 6), OneProcess(), EvalSpec(CAMS, max_depths=(200.0, 80.0)))
    assert res.complete and res.samples == 6
    m = res.metrics
    names = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
    for prefix, cap in (("val", 200.0), ("val_80m", 80.0)):
        ref = reference(batches, cap)
        for cam in CAMS + ("all",):
            got = [m[f"{prefix}/{cam}/{k}"] for k in names]
            np.testing.assert_allclose(got, ref[cam], rtol=1e-6, atol=1e-6, err_msg=f"{prefix}/{cam}")
        assert m[f"{prefix}/max_depth_m"] == cap
    assert not np.isclose(m["val/all/rmse"], m["val_80m/all/rmse"])  # the caps really differ on this data
    assert m["val/pose/trans_err_m"] == pytest.approx(1.0)  # identity predicted, 1 m of odometry
    assert not any(k.startswith("val_80m/pose") for k in m)  # pose once, under the first prefix


def test_fewer_samples_than_the_manifests_is_a_partial_evaluation_with_its_own_names():
    from pipeline.train.evaluate import PartialEvaluationError, check_complete

    res = evaluate(ImageModel(), ListLoader(_batches(n_batches=2), 8), OneProcess(), EvalSpec(CAMS, max_depths=(200.0, 80.0)))
    assert not res.complete and (res.samples, res.expected_samples) == (4, 8)
    keys = set(res.metrics)
    assert keys and not any(k.startswith("val/") or k.startswith("val_80m/") for k in keys)
    assert "val_partial/all/abs_rel" in keys and "val_partial_80m/all/abs_rel" in keys
    assert "4 of the 8 samples" in res.partial_message() and "PARTIAL" in res.summary()
    with pytest.raises(PartialEvaluationError, match="eval.allow_partial"):
        check_complete(res, allow_partial=False)
    check_complete(res, allow_partial=True)


def test_flip_post_processing_blends_the_mirrored_pass_as_surrounddepth():
    """ColumnModel predicts d(u) = 5 + u/2 for every image, so the mirrored pass, mirrored back,
    predicts d(W-1-u): the fused inverse depth is known in closed form."""
    batches = _batches(n_batches=1, B=1)
    direct = evaluate(ColumnModel(), ListLoader(batches, 1), OneProcess(), EvalSpec(CAMS, max_depths=(200.0,)))
    from pipeline.train.evaluate import predict

    d, _ = predict(ColumnModel(), batches[0], flip=True)
    u = np.arange(W, dtype=np.float64)
    inv, inv_back = 1 / (5 + 0.5 * u), 1 / (5 + 0.5 * (W - 1 - u))
    x = np.linspace(0, 1, W)
    left = 1 - np.clip(20 * (x - 0.05), 0, 1)  # Monodepth2 / SurroundDepth's edge ramp
    right = left[::-1]
    fused = right * inv + left * inv_back + (1 - left - right) * 0.5 * (inv + inv_back)
    np.testing.assert_allclose(d[0, 0, 0, 0].numpy(), 1 / fused, rtol=1e-5)
    assert fused[0] == pytest.approx(inv_back[0]) and fused[-1] == pytest.approx(inv[-1])  # edges: one pass each
    flipped = evaluate(ColumnModel(), ListLoader(batches, 1), OneProcess(),
                       EvalSpec(CAMS, max_depths=(200.0,), flip=True))
    assert flipped.metrics["val/all/abs_rel"] != direct.metrics["val/all/abs_rel"]
    assert torch.allclose(flip_post_process(torch.ones(3, W), torch.ones(3, W)), torch.ones(3, W))


def test_predict_gives_the_model_the_ego_body_and_asks_no_motion_of_the_mirrored_pass():
    """The batch's ``occ`` (the ego body, DDAD) reaches the model (the direct alignment must not read
    those pixels), and the mirrored pass, whose motion is not used, is run without the pose (the
    alignment would cost a second time for nothing).  Catches the mask dropped on the way."""
    from pipeline.train.evaluate import predict

    seen = []

    class Spy(ColumnModel):
        def forward(self, images, K, E, with_pose=True, ego_body=None):
            seen.append((with_pose, ego_body))
            return super().forward(images, K, E)

    batch = dict(_batches(n_batches=1, B=1)[0])
    batch["occ"] = torch.zeros(1, len(CAMS), 1, H, W)
    batch["occ"][..., -3:, :] = 1
    predict(Spy(), batch, flip=True)
    assert len(seen) == 2 and seen[0][0] is True and seen[0][1] is batch["occ"]
    assert seen[1][0] is False


def test_mosaics_show_the_same_fixed_samples_whatever_the_worker_interleaving(tmp_path):
    """Two shards of two samples: two workers deliver a, c, b, d; one worker a, b, c, d.  The
    mosaics must be of the manifest's first keys either way (they were of the first batches seen)."""
    from pipeline.loader import LoaderConfig, build_loader
    from pipeline.writer import read_manifest

    val = build_shards(tmp_path, "val", 2, 2, 2)
    first = [k for e in read_manifest(val)["shards"] for k in e["keys"]][:2]
    for workers in (1, 2):
        loader = build_loader(LoaderConfig(shards=str(val), batch_size=1, num_workers=workers, train=False))
        res = evaluate(ImageModel(), loader, OneProcess(), EvalSpec(CAMS, num_vis=2), step=7,
                       vis_dir=tmp_path / f"vis{workers}")
        assert sorted(p.stem for p in res.vis) == sorted(first), workers
        assert not res.vis_missing
        for p in res.vis:
            assert p.parent == tmp_path / f"vis{workers}" / "step-00000007" and p.is_file()


# ----------------------------------------------------------------------------- the job, on a trained run


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny run trained 2 steps with caps [80, 20], evaluated in the loop at its end (step 2),
    three validation shards of one sample (an odd number: two ranks get 2 and 1)."""
    from pipeline.train import trainer as tr

    root = tmp_path_factory.mktemp("evaljob")
    shards = root / "shards"
    build_shards(shards, "train", 1, 2, 1, limit=1)
    build_shards(shards, "val", 1, 3, 1)
    uri = f"sqlite:///{root / 'mlflow.db'}"
    old = os.environ.get("MLFLOW_TRACKING_URI")
    os.environ["MLFLOW_TRACKING_URI"] = uri
    torch.set_num_threads(1)
    try:
        cfg = load_config(REPO / "jobs/configs/synthetic.yaml", {
            "run": "a", "runs_dir": str(root / "runs"),
            "data": {"shards": str(shards), "num_workers": 0, "val_num_workers": 0, "shuffle_buffer": 0},
            "model": {"use_sam": False}, "loss": {"use_semantic": False},
            "train": {"epochs": 2, "log_every": 1, "progress_bar": False},
            "schedule": {"warmup_epochs": 0},
            "eval": {"every_steps": 0, "at_end": True, "num_vis": 1, "max_depths": [80, 20]},
            "checkpoint": {"every_steps": 0}, "tracking": {"experiment": "evaljob"}})
        res = tr.run(cfg)
    finally:
        if old is None:
            os.environ.pop("MLFLOW_TRACKING_URI", None)
        else:
            os.environ["MLFLOW_TRACKING_URI"] = old
    assert res.status == "FINISHED" and res.step == 2
    return {"root": root, "shards": shards, "uri": uri, "run_dir": res.run_dir, "run_id": res.mlflow_run_id,
            "cfg": cfg}


@pytest.fixture(autouse=True)
def _env(monkeypatch):
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    torch.set_num_threads(1)


def _client(uri):
    from mlflow import MlflowClient

    return MlflowClient(tracking_uri=uri)


def test_evaluate_job_equals_the_in_loop_evaluation_and_is_linked_to_its_run(trained, tmp_path):
    in_loop = json.loads((trained["run_dir"] / "eval" / "step-00000002.json").read_text())
    out = tmp_path / "job"
    rc = _job("evaluate").main(["--run", str(trained["run_dir"]), "--shards", str(trained["shards"]),
                                "--out", str(out), "--num-workers", "0", "--no-progress"])
    assert rc == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["metrics"] == in_loop["metrics"]  # the same numbers, bit for bit (same path, same weights)
    assert "val_20m/all/abs_rel" in doc["metrics"] and doc["complete"] and doc["samples"] == 3
    assert (out / "metrics.md").read_text().startswith("# Evaluation of step-00000002")
    assert len(list((out / "vis").rglob("*.png"))) == 1

    # MLflow: an evaluation run nested under the training run; the training run lists it
    client = _client(trained["uri"])
    eval_id = doc["mlflow"]["evaluation_run_id"]
    ev = client.get_run(eval_id)
    assert ev.data.tags["semismd.kind"] == "evaluation" and ev.info.status == "FINISHED"
    assert ev.data.tags["semismd.evaluates"] == trained["run_id"] == ev.data.tags["mlflow.parentRunId"]
    for k, v in in_loop["metrics"].items():
        if v is not None:
            assert ev.data.metrics[k] == pytest.approx(v, rel=1e-12), k
    train = client.get_run(trained["run_id"])
    assert eval_id in train.data.tags["semismd.evaluations"].split(",")
    listed = [a.path for a in client.list_artifacts(trained["run_id"], "evaluations")]
    assert f"evaluations/{eval_id}.json" in listed
    found = client.search_runs([train.info.experiment_id], f"tags.`semismd.evaluates` = '{trained['run_id']}'")
    assert eval_id in [r.info.run_id for r in found]


@pytest.mark.slow  # an accelerate launch of two processes: CI's slow tier
def test_evaluate_job_under_two_processes_equals_one(trained, tmp_path):
    one = tmp_path / "one"
    assert _job("evaluate").main(["--run", str(trained["run_dir"]), "--shards", str(trained["shards"]),
                                  "--out", str(one), "--num-workers", "0", "--no-mlflow", "--no-progress"]) == 0
    two = tmp_path / "two"
    env = child_env()
    cmd = [str(Path(sys.executable).parent / "accelerate"), "launch", "--config_file",
           str(REPO / "jobs/configs/accelerate/cpu_2proc.yaml"), "--main_process_port", str(free_port()),
           str(REPO / "jobs" / "evaluate.py"), "--run", str(trained["run_dir"]), "--shards", str(trained["shards"]),
           "--out", str(two), "--num-workers", "0", "--no-mlflow", "--no-progress"]
    rc = run_launch(cmd, tmp_path, env, tmp_path / "launcher.log", deadline_s=600)  # against a hang
    # judged by what rank 0 wrote (TOOLCHAIN.md: a few 2-process runs abort at exit after their work)
    if not (two / "metrics.json").is_file():
        pytest.fail(f"no report (rc {rc}; None: ended at the deadline):\n{(tmp_path / 'launcher.log').read_text()[-8000:]}")
    a, b = (json.loads((d / "metrics.json").read_text()) for d in (one, two))
    assert b["world_size"] == 2 and a["world_size"] == 1
    assert b["samples"] == a["samples"] == 3  # 2 + 1 across the ranks, each once
    assert b["metrics"] == a["metrics"]


def test_partial_validation_fails_the_final_evaluation_unless_allowed(trained, tmp_path, monkeypatch):
    """13.7: a validation shard missing.  Training: the run ends FAILED with exit 2 (after its
    final checkpoint), metrics under val_partial/ only, the run tagged.  The job: the same, unless
    --allow-partial."""
    from pipeline.train import trainer as tr

    shards = tmp_path / "shards"
    shutil.copytree(trained["shards"], shards)
    (shards / "val" / "shard-000001.tar").unlink()
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    argv = ["--shards", str(shards), "--run", "p", "--runs_dir", str(tmp_path / "runs"), "--data.num_workers", "0",
            "--data.val_num_workers", "0", "--model.use_sam", "false", "--loss.use_semantic", "false",
            "--train.epochs", "1", "--eval.every_steps", "0", "--checkpoint.every_steps", "0",
            "--train.progress_bar", "false", "--schedule.warmup_epochs", "0", "--tracking.experiment", "partial"]
    rc = tr.job_main(argv, recipe=REPO / "jobs/configs/synthetic.yaml", shard_command=lambda s, p: "build")
    assert rc == 2
    client = _client(uri)
    [run] = client.search_runs([client.get_experiment_by_name("partial").experiment_id])
    assert run.info.status == "FAILED"
    assert "2 of the 3 samples" in run.data.tags["semismd.partial_evaluation"]
    assert "val_partial/all/abs_rel" in run.data.metrics
    assert not any(k.startswith("val/") for k in run.data.metrics)
    assert (tmp_path / "runs" / "synthetic" / "p" / "checkpoints" / "step-00000001" / "COMPLETE").is_file()

    job = _job("evaluate")
    base = ["--run", str(trained["run_dir"]), "--shards", str(shards), "--num-workers", "0", "--no-progress",
            "--tracking-uri", trained["uri"]]
    assert job.main(base + ["--out", str(tmp_path / "e1")]) == 2
    doc = json.loads((tmp_path / "e1" / "metrics.json").read_text())
    assert not doc["complete"] and not any(k.startswith("val/") for k in doc["metrics"])
    ev = _client(trained["uri"]).get_run(doc["mlflow"]["evaluation_run_id"])
    assert ev.info.status == "FAILED" and "semismd.partial_evaluation" in ev.data.tags
    assert job.main(base + ["--out", str(tmp_path / "e2"), "--allow-partial"]) == 0


def test_export_is_loaded_like_its_checkpoint_and_refuses_damage(trained, tmp_path):
    from safetensors.torch import load_file

    from pipeline.export import ModelSourceError, load_model

    exp = tmp_path / "export"
    assert _job("export_model").main(["--run", str(trained["run_dir"]), "--out", str(exp)]) == 0
    assert sorted(p.name for p in exp.iterdir()) == ["config.yaml", "export.json", "model.safetensors"]
    ckpt = trained["run_dir"] / "checkpoints" / "step-00000002"
    a, b = load_model(checkpoint=exp), load_model(checkpoint=ckpt)
    assert a.step == b.step == 2 and a.mlflow_run_id == trained["run_id"] and a.cfg == b.cfg
    sa, sb = a.model.state_dict(), load_file(str(ckpt / "model.safetensors"))  # accelerate's own file
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not any("optimizer" in p.name for p in exp.iterdir())
    out = tmp_path / "ev"
    assert _job("evaluate").main(["--checkpoint", str(exp), "--shards", str(trained["shards"]), "--out", str(out),
                                  "--num-workers", "0", "--no-mlflow", "--no-progress"]) == 0
    in_loop = json.loads((trained["run_dir"] / "eval" / "step-00000002.json").read_text())
    assert json.loads((out / "metrics.json").read_text())["metrics"] == in_loop["metrics"]
    assert _job("export_model").main(["--run", str(trained["run_dir"]), "--out", str(exp)]) == 2  # not empty
    damaged = tmp_path / "damaged"
    shutil.copytree(exp, damaged)
    raw = bytearray((damaged / "model.safetensors").read_bytes())
    raw[-10] ^= 0xFF
    (damaged / "model.safetensors").write_bytes(bytes(raw))
    with pytest.raises(ModelSourceError, match="damaged"):
        load_model(checkpoint=damaged)


def test_evaluate_job_bad_input_exits_2_and_writes_nothing(trained, tmp_path, capsys, monkeypatch):
    job = _job("evaluate")
    run_dir, shards = trained["run_dir"], trained["shards"]
    client = _client(trained["uri"])
    exp_id = client.get_run(trained["run_id"]).info.experiment_id
    n_runs = len(client.search_runs([exp_id]))
    before = sorted(p.name for p in (run_dir / "eval").iterdir())

    broken = tmp_path / "runs" / "synthetic" / "broken"  # killed during its first save
    (broken / "checkpoints" / "step-00000004").mkdir(parents=True)
    (broken / "checkpoints" / ".tmp-step-00000008").mkdir()
    wrong = tmp_path / "wrong"  # the same weights, configs that do not match the shards
    ck = run_dir / "checkpoints" / "step-00000002"
    for name, edit in (("dataset", ("dataset: synthetic", "dataset: nuscenes")),
                       ("depth", ("max_depth: 80.0", "max_depth: 200.0"))):
        shutil.copytree(ck, wrong / name)
        cfgf = wrong / name / "config.yaml"
        assert edit[0] in cfgf.read_text()
        cfgf.write_text(cfgf.read_text().replace(edit[0], edit[1], 1))
    cases = [
        (["--run", str(tmp_path / "runs" / "synthetic" / "nope")], "no such run folder"),
        (["--run", str(broken)], "no complete checkpoint"),
        (["--checkpoint", str(broken / "checkpoints" / "step-00000004")], "is not complete"),
        (["--checkpoint", str(wrong / "dataset")], "hold dataset 'synthetic'"),
        (["--checkpoint", str(wrong / "depth")], "model.max_depth=200"),
        (["--run", str(run_dir), "--shards", str(shards / "train"), "--split", "val"], "built for split 'train'"),
        (["--run", str(run_dir), "--shards", str(tmp_path / "none")], "no shard set"),
        (["--run", str(run_dir), "--max-depth", "0.05"], "must exceed min_depth"),
        (["--run", str(run_dir), "--tracking-uri", f"sqlite:///{tmp_path / 'typo.db'}"], "does not exist"),
    ]
    for extra, message in cases:
        argv = ["--shards", str(shards), "--num-workers", "0", "--no-progress", *extra]
        if "--shards" in extra:
            i = argv.index("--shards")
            del argv[i:i + 2]
        assert job.main(argv) == 2, message
        err = capsys.readouterr().err
        assert message in err, (message, err)
    # the camera ring: shards whose samples list the cameras in another order than the model's dataset
    from pipeline.schema import CAMERA_RINGS
    from pipeline.train.evaluate import ShardMismatchError, check_shards

    monkeypatch.setitem(CAMERA_RINGS, "synthetic", CAMERA_RINGS["synthetic"][::-1])
    with pytest.raises(ShardMismatchError, match="ring"):
        check_shards(trained["cfg"], shards / "val", "val")
    monkeypatch.undo()
    assert sorted(p.name for p in (run_dir / "eval").iterdir()) == before
    assert not any(p.name.startswith(".tmp-") for p in (run_dir / "eval").iterdir())
    assert len(client.search_runs([exp_id])) == n_runs
    assert not (tmp_path / "typo.db").exists()


class ScaledOracle(torch.nn.Module):
    """depth = scale x the target frame's ground truth (which the batches encode in the images: 2 + 150 x
    mean RGB); pose = the batches' known odometry.  Closed-form metrics: AbsRel = |scale - 1|, RMSE log =
    |log scale|, δ<1.25 = 1 for scale < 1.25, pose errors 0."""

    def __init__(self, scale: float, T: torch.Tensor):
        super().__init__()
        self.scale, self.T = scale, T

    def forward(self, images, K, E, with_pose=True, ego_body=None):
        d = self.scale * (2.0 + 150.0 * images.mean(dim=3, keepdim=True))
        return {"depth": [d], "T_src_tgt": self.T.expand(images.shape[0], 4, 4).clone()}


def test_an_oracle_at_a_known_scale_and_the_true_pose_scores_the_closed_form():
    """Catches: the source frame's depth evaluated against the target's LiDAR (the frames' images differ,
    so the ratio is no longer the scale), LiDAR of the wrong frame, an inverted odometry ground truth
    (inv(T0) T1 instead of inv(T1) T0: the oracle's pose error would be twice the motion), a scale
    error in the metric formulas."""
    from semismd.geometry import pose_vec_to_mat

    T_src_tgt = pose_vec_to_mat(torch.tensor([[0.0, 0.0, 0.05]]), torch.tensor([[1.3, -0.2, 0.0]]))[0].double()
    batches = _batches(n_batches=2, B=2, seed=3)
    for b in batches:
        B = b["images"].shape[0]
        gt = 2.0 + 150.0 * b["images"].mean(dim=3, keepdim=True)  # [B,2,N,1,H,W], both frames' own truth
        sparse = torch.rand(gt.shape, generator=torch.Generator().manual_seed(1)) < 0.2
        b["depth"] = torch.where(sparse, gt, torch.zeros_like(gt))
        T0 = pose_vec_to_mat(torch.tensor([[0.0, 0.0, 0.3]] * B), torch.tensor([[5.0, 2.0, 0.0]] * B)).double()
        b["T_world_ego"] = torch.stack([T0, T0 @ torch.linalg.inv(T_src_tgt)], dim=1)  # inv(T1) @ T0 = T_src_tgt
    for scale in (1.0, 1.1, 0.85):
        res = evaluate(ScaledOracle(scale, T_src_tgt.float()), ListLoader(batches, 4), OneProcess(),
                       EvalSpec(CAMS, max_depths=(200.0,)))
        m = res.metrics
        for cam in CAMS + ("all",):
            assert m[f"val/{cam}/abs_rel"] == pytest.approx(abs(scale - 1), abs=1e-6), (scale, cam)
            assert m[f"val/{cam}/rmse_log"] == pytest.approx(abs(np.log(scale)), abs=1e-5), (scale, cam)
            assert m[f"val/{cam}/a1"] == 1.0
        assert m["val/pose/trans_err_m"] == pytest.approx(0.0, abs=1e-6)
        assert m["val/pose/rot_err_deg"] == pytest.approx(0.0, abs=1e-3)
