"""The learning benchmark: does training produce a good metric-depth model, and how fast?

``jobs/benchmark_learning.py`` parses the command line and calls :func:`main`.  It builds (or reuses)
synthetic training shards and validation shards of a *different seed* (other worlds, never seen in
training; they carry the exact dense depth), trains each variant of the synthetic recipe as shipped
(``jobs/configs/synthetic.yaml``; a variant only flips switches) for the same wall-clock budget of
training (evaluation time is not counted), evaluates at fixed intervals of that clock, and prints and
plots, against minutes and steps: validation AbsRel and δ<1.25 against the exact dense depth (every
non-sky pixel: the referee) and against the LiDAR (what a real dataset can measure), and the
ego-motion error (cm and degrees per frame) on the validation pairs and on the training pairs (the
trainer's running mean since the previous evaluation).  ``jobs/train_synthetic.py`` with the same
shards and ``--train.max_minutes`` learns the same: this module only calls the trainer.

Variants: ``full``, ``paper_pose`` (the motion is the pose net's, ``model.pose_refine=none``: the
paper's form, without the direct alignment the recipe uses), ``no_stst``, ``no_sam``, ``no_dm``,
``no_curvature`` (with a 200-step warm-up: see ``VARIANTS``), ``no_depth``, ``depth_only`` (the sparse depth loss alone), any named ablation of ``jobs/configs/ablations/`` (e.g. ``t3-1``), and
``NAME=key=value;key=value`` for an ad-hoc variant (``lr2e4=optim.lr=2e-4``).

``--repeats N`` trains every variant N times, interleaved (``full, depth_only, full, depth_only``):
the machine's speed drifts over an hour, so running one variant's repeats back to back would give
it the other hour.  Repeat r trains with the seed ``train.seed + r - 1`` (the recipe's, 0, or the
``--set``'s): the trainer reseeds every step from (seed, step), so two runs of one seed follow the
same trajectory step for step and differ only where the budget stops them, which is not another
run.  The first run of a variant keeps its name in the JSON, the later ones are ``NAME.2`` ...
``NAME.N``; each entry names its ``variant``, ``repeat`` and ``seed``, and a summary table gives,
per variant over its runs, the seeds, the mean, lowest and highest dense AbsRel at the end and the
mean of the median of the last three evaluations.

``--report A.json B.json ...`` trains nothing: it prints the tables of results that earlier
invocations wrote, as one comparison (:func:`merge_results`: the files must hold the same worlds; a
variant that comes again with the same recipe and another seed is another run of it, ``NAME.2``,
and the summary averages its runs; the same name with another recipe, or the same recipe and
seed again, is refused).  What a long comparison needs
when its variants do not fit one sitting: the tables at equal steps read across the invocations.

``--train-lidar BEAMSxFIRINGS`` renders the training worlds with a LiDAR of that resolution (its own
shard folder; the validation worlds keep theirs): ``64x2048`` puts returns on ~64 % of a 64x96 image,
so the depth loss becomes nearly dense supervision, the ceiling of what the depth network learns in
the budget when it is told the depth almost everywhere.

JSON: ``{"config": {..., "train_lidar": [beams, firings] or null, "motion_baselines": {"mean"|"zero": {"train_cm", "val_cm"}}}, "variants": {name: {"variant", "repeat", "seed", "overrides": [...], "steps": ..., "points": [{"minutes",
"step", "abs_rel", "a1" (LiDAR), "dense_abs_rel", "dense_a1" (exact dense depth), "trans_cm",
"rot_deg" (validation pairs), "spread_cm", "true_spread_cm" (how much the predicted / true
translations vary over the validation pairs: 0 for a net that predicts one motion for all),
"train_trans_cm", "train_rot_deg" (training pairs, None at step 0),
"cameras": {cam: dense AbsRel}}, ...]}}}``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
RECIPE = REPO_ROOT / "jobs" / "configs" / "synthetic.yaml"

# The variants of issues 9 and 18 (the paper's Tables III/IV switches, one at a time from the full model).
VARIANTS = {
    "full": [],
    "paper_pose": ["--set", "model.pose_refine=none"],  # the paper's pose net's motion, no alignment
    "no_stst": ["--set", "model.use_stst=false"],
    "no_sam": ["--set", "model.use_sam=false", "--set", "loss.use_semantic=false"],
    "no_dm": ["--set", "model.use_depth_in_pose=false"],
    # and a 200-step warm-up: with the recipe's 32 the depth collapsed to its lower bound within 10-60 steps
    # on seeds 0, 1 and 2 (the curvature term is what holds it off; docs/decisions.md), so the row would
    # measure a collapse, not the term
    "no_curvature": ["--set", "loss.use_curvature=false", "--set", "schedule.warmup_min_steps=200"],
    "no_depth": ["--set", "loss.use_depth=false"],
    "depth_only": ["--set", "loss.use_curvature=false", "--set", "loss.use_reprojection=false",
                   "--set", "loss.use_semantic=false"],
}


def variant_overrides(spec: str) -> tuple[str, list[str]]:
    """A --variants entry -> (name, override tokens)."""
    if "=" in spec:
        name, _, body = spec.partition("=")
        tokens = []
        for kv in filter(None, body.split(";")):
            tokens += ["--set", kv]
        return name, tokens
    if spec in VARIANTS:
        return spec, list(VARIANTS[spec])
    from pipeline.train.config import load_ablations

    if spec in load_ablations():
        return spec, ["--ablation", spec]
    raise SystemExit(f"benchmark_learning: unknown variant {spec!r} (known: {', '.join(VARIANTS)}, the names in "
                     f"jobs/configs/ablations/, or NAME=key=value;key=value)")


def build_world(out: Path, split: str, scenes: int, frames: int, height: int, width: int, seed: int,
                per_shard: int, workers: int, lidar: tuple[int, int] | None = None) -> None:
    """Shards of the synthetic world at ``out`` (kept when a complete set with these arguments is there).
    Validation worlds carry the exact dense depth (the default for split val).  ``lidar``: (beams,
    firings per turn) of the world's LiDAR; None: scaled to the image (``default_lidar``)."""
    from pipeline.sources.synthetic import SyntheticWorld
    from pipeline.writer import write_shards

    beams, firings = lidar if lidar is not None else (None, None)
    world = SyntheticWorld(scenes, frames, height, width, seed=seed, split=split, lidar_beams=beams,
                           lidar_azimuth_steps=firings)
    t0 = time.perf_counter()
    manifest = write_shards(world, out, samples_per_shard=per_shard, workers=workers, progress=False)
    print(f"{split} shards: {out} ({manifest['total_samples']} samples, seed {seed}; "
          f"{time.perf_counter() - t0:.0f} s)", flush=True)


