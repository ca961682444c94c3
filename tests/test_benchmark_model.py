"""jobs/benchmark_model.py: the report, the profile's coverage, baselines, the memory guard.

Timings are never asserted; what is checked is what a wrong benchmark would get wrong: a
module or loss missing from the profile, ranges that do not cover the step, a ratio against
the wrong measurement, a measurement that is not in its own process (peak memory shared),
a memory limit that does not stop a measurement, a bad argument accepted.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from processes import gone

REPO = Path(__file__).resolve().parents[1]
JOB = REPO / "jobs" / "benchmark_model.py"
ENV = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")


def _run(*args, timeout=300):
    return subprocess.run([sys.executable, str(JOB), *args], cwd=REPO, env=ENV, capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow  # four measuring children and a profile (half a minute): CI's slow tier
def test_quick_run_with_a_baseline_and_a_profile(tmp_path):
    out = tmp_path / "bench.json"
    r = _run("--quick", "--threads", "1", "--profile", "--baseline", f"same={REPO}", "--json", str(out))
    assert r.returncode == 0, r.stdout + r.stderr
    report = json.loads(out.read_text())
    assert not list(tmp_path.glob(".tmp-*")) and not list(tmp_path.glob("*.tmp"))  # atomic write
    assert "speed-up" in r.stdout and "profile: this cpu 64x96 train" in r.stdout
    res = {(e["config"]["label"], e["config"]["part"]): e for e in report["results"]}
    assert set(res) == {("this", "train"), ("this", "infer"), ("same", "train"), ("same", "infer")}
    pids = set()
    for (label, part), e in res.items():
        r_ = e["result"]
        assert "error" not in r_, r_
        assert r_["checkout"] == str(REPO) and r_["ms"] > 0 and r_["peak_rss_gib"] >= r_["rss_before_gib"] > 0
        assert r_["sam"] == "tiny" and r_["model"]["num_cameras"] == 6
        if label == "this":
            # against the baseline of the same device, size and part (here the same code)
            b = res[("same", part)]["result"]
            assert e["speedup"] == pytest.approx(b["ms"] / r_["ms"])
            assert e["memory_ratio"] == pytest.approx(r_["peak_rss_gib"] / b["peak_rss_gib"])
        prof = {row["range"]: row for row in r_["profile"]}
        step = prof["step"]["ms"]
        whole_peak = prof["peak (whole step)"]["peak_mib"]
        assert all(row["ms"] is None or row["ms"] <= step * 1.001 for row in r_["profile"])
        assert all(row["peak_mib"] is None or row["peak_mib"] <= whole_peak + 1e-6 for row in r_["profile"])
        modules = {"forward/resnet", "forward/sam", "forward/adapter", "forward/stst", "forward/decoder"}
        if part == "train":
            expect = modules | {"forward/pose", "loss:depth", "loss:curvature", "loss:reprojection",
                                "loss:semantic", "loss:semantic/sam", "backward", "optimizer",
                                "backward/resnet", "backward/decoder", "backward/sam (in loss)"}
            assert expect <= set(prof), sorted(set(prof))
            top = ["forward", "loss:depth", "loss:curvature", "loss:reprojection", "loss:semantic", "backward",
                   "optimizer"]
            covered = sum(prof[k]["ms"] for k in top)
            assert 0.8 * step <= covered <= step * 1.001, (covered, step)  # nothing big outside the ranges
            # the semantic loss reuses the forward's target features: SAM runs once in it, on the warped sources
            assert prof["loss:semantic/sam"]["calls"] == 1
        else:
            assert modules <= set(prof) and "forward/pose" not in prof  # inference skips the pose net
            assert not any(k.startswith(("loss:", "backward", "optimizer")) for k in prof)
        pids.add(r_["pid"])
    assert len(pids) == 4  # each measurement in its own process: its peak memory is its own
    assert report["params"]["trainable"] + report["params"]["frozen"] == report["params"]["total"]


def test_a_measurement_past_the_memory_limit_is_killed_and_reported(tmp_path):
    out = tmp_path / "bench.json"
    r = _run("--quick", "--parts", "infer", "--rss-limit-gib", "0.05", "--json", str(out))
    assert r.returncode == 0, r.stdout + r.stderr  # a refused size is reported, not a failure
    (e,) = json.loads(out.read_text())["results"]
    assert e["result"]["error"] == "resident memory passed --rss-limit-gib 0.05"
    assert e["result"]["observed_rss_gib"] > 0.05
    assert "not measured: resident memory passed" in r.stdout


def test_bad_arguments_and_a_failing_measurement(tmp_path):
    r = _run("--baseline", f"old={tmp_path / 'nowhere'}")
    assert r.returncode == 2 and "is not a checkout of this repository" in r.stderr
    r = _run("--sizes", "100x200")
    assert r.returncode == 2 and "multiples of 32" in r.stderr
    r = _run("--quick", "--parts", "infer", "--set", "model.no_such_field=1")
    assert r.returncode == 1 and "no ModelConfig field 'no_such_field'" in r.stderr


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGKILL"])
def test_a_measuring_child_ends_with_the_benchmark(sig):
    """The benchmark stopped while a measurement runs (SIGTERM as a scheduler sends it, or kill -9)
    leaves no measuring process behind: with SIGTERM the benchmark kills it and exits 143; with
    kill -9 the kernel kills it (PR_SET_PDEATHSIG).  The processes are the real ones, found by psutil."""
    import signal
    import time

    import psutil

    proc = subprocess.Popen([sys.executable, str(JOB), "--sizes", "64x96", "--sam", "tiny", "--parts", "train",
                             "--devices", "cpu", "--threads", "1", "--warmup", "0", "--repeats", "100000"],
                            cwd=REPO, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        parent = psutil.Process(proc.pid)
        deadline = time.monotonic() + 240
        workers = []
        while not workers:
            assert proc.poll() is None and time.monotonic() < deadline, "no measuring child appeared"
            workers = [c for c in parent.children(recursive=True) if "--worker" in c.cmdline()]
            time.sleep(0.2)
        time.sleep(2)  # the child is past its start-up, measuring
        assert all(w.is_running() for w in workers)
        os.kill(proc.pid, getattr(signal, sig))
        rc = proc.wait(timeout=60)
        assert rc == (143 if sig == "SIGTERM" else -signal.SIGKILL), (rc, proc.stderr.read()[-2000:])

        deadline = time.monotonic() + 30
        while not all(gone(w) for w in workers):
            assert time.monotonic() < deadline, f"measuring processes left after {sig}: {[w.pid for w in workers]}"
            time.sleep(0.2)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
