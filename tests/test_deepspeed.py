"""DeepSpeed on CPU (TOOLCHAIN.md): every shipped JSON validates at world size 8 with
DeepSpeed's own config class, and ZeRO-2 trains through plain ``deepspeed.initialize``
on two gloo processes with ranks in sync and the same update as one process on
the union of their data.  (The accelerate + DeepSpeed path needs a GPU.)"""
import json
import os
import sys
import textwrap
from pathlib import Path

import pytest
from processes import free_port, run_launch

REPO = Path(__file__).resolve().parents[1]
DS_DIR = REPO / "jobs" / "configs" / "deepspeed"
DS_JSONS = sorted(DS_DIR.glob("*.json"))


def _patched_world(monkeypatch, world: int):
    import deepspeed.comm as dist

    monkeypatch.setattr(dist, "get_rank", lambda *a, **k: 0)
    monkeypatch.setattr(dist, "get_world_size", lambda *a, **k: world)


def test_shipped_jsons_exist():
    assert [p.name for p in DS_JSONS] == ["zero2_bf16.json"]


@pytest.mark.parametrize("path", DS_JSONS, ids=lambda p: p.name)
def test_deepspeed_json_validates_at_world_size_8(path, monkeypatch):
    """Fill the "auto" fields the way the trainer does (from the nuScenes recipe), then
    let DeepSpeedConfig check the batch arithmetic and the ZeRO section for 8 GPUs."""
    from deepspeed.runtime.config import DeepSpeedConfig

    from pipeline.train.config import load_config
    from pipeline.train.trainer import fill_deepspeed_auto

    cfg = load_config(REPO / "jobs" / "configs" / "nuscenes.yaml")
    raw = json.loads(path.read_text())
    filled = fill_deepspeed_auto(raw, cfg)
    assert "auto" not in json.dumps(filled)
    _patched_world(monkeypatch, 8)
    ds = DeepSpeedConfig(filled)
    assert ds.zero_optimization_stage == 2
    assert ds.bfloat16_config.enabled and not ds.float16_config.enabled
    assert ds.train_micro_batch_size_per_gpu == cfg.data.batch_size == 1
    assert ds.gradient_accumulation_steps == cfg.train.grad_accum_steps
    assert ds.train_batch_size == 8 * cfg.data.batch_size * cfg.train.grad_accum_steps
    assert ds.gradient_clipping == cfg.optim.max_grad_norm


def test_deepspeed_config_rejects_broken_batch_arithmetic(monkeypatch):
    """The check above can fail: DeepSpeedConfig refuses a JSON whose batch sizes do not add up at 8 GPUs."""
    from deepspeed.runtime.config import DeepSpeedConfig

    _patched_world(monkeypatch, 8)
    bad = {"train_batch_size": 12, "train_micro_batch_size_per_gpu": 1, "gradient_accumulation_steps": 1,
           "zero_optimization": {"stage": 2}}
    with pytest.raises(AssertionError):
        DeepSpeedConfig(bad)


_WORKER = textwrap.dedent(r'''
    import json, os, sys
    import torch, deepspeed, deepspeed.ops
    torch.set_num_threads(1)
    # On a CPU accelerator DeepSpeed's comm backend JIT-compiles a shared-memory allreduce kernel
    # (deepspeed_shm_comm) at start.  No GPU run takes that path (gloo reduces without it here), and a
    # compile killed midway leaves torch's extension lock behind, on which every later launch waits
    # forever (CI, stop 26: a slow-tier run killed during the compile, then a 20-minute hang).
    deepspeed.ops.__compatible_ops__["deepspeed_shm_comm"] = False
    deepspeed.init_distributed(dist_backend="gloo")
    rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    out_dir, shipped = sys.argv[1], json.loads(open(sys.argv[2]).read())

    def model_and_data():
        torch.manual_seed(0)
        m = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))
        g = torch.Generator().manual_seed(1)
        x = torch.randn(world, 6, 4, 8, generator=g)   # [rank, step, batch, features]
        y = torch.randn(world, 6, 4, 1, generator=g)
        return m, x, y

    result = {"rank": rank}
    for name, cfg in (("fp32", {"train_micro_batch_size_per_gpu": 4, "gradient_accumulation_steps": 1,
                                "gradient_clipping": 0.0, "zero_optimization": {"stage": 2},
                                "steps_per_print": 10**9}),
                      ("shipped", shipped)):
        m, x, y = model_and_data()
        opt = torch.optim.Adam(m.parameters(), lr=1e-2, fused=True)  # the trainer's default (optim.fused)
        engine, _, _, _ = deepspeed.initialize(model=m, optimizer=opt, config=cfg)
        dtype = torch.bfloat16 if engine.bfloat16_enabled() else torch.float32
        losses = []
        for step in range(6):
            xb, yb = x[rank, step].to(dtype), y[rank, step].to(dtype)
            loss = torch.nn.functional.mse_loss(engine(xb).float(), yb.float())
            engine.backward(loss)
            engine.step()
            losses.append(float(loss.detach()))
        params = torch.cat([p.detach().float().reshape(-1) for p in engine.module.parameters()])
        gathered = [torch.zeros_like(params) for _ in range(world)]
        torch.distributed.all_gather(gathered, params)
        result[name] = {"losses": losses, "params": params.tolist(),
                        "max_rank_diff": max(float((g - params).abs().max()) for g in gathered),
                        "zero_stage": engine.zero_optimization_stage(), "bf16": engine.bfloat16_enabled()}

    # The project's network, loss and Adam through the same ZeRO-2 engine (fp32 on CPU), one
    # synthetic frame pair per rank.
    from pipeline.loader import collate
    from pipeline.sources.synthetic import SyntheticWorld
    from semismd.losses import LossConfig, SemiSMDLoss
    from semismd.model import ModelConfig, SemiSMD
    world_src = SyntheticWorld(scenes=1, frames_per_scene=2, height=64, width=96, seed=0)
    batch = collate([world_src.build(world_src.specs()[rank])])
    torch.manual_seed(0)
    net = SemiSMD(ModelConfig(use_sam=False, sam_encoder="tiny", stst_channels=32, stst_height=4, stst_width=6,
                              stst_heads=2, pose_channels=16))
    loss_fn = SemiSMDLoss(LossConfig(use_semantic=False))
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=1e-4, fused=True)
    cfg = {"train_micro_batch_size_per_gpu": 1, "gradient_accumulation_steps": 1, "gradient_clipping": 10.0,
           "zero_optimization": {"stage": 2}, "steps_per_print": 10**9}
    engine, _, _, _ = deepspeed.initialize(model=net, optimizer=opt, config=cfg)
    before = torch.cat([p.detach().reshape(-1) for p in engine.module.parameters()]).clone()
    losses = []
    for step in range(2):
        out = engine(batch["images"], batch["K"], batch["E"])
        total, terms = loss_fn(out, batch)
        engine.backward(total)
        engine.step()
        losses.append(float(total.detach()))
    params = torch.cat([p.detach().reshape(-1) for p in engine.module.parameters()])
    gathered = [torch.zeros_like(params) for _ in range(world)]
    torch.distributed.all_gather(gathered, params)
    result["semismd"] = {"losses": losses, "max_rank_diff": max(float((g - params).abs().max()) for g in gathered),
                         "moved": float((params - before).abs().max()), "zero_stage": engine.zero_optimization_stage()}
    with open(os.path.join(out_dir, f"rank{rank}.json"), "w") as f:
        json.dump(result, f)
''')


