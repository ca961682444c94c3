"""The commands a finished training run prints for its user to paste, and the MLflow page of the run.

They must run as printed from the shell the user has, where the project's venv is usually *not*
active (the README's first command never activates it): so the interpreter is written as a path,
``sys.executable`` (not resolved: a venv's ``bin/python`` is a symlink to the base interpreter,
and resolving it would lose the venv), relative to the current folder when it lies below it
(``.venv/bin/python``), else absolute; the same for ``jobs/`` scripts.

MLflow 3.18's UI opens an experiment in its GenAI view ("Traces", "Evaluations") unless told
otherwise: its side switch is the ``workflowType`` URL parameter (``genai`` or
``machine_learning``), remembered by the browser, and ``mlflow.experimentKind`` is the
experiment tag the UI's experiment-kind selector writes (``custom_model_development`` for
model training).  ``run_page_url`` carries ``workflowType=machine_learning`` and
``mark_training_experiment`` sets the tag, so a training run opens as a training run.
"""
from __future__ import annotations

import os
import shlex
import sys
from pathlib import Path

#: MLflow's experiment-kind tag and the value of a model-training experiment (the UI's own constants,
#: mlflow/server/js: ``mlflow.experimentKind``, ``CUSTOM_MODEL_DEVELOPMENT = "custom_model_development"``).
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
TRAINING_KIND = "custom_model_development"
UI_HOST, UI_PORT = "127.0.0.1", 5000  # `mlflow ui`'s defaults


def shell_path(path: str | os.PathLike, cwd: str | os.PathLike | None = None) -> str:
    """``path`` as a shell word that names it from ``cwd`` (default: the current folder): relative when
    below ``cwd`` (always with a ``/``, so the shell does not search PATH), else absolute; quoted."""
    p = Path(os.path.abspath(path))
    base = Path(os.path.abspath(cwd if cwd is not None else os.getcwd()))
    try:
        rel = p.relative_to(base)
        word = str(rel) if len(rel.parts) > 1 else f"./{rel}"
    except ValueError:
        word = str(p)
    return shlex.quote(word)


def python_command(cwd=None) -> str:
    """The interpreter running this process, as a path (see the module docstring)."""
    return shell_path(sys.executable, cwd)


def mlflow_command(cwd=None) -> str:
    """The ``mlflow`` command of this environment: its ``bin/mlflow`` beside the interpreter, else
    ``<python> -m mlflow``."""
    exe = Path(os.path.abspath(sys.executable)).parent / "mlflow"
    return shell_path(exe, cwd) if exe.is_file() else f"{python_command(cwd)} -m mlflow"


def run_page_url(experiment_id: str, run_id: str, host: str = UI_HOST, port: int = UI_PORT) -> str:
    """The run's page in ``mlflow ui`` (the UI's hash route ``/experiments/<id>/runs/<run id>``), in the
    UI's model-training view."""
    return f"http://{host}:{port}/#/experiments/{experiment_id}/runs/{run_id}?workflowType=machine_learning"


def mark_training_experiment(client, experiment_id: str) -> None:
    """Tag the experiment as model training (``mlflow.experimentKind``), unless it already has a kind."""
    exp = client.get_experiment(experiment_id)
    if EXPERIMENT_KIND_TAG not in (exp.tags or {}):
        client.set_experiment_tag(experiment_id, EXPERIMENT_KIND_TAG, TRAINING_KIND)


def finish_commands(*, tracking_uri: str, experiment: str, experiment_id: str, run_id: str, job: str,
                    repo_root: str | os.PathLike, cwd=None) -> list[tuple[str, str]]:
    """[(what, command or URL)] for a finished run: the MLflow UI on its store (sqlite stores only:
    a server store is already being served), the run's page there, and the comparison of the
    experiment's runs.  ``--tracking-uri`` is left out of the comparison when compare_runs'
    default (training's default store, seen from ``cwd``) is that store already."""
    out = []
    if tracking_uri.startswith("sqlite:///"):
        out.append(("open the MLflow UI on this run's store",
                    f"{mlflow_command(cwd)} ui --backend-store-uri {shlex.quote(tracking_uri)} --port {UI_PORT}"))
        out.append(("then this run's page", run_page_url(experiment_id, run_id)))
    from pipeline.train.tracking import default_tracking_uri

    base = Path(os.path.abspath(cwd if cwd is not None else os.getcwd()))
    name = experiment[len("semismd-"):] if experiment.startswith("semismd-") else experiment
    uri = "" if default_tracking_uri(base / "runs" / name) == tracking_uri else f" --tracking-uri {shlex.quote(tracking_uri)}"
    script = shell_path(Path(repo_root) / "jobs" / "compare_runs.py", cwd)
    out.append(("compare this experiment's runs (the paper's tables beside ours, curves)",
                f"{python_command(cwd)} {script} --experiment {shlex.quote(experiment)}{uri} "
                f"--out reports/{job} --overwrite"))
    return out
