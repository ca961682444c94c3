"""Compare training runs: the paper's Tables I-V and Fig. 7 filled in from MLflow, beside the paper's own rows.

    python jobs/compare_runs.py --experiment semismd-ddad --out reports/ddad
    python jobs/compare_runs.py --experiment semismd-ddad --runs full no-sam --out reports/ablation
    python jobs/compare_runs.py --experiment semismd-ddad --filter "params.model.use_stst = 'False'" --out r/
    python jobs/compare_runs.py --experiment semismd-ddad --benchmark bench/model.json --out reports/ddad

Writes to --out (a new or empty folder, or with --overwrite an earlier report): tables.md (also
printed), table1.csv ... table5.csv, the curves as PNG (fig7_*.png: validation AbsRel and δ<1.25
against step and epoch; loss_*.png: the loss terms) with their data in curves.csv, and report.json;
then logs the folder to MLflow as the artifacts of a comparison run (tag semismd.kind=comparison)
in the same experiment.  The MLflow store: --tracking-uri, else MLFLOW_TRACKING_URI, else the store the
training jobs use by default, runs/<job>/mlflow.db (the job: the experiment's name without semismd-,
e.g. runs/synthetic/mlflow.db for semismd-synthetic; --runs-dir to change runs/).
Rows of the paper (pipeline/paper_results.yaml) are labelled paper-reported.
Unknown experiment or run, a bad filter or benchmark file: an error naming it, exit 2, nothing written.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import os
import shutil
import sys
import tempfile
from datetime import datetime, timezone
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], allow_abbrev=False)
    p.add_argument("--experiment", required=True, help="MLflow experiment, e.g. semismd-ddad")
    p.add_argument("--runs", nargs="+", default=None, metavar="NAME", help="run names or ids (default: all)")
    p.add_argument("--filter", default="", help="MLflow filter string, e.g. \"params.model.use_sam = 'False'\"")
    p.add_argument("--source", choices=("auto", "loop", "eval"), default="auto",
                   help="numbers of a run: its newest complete evaluation run (eval), its in-loop values (loop), "
                        "or the first of these that exists (auto, default)")
    p.add_argument("--benchmark", default=None, help="jobs/benchmark_model.py --json output for Table V")
    p.add_argument("--out", required=True, help="report folder")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier report in --out")
    p.add_argument("--tracking-uri", default=None, help="MLflow store (default MLFLOW_TRACKING_URI, else "
                   "sqlite:///<runs-dir>/<job>/mlflow.db as training: <job> is the experiment without semismd-)")
    p.add_argument("--runs-dir", default="runs", help="the training runs' folder for the default store "
                   "(training's runs_dir; default runs)")
    p.add_argument("--no-mlflow-log", action="store_true", help="do not log the report as a comparison run")
    return p.parse_args(argv)


class UsageError(ValueError):
    pass


def default_store(experiment: str, runs_dir: str) -> str:
    """The store training logs to by default (pipeline.train.tracking.default_tracking_uri of
    ``<runs_dir>/<job>``), the job read off the experiment's name: ``semismd-<job>``."""
    from pipeline.train.tracking import default_tracking_uri

    job = experiment[len("semismd-"):] if experiment.startswith("semismd-") else experiment
    return default_tracking_uri(Path(runs_dir) / job)


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists():
        if not out.is_dir():
            raise UsageError(f"--out {str(out)!r} is a file")
        entries = list(out.iterdir())
        if entries and not overwrite:
            raise UsageError(f"--out {str(out)!r} is not empty: choose a new folder or pass --overwrite")
        if entries and not (out / "report.json").is_file():
            raise UsageError(f"--out {str(out)!r} holds files that are not a comparison report: not overwriting")


def build_report(client, args) -> dict:
    """Everything the report holds, computed before anything is written (raises CompareError)."""
    from pipeline import compare as cmp

    benchmark = None
    if args.benchmark:
        try:
            benchmark = json.loads(Path(args.benchmark).read_text())
        except (OSError, ValueError) as e:
            raise cmp.CompareError(f"--benchmark {args.benchmark!r}: {e}") from None
    paper = cmp.load_paper()
    exp, runs = cmp.select_runs(client, args.experiment, args.runs, args.filter, args.source)
    tables = [cmp.table1(runs, paper), cmp.table2(runs, paper), cmp.table3(runs, paper), cmp.table4(runs, paper),
              cmp.table5(paper, benchmark, args.benchmark or "")]
    curves = {}
    for key in cmp.CURVE_METRICS:
        for by in ("step", "epoch"):
            curves[f"fig7_{key.replace('/', '_')}_{by}.png"] = (key, by, cmp.curve_series(client, runs, key, by))
    for key in cmp.LOSS_TERMS:
        series = cmp.curve_series(client, runs, key, "step")
        if any(series.values()):
            curves[f"loss_{key.replace('/', '_')}.png"] = (key, "step", series)
    return {"experiment": exp, "runs": runs, "tables": tables, "curves": curves}


