"""Checkpoints (pipeline/train/checkpoint.py): atomic publication, pruning, resume resolution, RNG."""
import hashlib
import json
import random

import numpy as np
import pytest
import torch

from pipeline.train import checkpoint as ck


@pytest.fixture()
def acc():
    from accelerate import Accelerator
    from accelerate.state import AcceleratorState, GradientState

    a = Accelerator(cpu=True)
    yield a
    AcceleratorState._reset_state(reset_partial_state=False)
    GradientState._reset_state()


def _prepared(acc):
    torch.manual_seed(0)
    model = torch.nn.Linear(4, 3)
    opt = torch.optim.Adam(model.parameters(), lr=0.1)
    model, opt = acc.prepare(model, opt)
    loss = model(torch.randn(5, 4)).square().mean()
    loss.backward()
    opt.step()  # Adam now has state worth restoring
    return model, opt


def test_save_publishes_complete_checkpoint_with_train_state(tmp_path, acc):
    model, opt = _prepared(acc)
    mgr = ck.CheckpointManager(tmp_path / "ckpt", acc, keep_last=2)
    path = mgr.save(3, {"step": 3, "epoch": 1, "samples_seen": 12, "mlflow_run_id": "abc"}, "job: x\n")
    assert path.name == "step-00000003"
    marker = json.loads((path / "COMPLETE").read_text())
    assert marker["step"] == 3
    # every file of the checkpoint is recorded with its size and sha256 (computed here with hashlib)
    files = {p.relative_to(path).as_posix() for p in path.rglob("*") if p.is_file() and p.name != "COMPLETE"}
    assert set(marker["files"]) == files and "train_state.json" in files
    for rel, rec in marker["files"].items():
        data = (path / rel).read_bytes()
        assert rec == {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}, rel
    st = json.loads((path / "train_state.json").read_text())
    assert (st["step"], st["epoch"], st["samples_seen"], st["mlflow_run_id"], st["world_size"]) == (3, 1, 12, "abc", 1)
    assert len(st["rng"]) == 1 and set(st["rng"][0]) >= {"python", "numpy", "torch"}
    assert (path / "config.yaml").read_text() == "job: x\n"
    assert any(p.name.startswith("model") for p in path.iterdir())  # accelerate's weights
    assert not list((tmp_path / "ckpt").glob(".tmp-*"))


def test_keep_last_k_and_load_restores_weights_optimizer_rng(tmp_path, acc):
    model, opt = _prepared(acc)
    mgr = ck.CheckpointManager(tmp_path / "ckpt", acc, keep_last=2)
    for s in (1, 2, 3):
        mgr.save(s, {"step": s}, "")
    names = [p.name for p in ck.list_complete(tmp_path / "ckpt")]
    assert names == ["step-00000002", "step-00000003"]
    w = model.weight.detach().clone()
    exp_avg = opt.state_dict()["state"][0]["exp_avg"].clone()
    expect_rand = torch.rand(3)  # what the RNG gives right after the last save ...
    with torch.no_grad():
        model.weight.add_(1.0)
    opt.state_dict()["state"][0]["exp_avg"].add_(1.0)
    torch.rand(10)
    state = mgr.load(tmp_path / "ckpt" / "step-00000003")
    assert state["step"] == 3
    assert torch.equal(model.weight.detach(), w)
    assert torch.equal(opt.state_dict()["state"][0]["exp_avg"], exp_avg)
    assert torch.equal(torch.rand(3), expect_rand)  # ... and again after loading it