def true_translations(world):
    """[pairs, 3] metres: the translation of each pair's T_src_tgt = inv(T_world_ego(source)) @
    T_world_ego(target), from the world's trajectories (no rendering)."""
    import numpy as np

    out = []
    for spec in world.specs():
        sc = world.scene(spec.scene)
        T_src = sc.T_world_ego(float(world.source_frame(spec.frame)))
        out.append((np.linalg.inv(T_src) @ sc.T_world_ego(float(spec.frame)))[:3, 3])
    return np.array(out)


def motion_baselines(train_world, val_world) -> dict:
    """The translation error (cm/frame) of the two constant predictors a pose net must beat: always the
    training pairs' mean motion, and no motion; on the training and on the validation pairs."""
    import numpy as np

    tr, va = true_translations(train_world), true_translations(val_world)
    mean = tr.mean(0)

    def err(t, c):
        return 100.0 * float(np.linalg.norm(t - c, axis=1).mean())

    return {"mean": {"train_cm": err(tr, mean), "val_cm": err(va, mean)},
            "zero": {"train_cm": err(tr, 0.0), "val_cm": err(va, 0.0)}}


def _cm(metres: float | None) -> float | None:
    return None if metres is None else 100.0 * metres


def _metrics_point(m: dict) -> dict:
    """One evaluation's figures (its ``metrics``) as a benchmark point's fields."""
    dense = "val_dense/all/abs_rel" in m
    pre = "val_dense" if dense else "val"
    cams = sorted({k.split("/")[1] for k in m if k.startswith(pre + "/") and k.endswith("/abs_rel")} - {"all"})
    return {"abs_rel": m["val/all/abs_rel"],
            "a1": m["val/all/a1"],
            "dense_abs_rel": m.get("val_dense/all/abs_rel"),
            "dense_a1": m.get("val_dense/all/a1"),
            "trans_cm": 100.0 * m["val/pose/trans_err_m"],
            "rot_deg": m["val/pose/rot_err_deg"],
            "spread_cm": _cm(m.get("val/pose/pred_spread_m")),
            "true_spread_cm": _cm(m.get("val/pose/true_spread_m")),
            "cameras": {c: m[f"{pre}/{c}/abs_rel"] for c in cams}}