def write_report(report: dict, folder: Path) -> dict:
    from pipeline import compare as cmp
    from pipeline.fileio import write_atomic
    from pipeline.vis import plot_curves

    tables, runs = report["tables"], report["runs"]
    head = (f"# Comparison of {len(runs)} run(s) of experiment {report['experiment'].name}\n\n"
            f"Generated {datetime.now(timezone.utc).isoformat(timespec='seconds')} by jobs/compare_runs.py. "
            f"Rows marked paper-reported are the paper's numbers (pipeline/paper_results.yaml), not ours.\n\n")
    md = head + "\n".join(t.markdown() for t in tables)
    write_atomic(folder / "tables.md", md)
    for t in tables:
        write_atomic(folder / f"{t.key}.csv", t.csv())
    figures, buf = {}, io.StringIO()
    rows = csv.writer(buf, lineterminator="\n")
    rows.writerow(["run", "run_id", "metric", "x_axis", "x", "value"])
    ids = {r.label: r.run_id for r in runs}
    for name, (key, by, series) in report["curves"].items():
        figures[name] = plot_curves(series, folder / name, **cmp.curve_labels(key, by, runs))
        for label, pts in series.items():
            rows.writerows([label, ids[label], key, by, repr(x), repr(y)] for x, y in pts)
    write_atomic(folder / "curves.csv", buf.getvalue())
    doc = {"experiment": report["experiment"].name, "experiment_id": report["experiment"].experiment_id,
           "runs": [{"run_id": r.run_id, "name": r.name, "label": r.label, "dataset": r.dataset,
                     "switches": r.switches, "recipe": r.run.data.tags.get("recipe"), "numbers_from": r.source}
                    for r in runs],
           "tables": {t.key: {"title": t.title, "columns": [k for k, _ in t.columns], "rows": t.rows, "notes": t.notes}
                      for t in tables},
           "figures": figures}
    write_atomic(folder / "report.json", json.dumps(doc, indent=1, default=str))
    return {"markdown": md, "figures": figures}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    from mlflow import MlflowClient

    from pipeline.compare import CompareError

    uri = args.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI") or default_store(args.experiment, args.runs_dir)
    out = Path(args.out)
    try:
        if uri.startswith("sqlite:///") and not Path(uri[len("sqlite:///"):]).is_file():
            how = ("" if args.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI") else
                   f" (the default for experiment {args.experiment!r}: pass --tracking-uri, set MLFLOW_TRACKING_URI "
                   f"or --runs-dir)")
            raise UsageError(f"MLflow store {uri!r} does not exist{how}")  # MlflowClient would create an empty one
        _check_out(out, args.overwrite)
        client = MlflowClient(tracking_uri=uri)
        report = build_report(client, args)
    except (UsageError, CompareError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".tmp-{out.name}-"))
    try:
        written = write_report(report, tmp)
        os.chmod(tmp, 0o755)
        if out.exists():  # an empty folder or (with --overwrite) an earlier report: swap it out whole
            old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".old-{out.name}-"))
            os.replace(out, old / "report")
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    print(written["markdown"])
    print(f"report in {out}: tables.md, table1-5.csv, {len(written['figures'])} figures, curves.csv, report.json")
    if not args.no_mlflow_log:
        from pipeline.train.evaluate import TAG_KIND

        runs = report["runs"]
        run = client.create_run(report["experiment"].experiment_id,
                                run_name=f"compare-{datetime.now(timezone.utc).strftime('%Y%m%d-%H%M%S')}",
                                tags={TAG_KIND: "comparison", "semismd.compared": ",".join(r.run_id for r in runs),
                                      "semismd.report": str(out.resolve())})
        try:
            client.log_artifacts(run.info.run_id, str(out))
            client.set_terminated(run.info.run_id, "FINISHED")
        except BaseException:
            client.set_terminated(run.info.run_id, "FAILED")
            raise
        print(f"MLflow: comparison run {run.info.run_id} in {uri}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
