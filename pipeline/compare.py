"""The paper's tables and curves filled in from MLflow runs (``jobs/compare_runs.py``).

* Runs: the training runs of one experiment (evaluation and comparison runs, tagged
  ``semismd.kind``, are left out), optionally by name or id and by an MLflow filter string.
* Numbers of a run (``RunNumbers``): with ``source="auto"`` (default) those of its newest
  complete evaluation run (``jobs/evaluate.py``, found by the tag ``semismd.evaluates``), else
  the latest in-loop values of the training run itself (what ``mlflow.search_runs`` returns);
  ``"loop"`` / ``"eval"`` force one.  Every row says where its numbers come from.
* Tables (``Table``): I (all metrics, per dataset), II (per-camera AbsRel on DDAD in the
  paper's column order), III and IV (ablations at 80 m: ``val_80m/...``, or ``val/...`` when the
  run's first cap is 80 m), V (time and memory per frame from ``jobs/benchmark_model.py``'s
  JSON).  Rows from ``pipeline/paper_results.yaml`` are labelled "paper-reported"; ours "this
  project".  Run rows are labelled by the run's ``recipe`` tag (or name) and by its switches
  read from its params (``model.use_stst``, ``model.use_sam``, ``model.use_depth_in_pose``,
  ``loss.use_depth``, ``loss.use_curvature``, ``loss.use_reprojection``, ``loss.use_semantic``).
* Curves: validation AbsRel and δ<1.25 against step and epoch (the paper's Fig. 7) and the
  loss terms, one line per run.  Histories are read with ``metric_history``: one value per step,
  the last one logged, so the curves of a resumed run (which re-logs the steps between its last
  checkpoint and the kill) are right.
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from pipeline.train.evaluate import PARTIAL_TAG, TAG_KIND, find_evaluations

PAPER_FILE = Path(__file__).with_name("paper_results.yaml")
PAPER, OURS = "paper-reported", "this project"
SWITCHES = {"ST": "model.use_stst", "SAM": "model.use_sam", "DM": "model.use_depth_in_pose",
            "L_d": "loss.use_depth", "L_curv": "loss.use_curvature", "L_rep": "loss.use_reprojection",
            "L_seg": "loss.use_semantic"}
SWITCH_TITLES = {"L_curv": "L_∇"}
DEPTH_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
METRIC_TITLES = {"abs_rel": "Abs.Rel.", "sq_rel": "Sq.Rel.", "rmse": "RMSE", "rmse_log": "RMSE log",
                 "a1": "δ<1.25", "a2": "δ<1.25²", "a3": "δ<1.25³"}
CURVE_METRICS = ("val/all/abs_rel", "val/all/a1")
LOSS_TERMS = ("train/loss", "train/depth", "train/curvature", "train/reprojection", "train/semantic")
#: what a curve's y axis shows, in words (METRIC_TITLES' names, as the paper writes them, for the depth errors)
CURVE_NAMES = {"abs_rel": "AbsRel", "sq_rel": "SqRel", "rmse": "RMSE (m)", "rmse_log": "RMSE log",
               "a1": "δ<1.25", "a2": "δ<1.25²", "a3": "δ<1.25³", "train/loss": "training loss (total, balanced)",
               "train/depth": "sparse depth loss L_d", "train/curvature": "curvature loss L_∇",
               "train/reprojection": "reprojection loss L_rep", "train/semantic": "semantic loss L_seg"}
AXIS_NAMES = {"step": "training step", "epoch": "epoch"}


def curve_labels(key: str, by: str, runs: list["RunNumbers"]) -> dict[str, str]:
    """Readable title and axis names of the curve of metric ``key`` against ``by`` (step or epoch):
    ``{"title", "xlabel", "ylabel"}``.  A validation metric (``val/all/a1``, ``val_80m/all/abs_rel``)
    is named as the paper does (δ<1.25, AbsRel), with the dataset(s) of the runs and the depth cap
    D_max it was evaluated at (the run's ``val/max_depth_m``, or the ``val_<cap>m`` prefix)."""
    parts = key.split("/")
    datasets = ", ".join(sorted({r.dataset for r in runs})) or "no runs"
    if parts[0].startswith("val") and len(parts) == 3:
        prefix, where, name = parts
        if prefix.startswith("val_") and prefix.endswith("m"):
            caps = {float(prefix[4:-1])}
        else:
            caps = {r.metrics.get("val/max_depth_m") for r in runs} - {None}
        cap = (" " + " / ".join(f"{c:g}" for c in sorted(caps)) + " m") if caps else " of the dataset"
        cams = "all cameras" if where == "all" else where
        ylabel = CURVE_NAMES.get(name, name)
        title = f"Validation {ylabel}, {cams}, {datasets}, D_max{cap}"
    else:
        ylabel = CURVE_NAMES.get(key, key)
        title = f"{ylabel[0].upper()}{ylabel[1:]}, {datasets}"
    return {"title": title, "xlabel": AXIS_NAMES.get(by, by), "ylabel": ylabel}


class CompareError(ValueError):
    """Bad input to the comparison (unknown experiment or run, bad filter or benchmark file); exit 2."""


# ----------------------------------------------------------------------------- reading MLflow


def metric_history(client, run_id: str, key: str) -> list[tuple[int, float]]:
    """[(step, value)] ascending by step, one value per step: where a step was logged more than
    once (a resumed run logs again the steps between its last checkpoint and the kill), the value
    logged last (latest timestamp; on a tie the later entry) wins.

    (A small reader kept here until the trainer's tracking module offers one for both.)"""
    best: dict[int, tuple[tuple[int, int], float]] = {}
    for i, m in enumerate(client.get_metric_history(run_id, key)):
        order = (int(m.timestamp), i)
        if m.step not in best or order >= best[m.step][0]:
            best[m.step] = (order, float(m.value))
    return [(s, best[s][1]) for s in sorted(best)]


def load_paper(path: str | Path = PAPER_FILE) -> dict:
    try:
        doc = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as e:
        raise CompareError(f"paper numbers {str(path)!r}: {e}") from None
    return doc["tables"]


def _bool(v: str | None) -> bool | None:
    return {"true": True, "false": False}.get(str(v).lower()) if v is not None else None


@dataclass
class RunNumbers:
    """One training run and the numbers the tables use.

    metrics: flat MLflow metrics (``val/...``) of the chosen source; source: where they come
    from, in words; switches: {"ST": True, ...} from the run's params (None = not recorded)."""

    run: Any
    metrics: dict[str, float]
    source: str
    switches: dict[str, bool | None]
    label: str = ""
    notes: list[str] = field(default_factory=list)

    @property
    def run_id(self) -> str:
        return self.run.info.run_id

    @property
    def name(self) -> str:
        return self.run.info.run_name

    @property
    def dataset(self) -> str:
        return self.run.data.params.get("data.dataset") or self.run.data.tags.get("dataset", "?")

    @property
    def steps_per_epoch(self) -> int | None:
        v = self.run.data.tags.get("steps_per_epoch")
        return int(v) if v and v.isdigit() and int(v) > 0 else None

    def switches_off(self) -> str:
        off = [SWITCH_TITLES.get(k, k) for k, v in self.switches.items() if v is False]
        unknown = [SWITCH_TITLES.get(k, k) for k, v in self.switches.items() if v is None]
        text = "all on" if not off else "off: " + ", ".join(off)
        return text + (f" (not recorded: {', '.join(unknown)})" if unknown else "")

    def prefix_at(self, max_depth: float) -> str | None:
        """The metric prefix evaluated at ``max_depth`` m: ``val_<cap>m`` or ``val`` when its cap is it."""
        p = f"val_{max_depth:g}m"
        if f"{p}/all/abs_rel" in self.metrics:
            return p
        cap = self.metrics.get("val/max_depth_m")
        if cap is not None and abs(cap - max_depth) < 1e-6 and "val/all/abs_rel" in self.metrics:
            return "val"
        return None


def _experiment(client, name: str):
    exp = client.get_experiment_by_name(name)
    if exp is None:
        known = sorted(e.name for e in client.search_experiments())
        raise CompareError(f"no MLflow experiment {name!r} in this store; experiments: {', '.join(known) or 'none'}")
    return exp


def _search(client, exp_ids: list[str], filter_string: str = "") -> list:
    from mlflow.exceptions import MlflowException

    runs, token = [], None
    while True:
        try:
            page = client.search_runs(exp_ids, filter_string=filter_string, max_results=1000, page_token=token,
                                      order_by=["attributes.start_time ASC"])
        except MlflowException as e:
            raise CompareError(f"--filter {filter_string!r}: {e.message}") from None
        runs += list(page)
        token = page.token
        if not token:
            return runs


def select_runs(client, experiment: str, names: list[str] | None = None, filter_string: str = "",
                source: str = "auto") -> tuple[Any, list[RunNumbers]]:
    """(experiment, [RunNumbers]) of the training runs to compare, oldest first."""
    if source not in ("auto", "loop", "eval"):
        raise CompareError(f"source must be auto, loop or eval, got {source!r}")
    exp = _experiment(client, experiment)
    runs = [r for r in _search(client, [exp.experiment_id], filter_string) if TAG_KIND not in r.data.tags]
    if names:
        chosen = []
        for n in names:
            hits = [r for r in runs if r.info.run_id == n or r.info.run_name == n]
            if not hits:
                avail = sorted({r.info.run_name for r in runs})
                raise CompareError(f"no training run named {n!r} in experiment {experiment!r}"
                                   + (f" matching --filter {filter_string!r}" if filter_string else "")
                                   + f"; runs: {', '.join(avail) or 'none'}")
            chosen.append(hits[-1])  # a reused name: the newest run of that name
        runs = chosen
    if not runs:
        raise CompareError(f"experiment {experiment!r} has no training runs"
                           + (f" matching --filter {filter_string!r}" if filter_string else ""))
    out = [numbers_for(client, [exp.experiment_id], r, source) for r in runs]
    _label(out)
    return exp, out


def numbers_for(client, exp_ids: list[str], run, source: str = "auto") -> RunNumbers:
    params = run.data.params
    switches = {k: _bool(params.get(p)) for k, p in SWITCHES.items()}
    notes = []
    if PARTIAL_TAG in run.data.tags:
        notes.append(f"tagged {PARTIAL_TAG}: {run.data.tags[PARTIAL_TAG]}")
    if source in ("auto", "eval"):
        evals = [e for e in find_evaluations(client, exp_ids, run.info.run_id)
                 if e.info.status == "FINISHED" and PARTIAL_TAG not in e.data.tags]
        if evals:
            e = evals[0]
            step = e.data.tags.get("semismd.checkpoint_step", "?")
            return RunNumbers(run, dict(e.data.metrics), f"evaluation run {e.info.run_id} (checkpoint step {step}, "
                              f"{e.data.tags.get('semismd.split', '?')})", switches, notes=notes)
        if source == "eval":
            return RunNumbers(run, {}, "no complete evaluation run", switches, notes=notes)
    hist = metric_history(client, run.info.run_id, "val/all/abs_rel")
    src = f"in-loop, step {hist[-1][0]}" if hist else "no complete in-loop evaluation"
    return RunNumbers(run, dict(run.data.metrics), src, switches, notes=notes)


def _label(runs: list[RunNumbers]) -> None:
    """Row labels: the run's recipe tag or name; a label shared by several runs gets the run id's start."""
    base = [r.run.data.tags.get("recipe") or r.name for r in runs]
    for r, b in zip(runs, base):
        r.label = b if base.count(b) == 1 else f"{b} ({r.run_id[:8]})"


# ----------------------------------------------------------------------------- tables


@dataclass
class Table:
    """A table: ``columns`` [(key, header)], ``rows`` [{key: value}] (floats, bools, str, None)."""

    key: str
    title: str
    columns: list[tuple[str, str]]
    rows: list[dict]
    notes: list[str] = field(default_factory=list)

    def markdown(self) -> str:
        lines = [f"## {self.title}", "",
                 "| " + " | ".join(h or k for k, h in self.columns) + " |",
                 "|" + "|".join("---:" if self._numeric(k) else "---" for k, _ in self.columns) + "|"]
        for row in self.rows:
            lines.append("| " + " | ".join(_cell(row.get(k), k) for k, _ in self.columns) + " |")
        lines.append("")
        lines += [f"- {n}" for n in self.notes]
        return "\n".join(lines) + ("\n" if self.notes else "")

    def csv(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow([k for k, _ in self.columns])
        for row in self.rows:
            w.writerow(["" if row.get(k) is None else (repr(row[k]) if isinstance(row[k], float) else row[k])
                        for k, _ in self.columns])
        return buf.getvalue()

    def _numeric(self, key: str) -> bool:
        return any(isinstance(r.get(key), (int, float)) and not isinstance(r.get(key), bool) for r in self.rows)


def _cell(v, key: str) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "✓" if v else "✗"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "–"
        return f"{v:.1f}" if key in ("gpu_mb", "inference_ms", "max_depth") else f"{v:.3f}"
    return str(v).replace("|", "/")


def _metric(r: RunNumbers, prefix: str | None, cam: str, key: str) -> float | None:
    if prefix is None:
        return None
    v = r.metrics.get(f"{prefix}/{cam}/{key}")
    return None if v is None or not math.isfinite(v) else float(v)


def _wxh(tag: str | None) -> str | None:
    """Our tag "448x800" (H x W) in the paper's "800x448" (W x H)."""
    if not tag or "x" not in tag:
        return None
    h, w = tag.split("x", 1)
    return f"{w}x{h}"


def _run_notes(runs: list[RunNumbers]) -> list[str]:
    return [f"{r.label}: {n}" for r in runs for n in r.notes]


def table1(runs: list[RunNumbers], paper: dict) -> Table:
    p = paper["table1"]
    cols = ([("method", "Method"), ("source", "Source")]
            + [(k, p["columns"][k]) for k in ("image_size", "supervision", "dataset")]
            + [("max_depth", "D_max (m)")] + [(k, p["columns"][k]) for k in DEPTH_KEYS]
            + [("switches", "Switches"), ("numbers", "Numbers from"), ("run_id", "MLflow run")])
    rows = []
    d_max = {"ddad": 200.0, "nuscenes": 80.0}
    datasets = ["ddad", "nuscenes"] + sorted({r.dataset for r in runs} - {"ddad", "nuscenes"})
    for ds in datasets:
        rows += [{**{k: v for k, v in row.items()}, "source": PAPER, "max_depth": d_max.get(ds)}
                 for row in p["rows"] if row["dataset"] == ds]
        for r in runs:
            if r.dataset != ds:
                continue
            sup = "Semi" if r.switches.get("L_d") is not False else "Self"
            rows.append({"method": r.label, "source": OURS, "image_size": _wxh(r.run.data.tags.get("semismd.image_size")),
                         "supervision": sup, "dataset": ds, "max_depth": r.metrics.get("val/max_depth_m"),
                         **{k: _metric(r, "val", "all", k) for k in DEPTH_KEYS}, "switches": r.switches_off(),
                         "numbers": r.source, "run_id": r.run_id})
    notes = list(p.get("notes", [])) + [
        "Paper-reported rows are transcribed from the paper (pipeline/paper_results.yaml); \"this project\" rows "
        "are read from MLflow (metrics val/all/*: the first evaluation cap, the dataset's D_max by default)."]
    return Table("table1", p["title"], cols, rows, notes + _run_notes(runs))


def table2(runs: list[RunNumbers], paper: dict) -> Table:
    p = paper["table2"]
    cams = list(p["cameras"])
    cols = ([("method", "Method"), ("source", "Source")] + [(c, c) for c in cams]
            + [("avg", "Avg. (as stated)"), ("mean6", "mean of the six"), ("numbers", "Numbers from"),
               ("run_id", "MLflow run")])
    rows = []
    for row in p["rows"]:
        vals = [row[c] for c in cams]
        rows.append({**row, "source": PAPER, "mean6": sum(vals) / len(vals)})
    ddad = [r for r in runs if r.dataset == "ddad"]
    for r in ddad:
        vals = {c: _metric(r, "val", p["cameras"][c], "abs_rel") for c in cams}
        known = [v for v in vals.values() if v is not None]
        rows.append({"method": r.label, "source": OURS, **vals, "avg": _metric(r, "val", "all", "abs_rel"),
                     "mean6": sum(known) / len(known) if len(known) == len(cams) else None,
                     "numbers": r.source, "run_id": r.run_id})
    notes = list(p.get("notes", []))
    notes.append("Avg. of this project's rows is val/all/abs_rel, the mean of the camera means (as SurroundDepth "
                 "averages), so it equals the mean of the six.")
    if len(ddad) < len(runs):
        notes.append(f"{len(runs) - len(ddad)} selected run(s) are not DDAD runs and have no row here.")
    ours = next(r for r in p["rows"] if r["method"] == "Semi-SMD")
    m6 = sum(ours[c] for c in cams) / len(cams)
    notes.append(f"Semi-SMD as printed: Avg. {ours['avg']:.3f}; the mean of its six cameras: {m6:.3f}.")
    return Table("table2", p["title"], cols, rows, notes)


def _ablation(key: str, runs: list[RunNumbers], paper: dict) -> Table:
    p = paper[key]
    sw = list(p["switches"])
    metric_keys = [k for k in p["columns"] if k in DEPTH_KEYS]
    cap = float(p["max_depth"])
    cols = ([("id", "ID / run"), ("source", "Source"), ("dataset", "Dataset")] + [(s, p["columns"][s]) for s in sw]
            + [(k, p["columns"][k]) for k in metric_keys]
            + [("others", "Other switches"), ("numbers", "Numbers from"), ("run_id", "MLflow run")])
    rows = [{**row, "source": PAPER, "dataset": p["dataset"]} for row in p["rows"]]
    missing = []
    for r in runs:
        prefix = r.prefix_at(cap)
        if prefix is None:
            missing.append(r.label)
        others = {k: v for k, v in r.switches.items() if k not in sw}
        off = [SWITCH_TITLES.get(k, k) for k, v in others.items() if v is False]
        rows.append({"id": r.label, "source": OURS, "dataset": r.dataset, **{s: r.switches.get(s) for s in sw},
                     **{k: _metric(r, prefix, "all", k) for k in metric_keys},
                     "others": "off: " + ", ".join(off) if off else "all on",
                     "numbers": f"{r.source}, {prefix or '-'}/", "run_id": r.run_id})
    notes = [f"Evaluation depth {cap:g} m: metrics val_{cap:g}m/all/* (or val/all/* when the run's first cap is "
             f"{cap:g} m). Switch columns are read from each run's params."]
    if missing:
        notes.append(f"No {cap:g} m evaluation for: {', '.join(missing)}. Train with eval.max_depths: [200, {cap:g}] "
                     f"or run jobs/evaluate.py --max-depth 200 {cap:g} on its checkpoint.")
    return Table(key, p["title"], cols, rows, notes + _run_notes(runs))


def table3(runs, paper) -> Table:
    return _ablation("table3", runs, paper)


def table4(runs, paper) -> Table:
    t = _ablation("table4", runs, paper)
    t.notes.append("With L_d off this project's loss balance has no anchor (the weights become 1), so a row "
                   "without L_d is not the paper's row ⑤ (see docs/decisions.md).")
    return t


def table5(paper: dict, benchmark: dict | None = None, where: str = "") -> Table:
    p = paper["table5"]
    cols = [("method", p["columns"]["method"]), ("source", "Source"), ("gpu_mb", p["columns"]["gpu_mb"]),
            ("inference_ms", p["columns"]["inference_ms"]), ("setting", "Measured on")]
    rows = [{**row, "source": PAPER} for row in p["rows"]]
    notes = list(p.get("notes", []))
    if benchmark is None:
        notes.append("No benchmark given: run python jobs/benchmark_model.py --json bench/model.json and pass "
                     "--benchmark bench/model.json.")
    else:
        try:
            results = benchmark["results"]
            for res in results:
                gpu = res.get("infer_peak_mib") if res["device"] == "cuda" else None
                setting = (f"{res['device']}{' ' + benchmark.get('cuda_device', '') if res['device'] == 'cuda' else ''}"
                           f", {res['height']}x{res['width']}, {res['amp']}, SAM {res.get('sam', '?')}")
                rows.append({"method": "Semi-SMD", "source": OURS, "gpu_mb": gpu,
                             "inference_ms": float(res["infer_ms_per_frame"]), "setting": setting})
                if gpu is None:
                    notes.append(f"{setting}: no GPU memory on CPU (peak RSS increase "
                                 f"{res.get('infer_peak_rss_increase_mib', float('nan')):.1f} MiB).")
        except (KeyError, TypeError, ValueError) as e:
            raise CompareError(f"benchmark file {where!r}: not a jobs/benchmark_model.py report ({type(e).__name__}: {e})") from None
        notes.append("This project's time is per frame = per sample (2 frames x 6 cameras) / 2, as the "
                     "benchmark labels it; memory is peak allocated above the model (MiB).")
    return Table("table5", p["title"], cols, rows, notes)


# ----------------------------------------------------------------------------- curves


def curve_series(client, runs: list[RunNumbers], key: str, by: str = "step") -> dict[str, list[tuple[float, float]]]:
    """{run label: [(step or epoch, value)]} from ``metric_history`` (one value per step)."""
    out = {}
    for r in runs:
        hist = metric_history(client, r.run_id, key)
        if by == "epoch":
            spe = r.steps_per_epoch
            if spe is None:
                continue
            hist = [(s / spe, v) for s, v in hist]
        out[r.label] = [(float(s), float(v)) for s, v in hist if math.isfinite(v)]
    return out