@pytest.mark.slow  # two DeepSpeed processes (about a minute): CI's slow tier
def test_zero2_two_cpu_processes(tmp_path):
    """ZeRO-2 through deepspeed.initialize on 2 gloo processes, each with its own data.

    Judged by the files the ranks wrote (a 2-process run may abort at interpreter
    exit after its work is done, TOOLCHAIN.md)."""
    import torch

    from pipeline.train.config import load_config
    from pipeline.train.trainer import fill_deepspeed_auto

    cfg = load_config(REPO / "jobs" / "configs" / "nuscenes.yaml")
    shipped = fill_deepspeed_auto(json.loads((DS_DIR / "zero2_bf16.json").read_text()), cfg)
    shipped["train_micro_batch_size_per_gpu"] = 4
    shipped["steps_per_print"] = 10**9
    (tmp_path / "shipped.json").write_text(json.dumps(shipped))
    script = tmp_path / "ds_worker.py"
    script.write_text(_WORKER)
    # Anything DeepSpeed would JIT-compile goes to a folder of this test's own, never a shared cache
    # where another run's stale lock could wait.
    extensions = tmp_path / "torch_extensions"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO), TORCH_EXTENSIONS_DIR=str(extensions))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(free_port()), str(script), str(tmp_path), str(tmp_path / "shipped.json")]
    # a deadline against a hang, not a speed limit: 207 s measured beside a CPU hog (load 10 on 2 cores)
    rc = run_launch(cmd, tmp_path, env, tmp_path / "launcher.log", deadline_s=900)
    files = [tmp_path / f"rank{r}.json" for r in range(2)]
    if not all(f.is_file() for f in files):
        pytest.fail(f"ranks did not finish (rc {rc}; None: ended at the deadline):\n{(tmp_path / 'launcher.log').read_text()[-8000:]}")
    built = sorted(p.name for p in extensions.glob("*")) if extensions.is_dir() else []
    assert not built, f"DeepSpeed JIT-compiled {built} on CPU: a compile killed midway hangs later launches"
    r0, r1 = (json.loads(f.read_text()) for f in files)
    for name in ("fp32", "shipped"):
        assert r0[name]["zero_stage"] == 2
        assert r0[name]["max_rank_diff"] == 0.0 and r1[name]["max_rank_diff"] == 0.0, name
        assert r0[name]["params"] == r1[name]["params"], name
        assert r0[name]["losses"] != r1[name]["losses"]  # the ranks really had different data
    assert r0["shipped"]["bf16"] is True
    # the Semi-SMD network and loss: trained (parameters moved), ranks identical, different data
    sm0, sm1 = r0["semismd"], r1["semismd"]
    assert sm0["zero_stage"] == 2 and sm0["moved"] > 0
    assert sm0["max_rank_diff"] == 0.0 and sm1["max_rank_diff"] == 0.0
    assert all(v == v and v > 0 for v in sm0["losses"] + sm1["losses"]) and sm0["losses"] != sm1["losses"]

    # Reference: one process, plain torch Adam (the per-parameter loop) on the mean of both ranks' losses
    # (= DDP's mean gradient): ZeRO-2 with the fused kernel the trainer passes it takes the same steps.
    torch.manual_seed(0)
    m = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 6, 4, 8, generator=g)
    y = torch.randn(2, 6, 4, 1, generator=g)
    opt = torch.optim.Adam(m.parameters(), lr=1e-2)
    for step in range(6):
        opt.zero_grad()
        loss = sum(torch.nn.functional.mse_loss(m(x[r, step]), y[r, step]) for r in range(2)) / 2
        loss.backward()
        opt.step()
    ref = torch.cat([p.detach().reshape(-1) for p in m.parameters()])
    got = torch.tensor(r0["fp32"]["params"])
    assert torch.allclose(got, ref, atol=1e-5, rtol=0), float((got - ref).abs().max())