def read_points(run_dir: Path) -> list[dict]:
    """The evaluation points the trainer wrote to <run>/eval/step-*.json, in step order.  A run with a
    weight average (train.ema_decay) is scored by the average; with eval.raw_weights_too its point
    also holds the raw weights' figures at the same step (``raw``)."""
    points = []
    for path in sorted((run_dir / "eval").glob("step-*.json")):
        d = json.loads(path.read_text())
        tp = d.get("train_pose") or {}
        point = {"minutes": float(d.get("train_minutes", float("nan"))), "step": int(d["step"]),
                 "weights": d.get("weights", "raw"), **_metrics_point(d["metrics"]),
                 "train_trans_cm": 100.0 * tp["trans_err_m"] if tp else None,
                 "train_rot_deg": tp.get("rot_err_deg")}
        if d.get("raw_weights"):
            point["raw"] = _metrics_point(d["raw_weights"])
        points.append(point)
    return points


PLOTTED = [("dense_abs_rel", "AbsRel, exact dense depth (val)"), ("dense_a1", "δ<1.25, exact dense depth (val)"),
           ("abs_rel", "AbsRel, LiDAR (val)"), ("trans_cm", "translation error, cm/frame"),
           ("rot_deg", "rotation error, °/frame")]


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(PLOTTED), figsize=(4.2 * len(PLOTTED), 8), squeeze=False)
    for row, x in enumerate(("minutes", "step")):
        for col, (k, title) in enumerate(PLOTTED):
            ax = axes[row][col]
            for i, (name, v) in enumerate(result["variants"].items()):
                pts = [p for p in v["points"] if p.get(k) is not None]
                line, = ax.plot([p[x] for p in pts], [p[k] for p in pts], marker="o", ms=3, label=name)
                if k in ("trans_cm", "rot_deg"):  # the training pairs' error, dashed, same colour
                    tk = "train_" + k
                    tp = [p for p in v["points"] if p.get(tk) is not None]
                    ax.plot([p[x] for p in tp], [p[tk] for p in tp], ls="--", color=line.get_color(), lw=1)
            ax.set_xlabel("training minutes" if x == "minutes" else "step")
            ax.set_title(title + (" (dashed: training pairs)" if k in ("trans_cm", "rot_deg") else ""), fontsize=9)
            ax.grid(alpha=0.3)
            if k in ("abs_rel", "dense_abs_rel", "trans_cm", "rot_deg"):
                ax.set_yscale("log")
    axes[0][0].legend(fontsize=8)
    c = result["config"]
    fig.suptitle(f"Learning benchmark, synthetic world {c['height']}×{c['width']}: {c['train_pairs']} training pairs "
                 f"(seed {c['train_seed']}), {c['val_pairs']} held-out validation pairs (seed {c['val_seed']}), "
                 f"{c['minutes']:g} min of training per variant, D_max 80 m")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)


def _f(v, fmt: str) -> str:
    return format(v, fmt) if v is not None else "–"


def table(result: dict) -> str:
    """Per variant at the end of its budget; ``last-3 dense`` is the median dense AbsRel of its last
    three evaluations (the runs swing between evaluations, so one point can mislead)."""
    import numpy as np

    head = (f"{'variant':<16} {'steps':>6} {'dense AbsRel':>12} {'dense δ<1.25':>12} {'LiDAR AbsRel':>12} "
            f"{'LiDAR δ<1.25':>12} {'val t cm':>8} {'t spread':>8} {'train t cm':>10} {'val r °':>7} "
            f"{'best dense':>10} {'last-3 dense':>12}")
    lines = [head, "-" * len(head)]
    for key, label in (("mean", "predict mean t"), ("zero", "predict no t")):
        b = (result.get("config") or {}).get("motion_baselines", {}).get(key)
        if b:
            lines.append(f"{label:<16} {'':>6} {'':>12} {'':>12} {'':>12} {'':>12} {b['val_cm']:>8.1f} "
                         f"{0.0:>8.1f} {b['train_cm']:>10.1f}")
    # the untrained network depends on the seed (its initialisation): one row per seed, from the first
    # variant trained with it, labelled with the seed where the runs have more than one (a switched-off
    # module changes it too: the docs give those variants' step 0)
    seeds = {v.get("seed") for v in result["variants"].values()}
    shown: set = set()
    for name, v in result["variants"].items():
        pts = v["points"]
        if not pts:
            lines.append(f"{name:<16} (no evaluation)")
            continue
        if v.get("seed") not in shown and pts[0]["step"] == 0:
            p0 = pts[0]
            if not shown and p0.get("true_spread_cm") is not None:
                lines.append(f"{'true motion':<16} {'':>6} {'':>12} {'':>12} {'':>12} {'':>12} {0.0:>8.1f} "
                             f"{p0['true_spread_cm']:>8.1f}")
            label = f"untrained s{v.get('seed')}" if len(seeds) > 1 else "untrained"
            lines.append(f"{label:<16} {0:>6d} {_f(p0['dense_abs_rel'], '12.3f')} {_f(p0['dense_a1'], '12.3f')} "
                         f"{p0['abs_rel']:>12.3f} {p0['a1']:>12.3f} {p0['trans_cm']:>8.1f} "
                         f"{_f(p0.get('spread_cm'), '8.1f')} {'':>10} {p0['rot_deg']:>7.3f}")
            shown.add(v.get("seed"))
        last = pts[-1]
        dense = [p["dense_abs_rel"] for p in pts if p.get("dense_abs_rel") is not None]
        lines.append(f"{name:<16} {last['step']:>6d} {_f(last['dense_abs_rel'], '12.3f')} {_f(last['dense_a1'], '12.3f')} "
                     f"{last['abs_rel']:>12.3f} {last['a1']:>12.3f} {last['trans_cm']:>8.1f} "
                     f"{_f(last.get('spread_cm'), '8.1f')} {_f(last['train_trans_cm'], '10.1f')} {last['rot_deg']:>7.3f} "
                     f"{_f(min(dense) if dense else None, '10.3f')} "
                     f"{_f(float(np.median(dense[-3:])) if dense else None, '12.3f')}")
    return "\n".join(lines)


