"""The CUDA path (marked ``cuda``: skipped without a GPU; ``jobs/gpu_check.sh`` runs them).

What cannot be checked on the CPU machines this project is developed on: that the
attention calls keep shapes and dtypes for which SDPA's fused kernels exist under bf16
(a kernel restriction makes SDPA fall back to its unfused math path silently), that the
frozen encoder and the semantic loss do not synchronise with the host, that bf16 and
channels-last give the fp32 result within bf16's precision, and that the benchmark's CUDA
path runs.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

pytestmark = pytest.mark.cuda

REPO = Path(__file__).resolve().parents[1]
DEV = "cuda"


def _fused_backends():
    from torch.nn.attention import SDPBackend

    return [b for b in (getattr(SDPBackend, n, None) for n in ("FLASH_ATTENTION", "EFFICIENT_ATTENTION",
                                                               "CUDNN_ATTENTION")) if b is not None]


def test_tiny_vit_window_attention_runs_on_a_fused_sdpa_kernel_in_bf16():
    """Stage-2 window attention (14x14 tokens, 5 heads of 32, additive relative-position bias):
    with the math backend excluded, SDPA must still run it, forward and backward (the semantic
    loss's gradient into the warped image), and match fp32."""
    from torch.nn.attention import sdpa_kernel

    from semismd.model.tiny_vit import Attention

    torch.manual_seed(0)
    attn = Attention(160, 32, 5, 14).to(DEV)
    with torch.no_grad():
        attn.attention_biases.normal_(0, 0.5)
    attn.requires_grad_(False)  # frozen, as in the SAM encoder (a bias needing a gradient rules kernels out)
    x = torch.randn(20, 196, 160, device=DEV, requires_grad=True)
    ref = attn(x.float())
    with sdpa_kernel(_fused_backends()), torch.autocast(DEV, dtype=torch.bfloat16):
        y = attn(x)  # RuntimeError "No available kernel" if only the math path would take it
    y.float().square().mean().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
    rel = (y.float() - ref).norm() / ref.norm()
    assert rel < 2e-2, rel


def test_stst_attention_runs_on_flash_attention_in_bf16():
    from torch.nn.attention import SDPBackend, sdpa_kernel

    from semismd.model.stst import STST

    torch.manual_seed(0)
    stst = STST(64, 128, 12, 20, 4, 2, 6).to(DEV)
    x = torch.randn(1, 2, 6, 64, 28, 50, device=DEV, requires_grad=True)
    ref = stst(x)
    with sdpa_kernel([SDPBackend.FLASH_ATTENTION]), torch.autocast(DEV, dtype=torch.bfloat16):
        y = stst(x)
    y.float().mean().backward()
    assert torch.isfinite(x.grad).all()
    assert ((y.float() - ref).norm() / ref.norm()) < 2e-2


def test_mobilesam_encoder_and_semantic_loss_do_not_synchronise_with_the_host():
    """The frozen encoder (content crop, checkpointed backward) and both semantic losses run
    without a host synchronisation (torch raises on one in sync-debug mode 'error')."""
    from semismd.losses import semantic_feature_loss, semantic_loss
    from semismd.model.sam import MobileSAMEncoder

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        enc = MobileSAMEncoder(None).to(DEV)
    H, W = 448, 800
    tgt = torch.rand(2, 3, H, W, device=DEV)
    warped = torch.rand(2, 3, H, W, device=DEV, requires_grad=True)
    valid = (torch.rand(2, 1, H, W, device=DEV) > 0.2).float()
    depth = torch.full((2, 1, H, W), 10.0, device=DEV, requires_grad=True)
    K = torch.tensor([[640.0, 0, 399.5], [0, 640.0, 223.5], [0, 0, 1]], device=DEV).expand(2, 3, 3)
    T = torch.eye(4, device=DEV).expand(2, 4, 4).clone()
    T[:, 0, 3] = 0.5
    with torch.no_grad(), torch.autocast(DEV, dtype=torch.bfloat16):
        f_tgt = enc(tgt)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        with torch.autocast(DEV, dtype=torch.bfloat16):
            loss = semantic_loss(f_tgt, warped, valid, enc, tgt, f_src=f_tgt.roll(1, 0))
            loss2 = semantic_feature_loss(f_tgt, f_tgt.roll(1, 0), depth, K, K, T, valid)
        (loss + loss2).backward()
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert torch.isfinite(warped.grad).all() and warped.grad.abs().sum() > 0
    assert torch.isfinite(depth.grad).all() and depth.grad.abs().sum() > 0


def test_bf16_channels_last_training_step_and_inference_match_fp32():
    """One training step of the paper's loss under bf16 autocast with channels-last convolutions
    is finite, its depth within bf16's precision of fp32's; inference (inference_mode, no pose)
    gives the same depth as the training forward."""
    from pipeline.bench.model import _to_channels_last, make_batch

    from pipeline.infer import predict_depth
    from semismd.losses import SemiSMDLoss
    from semismd.model import ModelConfig, SemiSMD

    torch.manual_seed(0)
    cfg = ModelConfig(sam_encoder="tiny", num_cameras=6)
    model = SemiSMD(cfg).to(DEV)
    batch = make_batch(192, 320, 6, DEV)
    images, K, E = batch["images"], batch["K"], batch["E"]
    with torch.no_grad():
        ref = model(images, K, E)["depth"][0].float()
    _to_channels_last(model)
    loss_fn = SemiSMDLoss()
    with torch.autocast(DEV, dtype=torch.bfloat16):
        out = model(images, K, E)
        total, terms = loss_fn(out, batch, model.sam_features, step=0)
    total.backward()
    assert math.isfinite(float(total.detach()))
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    d = out["depth"][0].detach().float()
    assert ((d - ref).abs() / ref).mean() < 2e-2
    model.eval()
    pred = predict_depth(model, images, K, E, autocast=lambda: torch.autocast(DEV, dtype=torch.bfloat16))
    assert ((pred - ref[:, 0, :, 0]).abs() / ref[:, 0, :, 0]).mean() < 2e-2


def test_benchmark_cuda_path_writes_gpu_memory_figures(tmp_path):
    out = tmp_path / "bench.json"
    subprocess.run([sys.executable, str(REPO / "jobs" / "benchmark_model.py"), "--devices", "cuda", "--quick",
                    "--channels-last", "--json", str(out)], check=True, cwd=REPO, timeout=600)
    report = json.loads(out.read_text())
    for e in report["results"]:
        r = e["result"]
        assert "error" not in r, r
        assert r["device"] == "cuda" and r["amp"] == "bf16" and r["peak_allocated_mib"] > 0 and r["ms"] > 0


def test_the_weight_average_of_bf16_weights_on_the_gpu_is_the_cpu_average_of_them():
    """The average (train.ema_decay) of weights that live on the GPU in bf16, as under DeepSpeed's bf16
    mode: kept in fp32 on the device, equal to the CPU's average of the same bf16 values, and copied
    into and out of the bf16 network exactly.  Bugs caught: the shadow kept in bf16 (updates of
    (1 - d) w below bf16's resolution vanish), kept on the CPU, or the copy-back rounding the weights."""
    from pipeline.train.ema import WeightAverage

    torch.manual_seed(0)
    cpu = torch.nn.Sequential(torch.nn.Linear(8, 8), torch.nn.BatchNorm1d(8)).to(torch.bfloat16)
    gpu = torch.nn.Sequential(torch.nn.Linear(8, 8), torch.nn.BatchNorm1d(8)).to(DEV, torch.bfloat16)
    gpu.load_state_dict(cpu.state_dict())
    a, b = WeightAverage(cpu, 0.999), WeightAverage(gpu, 0.999)
    for _ in range(50):
        with torch.no_grad():
            for p in cpu.parameters():
                p.add_(torch.randn_like(p) * 0.01)
        gpu.load_state_dict(cpu.state_dict())
        a.update(cpu)
        b.update(gpu)
    for k, v in a.shadow.items():
        assert b.shadow[k].device.type == "cuda" and b.shadow[k].dtype == torch.float32
        torch.testing.assert_close(b.shadow[k].cpu(), v, rtol=1e-6, atol=1e-7)
    before = {k: v.clone() for k, v in gpu.state_dict().items()}
    with b.applied(gpu):
        pass
    assert all(torch.equal(v, before[k]) for k, v in gpu.state_dict().items())
