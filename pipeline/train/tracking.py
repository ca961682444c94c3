"""MLflow tracking for a training run (the validation depth mosaics are in ``pipeline/vis.py``).

* Tracking URI: ``TrackingConfig.tracking_uri``, else ``MLFLOW_TRACKING_URI``,
  else a local sqlite store ``sqlite:///<runs_dir>/<job>/mlflow.db`` (the run
  folder's parent).  Experiments created in any local sqlite store keep their
  artifacts in ``mlartifacts/`` beside the .db file.
* One experiment per dataset (``semismd-<dataset>``), one MLflow run per
  training run.  Only rank 0 talks to MLflow; the run id it opens (or the one
  a resumed checkpoint names) is broadcast so every rank holds it.
* Metrics are logged in ``log_batch`` calls; callers reduce across ranks first
  (accelerate's own tracker would log rank 0's values only).
* One value per step: ``log_metrics`` holds metrics until ``flush``, which the
  trainer calls when a checkpoint has made their steps durable (and when the run
  ends).  A run killed between checkpoints (kill -9, a lost node) resumes from
  the last checkpoint and logs the replayed steps for the first time, so the
  store (and the MLflow UI's charts) hold each step once.  Only a run that goes
  back behind what it already logged (a resume after a failure or Ctrl-C, or an
  explicit ``--resume`` of an older checkpoint) logs steps again; every resume is
  recorded in the run's tags (``resume.<n>``), and ``metric_history`` gives
  readers one value per step, the latest.
* ``end(status)``: FINISHED, FAILED or KILLED.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from pipeline.train.errors import TrackingError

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


def metric_history(client, run_id: str, key: str) -> list[tuple[int, float]]:
    """``[(step, value), ...]`` of metric ``key`` of MLflow run ``run_id``, one value per step (the
    latest logged, by timestamp), ascending steps.  The way to read a run's history: a run that
    resumed behind what it had already logged holds the replayed steps twice (module docstring)."""
    latest: dict[int, tuple[int, float]] = {}
    for m in client.get_metric_history(run_id, key):
        if m.step not in latest or m.timestamp >= latest[m.step][0]:
            latest[m.step] = (m.timestamp, m.value)
    return [(step, latest[step][1]) for step in sorted(latest)]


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
        self._pending: list = []  # mlflow.entities.Metric not yet flushed
        self.previous_status: str | None = None  # of a re-opened run, before this launch set it RUNNING

    @property
    def is_logger(self) -> bool:
        return self.enabled and self.accelerator.is_main_process

    def _client(self):
        if self.client is None:
            os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
            from mlflow import MlflowClient

            self.client = MlflowClient(tracking_uri=self.tracking_uri)
        return self.client

    def check_resumable(self, run_id: str):
        """TrackingError unless ``run_id`` is a run of this experiment in this store (rank 0; writes nothing).
        Returns the run."""
        from mlflow.exceptions import MlflowException

        client = self._client()
        try:
            run = client.get_run(run_id)
        except MlflowException as e:
            raise TrackingError(f"MLflow run {run_id} (recorded in the run folder) is not in the tracking store "
                                f"{self.tracking_uri!r}: {e.message if hasattr(e, 'message') else e}. Point "
                                f"MLFLOW_TRACKING_URI at the store that holds it") from None
        exp = client.get_experiment_by_name(self.experiment)
        if exp is None or run.info.experiment_id != exp.experiment_id:
            raise TrackingError(f"MLflow run {run_id} (recorded in the run folder) belongs to experiment "
                                f"{run.info.experiment_id}, not {self.experiment!r}")
        return run

    def start(self, run_name: str, resume_run_id: str | None = None, tags: dict[str, str] | None = None) -> str | None:
        """Open (or re-open, when resuming) the run on rank 0; returns the run id on every rank."""
        from accelerate.utils import broadcast_object_list

        holder = [None]
        if self.is_logger:
            client = self._client()
            if resume_run_id:
                self.previous_status = self.check_resumable(resume_run_id).info.status
                client.update_run(resume_run_id, status="RUNNING")
                self.run_id = resume_run_id
            else:
                exp = client.get_experiment_by_name(self.experiment)
                if exp is None:
                    loc = self.artifact_root.resolve().as_uri() if self.artifact_root is not None else None
                    exp_id = client.create_experiment(self.experiment, artifact_location=loc)
                else:
                    exp_id = exp.experiment_id
                self.run_id = client.create_run(exp_id, run_name=run_name, tags=tags or {}).info.run_id
            self._active = True
            holder[0] = self.run_id
        if self.accelerator.num_processes > 1:
            broadcast_object_list(holder, from_process=0)
        self.run_id = holder[0]
        return self.run_id

    def record_resume(self, step: int, checkpoint: str | None) -> int | None:
        """Record a resume at ``step`` in the run's tags (``resumes``: how many; ``resume.<n>``: JSON with
        step, time and checkpoint).  Returns the last step the run had already logged metrics for
        (``train/lr``, logged every log interval), when that is beyond ``step``: those steps are
        logged again (``metric_history`` keeps the latest)."""
        if not self._active:
            return None
        client = self._client()
        run = client.get_run(self.run_id)
        n = int(run.data.tags.get("resumes", "0")) + 1
        logged = max((m.step for m in client.get_metric_history(self.run_id, "train/lr")), default=0)
        record = {"step": step, "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "checkpoint": checkpoint,
                  "previous_status": self.previous_status, "logged_up_to": logged}
        self.set_tags({"resumes": n, f"resume.{n}": json.dumps(record)})
        return logged if logged > step else None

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
        """Hold ``metrics`` of ``step`` (stamped now) until ``flush``."""
        if not self._active or not metrics:
            return
        from mlflow.entities import Metric

        ts = int(time.time() * 1000)
        self._pending.extend(Metric(k, float(v), ts, int(step)) for k, v in metrics.items())

    def flush(self) -> None:
        """Send the held metrics (call when their steps are durable: after a checkpoint, at the end)."""
        if not self._active:
            self._pending.clear()
            return
        pending, self._pending = self._pending, []
        if pending:
            self.client.log_batch(self.run_id, metrics=pending)  # the client splits it into requests MLflow takes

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
        """Flush what is held, then mark the run ``status``."""
        if status not in MLFLOW_STATUSES:
            raise ValueError(f"Tracker.end: status must be one of {MLFLOW_STATUSES}, got {status!r}")
        if self._active:
            try:
                self.flush()
            finally:
                self.client.set_terminated(self.run_id, status=status)
                self._active = False

