"""jobs/compare_runs.py and pipeline/compare.py on two tiny synthetic runs with different switches,
trained into a real MLflow store (sqlite in a temporary folder).

Independent references: ``mlflow.search_runs`` (the DataFrame MLflow itself builds) and the
evaluation job's own metrics.json for the table values, the paper's numbers parsed here from
pipeline/paper_results.yaml (and a few checked against the LaTeX source), and MLflow's raw
metric history for the one-value-per-step reader.
"""
from __future__ import annotations

import csv
import importlib.util
import json
import math
import re
import time
from pathlib import Path

import cv2
import pytest
import torch
import yaml

from pipeline.train.config import load_config
from shared_data import require

REPO = Path(__file__).resolve().parents[1]
PAPER_TEX = Path(__file__).resolve().parents[2] / "shared" / "docs" / "paper" / "semi-smd.tex"
EXP = "cmp"


def _job(name):
    spec = importlib.util.spec_from_file_location(f"job_{name}", REPO / "jobs" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """Runs A (all modules) and B (no STST, recipe tag "no-st"), 2 steps each, evaluated in the
    loop at steps 1 and 2; B also evaluated by jobs/evaluate.py (so its numbers come from there)."""
    import os

    from pipeline.sources.synthetic import SyntheticWorld
    from pipeline.train import trainer as tr
    from pipeline.writer import write_shards

    root = tmp_path_factory.mktemp("compare")

    class One(SyntheticWorld):
        def specs(self):
            return super().specs()[:1]

    write_shards(One(scenes=1, frames_per_scene=2, height=64, width=96, seed=0, split="train"), root / "s" / "train",
                 samples_per_shard=1, progress=False)
    write_shards(SyntheticWorld(scenes=1, frames_per_scene=2, height=64, width=96, seed=0, split="val"),
                 root / "s" / "val", samples_per_shard=1, progress=False)
    uri = f"sqlite:///{root / 'mlflow.db'}"
    os.environ["MLFLOW_TRACKING_URI"] = uri
    os.environ["MLFLOW_DISABLE_TELEMETRY"] = "true"
    torch.set_num_threads(1)
    results = {}
    try:
        for name, stst in (("A", True), ("B", False)):
            cfg = load_config(REPO / "jobs/configs/synthetic.yaml", {
                "run": name, "runs_dir": str(root / "runs"),
                "data": {"shards": str(root / "s"), "num_workers": 0, "val_num_workers": 0, "shuffle_buffer": 0},
                "model": {"use_sam": False, "use_stst": stst}, "loss": {"use_semantic": False},
                "train": {"epochs": 2, "log_every": 1, "progress_bar": False}, "schedule": {"warmup_epochs": 0},
                "eval": {"every_steps": 1, "at_end": True, "num_vis": 0}, "checkpoint": {"every_steps": 0},
                "tracking": {"experiment": EXP}})
            results[name] = tr.run(cfg)
            assert results[name].status == "FINISHED"
    finally:
        os.environ.pop("MLFLOW_TRACKING_URI", None)
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    client.set_tag(results["B"].mlflow_run_id, "recipe", "no-st")  # as the named ablation recipes will
    out = root / "evalB"
    assert _job("evaluate").main(["--run", str(results["B"].run_dir), "--shards", str(root / "s"), "--out", str(out),
                                  "--num-workers", "0", "--no-progress"]) == 0
    return {"root": root, "uri": uri, "A": results["A"], "B": results["B"], "evalB": out, "client": client}


def test_compare_runs_tables_equal_mlflow_and_the_paper_and_plot_one_curve_per_run(store, tmp_path, capsys):
    import mlflow

    out = tmp_path / "report"
    assert _job("compare_runs").main(["--experiment", EXP, "--out", str(out), "--tracking-uri", store["uri"]]) == 0
    printed = capsys.readouterr().out
    assert "Table I" in printed and "paper-reported" in printed
    report = json.loads((out / "report.json").read_text())
    a_id, b_id = store["A"].mlflow_run_id, store["B"].mlflow_run_id
    assert [r["run_id"] for r in report["runs"]] == [a_id, b_id]  # the two training runs, not the evaluation run

    # Table I: this project's rows equal what MLflow returns (A: in-loop, B: its evaluation run's JSON)
    mlflow.set_tracking_uri(store["uri"])
    df = mlflow.search_runs(experiment_names=[EXP]).set_index("run_id")
    evalB = json.loads((store["evalB"] / "metrics.json").read_text())["metrics"]
    t1 = {r["run_id"]: r for r in _rows(out / "table1.csv") if r["source"] == "this project"}
    keys = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
    for k in keys:
        assert float(t1[a_id][k]) == df.loc[a_id, f"metrics.val/all/{k}"], k
        assert float(t1[b_id][k]) == evalB[f"val/all/{k}"], k
    assert t1[a_id]["method"] == "A" and t1[b_id]["method"] == "no-st"  # name, or the recipe tag
    assert "in-loop, step 2" in t1[a_id]["numbers"] and "evaluation run" in t1[b_id]["numbers"]
    assert (t1[a_id]["switches"], t1[b_id]["switches"]) == ("off: SAM, L_seg", "off: ST, SAM, L_seg")
    # Table III: rows labelled by the switches read from the params
    t3 = {r["run_id"]: r for r in _rows(out / "table3.csv") if r["source"] == "this project"}
    assert (t3[a_id]["ST"], t3[b_id]["ST"]) == ("True", "False")
    assert t3[a_id]["SAM"] == t3[b_id]["SAM"] == "False" and t3[a_id]["DM"] == "True"
    assert float(t3[a_id]["abs_rel"]) == df.loc[a_id, "metrics.val/all/abs_rel"]  # synthetic D_max is 80 m

    # the paper's rows equal the data file, table by table
    paper = yaml.safe_load((REPO / "pipeline" / "paper_results.yaml").read_text())["tables"]
    for key, t in paper.items():
        rows = [r for r in _rows(out / f"{key}.csv") if r["source"] == "paper-reported"]
        assert len(rows) == len(t["rows"]), key
        for got, want in zip(rows, t["rows"]):
            for col, v in want.items():
                if isinstance(v, bool):
                    assert got[col] == str(v), (key, col)
                elif isinstance(v, (int, float)):
                    assert float(got[col]) == pytest.approx(v, abs=1e-12), (key, col)
                else:
                    assert got[col] == v, (key, col)
    t2 = [r for r in _rows(out / "table2.csv") if r["method"] == "Semi-SMD"][0]
    assert float(t2["avg"]) == 0.155 and round(float(t2["mean6"]), 3) == 0.168  # both printed, and said so
    assert "0.155" in printed and "0.168" in printed

    # curves: every figure exists and has one line per run
    assert report["figures"]
    for name, fig in report["figures"].items():
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[0] > 100, name
        assert fig["labels"] == ["A", "no-st"], name
    fig7 = report["figures"]["fig7_val_all_abs_rel_step.png"]
    assert fig7["points"] == {"A": 2, "no-st": 2}  # evaluations at steps 1 and 2
    curves = _rows(out / "curves.csv")
    for rid in (a_id, b_id):  # each run's own curve, as MLflow holds it
        hist = store["client"].get_metric_history(rid, "val/all/abs_rel")
        mine = sorted((float(r["x"]), float(r["value"])) for r in curves
                      if r["run_id"] == rid and r["metric"] == "val/all/abs_rel" and r["x_axis"] == "step")
        assert mine == sorted((float(m.step), m.value) for m in hist)

    # logged as a comparison run, kept out of the training runs
    client = store["client"]
    comp = [r for r in client.search_runs([client.get_experiment_by_name(EXP).experiment_id])
            if r.data.tags.get("semismd.kind") == "comparison"]
    assert len(comp) == 1 and set(comp[0].data.tags["semismd.compared"].split(",")) == {a_id, b_id}
    assert "tables.md" in [a.path for a in client.list_artifacts(comp[0].info.run_id)]


def test_filter_and_run_names_select_runs(store, tmp_path):
    job = _job("compare_runs")
    out = tmp_path / "f"
    assert job.main(["--experiment", EXP, "--filter", "params.`model.use_stst` = 'False'", "--out", str(out),
                     "--tracking-uri", store["uri"], "--no-mlflow-log"]) == 0
    assert [r["name"] for r in json.loads((out / "report.json").read_text())["runs"]] == ["B"]
    out2 = tmp_path / "n"
    assert job.main(["--experiment", EXP, "--runs", "A", "--out", str(out2), "--tracking-uri", store["uri"],
                     "--no-mlflow-log", "--source", "loop"]) == 0
    [run] = json.loads((out2 / "report.json").read_text())["runs"]
    assert run["name"] == "A" and run["switches"]["ST"] is True


def test_compare_runs_bad_input_exits_2_and_writes_nothing(store, tmp_path, capsys):
    job = _job("compare_runs")
    out = tmp_path / "r"
    base = ["--out", str(out), "--tracking-uri", store["uri"], "--no-mlflow-log"]
    cases = [
        (["--experiment", "nope"], "no MLflow experiment 'nope'"),
        (["--experiment", EXP, "--runs", "A", "Z"], "no training run named 'Z'"),
        (["--experiment", EXP, "--filter", "params.x ==== 1"], "--filter"),
        (["--experiment", EXP, "--benchmark", str(tmp_path / "none.json")], "--benchmark"),
        (["--experiment", EXP, "--tracking-uri", f"sqlite:///{tmp_path / 'typo.db'}"], "does not exist"),
    ]
    for extra, message in cases:
        assert job.main(base + extra) == 2, message  # the last --tracking-uri wins
        assert message in capsys.readouterr().err, message
        assert not out.exists()
    assert not (tmp_path / "typo.db").exists()
    out.mkdir()
    (out / "mine.txt").write_text("x")
    assert job.main(["--experiment", EXP, *base]) == 2
    assert "not empty" in capsys.readouterr().err and (out / "mine.txt").read_text() == "x"


def test_table5_reads_the_model_benchmark(store, tmp_path):
    from pipeline import compare as cmp

    bench = {"results": [{"device": "cuda", "height": 448, "width": 800, "amp": "bf16", "sam": "mobilesam",
                          "infer_ms_per_frame": 123.5, "infer_peak_mib": 4321.0},
                         {"device": "cpu", "height": 64, "width": 96, "amp": "no", "sam": "tiny",
                          "infer_ms_per_frame": 50.0, "infer_peak_rss_increase_mib": 12.0}], "cuda_device": "H100"}
    t = cmp.table5(cmp.load_paper(), bench)
    ours = [r for r in t.rows if r["source"] == cmp.OURS]
    assert [(r["gpu_mb"], r["inference_ms"]) for r in ours] == [(4321.0, 123.5), (None, 50.0)]
    with pytest.raises(cmp.CompareError, match="not a jobs/benchmark_model.py report"):
        cmp.table5(cmp.load_paper(), {"results": [{"device": "cuda"}]}, "b.json")


def test_metric_history_keeps_one_value_per_step_the_latest(store):
    """A resumed run logs again the steps between its last checkpoint and the kill."""
    from mlflow.entities import Metric

    from pipeline.compare import metric_history

    client = store["client"]
    exp = client.get_experiment_by_name(EXP)
    run = client.create_run(exp.experiment_id, run_name="resumed", tags={"semismd.kind": "comparison"})
    t0 = int(time.time() * 1000)
    logged = [(1, 1.0, t0), (2, 2.0, t0 + 1), (3, 3.0, t0 + 2), (2, 20.0, t0 + 10), (3, 30.0, t0 + 11), (4, 4.0, t0 + 12)]
    client.log_batch(run.info.run_id, metrics=[Metric("val/all/abs_rel", v, ts, s) for s, v, ts in logged])
    assert len(client.get_metric_history(run.info.run_id, "val/all/abs_rel")) == 6  # MLflow keeps both
    assert metric_history(client, run.info.run_id, "val/all/abs_rel") == [(1, 1.0), (2, 20.0), (3, 30.0), (4, 4.0)]
    client.set_terminated(run.info.run_id)


def test_paper_numbers_file_matches_the_latex_tables():
    """Spot checks of the transcription against ../shared/docs/paper/semi-smd.tex itself."""
    require(PAPER_TEX)
    tex = PAPER_TEX.read_text()
    paper = yaml.safe_load((REPO / "pipeline" / "paper_results.yaml").read_text())["tables"]
    def nums(s: str) -> list[float]:
        s = re.sub(r"\\color(first|second|third)", " ", s)
        return [float(x) for x in re.findall(r"(?<![\w.])\d+\.\d+(?![\w.])", s)]

    # Table II, the Semi-SMD row: six cameras then Avg.
    row = re.search(r"Ours\s*&(.*?)\\\\\s*\\bottomrule", tex[tex.index("tab:percamera"):], re.S).group(1)
    ours = next(r for r in paper["table2"]["rows"] if r["method"] == "Semi-SMD")
    assert nums(row) == [ours[c] for c in ("CAM-01", "CAM-05", "CAM-06", "CAM-07", "CAM-08", "CAM-09", "avg")]
    # Table I, Semi-SMD on DDAD (the first "Ours" row of the table)
    t1 = tex[tex.index("tab:withbaseline"):]
    row = re.search(r"Ours &(.*?)\\\\", t1, re.S).group(1)
    want = next(r for r in paper["table1"]["rows"] if r["method"] == "Semi-SMD" and r["dataset"] == "ddad")
    assert nums(row) == [want[k] for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")]
    # Table IV row 5 (no L_d)
    t4 = tex[tex.index("tab:abla-loss"):]
    row = re.search(r"ding\{176\}(.*?)\\\\", t4, re.S).group(1)
    r5 = paper["table4"]["rows"][0]
    assert nums(row) == [r5[k] for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a3")]
    assert math.isclose(sum(ours[c] for c in ("CAM-01", "CAM-05", "CAM-06", "CAM-07", "CAM-08", "CAM-09")) / 6, 0.168)


def test_compare_runs_finds_the_store_training_logs_to_by_default(store, tmp_path, monkeypatch, capsys):
    """Without --tracking-uri or MLFLOW_TRACKING_URI, compare_runs reads the store a training run of
    the experiment's job logs to by default (training's own resolver, run from the same folder)."""
    import shutil

    from pipeline.train.tracking import resolve_tracking_uri

    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.chdir(tmp_path)
    cfg = load_config(REPO / "jobs/configs/synthetic.yaml", {"tracking": {"experiment": EXP}, "job": EXP})
    uri, is_default = resolve_tracking_uri(cfg.tracking.tracking_uri, Path(cfg.runs_dir) / cfg.job)
    assert is_default and uri.startswith("sqlite:///")
    db = Path(uri[len("sqlite:///"):])
    db.parent.mkdir(parents=True)
    shutil.copy(store["uri"][len("sqlite:///"):], db)  # the fixture's runs, where training would have put them
    out = tmp_path / "report"
    assert _job("compare_runs").main(["--experiment", EXP, "--out", str(out), "--no-mlflow-log"]) == 0
    names = {r["name"] for r in json.loads((out / "report.json").read_text())["runs"]}
    assert names == {"A", "B"}
    # elsewhere the default store does not exist: refused by name, not created empty
    monkeypatch.chdir(tmp_path / "report")
    assert _job("compare_runs").main(["--experiment", EXP, "--out", str(tmp_path / "r2"), "--no-mlflow-log"]) == 2
    err = capsys.readouterr().err
    assert "does not exist (the default for experiment 'cmp'" in err and not (tmp_path / "report" / "runs").exists()


def test_curve_titles_and_axes_are_named_as_the_paper_names_them():
    """Readable names instead of MLflow keys: the metric as the paper writes it, the dataset, D_max."""
    from types import SimpleNamespace

    from pipeline.compare import curve_labels

    run = SimpleNamespace(dataset="ddad", metrics={"val/max_depth_m": 200.0})
    a1 = curve_labels("val/all/a1", "step", [run])
    assert a1 == {"title": "Validation δ<1.25, all cameras, ddad, D_max 200 m", "xlabel": "training step",
                  "ylabel": "δ<1.25"}
    at80 = curve_labels("val_80m/all/abs_rel", "epoch", [run])
    assert at80["title"] == "Validation AbsRel, all cameras, ddad, D_max 80 m" and at80["xlabel"] == "epoch"
    assert curve_labels("train/depth", "step", [run])["ylabel"] == "sparse depth loss L_d"
    for key in ("val/all/abs_rel", "val/all/a1", "train/loss"):  # no raw key left in what is drawn
        assert key not in " ".join(curve_labels(key, "step", [run]).values())
