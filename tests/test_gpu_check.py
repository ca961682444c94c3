"""jobs/gpu_check.sh and jobs/gpu_check_report.py, the parts that do not need a GPU.

Without CUDA the script must refuse cleanly (exit 2, nothing run) after listing the CUDA
tests; with a broken environment it must refuse before anything else; the training check
must catch a loss that does not fall, a non-finite or skipped step and a short run; the
summary must mark the targets from the benchmark's Table V figures.  The whole plumbing runs
on the CPU under GPU_CHECK_DRY_RUN=1 (slow).
"""
from __future__ import annotations

import ast
import importlib.util
import json
import math
import os
import subprocess
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "jobs" / "gpu_check.sh"


def _report_module():
    spec = importlib.util.spec_from_file_location("gpu_check_report", REPO / "jobs" / "gpu_check_report.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _cuda_test_names() -> set[str]:
    """The test functions of tests/test_cuda.py, read from its source (the module is marked cuda)."""
    tree = ast.parse((REPO / "tests" / "test_cuda.py").read_text())
    assert any(isinstance(n, ast.Assign) and ast.unparse(n).startswith("pytestmark = pytest.mark.cuda")
               for n in tree.body)
    return {f"tests/test_cuda.py::{n.name}" for n in tree.body if isinstance(n, ast.FunctionDef)
            and n.name.startswith("test_")}


@pytest.mark.slow  # the script and a pytest run inside it (half a minute): CI's slow tier
@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA: the script would run for real")
def test_without_cuda_it_lists_the_cuda_tests_and_refuses(tmp_path):
    out = tmp_path / "out"
    env = {k: v for k, v in os.environ.items() if k != "GPU_CHECK_DRY_RUN"}
    r = subprocess.run(["bash", str(SCRIPT), str(out)], cwd=REPO, env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "sees no CUDA device" in r.stderr and "nothing was run" in r.stderr
    listed = set((out / "cuda_tests.txt").read_text().split())
    assert listed == _cuda_test_names() and len(listed) >= 5
    for name in listed:
        assert name.split("::")[1] in r.stdout
    # nothing was run: no tests, no shards, no training, no benchmark, no summary
    assert sorted(p.name for p in out.iterdir()) == ["cuda_tests.txt", "environment.json", "import_error.txt"]
    # and the same tests skip cleanly here
    p = subprocess.run([str(REPO / ".venv" / "bin" / "python") if (REPO / ".venv").is_dir() else "python", "-m",
                        "pytest", "-q", "-m", "cuda", "tests/test_cuda.py", "-rs", "-p", "no:cacheprovider"],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and f"{len(listed)} skipped" in p.stdout and "needs a CUDA GPU" in p.stdout


def test_without_the_project_environment_it_refuses_first(tmp_path):
    r = subprocess.run(["bash", str(SCRIPT), str(tmp_path / "out")], cwd=REPO, env=dict(os.environ, PYTHON="false"),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "cannot import the project" in r.stderr and "pip install -e" in r.stderr
    assert not (tmp_path / "out" / "cuda_tests.txt").exists()


def test_training_check():
    rep = _report_module()
    falling = [3.0 - 0.04 * i for i in range(50)]
    ok = rep.check_training(falling, 0.0)
    assert ok["ok"] and ok["first_mean"] > ok["last_mean"] and ok["problems"] == []
    flat = rep.check_training([2.0 + 0.01 * math.sin(i) for i in range(50)] + [2.5] * 5, 0.0)
    assert not flat["ok"] and "did not fall" in flat["problems"][0]
    nan = rep.check_training(falling[:20] + [float("nan")] + falling[20:], 0.0)
    assert not nan["ok"] and any("not finite" in p for p in nan["problems"])
    skipped = rep.check_training(falling, 2.0)
    assert not skipped["ok"] and any("skipped as non-finite" in p for p in skipped["problems"])
    short = rep.check_training(falling[:10], 0.0)
    assert not short["ok"] and any("only 10" in p for p in short["problems"])
    assert not rep.check_training([], None)["ok"]


def test_training_check_reads_the_runs_per_step_loss_from_mlflow(tmp_path):
    import mlflow

    rep = _report_module()
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = mlflow.tracking.MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("semismd-synthetic")
    run = client.create_run(exp, run_name="gpu-check")
    for step in range(30, 0, -1):  # logged out of order: the check sorts by step
        client.log_metric(run.info.run_id, "train/loss", 1.0 + step / 10, step=step)
    client.log_metric(run.info.run_id, "train/nonfinite_skipped", 0.0, step=30)
    client.log_metric(run.info.run_id, "val/all/abs_rel", 0.5, step=30)
    out = tmp_path / "training.json"
    assert rep.main(["training", "--tracking-uri", uri, "--run", "gpu-check", "--json", str(out)]) == 1
    res = json.loads(out.read_text())  # the loss rises with the step: a failure
    assert res["losses"][0] == pytest.approx(1.1) and res["val"] == {"val/all/abs_rel": 0.5}
    assert not res["ok"] and "did not fall" in res["problems"][0]
    assert rep.main(["training", "--tracking-uri", uri, "--run", "other", "--json", str(out)]) == 2


def test_summary_marks_the_targets(tmp_path):
    rep = _report_module()
    (tmp_path / "environment.json").write_text(json.dumps({"cuda_available": True, "device": "H100"}))
    (tmp_path / "cuda_tests.xml").write_text('<testsuites><testsuite tests="5" failures="0" errors="0" skipped="0">'
                                             '</testsuite></testsuites>')
    (tmp_path / "training.json").write_text(json.dumps({"ok": True}))
    (tmp_path / "benchmark_model.json").write_text(json.dumps({"results": [], "table_v": {
        "infer_ms_per_frame": 30.0, "infer_peak_allocated_mib": 2000.0, "train_samples_per_s": 40.0}}))
    s = rep.summary(tmp_path)
    assert s["ok"] and not s["dry_run"] and s["cuda_tests"]["passed"] == 5
    assert {k: v["met"] for k, v in s["targets"].items()} == {
        "infer_ms_per_frame": False, "infer_peak_allocated_mib": True, "train_samples_per_s": True}
    assert json.loads((tmp_path / "gpu_check.json").read_text())["ok"] is True
    (tmp_path / "cuda_tests.xml").write_text('<testsuite tests="5" failures="1" errors="0" skipped="0"/>')
    assert not rep.summary(tmp_path)["ok"]


@pytest.mark.slow
def test_dry_run_on_the_cpu_trains_checks_and_summarises(tmp_path):
    """The plumbing end to end on the CPU (GPU_CHECK_DRY_RUN=1): shards, 50 training steps whose
    loss must fall, the benchmark, the summary (about 4 minutes on 2 cores)."""
    out = tmp_path / "out"
    r = subprocess.run(["bash", str(SCRIPT), str(out)], cwd=REPO, env=dict(os.environ, GPU_CHECK_DRY_RUN="1"),
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    s = json.loads((out / "gpu_check.json").read_text())
    assert s["ok"] and s["dry_run"] and s["training"]["steps_logged"] == 50
    assert s["training"]["last_mean"] < s["training"]["first_mean"]
    bench = json.loads((out / "benchmark_model.json").read_text())
    assert {e["config"]["part"] for e in bench["results"]} == {"train", "infer"}
