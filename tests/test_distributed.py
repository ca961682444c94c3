"""Two CPU processes through ``accelerate launch --config_file jobs/configs/accelerate/cpu_2proc.yaml``
(gloo DDP; TOOLCHAIN.md: ``--cpu --num_processes 2`` would silently start one process).

One run in two launches: the first is stopped by a SIGTERM delivered to rank 1 only
(both ranks must stop at the same step, save it together and exit 143; none may hang),
the second resumes it with ``--resume auto``.  Checked: parameters identical across ranks,
ranks saw disjoint samples, the resumed launch draws the same batches the first one did,
an odd number of train shards does not hang, validation over an odd number of shards
(unequal batch counts per rank) counts every sample once, a single MLflow run exists in the
default sqlite store and holds each step once.  Judged by what the ranks wrote: about 4 in
100 two-process runs here abort at interpreter exit after all work is done (TOOLCHAIN.md),
so the exit code alone is not the verdict.
"""
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from processes import child_env, end_tree, free_port

REPO = Path(__file__).resolve().parents[1]

_SCRIPT = textwrap.dedent(r'''
    import json, os, signal, sys, time
    from pathlib import Path
    import torch
    torch.set_num_threads(1)
    from pipeline.train import trainer as tr
    from pipeline.train.config import load_config

    out = Path(sys.argv[1])
    keys = {}
    rank = int(os.environ.get("RANK", "0"))
    (out / f"pid{rank}.tmp").write_text(str(os.getpid()))  # for the test's clean-up
    os.replace(out / f"pid{rank}.tmp", out / f"pid{rank}")
    if os.environ.get("PARK_RANK") == str(rank):
        # park this rank inside its first loss until the test has sent it a signal
        marker = out / "parked"
        real_loss = tr.SemiSMDLoss.__call__
        calls = [0]

        def parked(self, outputs, batch, sam_encoder=None, **kw):
            if calls[0] == 0:
                (out / "parked.tmp").write_text(str(os.getpid()))
                os.replace(out / "parked.tmp", marker)  # whole, never empty, when the test sees it
                while not (out / "release").exists():
                    time.sleep(0.02)
            calls[0] += 1
            return real_loss(self, outputs, batch, sam_encoder, **kw)

        tr.SemiSMDLoss.__call__ = parked

    class Recording:
        """The real loader, recording which sample keys this rank's training batches held per epoch."""
        def __init__(self, inner):
            self.inner = inner
        def __len__(self):
            return len(self.inner)
        def __getattr__(self, name):
            return getattr(self.inner, name)
        def set_epoch(self, e):
            self.inner.set_epoch(e)
        def __iter__(self):
            for b in self.inner:
                keys.setdefault(str(self.inner.epoch), []).extend(b["key"])
                yield b

    real = tr.build_loader
    tr.build_loader = lambda cfg, rank=0, world_size=1: Recording(real(cfg, rank, world_size)) if cfg.train \
        else real(cfg, rank, world_size)
    cfg = load_config(sys.argv[2], sys.argv[3:])
    res = tr.run(cfg)
    # the launcher stops the other rank (SIGTERM) as soon as one exits non-zero: write first
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    import torch.distributed as dist
    rank = dist.get_rank() if dist.is_initialized() else 0
    (out / f"rank{rank}.json").write_text(json.dumps({
        "rank": rank, "world": dist.get_world_size() if dist.is_initialized() else 1,
        "digest": res.param_digest, "keys": keys, "step": res.step, "status": res.status,
        "run_id": res.mlflow_run_id, "uri": res.tracking_uri, "eval": res.eval_metrics, "losses": res.losses,
        "samples_seen": res.samples_seen, "steps_per_epoch": res.steps_per_epoch,
        "resumed_from": str(res.resumed_from) if res.resumed_from else None}))
    sys.exit(128 + res.signal if res.status == "KILLED" else 0)
''')