def test_half_written_checkpoints_are_never_picked(tmp_path, acc, monkeypatch):
    _prepared(acc)
    root = tmp_path / "ckpt"
    mgr = ck.CheckpointManager(root, acc, keep_last=5)
    mgr.save(1, {"step": 1}, "")
    # a run killed between the rename and the COMPLETE marker
    real = ck.write_atomic

    def dying(path, text):
        if str(path).endswith(ck.COMPLETE):
            raise KeyboardInterrupt
        real(path, text)

    monkeypatch.setattr(ck, "write_atomic", dying)
    with pytest.raises(KeyboardInterrupt):
        mgr.save(2, {"step": 2}, "")
    monkeypatch.setattr(ck, "write_atomic", real)
    assert (root / "step-00000002").is_dir() and not ck.is_complete(root / "step-00000002")
    # a run killed while accelerate was still writing into the temp folder
    (root / ".tmp-step-00000003").mkdir()
    (root / ".tmp-step-00000003" / "model.safetensors").write_bytes(b"partial")
    assert ck.latest_complete(root) == root / "step-00000001"
    assert ck.resolve_resume("auto", root) == root / "step-00000001"
    with pytest.raises(ck.CheckpointError, match="incomplete"):
        ck.resolve_resume(str(root / "step-00000002"), root)
    with pytest.raises(ck.CheckpointError, match="no such"):
        ck.resolve_resume(str(root / "step-00000099"), root)
    assert ck.resolve_resume("", root) is None
    assert ck.resolve_resume("auto", tmp_path / "empty") is None
    # the next save cleans the leftovers of the killed run
    mgr.save(4, {"step": 4}, "")
    assert not (root / ".tmp-step-00000003").exists()


def test_world_size_mismatch_is_refused(tmp_path, acc):
    _prepared(acc)
    mgr = ck.CheckpointManager(tmp_path / "ckpt", acc)
    p = mgr.save(1, {"step": 1}, "")
    st = json.loads((p / "train_state.json").read_text())
    st["world_size"] = 8
    (p / "train_state.json").write_text(json.dumps(st))
    with pytest.raises(ck.CheckpointError, match="world size 8"):
        mgr.load(p)


def test_rng_capture_restore_round_trip():
    random.seed(1), np.random.seed(2), torch.manual_seed(3)
    state = json.loads(json.dumps(ck.capture_rng()))  # must survive JSON
    a = (random.random(), np.random.rand(), torch.rand(2))
    random.seed(9), np.random.seed(9), torch.manual_seed(9)
    ck.restore_rng(state)
    b = (random.random(), np.random.rand(), torch.rand(2))
    assert a[0] == b[0] and a[1] == b[1] and torch.equal(a[2], b[2])


def test_verify_names_the_damaged_file_and_latest_intact_falls_back(tmp_path, acc):
    """A checkpoint whose COMPLETE marker is present but whose bytes changed: truncated, same size with
    one byte flipped, or a file gone.  verify names the file; latest_intact returns the newest intact one."""
    _prepared(acc)
    root = tmp_path / "ckpt"
    mgr = ck.CheckpointManager(root, acc, keep_last=5)
    for s in (1, 2):
        mgr.save(s, {"step": s}, "")
    good, newest = root / "step-00000001", root / "step-00000002"
    assert ck.verify(newest) is True and ck.latest_intact(root) == (newest, [])
    weights = next(p for p in newest.iterdir() if p.name.startswith("model"))
    data = weights.read_bytes()

    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(ck.CheckpointDamaged, match=f"{weights.name} has {len(data) // 2} bytes, the marker records {len(data)}"):
        ck.verify(newest)
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0x01
    weights.write_bytes(bytes(flipped))
    with pytest.raises(ck.CheckpointDamaged, match=f"{weights.name} does not match the sha256"):
        ck.verify(newest)
    found, damaged = ck.latest_intact(root)
    assert found == good and [d.path for d in damaged] == [newest] and damaged[0].file == weights.name
    with pytest.raises(ck.CheckpointDamaged):  # an explicit --resume of it is refused, not replaced
        ck.resolve_resume(str(newest), root)
    weights.unlink()
    with pytest.raises(ck.CheckpointDamaged, match=f"{weights.name} is missing"):
        ck.verify(newest)

    moved = ck.set_aside(newest, ck.DAMAGED_PREFIX)
    assert moved == root / "damaged-step-00000002" and ck.list_complete(root) == [good]


def test_a_marker_without_file_records_is_still_accepted(tmp_path, acc):
    """Checkpoints written before the marker recorded files (COMPLETE holds the step alone) still load."""
    _prepared(acc)
    mgr = ck.CheckpointManager(tmp_path / "ckpt", acc)
    p = mgr.save(1, {"step": 1}, "")
    (p / "COMPLETE").write_text("1\n")
    assert ck.verify(p) is False and ck.latest_intact(tmp_path / "ckpt") == (p, [])
    (p / "COMPLETE").write_text("garbage")
    with pytest.raises(ck.CheckpointDamaged, match="COMPLETE is not a checkpoint marker"):
        ck.verify(p)
