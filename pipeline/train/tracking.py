"""MLflow tracking for a training run (the validation depth mosaics are in ``pipeline/vis.py``).

* Tracking URI: ``TrackingConfig.tracking_uri``, else ``MLFLOW_TRACKING_URI``,
  else a local sqlite store ``sqlite:///<runs_dir>/<job>/mlflow.db`` (the run
  folder's parent).  Experiments created in any local sqlite store keep their
  artifacts in ``mlartifacts/`` beside the .db file.
* One experiment per dataset (``semismd-<dataset>``), one MLflow run per
  training run.  Only rank 0 talks to MLflow; the run id it opens (or the one
  a resumed checkpoint names) is broadcast so every rank holds it.
* Metrics are logged in one ``log_batch`` call per step; callers reduce across
  ranks first (accelerate's own tracker would log rank 0's values only).
* ``end(status)``: FINISHED, FAILED or KILLED.
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

# The pictures moved to pipeline/vis.py (one module for the trainer, evaluate, infer and
# compare_runs); re-exported here for code that imported them from this module.
from pipeline.vis import colorize_depth, colorize_error, depth_mosaic, write_png  # noqa: F401

MLFLOW_STATUSES = ("FINISHED", "FAILED", "KILLED")


def default_tracking_uri(job_dir: str | os.PathLike) -> str:
    return f"sqlite:///{(Path(job_dir).resolve() / 'mlflow.db')}"


def resolve_tracking_uri(configured: str, job_dir: str | os.PathLike) -> tuple[str, bool]:
    """(uri, is_default_local_store)."""
    if configured:
        return configured, False
    env = os.environ.get("MLFLOW_TRACKING_URI", "")
    if env:
        return env, False
    return default_tracking_uri(job_dir), True


def local_artifact_root(tracking_uri: str) -> Path | None:
    """For a local sqlite store, ``<folder of the .db>/mlartifacts`` (new experiments put their
    artifacts there instead of MLflow's default ``./mlruns`` of whatever the working directory is);
    None for a server, which decides itself."""
    prefix = "sqlite:///"
    if tracking_uri.startswith(prefix):
        return Path(tracking_uri[len(prefix):]).parent / "mlartifacts"
    return None


class Tracker:
    """An MLflow run driven from rank 0; every method is a no-op on other ranks.

    ``start`` is collective (it broadcasts the run id).
    """

    def __init__(self, accelerator, enabled: bool, tracking_uri: str, experiment: str,
                 artifact_root: str | os.PathLike | None = None):
        self.accelerator = accelerator
        self.enabled = enabled
        self.tracking_uri = tracking_uri
        self.experiment = experiment
        self.artifact_root = Path(artifact_root) if artifact_root is not None else None
        self.run_id: str | None = None
        self.client = None
        self._active = False

    @property
    def is_logger(self) -> bool:
        return self.enabled and self.accelerator.is_main_process

    def start(self, run_name: str, resume_run_id: str | None = None, tags: dict[str, str] | None = None) -> str | None:
        """Open (or re-open, when resuming) the run on rank 0; returns the run id on every rank."""
        from accelerate.utils import broadcast_object_list

        holder = [None]
        if self.is_logger:
            os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
            from mlflow import MlflowClient

            self.client = MlflowClient(tracking_uri=self.tracking_uri)
            exp = self.client.get_experiment_by_name(self.experiment)
            if exp is None:
                loc = self.artifact_root.resolve().as_uri() if self.artifact_root is not None else None
                exp_id = self.client.create_experiment(self.experiment, artifact_location=loc)
            else:
                exp_id = exp.experiment_id
            if resume_run_id:
                run = self.client.get_run(resume_run_id)  # raises naming the id if it is not in this store
                if run.info.experiment_id != exp_id:
                    raise RuntimeError(f"MLflow run {resume_run_id} from the checkpoint belongs to experiment "
                                       f"{run.info.experiment_id}, not {self.experiment!r} ({exp_id})")
                self.client.update_run(resume_run_id, status="RUNNING")
                self.run_id = resume_run_id
            else:
                run = self.client.create_run(exp_id, run_name=run_name, tags=tags or {})
                self.run_id = run.info.run_id
            self._active = True
            holder[0] = self.run_id
        if self.accelerator.num_processes > 1:
            broadcast_object_list(holder, from_process=0)
        self.run_id = holder[0]
        return self.run_id

    def log_params(self, params: dict[str, str]) -> list[str]:
        """Log params; on a resumed run keys already present keep their first value.  Returns changed keys."""
        if not self._active:
            return []
        from mlflow.entities import Param

        existing = self.client.get_run(self.run_id).data.params
        changed = [k for k, v in params.items() if k in existing and existing[k] != str(v)[:6000]]
        new = [Param(k, str(v)[:6000]) for k, v in params.items() if k not in existing]
        if new:
            self.client.log_batch(self.run_id, params=new)
        return changed

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        if not self._active or not metrics:
            return
        from mlflow.entities import Metric

        ts = int(time.time() * 1000)
        self.client.log_batch(self.run_id, metrics=[Metric(k, float(v), ts, int(step)) for k, v in metrics.items()])

    def set_tags(self, tags: dict[str, Any]) -> None:
        if not self._active or not tags:
            return
        from mlflow.entities import RunTag

        self.client.log_batch(self.run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])

    def log_artifact(self, local_path: str | os.PathLike, artifact_path: str | None = None) -> None:
        if self._active:
            self.client.log_artifact(self.run_id, str(local_path), artifact_path)

    def log_text(self, text: str, artifact_file: str) -> None:
        if self._active:
            self.client.log_text(self.run_id, text, artifact_file)

    def end(self, status: str) -> None:
        if status not in MLFLOW_STATUSES:
            raise ValueError(f"Tracker.end: status must be one of {MLFLOW_STATUSES}, got {status!r}")
        if self._active:
            self.client.set_terminated(self.run_id, status=status)
            self._active = False
