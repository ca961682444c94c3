"""Training against a real MLflow tracking server.

``.ci/run`` starts ``mlflow server`` on 127.0.0.1 with a sqlite store and its
artifacts in an S3-compatible server (moto, also on 127.0.0.1), exports
SEMISMD_TEST_MLFLOW_SERVER=http://127.0.0.1:PORT (and SEMISMD_TEST_MLFLOW_ARTIFACTS,
SEMISMD_TEST_S3_ENDPOINT, so the test checks the artifacts landed in the bucket)
and stops the servers by their PIDs afterwards.  Without SEMISMD_TEST_MLFLOW_SERVER
(a local ``pytest``) the test is skipped.
"""
import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SERVER = os.environ.get("SEMISMD_TEST_MLFLOW_SERVER", "")

pytestmark = pytest.mark.skipif(not SERVER, reason="SEMISMD_TEST_MLFLOW_SERVER is not set: no MLflow server to "
                                                   "talk to (.ci/run starts one)")


def test_train_against_server_and_read_back(tmp_path, monkeypatch):
    import mlflow
    from mlflow import MlflowClient

    from pipeline.sources.synthetic import SyntheticWorld
    from pipeline.train.config import load_config
    from pipeline.train.trainer import run
    from pipeline.writer import write_shards

    torch.set_num_threads(1)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", SERVER)
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
    for split, scenes in (("train", 1), ("val", 1)):
        write_shards(SyntheticWorld(scenes=scenes, frames_per_scene=2, height=64, width=96, seed=0, split=split),
                     tmp_path / "shards" / split, samples_per_shard=1, progress=False)
    experiment = f"semismd-server-test-{tmp_path.name}"
    cfg = load_config(REPO / "jobs/configs/synthetic.yaml", {
        "run": "server", "runs_dir": str(tmp_path / "runs"),
        "data": {"shards": str(tmp_path / "shards"), "num_workers": 0, "val_num_workers": 0},
        "model": {"use_sam": False}, "loss": {"use_semantic": False},
        "train": {"epochs": 1, "log_every": 1, "progress_bar": False}, "schedule": {"warmup_epochs": 0},
        "eval": {"every_steps": 0, "num_vis": 1}, "checkpoint": {"every_steps": 0},
        "tracking": {"experiment": experiment},
    })
    res = run(cfg)
    assert res.status == "FINISHED" and res.step == 2 and res.tracking_uri == SERVER

    mlflow.set_tracking_uri(SERVER)
    df = mlflow.search_runs(experiment_names=[experiment])
    assert list(df["run_id"]) == [res.mlflow_run_id]
    row = df.iloc[0]
    assert row["status"] == "FINISHED"
    assert row["params.optim.lr"] == "0.0005"  # the synthetic recipe's lr, as its YAML writes it (5.0e-4)
    assert row["metrics.train/loss"] > 0
    assert row["metrics.val/all/images"] == 12  # 2 val samples x 6 cameras
    client = MlflowClient(tracking_uri=SERVER)
    assert [m.step for m in client.get_metric_history(res.mlflow_run_id, "train/loss")] == [1, 2]
    local = Path(client.download_artifacts(res.mlflow_run_id, "", str(tmp_path / "dl")))
    assert load_config(local / "config.yaml") == cfg
    assert len(list((local / "vis").rglob("*.png"))) == 1
    artifacts = os.environ.get("SEMISMD_TEST_MLFLOW_ARTIFACTS", "")
    if artifacts.startswith("s3://"):  # .ci/run: the server stores artifacts in its S3-compatible server
        import boto3

        bucket, _, prefix = artifacts[len("s3://"):].partition("/")
        s3 = boto3.client("s3", endpoint_url=os.environ["SEMISMD_TEST_S3_ENDPOINT"], region_name="us-east-1",
                          aws_access_key_id="ci", aws_secret_access_key="ci")
        keys = [o["Key"] for page in s3.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix)
                for o in page.get("Contents", [])]
        mine = [k for k in keys if f"/{res.mlflow_run_id}/" in k]
        assert any(k.endswith("/config.yaml") for k in mine) and any(k.endswith(".png") for k in mine), keys
        body = s3.get_object(Bucket=bucket, Key=next(k for k in mine if k.endswith("/config.yaml")))["Body"].read()
        assert body == (local / "config.yaml").read_bytes()