def summary(result: dict) -> dict[str, dict]:
    """Per variant over its runs (``--repeats``): {name: {"runs", "seeds", "steps" (mean), "dense_end" (mean),
    "dense_end_min", "dense_end_max", "dense_last3" (mean of each run's median of its last three
    evaluations)}}; runs without a dense evaluation after step 0 are left out."""
    import numpy as np

    groups: dict[str, list[dict]] = {}
    for key, v in result["variants"].items():
        dense = [p["dense_abs_rel"] for p in v["points"] if p["step"] > 0 and p.get("dense_abs_rel") is not None]
        if dense:
            groups.setdefault(v.get("variant", key), []).append(
                {"seed": v.get("seed"), "steps": v["points"][-1]["step"], "end": dense[-1],
                 "last3": float(np.median(dense[-3:]))})
    return {name: {"runs": len(g), "seeds": [r["seed"] for r in g], "steps": float(np.mean([r["steps"] for r in g])),
                   "dense_end": float(np.mean([r["end"] for r in g])),
                   "dense_end_min": min(r["end"] for r in g), "dense_end_max": max(r["end"] for r in g),
                   "dense_last3": float(np.mean([r["last3"] for r in g]))} for name, g in groups.items()}


def table_summary(result: dict) -> str:
    head = (f"{'variant':<16} {'runs':>4} {'seeds':>8} {'mean steps':>10} {'dense AbsRel at the end: mean':>30} "
            f"{'lowest':>7} {'highest':>7} {'mean of last-3 medians':>23}")
    lines = ["over the repeats (each variant's runs):", head, "-" * len(head)]
    for name, g in summary(result).items():
        seeds = ",".join("?" if x is None else str(x) for x in g["seeds"])
        lines.append(f"{name:<16} {g['runs']:>4d} {seeds:>8} {g['steps']:>10.0f} {g['dense_end']:>30.3f} "
                     f"{g['dense_end_min']:>7.3f} {g['dense_end_max']:>7.3f} {g['dense_last3']:>23.3f}")
    return "\n".join(lines)


def at_equal_steps(result: dict) -> tuple[int, dict[str, dict]]:
    """The variants compared at equal steps as well as equal minutes (the machine is shared, so the
    minutes a step takes vary): S = the fewest steps any variant reached, and for each variant its
    last evaluation at or before step S -> (S, {name: point})."""
    ends = [v["points"][-1]["step"] for v in result["variants"].values() if v["points"]]
    if not ends:
        return 0, {}
    S = min(ends)
    return S, {name: max((p for p in v["points"] if p["step"] <= S), key=lambda p: p["step"])
               for name, v in result["variants"].items() if v["points"]}