def _build(root: Path, split: str, samples: int) -> None:
    from pipeline.sources.synthetic import SyntheticWorld
    from pipeline.writer import write_shards

    class Limited(SyntheticWorld):
        def specs(self):
            return super().specs()[:samples]

    write_shards(Limited(scenes=3, frames_per_scene=2, height=64, width=96, seed=0, split=split), root / split,
                 samples_per_shard=1, progress=False)


def _launch(tmp_path, script, out, overrides, env, park_rank=None):
    env = dict(env, **({"PARK_RANK": str(park_rank)} if park_rank is not None else {}))
    cmd = [str(Path(sys.executable).parent / "accelerate"), "launch", "--config_file",
           str(REPO / "jobs/configs/accelerate/cpu_2proc.yaml"), "--main_process_port", str(free_port()),
           str(script), str(out), str(REPO / "jobs/configs/synthetic.yaml"), *overrides]
    log = open(out / "launcher.log", "w")
    return subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


def _kill_all(proc, out, script):
    """What is left of a launch: the launcher and each rank with its DataLoader workers (torch starts
    every rank in its own session).  Ranks that outlived the launcher are found by the PIDs they wrote;
    only processes still running this test's script are touched."""
    end_tree(proc)
    for f in [out / f"pid{r}" for r in range(2) if (out / f"pid{r}").is_file()]:
        pid = int(f.read_text())
        try:
            if str(script) in Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace"):
                os.killpg(pid, signal.SIGKILL)
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            pass


def _ranks(proc, out):
    files = [out / f"rank{r}.json" for r in range(2)]
    if not all(f.is_file() for f in files):
        pytest.fail(f"ranks did not finish (rc {proc.returncode}):\n{(out / 'launcher.log').read_text()[-8000:]}")
    return [json.loads(f.read_text()) for f in files]


