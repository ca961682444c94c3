"""Errors a user or an operator can fix (exit code 2, one clear line, no traceback).

``jobs/train_*.py`` (``trainer.job_main``) turns these, ``ConfigError``,
``MissingShardsError`` and ``ManifestError`` into exit code 2.  The trainer
raises them before it writes anything wherever it can (run folder, MLflow run).
"""
from __future__ import annotations


class UserError(RuntimeError):
    """A problem with the command line, the data, the run folder or the tracking store; the message says
    which and what to do."""


class RunFolderError(UserError):
    """The run folder cannot be used as asked: it exists, another process holds it, it is a copy."""


class DataError(UserError):
    """The shards cannot be trained on as they are (e.g. an image size the network cannot take)."""


class TrackingError(UserError):
    """The MLflow run a run folder or checkpoint names is not usable in this tracking store."""