def weight_average_rows(result: dict) -> dict[str, dict]:
    """For each variant that evaluated its weight average and its raw weights at the same steps
    (eval.raw_weights_too): over its evaluations after step 0, the dense AbsRel's mean, its median of the
    last three, and its swing (the mean |change| from one evaluation to the next), for the average and
    for the raw weights -> {name: {"evals", "avg": {...}, "raw": {...}}}."""
    import numpy as np

    out = {}
    for name, v in result["variants"].items():
        pts = [p for p in v["points"] if p["step"] > 0 and p.get("raw") and p.get("dense_abs_rel") is not None]
        if not pts:
            continue
        row = {"evals": len(pts)}
        for which, series in (("avg", [p["dense_abs_rel"] for p in pts]), ("raw", [p["raw"]["dense_abs_rel"] for p in pts])):
            row[which] = {"end": series[-1], "mean": float(np.mean(series)), "last3": float(np.median(series[-3:])),
                          "swing": float(np.mean(np.abs(np.diff(series)))) if len(series) > 1 else None}
        out[name] = row
    return out


def table_weight_average(result: dict) -> str:
    rows = weight_average_rows(result)
    if not rows:
        return ""
    head = (f"{'variant':<16} {'evals':>5} {'weights':>8} {'dense end':>9} {'mean':>7} {'last-3':>7} "
            f"{'swing':>7}")
    lines = ["the weight average against the raw weights, evaluated at the same steps (dense AbsRel; swing: "
             "mean |change| between evaluations):", head, "-" * len(head)]
    for name, r in rows.items():
        for which, label in (("avg", "average"), ("raw", "raw")):
            x = r[which]
            lines.append(f"{name if which == 'avg' else '':<16} {r['evals'] if which == 'avg' else '':>5} "
                         f"{label:>8} {x['end']:>9.3f} {x['mean']:>7.3f} {x['last3']:>7.3f} {_f(x['swing'], '7.3f')}")
    return "\n".join(lines)


def table_equal_steps(result: dict) -> str:
    S, pts = at_equal_steps(result)
    head = (f"{'variant':<16} {'step':>6} {'minutes':>7} {'dense AbsRel':>12} {'dense δ<1.25':>12} "
            f"{'LiDAR AbsRel':>12} {'val t cm':>8}")
    lines = [f"at equal steps (the last evaluation at or before step {S}, the fewest any variant reached):",
             head, "-" * len(head)]
    for name, p in pts.items():
        lines.append(f"{name:<16} {p['step']:>6d} {p['minutes']:>7.1f} {_f(p['dense_abs_rel'], '12.3f')} "
                     f"{_f(p['dense_a1'], '12.3f')} {p['abs_rel']:>12.3f} {p['trans_cm']:>8.1f}")
    return "\n".join(lines)


# What makes two invocations' results comparable: the same worlds at the same size (the baselines are
# computed from the worlds' trajectories, so they fingerprint the worlds themselves, not only their counts).
SAME_WORLDS = ("height", "width", "train_seed", "val_seed", "train_pairs", "val_pairs", "train_lidar",
               "motion_baselines")


class ReportError(ValueError):
    """A result file that cannot be read, or cannot be compared with the others (the message names it)."""


