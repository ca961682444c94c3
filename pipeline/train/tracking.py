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
* One value per step: ``log_metrics`` holds metrics until the checkpoint that
  makes their steps durable spools them (``spool``, below), and the spool is sent
  right after it (``send_spool``; a failed run's last metrics: ``flush`` at its
  end).  A run killed between checkpoints (kill -9, a lost node) resumes from
  the last checkpoint and logs the replayed steps for the first time, so the
  store (and the MLflow UI's charts) hold each step once.  Only a run that goes
  back behind what it already logged (a resume after a failure or Ctrl-C, or an
  explicit ``--resume`` of an older checkpoint) logs steps again; every resume is
  recorded in the run's tags (``resume.<n>``), and ``metric_history`` gives
  readers one value per step, the latest.
* Outages (issue 20): tracking never stops training.  The run's MLflow client
  retries a request twice with a short back-off and gives up after
  ``HTTP_TIMEOUT_S`` (mlflow's defaults, 7 retries and 120 s, would make every
  request of an outage cost minutes); ``MLFLOW_HTTP_REQUEST_*`` set by the
  operator win.  A failed request prints ONE warning line for the outage (and one
  when the store answers again), and while it lasts requests are tried again at
  most every ``RETRY_S`` seconds.  Metrics (and tags) never go straight to the
  server: at each checkpoint the held ones are written to the run folder's
  durable spool (``tracking-spool/step-XXXXXXXX.json``, atomically, just before
  the checkpoint is published; ``spool``), then the spool is sent, oldest first,
  each file removed once the store took it (``send_spool``).  What the store
  could not take waits there for the next checkpoint, the end of the run, or the
  next launch (``--resume auto``), which first drops the spool files of steps
  after the checkpoint it resumes from (those steps are trained and logged
  again) and sends the rest.  A file sent twice (the store took it, the answer
  was lost) adds nothing: it carries the metrics' original timestamps, and the
  store keeps one row per (key, step, timestamp, value).  Text and artifact
  uploads attempted during an outage are skipped (their files are in the run
  folder: ``config.yaml``, ``eval/``, ``vis/``).
* ``check_reachable`` (before any step): a tracking server that does not answer
  refuses the run (``TrackingError``, exit 2, naming the URI).
* ``end(status)``: FINISHED, FAILED or KILLED.
"""
from __future__ import annotations

import json
import os
import re
import sys
import time
from pathlib import Path
from typing import Any

from pipeline.fileio import write_atomic
from pipeline.train.errors import TrackingError


MLFLOW_STATUSES = ("FINISHED", "FAILED", "KILLED")
SPOOL_DIR = "tracking-spool"  # in the run folder
REJECTED_DIR = "rejected"  # in the spool: files the store refused or that cannot be read
_SPOOL_RE = re.compile(r"^step-(\d{8})\.json$")
# The run's MLflow client: a request to a server that is gone fails in about 2 s (measured: refused
# connection, 2 retries, back-off factor 1) or HTTP_TIMEOUT_S for one that hangs; set unless the
# operator set them.
HTTP_RETRIES, HTTP_BACKOFF, HTTP_TIMEOUT_S = 2, 1, 10
RETRY_S = 30.0  # during an outage, requests are tried again at most this often (the end of the run always tries)


def _first_line(e: BaseException) -> str:
    text = str(getattr(e, "message", None) or e).strip().splitlines()
    return (text[0] if text else type(e).__name__)[:300]


def is_rejection(e: BaseException) -> bool:
    """True when the store answered and refused the request itself (HTTP 400 or 404: an invalid metric
    name, a run deleted or not in the store), which sending again will not change; False for an
    outage (no answer, 5xx, 429) and for refusals an operator fixes (401, 403: credentials)."""
    from mlflow.exceptions import MlflowException

    return isinstance(e, MlflowException) and e.get_http_status_code() in (400, 404)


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
        self._pending: list = []  # mlflow.entities.Metric not yet spooled
        self._pending_tags: dict[str, str] = {}  # tags the store did not take: spooled with the metrics
        self.previous_status: str | None = None  # of a re-opened run, before this launch set it RUNNING
        self.spool_dir: Path | None = None  # <run folder>/tracking-spool, set by attach()
        self._down = False  # an outage is going on (warned once)
        self._retry_at = 0.0  # time.monotonic() before which requests are not tried during an outage

    @property
    def is_logger(self) -> bool:
        return self.enabled and self.accelerator.is_main_process

    def attach(self, run_dir: str | os.PathLike) -> None:
        """Keep the spool in ``run_dir`` (rank 0 writes it)."""
        self.spool_dir = Path(run_dir) / SPOOL_DIR

    def check_reachable(self) -> None:
        """TrackingError unless the tracking server answers (rank 0, before any step; writes nothing).
        Local stores (sqlite, files) are created on demand and not checked here."""
        if not self.is_logger or not self.tracking_uri.startswith(("http://", "https://")):
            return
        try:
            self._client().search_experiments(max_results=1)
        except Exception as e:  # noqa: BLE001 - any failure to answer refuses the run
            raise TrackingError(f"cannot reach the MLflow tracking server {self.tracking_uri!r} ({_first_line(e)}); "
                                f"start it, or point MLFLOW_TRACKING_URI at one that answers (no step was run)") from None

    def _try(self, what: str, fn, *args, force: bool = False, on_reject=None, **kw) -> bool:
        """``fn(*args, **kw)``; False (after ONE warning line per outage) when the store does not take it.
        During an outage nothing is tried before ``RETRY_S`` has passed, unless ``force``.  With
        ``on_reject``, a store that answers but refuses the request (:func:`is_rejection`) is no outage:
        ``on_reject(exception)`` is called and False returned."""
        if self._down and not force and time.monotonic() < self._retry_at:
            return False
        try:
            fn(*args, **kw)
        except Exception as e:  # noqa: BLE001 - tracking must never stop training
            if on_reject is not None and is_rejection(e):
                self._answers_again()
                on_reject(e)
                return False
            if not self._down:
                print(f"warning: MLflow tracking store {self.tracking_uri} did not take {what} ({_first_line(e)}): "
                      f"training goes on; metrics wait in {self.spool_dir or 'the run folder'} and are sent when it "
                      f"answers again or at the next --resume auto; text and artifact uploads are skipped meanwhile "
                      f"(their files are in the run folder)", file=sys.stderr, flush=True)
            self._down = True
            self._retry_at = time.monotonic() + RETRY_S
            return False
        self._answers_again()
        return True

    def _answers_again(self) -> None:
        if self._down:
            print(f"MLflow tracking store {self.tracking_uri} answers again", file=sys.stderr, flush=True)
            self._down = False

    def _client(self):
        if self.client is None:
            os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
            os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", str(HTTP_RETRIES))
            os.environ.setdefault("MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR", str(HTTP_BACKOFF))
            os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", str(HTTP_TIMEOUT_S))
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

        holder = [(None, None)]  # (run id, error): the error is raised on every rank
        if self.is_logger:
            try:
                self._open(run_name, resume_run_id, tags)
                holder[0] = (self.run_id, None)
            except TrackingError as e:
                holder[0] = (None, str(e))
            except Exception as e:  # noqa: BLE001 - the run is refused before any step (exit 2)
                holder[0] = (None, f"cannot open an MLflow run in {self.tracking_uri!r} ({_first_line(e)}); start "
                                   f"the tracking server, or point MLFLOW_TRACKING_URI at one that answers "
                                   f"(no step was run)")
        if self.accelerator.num_processes > 1:
            broadcast_object_list(holder, from_process=0)
        self.run_id, error = holder[0]
        if error is not None:
            raise TrackingError(error)
        return self.run_id

    def _open(self, run_name: str, resume_run_id: str | None, tags: dict[str, str] | None) -> None:
        client = self._client()
        if resume_run_id:
            self.previous_status = self.check_resumable(resume_run_id).info.status
            client.update_run(resume_run_id, status="RUNNING")
            self.run_id = resume_run_id
        else:
            from pipeline.train.commands import mark_training_experiment

            exp = client.get_experiment_by_name(self.experiment)
            if exp is None:
                loc = self.artifact_root.resolve().as_uri() if self.artifact_root is not None else None
                exp_id = client.create_experiment(self.experiment, artifact_location=loc)
            else:
                exp_id = exp.experiment_id
            # MLflow's UI opens an experiment without a kind in its GenAI view: mark it as model training
            mark_training_experiment(client, exp_id)
            self.run_id = client.create_run(exp_id, run_name=run_name, tags=tags or {}).info.run_id
        self._active = True

    def record_resume(self, step: int, checkpoint: str | None) -> int | None:
        """Record a resume at ``step`` in the run's tags (``resumes``: how many; ``resume.<n>``: JSON with
        step, time and checkpoint).  Returns the last step the run had already logged metrics for
        (``train/lr``, logged every log interval), when that is beyond ``step``: those steps are
        logged again (``metric_history`` keeps the latest).  Call after ``send_spool``."""
        if not self._active:
            return None
        found: dict = {}

        def read():
            client = self._client()
            found["run"] = client.get_run(self.run_id)
            found["logged"] = max((m.step for m in client.get_metric_history(self.run_id, "train/lr")), default=0)

        if not self._try("the run's resume record", read):
            return None
        n = int(found["run"].data.tags.get("resumes", "0")) + 1
        logged = found["logged"]
        record = {"step": step, "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "checkpoint": checkpoint,
                  "previous_status": self.previous_status, "logged_up_to": logged}
        self.set_tags({"resumes": n, f"resume.{n}": json.dumps(record)})
        return logged if logged > step else None

    def log_params(self, params: dict[str, str]) -> list[str]:
        """Log params; on a resumed run keys already present keep their first value.  Returns changed keys."""
        if not self._active:
            return []
        from mlflow.entities import Param

        changed: list[str] = []

        def send():
            existing = self.client.get_run(self.run_id).data.params
            changed.extend(k for k, v in params.items() if k in existing and existing[k] != str(v)[:6000])
            new = [Param(k, str(v)[:6000]) for k, v in params.items() if k not in existing]
            if new:
                self.client.log_batch(self.run_id, params=new)

        self._try("the run's params", send)
        return changed

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        """Hold ``metrics`` of ``step`` (stamped now) until ``spool``."""
        if not self._active or not metrics:
            return
        from mlflow.entities import Metric

        ts = int(time.time() * 1000)
        self._pending.extend(Metric(k, float(v), ts, int(step)) for k, v in metrics.items())

    # -- the spool -------------------------------------------------------------------------------

    def spool_files(self) -> list[tuple[int, Path]]:
        """``[(step, path), ...]`` of the spool, oldest first."""
        if self.spool_dir is None or not self.spool_dir.is_dir():
            return []
        found = [(int(m.group(1)), p) for p in self.spool_dir.iterdir() if (m := _SPOOL_RE.match(p.name))]
        return sorted(found)

    def spool(self, step: int) -> None:
        """Write the held metrics and tags to ``tracking-spool/step-<step>.json`` (atomically) and forget
        them.  The trainer calls it just before it publishes checkpoint ``step`` (rank 0)."""
        if not self._active or self.spool_dir is None:
            self._pending.clear()
            self._pending_tags.clear()
            return
        if not self._pending and not self._pending_tags:
            return
        record = {"run_id": self.run_id, "step": int(step),
                  "metrics": [[m.key, m.value, m.timestamp, m.step] for m in self._pending],
                  "tags": dict(self._pending_tags)}
        path = self.spool_dir / f"step-{step:08d}.json"
        if path.exists():  # re-saving a step: keep what the earlier save spooled too
            old = json.loads(path.read_text())
            record["metrics"] = old["metrics"] + record["metrics"]
            record["tags"] = {**old.get("tags", {}), **record["tags"]}
        write_atomic(path, json.dumps(record))
        self._pending.clear()
        self._pending_tags.clear()

    def drop_spool_after(self, step: int) -> list[int]:
        """Remove the spool files of steps after ``step`` (a resume from checkpoint ``step`` trains and
        logs those steps again), and those of another MLflow run (a forked copy of a run folder: the
        original's folder keeps its own spool).  Returns their steps."""
        dropped = []
        for s, path in self.spool_files():
            if s > step or json.loads(path.read_text()).get("run_id") != self.run_id:
                path.unlink(missing_ok=True)
                dropped.append(s)
        return dropped

    def send_spool(self, *, force: bool = False) -> bool:
        """Send the spool to the store, oldest file first, each removed once the store took it (to the
        MLflow run it names).  True when the spool is empty afterwards."""
        if not self.is_logger or self.client is None:
            return not self.spool_files()
        from mlflow.entities import Metric, RunTag

        for _, path in self.spool_files():
            try:
                record = json.loads(path.read_text())
                run_id = record["run_id"]
                metrics = [Metric(k, float(v), int(ts), int(st)) for k, v, ts, st in record["metrics"]]
                tags = [RunTag(k, str(v)) for k, v in record.get("tags", {}).items()]
            except (OSError, ValueError, KeyError, TypeError) as e:  # damaged: it would block every later file
                self._set_aside(path, f"it cannot be read ({_first_line(e)})")
                continue
            refused = []
            # the client splits a long batch into requests MLflow takes
            if self._try(f"the metrics spooled in {path.name}", self.client.log_batch, run_id,
                         metrics=metrics, tags=tags, force=force, on_reject=refused.append):
                path.unlink()
            elif not refused:
                return False  # an outage: this file and the later ones wait
            else:
                # refused as a whole (one bad name, a deleted run): send it key by key, so that only what
                # the store refuses is held back; a key sent twice adds nothing (original timestamps)
                kept = self._send_key_by_key(run_id, metrics, tags)
                if kept is None:
                    return False  # an outage began meanwhile: the file waits
                self._set_aside(path, f"the store refused {', '.join(sorted(kept['refused']))} "
                                      f"({_first_line(refused[0])})", kept)
            force = False  # the store answered: no need to force the next file
        return True

    def _send_key_by_key(self, run_id: str, metrics: list, tags: list) -> dict | None:
        """Send each metric key's points, and each tag, in a request of its own.  Returns a spool record
        of what the store refused (with its reasons under "refused"), or None if it stopped answering."""
        by_key: dict[str, list] = {}
        for m in metrics:
            by_key.setdefault(m.key, []).append(m)
        kept = {"run_id": run_id, "metrics": [], "tags": {}, "refused": {}}
        for key, group in [(k, {"metrics": g}) for k, g in by_key.items()] + [(t.key, {"tags": [t]}) for t in tags]:
            refused = []
            if self._try(f"{key!r}", self.client.log_batch, run_id, on_reject=refused.append, **group):
                continue
            if not refused:
                return None
            kept["refused"][key] = _first_line(refused[0])
            kept["metrics"] += [[m.key, m.value, m.timestamp, m.step] for m in group.get("metrics", [])]
            kept["tags"].update({t.key: t.value for t in group.get("tags", [])})
        return kept

    def _set_aside(self, path: Path, why: str, record: dict | None = None) -> None:
        """Take a spool file out of the spool, into ``tracking-spool/rejected/`` (for a person to read), so
        that it holds back none of the files after it: the file itself, or ``record`` (what of it the store
        refused) in its place."""
        dest = path.parent / REJECTED_DIR / path.name
        dest.parent.mkdir(exist_ok=True)
        if record is None:
            os.replace(path, dest)
        else:
            write_atomic(dest, json.dumps(record, indent=1))
            path.unlink()
        print(f"warning: {path} is not sent to MLflow as it is: {why}; kept in {dest}, the later spool files go on",
              file=sys.stderr, flush=True)

    def flush(self, force: bool = True) -> None:
        """Send the held metrics straight away, not through the spool (the end of a failed run: they are
        not durable, a resume trains their steps again); dropped if the store does not take them."""
        pending, self._pending = self._pending, []
        if self._active and pending:
            self._try("the last metrics", self.client.log_batch, self.run_id, metrics=pending, force=force)

    def set_tags(self, tags: dict[str, Any]) -> None:
        """Set tags now; those the store does not take go to the spool with the next checkpoint."""
        if not self._active or not tags:
            return
        from mlflow.entities import RunTag

        tags = {k: str(v) for k, v in tags.items()}
        entries = [RunTag(k, v) for k, v in tags.items()]
        refused = []
        if self._try("tags", self.client.log_batch, self.run_id, tags=entries, on_reject=refused.append):
            return
        if refused:  # the store answered and refused the batch: keep what it takes, name what it does not
            kept = self._send_key_by_key(self.run_id, [], entries)
            if kept is not None:
                for key, why in kept["refused"].items():
                    print(f"warning: MLflow refused the tag {key!r} of run {self.run_id}: {why}", file=sys.stderr,
                          flush=True)
                return
        self._pending_tags.update(tags)

    def log_artifact(self, local_path: str | os.PathLike, artifact_path: str | None = None) -> None:
        if self._active:
            self._try(f"the artifact {Path(local_path).name}", self.client.log_artifact, self.run_id,
                      str(local_path), artifact_path)

    def log_text(self, text: str, artifact_file: str) -> None:
        if self._active:
            self._try(f"the artifact {artifact_file}", self.client.log_text, self.run_id, text, artifact_file)

    def end(self, status: str) -> None:
        """Send the spool and what is held, then mark the run ``status``; never raises for the store.
        What the store did not take stays in the spool, and the console says so."""
        if status not in MLFLOW_STATUSES:
            raise ValueError(f"Tracker.end: status must be one of {MLFLOW_STATUSES}, got {status!r}")
        if not self._active:
            return
        try:
            if self._pending_tags:  # tags held since the last checkpoint (an outage): spooled at no step
                self.spool(max([s for s, _ in self.spool_files()], default=0))
            emptied = self.send_spool(force=True)  # the one request that waits for a store still away
            self.flush(force=emptied)
            self._try(f"the run's status {status}", self.client.set_terminated, self.run_id, status=status,
                      force=emptied)
            if not emptied:
                left = self.spool_files()
                print(f"note: the metrics of {len(left)} checkpoint interval(s) (up to step {left[-1][0]}) wait in "
                      f"{self.spool_dir}: the next launch of this run with --resume auto sends them "
                      f"(MLflow run {self.run_id} stays {'RUNNING' if self._down else status} until then)",
                      file=sys.stderr, flush=True)
        finally:
            self._active = False
