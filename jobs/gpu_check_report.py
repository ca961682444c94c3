"""The checks and the summary of ``jobs/gpu_check.sh`` (kept here so that tests can run them).

    python jobs/gpu_check_report.py training --tracking-uri sqlite:///OUT/mlflow.db --run gpu-check --json OUT/training.json
    python jobs/gpu_check_report.py summary --out OUT          # reads OUT/*.json, OUT/cuda_tests.xml; writes OUT/gpu_check.json

``training``: the run's per-step training loss (``train/loss``, logged every step) must be
finite at every step, no step may have been skipped as non-finite, and the loss must fall:
the mean of the last ``--window`` steps below the mean of the first ``--window``.  Exit 1
if a check fails (the JSON says which), 2 if the run is not in the store.

``summary``: the CUDA tests' outcome (pytest's JUnit XML), the training check, and the
paper's Table V figures from ``benchmark_model.json`` against issue 15's targets (inference
<= 25 ms and <= 2.5 GB per frame, training >= 27 samples/s on one H100); exit 0 when the
tests passed and the training check held (the targets are reported, not required).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.fileio import write_atomic  # noqa: E402

TARGETS = {"infer_ms_per_frame": ("<=", 25.0), "infer_peak_allocated_mib": ("<=", 2500 * 1e6 / 2**20),
           "train_samples_per_s": (">=", 27.0)}


def check_training(values: list[float], nonfinite_skipped: float | None, window: int = 5,
                   min_steps: int = 20) -> dict:
    """values: the per-step training loss in step order."""
    finite = [v for v in values if math.isfinite(v)]
    out = {"steps_logged": len(values), "all_finite": len(finite) == len(values) and bool(values),
           "nonfinite_skipped": nonfinite_skipped}
    problems = []
    if len(values) < min_steps:
        problems.append(f"only {len(values)} per-step losses logged (expected >= {min_steps})")
    if not out["all_finite"]:
        problems.append("a logged training loss is not finite")
    if nonfinite_skipped:
        problems.append(f"{nonfinite_skipped:g} steps were skipped as non-finite")
    if len(finite) >= 2 * window:
        first, last = sum(finite[:window]) / window, sum(finite[-window:]) / window
        out.update(first_mean=first, last_mean=last, fell_by=1 - last / first if first else None)
        if not last < first:
            problems.append(f"the loss did not fall: mean of the first {window} steps {first:.4g}, "
                            f"of the last {window} {last:.4g}")
    out["problems"] = problems
    out["ok"] = not problems
    return out


def read_run(tracking_uri: str, run_name: str) -> tuple[list[float], float | None, dict]:
    """Per-step train/loss, the last train/nonfinite_skipped and the final val metrics of a run."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=tracking_uri)
    runs = [r for e in client.search_experiments() for r in client.search_runs([e.experiment_id])
            if r.info.run_name == run_name]
    if not runs:
        raise LookupError(f"no run named {run_name!r} in {tracking_uri}")
    run = runs[0]
    hist = sorted(client.get_metric_history(run.info.run_id, "train/loss"), key=lambda m: m.step)
    skipped = run.data.metrics.get("train/nonfinite_skipped")
    val = {k: v for k, v in run.data.metrics.items() if k.startswith("val/all/")}
    return [m.value for m in hist], skipped, val


def junit_counts(path: Path) -> dict:
    if not path.is_file():
        return {"ran": False}
    root = ET.parse(path).getroot()
    suites = [root] if root.tag == "testsuite" else list(root.iter("testsuite"))
    c = {k: sum(int(s.get(k, 0)) for s in suites) for k in ("tests", "failures", "errors", "skipped")}
    c["passed"] = c["tests"] - c["failures"] - c["errors"] - c["skipped"]
    c["ran"] = True
    return c


def summary(out: Path) -> dict:
    def load(name):
        p = out / name
        return json.loads(p.read_text()) if p.is_file() else None

    env = load("environment.json") or {}
    tests = junit_counts(out / "cuda_tests.xml")
    training = load("training.json")
    bench = load("benchmark_model.json")
    table = (bench or {}).get("table_v")
    targets = {}
    if table:
        for k, (op, lim) in TARGETS.items():
            if k in table:
                v = table[k]
                targets[k] = {"value": v, "target": f"{op} {lim:g}", "met": v <= lim if op == "<=" else v >= lim}
    dry = not env.get("cuda_available", False)  # GPU_CHECK_DRY_RUN: the plumbing on a CPU, no CUDA tests
    tests_ok = dry or (tests.get("ran") and tests["failures"] == 0 and tests["errors"] == 0 and tests["passed"] > 0)
    ok = bool(tests_ok and training and training.get("ok"))
    report = {"ok": ok, "dry_run": dry, "environment": env, "cuda_tests": tests, "training": training, "table_v": table,
              "targets": targets, "benchmark_errors": [e["result"]["error"] for e in (bench or {}).get("results", [])
                                                       if "error" in e["result"]]}
    write_atomic(out / "gpu_check.json", json.dumps(report, indent=2))
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("training")
    t.add_argument("--tracking-uri", required=True)
    t.add_argument("--run", required=True)
    t.add_argument("--window", type=int, default=5)
    t.add_argument("--json", required=True)
    s = sub.add_parser("summary")
    s.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if args.cmd == "training":
        try:
            values, skipped, val = read_run(args.tracking_uri, args.run)
        except LookupError as e:
            print(f"gpu_check: {e}", file=sys.stderr)
            return 2
        res = check_training(values, skipped, window=args.window)
        res["val"] = val
        res["losses"] = values
        write_atomic(args.json, json.dumps(res, indent=2))
        for p in res["problems"]:
            print(f"gpu_check: training: {p}", file=sys.stderr)
        print(f"training: {res['steps_logged']} steps, loss {res.get('first_mean', float('nan')):.4g} -> "
              f"{res.get('last_mean', float('nan')):.4g}, {'ok' if res['ok'] else 'FAILED'}")
        return 0 if res["ok"] else 1
    rep = summary(Path(args.out))
    print(json.dumps({k: rep[k] for k in ("ok", "cuda_tests", "table_v", "targets")}, indent=2))
    return 0 if rep["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