def merge_results(paths: list[Path]) -> dict:
    """Several invocations' JSON results as one, so that the tables compare variants measured in
    different invocations (different hours or sessions: read them at equal steps).

    Every file must hold the same worlds (``SAME_WORLDS`` of its ``config``).  A variant that comes
    again with the same recipe (its ``overrides`` and the invocation's ``--set`` extras, the seed left
    out, and the ``model.pose_refine`` it trained with: ``_motion_of``) and another seed is another run of it and becomes ``NAME.2`` ..., as ``--repeats`` names
    them, so the summary averages the runs; the same name with another recipe is refused, and so is
    the same recipe with the same seed (the trainer reseeds every step from the seed, so that run
    follows the first one's trajectory step for step: the same run stopped elsewhere, which would
    count as a second).  An entry's seed is its ``seed``, else (files written before it was recorded)
    the last ``train.seed=`` of its tokens, else the recipe's.  The merged ``config`` is the first
    file's, with ``sources``: [{"path", "started", "minutes", "extra", "variants": [keys]}]; each
    merged variant records its ``source``, ``extra`` and ``seed``.  Raises :class:`ReportError`."""
    merged: dict | None = None
    recipes: dict[str, tuple] = {}  # variant name -> (recipe, the file it came from)
    for path in map(Path, paths):
        try:
            r = json.loads(path.read_text())
        except OSError as e:
            raise ReportError(f"{path}: cannot read it: {e.strerror or e}") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ReportError(f"{path}: not JSON ({e})") from None
        if (not isinstance(r, dict) or not isinstance(r.get("config"), dict)
                or not isinstance(r.get("variants"), dict)):
            raise ReportError(f"{path}: not a learning-benchmark result (it needs 'config' and 'variants')")
        for key, v in r["variants"].items():
            if not isinstance(v, dict) or not isinstance(v.get("points"), list):
                raise ReportError(f"{path}: variants.{key} has no 'points' list")
        cfg = r["config"]
        if merged is None:
            merged = {"config": {**cfg, "sources": []}, "variants": {}}
        else:
            sources = merged["config"]["sources"]
            same = [s["path"] for s in sources if s["started"] == cfg.get("started")]
            if same:  # its runs would count twice, as repeats of themselves
                raise ReportError(f"{path}: the same invocation (started {cfg.get('started')}) as {same[0]}")
            for k in SAME_WORLDS:
                if cfg.get(k) != merged["config"].get(k):
                    raise ReportError(f"{path}: config.{k} is {cfg.get(k)!r} where {sources[0]['path']} has "
                                      f"{merged['config'].get(k)!r}: measured on other worlds, not comparable")
        extra = list(cfg.get("extra") or [])
        keys = []
        for key, v in r["variants"].items():
            name = v.get("variant", key)
            over = list(v.get("overrides") or [])
            try:
                seed = int(v["seed"]) if v.get("seed") is not None else _seed_of([*over, *extra])
            except (TypeError, ValueError):
                raise ReportError(f"{path}: variants.{key}: its seed is not an integer") from None
            recipe = (tuple(_without_seed(over)), tuple(_without_seed(extra)), _motion_of(v, [*over, *extra]))
            if name in recipes and recipes[name][0] != recipe:
                raise ReportError(f"{path}: variant {name!r} was trained with {_recipe_text(recipe)} but in "
                                  f"{recipes[name][1]} with {_recipe_text(recipes[name][0])}: another recipe "
                                  f"under the same name")
            recipes.setdefault(name, (recipe, path))
            runs = [w for w in merged["variants"].values() if w["variant"] == name]
            twin = next((w for w in runs if w["seed"] == seed), None)
            if twin is not None:
                raise ReportError(f"{path}: variant {name!r} with seed {seed} again, as in {twin['source']}: the "
                                  f"trainer reseeds every step from the seed, so it follows that run step for step "
                                  f"(the same run stopped at another step, not another run); train it again with "
                                  f"another seed (--set train.seed=N, or --repeats)")
            repeat = 1 + len(runs)
            new_key = name if repeat == 1 else f"{name}.{repeat}"
            merged["variants"][new_key] = {**v, "variant": name, "repeat": repeat, "seed": seed,
                                           "source": str(path), "extra": extra}
            keys.append(new_key)
        merged["config"]["sources"].append({"path": str(path), "started": cfg.get("started"),
                                            "minutes": cfg.get("minutes"), "extra": extra, "variants": keys})
    if merged is None:
        raise ReportError("no result files given")
    return merged


def _without_seed(tokens: list[str]) -> list[str]:
    """Override tokens (``["--set", "k=v", ...]`` or ``["k=v", ...]``) without the ``train.seed=`` ones."""
    out: list[str] = []
    for tok in tokens:
        if tok.startswith("train.seed="):
            if out and out[-1] == "--set":
                out.pop()
            continue
        out.append(tok)
    return out


def _last_set(tokens: list[str], key: str) -> str | None:
    """The value of the last ``key=value`` among these override tokens (the one that wins), else None."""
    for tok in reversed(tokens):
        if tok.startswith(key + "="):
            return tok.partition("=")[2]
    return None


def _seed_of(tokens: list[str]) -> int:
    """The training seed these override tokens give the recipe: the last ``train.seed=``, else the recipe's."""
    seed = _last_set(tokens, "train.seed")
    if seed is not None:
        return int(seed)
    from pipeline.train.config import load_config

    return load_config(RECIPE).train.seed


def _motion_of(v: dict, tokens: list[str]) -> str:
    """A variant's ``model.pose_refine``: recorded, else (files written before it was) the last
    ``model.pose_refine=`` of its tokens, else ``none``, the recipe's until 2026-12-24: an old file's
    ``full`` is not the same recipe as today's."""
    if v.get("pose_refine"):
        return str(v["pose_refine"])
    return _last_set(tokens, "model.pose_refine") or "none"


def _recipe_text(recipe: tuple) -> str:
    over, extra, motion = recipe
    return f"{' '.join(over + extra) or 'the recipe as shipped'} (model.pose_refine {motion})"