@pytest.mark.slow  # two DDP launches (about a minute): CI's slow tier
def test_two_process_ddp_run_stopped_by_sigterm_on_one_rank_then_resumed(tmp_path):
    shards = tmp_path / "shards"
    _build(shards, "train", 5)  # 5 shards of 1 sample: 3 vs 2 shards per rank
    _build(shards, "val", 3)    # 3 shards: rank 0 evaluates 2 samples, rank 1 one
    script = tmp_path / "train_2proc.py"
    script.write_text(_SCRIPT)
    overrides = [
        "--run", "ddp", "--runs_dir", str(tmp_path / "runs"), "--checkpoint.resume", "auto",
        "--data.shards", str(shards), "--data.num_workers", "1", "--data.val_num_workers", "1",
        "--train.epochs", "2", "--train.log_every", "1", "--train.progress_bar", "false",
        "--schedule.warmup_epochs", "0.5", "--optim.lr", "1e-4",
        "--eval.every_steps", "2", "--eval.num_vis", "1",
        "--checkpoint.every_steps", "2", "--checkpoint.keep_last", "1",
        "--train.ema_decay", "0.9",  # the weight average: kept alike on both ranks, saved by rank 0, resumed
        "--eval.raw_weights_too", "true",
    ]
    env = child_env()
    ckpts = tmp_path / "runs" / "synthetic" / "ddp" / "checkpoints"

    # -- launch 1: rank 1 parks in its first step; SIGTERM to rank 1 alone ----------------------------
    out1 = tmp_path / "out1"
    out1.mkdir()
    proc = _launch(tmp_path, script, out1, overrides, env, park_rank=1)
    try:
        t0 = time.monotonic()
        while not (out1 / "parked").exists():
            if proc.poll() is not None or time.monotonic() - t0 > 600:  # start-up of 2 ranks on a loaded machine
                pytest.fail(f"rank 1 did not park (rc {proc.poll()}):\n{(out1 / 'launcher.log').read_text()[-8000:]}")
            time.sleep(0.05)
        os.kill(int((out1 / "parked").read_text()), signal.SIGTERM)
        (out1 / "release").write_text("")
        try:
            proc.wait(timeout=600)  # a rank left waiting in a collective would hang here (not a speed limit)
        except subprocess.TimeoutExpired:
            pytest.fail(f"launch 1 hung after the SIGTERM:\n{(out1 / 'launcher.log').read_text()[-8000:]}")
    finally:
        _kill_all(proc, out1, script)
    a0, a1 = _ranks(proc, out1)
    assert (a0["world"], a1["world"]) == (2, 2)  # really two processes in one group
    assert a0["status"] == a1["status"] == "KILLED" and a0["step"] == a1["step"] == 1  # the same step on both
    assert [p.name for p in ckpts.iterdir()] == ["step-00000001"]
    st = json.loads((ckpts / "step-00000001" / "train_state.json").read_text())
    assert st["step"] == 1 and st["world_size"] == 2 and len(st["rng"]) == 2
    assert a0["digest"] == a1["digest"]

    # -- launch 2: --resume auto continues at step 1 -------------------------------------------------
    out2 = tmp_path / "out2"
    out2.mkdir()
    proc = _launch(tmp_path, script, out2, overrides, env)
    try:
        proc.wait(timeout=900)  # 4 steps, 2 evaluations, 2 checkpoints on 2 ranks: minutes under load
    except subprocess.TimeoutExpired:
        pass
    finally:
        _kill_all(proc, out2, script)
    r0, r1 = _ranks(proc, out2)
    assert r0["resumed_from"] == str(ckpts / "step-00000001")

    # equal batches per rank despite 3 vs 2 shards: min over ranks = 2 per epoch, 2 epochs
    assert r0["steps_per_epoch"] == r1["steps_per_epoch"] == 2
    assert r0["step"] == r1["step"] == 4 and r0["status"] == r1["status"] == "FINISHED"
    assert r0["samples_seen"] == 8  # global: 4 steps x 1 sample x 2 ranks
    # same parameters on both ranks after 4 optimizer steps
    assert r0["digest"] == r1["digest"]
    # each rank its own samples: disjoint within every epoch, 2 per rank per epoch; the resumed launch
    # drew (and dropped) the batch the first launch trained on, so epoch 0 is whole in launch 2's record
    for epoch in ("0", "1"):
        k0, k1 = r0["keys"][epoch], r1["keys"][epoch]
        assert len(k0) == len(k1) == 2 and not set(k0) & set(k1), (epoch, k0, k1)
    assert a0["keys"]["0"] == r0["keys"]["0"][:1] and a1["keys"]["0"] == r1["keys"]["0"][:1]
    # losses are reduced across ranks before anyone uses them: both ranks report the same values
    assert r0["losses"] == r1["losses"] and a0["losses"] == a1["losses"]
    # evaluation: every validation sample exactly once across the ranks (2 + 1), same result on both
    assert r0["eval"]["val/pose/samples"] == 3 and r0["eval"]["val/all/images"] == 18
    assert r0["eval"] == r1["eval"]

    # one MLflow run, in the default store (sqlite beside the run folder), id known on both ranks
    assert r0["run_id"] == r1["run_id"] == a0["run_id"] and r0["run_id"]
    uri = f"sqlite:///{(tmp_path / 'runs' / 'synthetic').resolve()}/mlflow.db"
    assert r0["uri"] == uri
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
    assert [r.info.run_id for r in runs] == [r0["run_id"]]
    run = runs[0]
    assert run.info.status == "FINISHED"
    assert json.loads(run.data.tags["resume.1"])["previous_status"] == "KILLED"
    assert run.data.params["data.num_workers"] == "1"
    assert run.data.tags["world_size"] == "2"
    assert [m.step for m in client.get_metric_history(r0["run_id"], "train/loss")] == [1, 2, 3, 4]
    assert [m.step for m in client.get_metric_history(r0["run_id"], "val/all/abs_rel")] == [2, 4]
    # checkpoints: written collectively every 2 steps, only the last kept
    assert [p.name for p in sorted(ckpts.iterdir())] == ["step-00000004"]
    st = json.loads((ckpts / "step-00000004" / "train_state.json").read_text())
    assert st["world_size"] == 2 and len(st["rng"]) == 2 and st["mlflow_run_id"] == r0["run_id"]
    assert (ckpts / "step-00000004" / "random_states_1.pkl").is_file()
    # the weight average: 4 updates across the two launches.  The two ranks' in-loop evaluation (each rank
    # its share of the samples, with its own copy of the weights) equals one process evaluating what rank 0
    # saved, for the average and for the raw weights.  Bugs caught: a rank whose average was not resumed or
    # not updated like rank 0's; a rank evaluating with BatchNorm statistics of its own (its running
    # statistics follow its own batches under DDP) instead of rank 0's, which the checkpoint holds.
    assert st["ema_updates"] == 4 and (ckpts / "step-00000004" / "ema.safetensors").is_file()
    in_loop = json.loads((tmp_path / "runs" / "synthetic" / "ddp" / "eval" / "step-00000004.json").read_text())
    assert in_loop["weights"] == "ema"
    for weights, figures in (("ema", in_loop["metrics"]), ("raw", in_loop["raw_weights"])):
        report = tmp_path / f"job-{weights}"
        done = subprocess.run([sys.executable, str(REPO / "jobs" / "evaluate.py"), "--checkpoint",
                               str(ckpts / "step-00000004"), "--shards", str(shards), "--out", str(report),
                               "--num-workers", "0", "--no-mlflow", "--no-progress", "--weights", weights],
                              cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stdout + done.stderr
        one = json.loads((report / "metrics.json").read_text())
        assert one["model"]["weights"] == weights and one["samples"] == 3
        for k, v in figures.items():
            if v is not None:
                assert one["metrics"][k] == pytest.approx(v, rel=1e-9, abs=1e-12), (weights, k)


@pytest.mark.slow  # one two-process launch (under a minute): CI's slow tier
@pytest.mark.parametrize("overrides", [["--loss.motion", "odometry"], ["--loss.use_reprojection", "false",
                                                                       "--loss.use_semantic", "false"]],
                         ids=["odometry_motion", "depth_loss_only"])
def test_two_process_ddp_trains_when_nothing_trains_the_pose_net(tmp_path, overrides):
    """``loss.motion: odometry`` (the learning benchmark's ceiling) and the depth loss alone leave the pose
    net without a gradient: DDP must be told (find_unused_parameters) or its second step fails with
    "Expected to have finished reduction in the prior iteration"."""
    shards = tmp_path / "shards"
    _build(shards, "train", 4)
    _build(shards, "val", 2)
    script = tmp_path / "train_2proc.py"
    script.write_text(_SCRIPT)
    args = ["--run", "ddp", "--runs_dir", str(tmp_path / "runs"), "--data.shards", str(shards),
            "--data.num_workers", "0", "--data.val_num_workers", "0", "--train.epochs", "2",
            "--train.log_every", "1", "--train.progress_bar", "false", "--schedule.warmup_epochs", "0.5",
            "--eval.every_steps", "0", "--eval.num_vis", "0", "--checkpoint.every_steps", "0", *overrides]
    env = child_env()
    out = tmp_path / "out"
    out.mkdir()
    proc = _launch(tmp_path, script, out, args, env)
    try:
        proc.wait(timeout=900)  # 4 steps and one evaluation on 2 ranks: minutes under load
    except subprocess.TimeoutExpired:
        pass
    finally:
        _kill_all(proc, out, script)
    r0, r1 = _ranks(proc, out)
    assert (r0["world"], r1["world"]) == (2, 2)
    assert r0["step"] == r1["step"] == 4 and r0["status"] == r1["status"] == "FINISHED"
    assert r0["digest"] == r1["digest"]  # the trained parameters still agree across the ranks
    assert r0["eval"]["val/pose/samples"] == 2  # the untrained pose net is still scored
