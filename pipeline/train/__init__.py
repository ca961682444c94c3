"""The training machinery: config, schedule, tracking (MLflow), checkpoints, evaluation loop, trainer.

Entry point: ``pipeline.train.trainer.run(cfg) -> TrainResult`` with ``cfg`` from
``pipeline.train.config.load_config(recipe_yaml, overrides)``; the job scripts
``jobs/train_{nuscenes,ddad,synthetic}.py`` are thin wrappers around it.
"""
from pipeline.train.config import ConfigError, TrainConfig, flatten, load_config, to_yaml

__all__ = ["ConfigError", "TrainConfig", "flatten", "load_config", "to_yaml", "run"]


def run(cfg: TrainConfig):
    """``pipeline.train.trainer.run`` (imported on use: it pulls in accelerate and MLflow)."""
    from pipeline.train.trainer import run as _run

    return _run(cfg)