def report(result: dict) -> str:
    """The tables of a (merged) result: per variant at its end, at equal steps, the weight average
    against the raw weights where both were read, and the summary over the runs of a variant where
    there are several."""
    lines = []
    for s in result["config"].get("sources", []):
        lines.append(f"{s['path']}: started {s['started']}, {s['minutes']} minutes a variant, "
                     f"{' '.join(s['extra']) or 'no --set'}: {', '.join(s['variants'])}")
    parts = ["\n".join(lines)] if lines else []
    parts += [table(result), table_equal_steps(result)]
    if weight_average_rows(result):
        parts.append(table_weight_average(result))
    if any(v.get("repeat", 1) > 1 for v in result["variants"].values()):
        parts.append(table_summary(result))
    return "\n\n".join(parts)


def parser(doc: str = __doc__) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0], allow_abbrev=False)
    p.add_argument("--minutes", type=float, default=30.0, help="training wall-clock budget per variant")
    p.add_argument("--eval-minutes", type=float, default=None,
                   help="evaluate every this many training minutes (default: budget / 10)")
    p.add_argument("--height", type=int, default=64)
    p.add_argument("--width", type=int, default=96)
    p.add_argument("--train-seed", type=int, default=0)
    p.add_argument("--val-seed", type=int, default=1)
    p.add_argument("--train-scenes", type=int, default=64, help="training worlds (default 64 x 16 frames = 1,024 pairs)")
    p.add_argument("--train-frames", type=int, default=16)
    p.add_argument("--val-scenes", type=int, default=4)
    p.add_argument("--val-frames", type=int, default=8)
    p.add_argument("--variants", default="full,depth_only,no_stst,no_sam,no_dm,no_curvature")
    p.add_argument("--train-lidar", default=None, metavar="BEAMSxFIRINGS",
                   help="the training worlds' LiDAR, beams x firings per turn (default: scaled to the image, "
                        "returns on ~1 %% of its pixels; the validation worlds keep it): 64x2048 puts returns on "
                        "~64 %% of a 64x96 image, so the depth loss is nearly dense supervision (what the depth "
                        "network can reach in the budget when told the depth almost everywhere)")
    p.add_argument("--repeats", type=int, default=1,
                   help="train every variant this many times, interleaved (full, depth_only, full, ...), repeat r "
                        "with the seed train.seed + r - 1 (one seed retraces its run step for step)")
    p.add_argument("--threads", type=int, default=2, help="torch threads for training (the machine's cores)")
    p.add_argument("--shards-dir", default=str(REPO_ROOT / "bench" / "learning-shards"))
    p.add_argument("--runs-dir", default=str(REPO_ROOT / "bench" / "learning-runs"))
    p.add_argument("--json", default=str(REPO_ROOT / "bench" / "learning.json"))
    p.add_argument("--plot", default=None, help="PNG path (default: next to --json)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="extra config override for every variant (repeatable)")
    p.add_argument("--report", nargs="+", default=None, metavar="JSON",
                   help="train nothing: print the tables of these results (earlier invocations' --json on the "
                        "same worlds) as one comparison, a variant that comes again as another run of it; "
                        "with --plot, plot them too")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    if args.report is not None:
        try:
            result = merge_results([Path(x) for x in args.report])
        except ReportError as e:
            print(f"benchmark_learning: --report: {e}", file=sys.stderr)
            return 2
        print(report(result))
        if args.plot:
            plot(result, Path(args.plot))
            print(f"\nwrote {args.plot}")
        return 0

    import torch

    from pipeline.train.config import ConfigError, load_config
    from pipeline.train.trainer import run

    for x in ("height", "width"):
        if getattr(args, x) % 32:
            print(f"benchmark_learning: --{x} {getattr(args, x)} must be a multiple of 32", file=sys.stderr)
            return 2
    torch.set_num_threads(args.threads)
    if args.repeats < 1:
        print(f"benchmark_learning: --repeats {args.repeats} must be >= 1", file=sys.stderr)
        return 2
    lidar = None
    if args.train_lidar is not None:
        try:
            lidar = tuple(int(x) for x in args.train_lidar.lower().split("x"))
        except ValueError:
            lidar = ()
        if len(lidar) != 2 or min(lidar) < 1:
            print(f"benchmark_learning: --train-lidar {args.train_lidar!r} must be BEAMSxFIRINGS, two positive "
                  f"integers (e.g. 64x2048)", file=sys.stderr)
            return 2
    variants = [variant_overrides(v.strip()) for v in args.variants.split(",") if v.strip()]
    names = [name for name, _ in variants]
    if len(set(names)) < len(names):
        # two runs of one name would share a JSON entry and a run folder, which the trainer refuses the second time
        twice = ", ".join(sorted({n for n in names if names.count(n) > 1}))
        print(f"benchmark_learning: --variants names a variant twice ({twice}); use --repeats to train one "
              f"several times", file=sys.stderr)
        return 2
    runs = [(name if r == 1 else f"{name}.{r}", name, r, over)
            for r in range(1, args.repeats + 1) for name, over in variants]
    size = f"{args.height}x{args.width}"
    # a training LiDAR of its own gets a folder of its own: a default run must never train on a dense set
    shards = Path(args.shards_dir) / (f"{size}-train{args.train_seed}x{args.train_scenes}x{args.train_frames}"
                                      f"-val{args.val_seed}x{args.val_scenes}x{args.val_frames}"
                                      + ("" if lidar is None else f"-trainlidar{lidar[0]}x{lidar[1]}"))
    build_world(shards / "train", "train", args.train_scenes, args.train_frames, args.height, args.width,
                args.train_seed, 16, 2, lidar=lidar)
    build_world(shards / "val", "val", args.val_scenes, args.val_frames, args.height, args.width, args.val_seed, 4, 2)
    from pipeline.sources.synthetic import SyntheticWorld

    baselines = motion_baselines(
        SyntheticWorld(args.train_scenes, args.train_frames, args.height, args.width, seed=args.train_seed,
                       split="train"),
        SyntheticWorld(args.val_scenes, args.val_frames, args.height, args.width, seed=args.val_seed, split="val"))
    eval_minutes = args.eval_minutes or args.minutes / 10
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    result = {"config": {"minutes": args.minutes, "eval_minutes": eval_minutes, "height": args.height,
                         "width": args.width, "train_seed": args.train_seed, "val_seed": args.val_seed,
                         "train_pairs": args.train_scenes * args.train_frames,
                         "val_pairs": args.val_scenes * args.val_frames, "threads": args.threads,
                         "recipe": str(RECIPE.relative_to(REPO_ROOT)), "extra": args.set, "started": stamp,
                         "repeats": args.repeats, "motion_baselines": baselines,
                         "train_lidar": None if lidar is None else list(lidar)},
              "variants": {}}
    json_path = Path(args.json)
    plot_path = Path(args.plot) if args.plot else json_path.with_suffix(".png")
    for key, name, repeat, over in runs:
        extra = [tok for kv in args.set for tok in ("--set", kv)]
        tokens = ["--data.shards", str(shards), "--runs_dir", args.runs_dir, "--run", f"{stamp}-{key}",
                  # a time budget, not an epoch count: the schedule spans the run the budget allows
                  "--set", f"train.max_minutes={args.minutes}", "--set", f"eval.every_minutes={eval_minutes}",
                  "--set", "eval.every_steps=0", "--set", "eval.at_start=true", "--set", "checkpoint.every_steps=0",
                  "--set", "eval.num_vis=1",
                  "--set", "train.progress_bar=false", *over, *extra]
        try:
            cfg = load_config(RECIPE, tokens)
            if repeat > 1:  # another seed: the same one would retrace the first run step for step
                cfg = load_config(RECIPE, [*tokens, "--set", f"train.seed={cfg.train.seed + repeat - 1}"])
        except ConfigError as e:
            print(f"benchmark_learning: variant {name}: config error: {e}", file=sys.stderr)
            return 2
        print(f"\n=== variant {key}: {' '.join(over) or '(the recipe as shipped)'}, seed {cfg.train.seed}", flush=True)
        res = run(cfg)
        result["variants"][key] = {"variant": name, "repeat": repeat, "seed": cfg.train.seed, "overrides": over,
                                   "pose_refine": cfg.model.pose_refine, "steps": res.step,
                                   "run_dir": str(res.run_dir), "points": read_points(Path(res.run_dir))}
        if res.signal is not None:
            # The operator's SIGTERM stopped this variant's training (checkpoint saved): it stops the
            # benchmark too, with what was measured so far written and marked as cut short.
            result["variants"][key]["stopped_by_signal"] = res.signal
        json_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = json_path.with_name(json_path.name + ".tmp")
        tmp.write_text(json.dumps(result, indent=1))
        os.replace(tmp, json_path)
        plot(result, plot_path)
        if res.signal is not None:
            print("\n" + report(result))
            print(f"\nbenchmark_learning: signal {res.signal} during variant {key}: stopped, the variants "
                  f"after it not run; wrote {json_path}", file=sys.stderr)
            return 128 + int(res.signal)
    print("\n" + report(result))
    print(f"\nwrote {json_path} and {plot_path}")
    return 0
