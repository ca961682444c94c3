"""The training config (pipeline/train/config.py) and every shipped config file."""
from pathlib import Path

import pytest
import yaml

from pipeline.train.config import (ConfigError, TrainConfig, flatten, from_dict, load_config, parse_overrides,
                                   save_yaml, to_dict)

REPO = Path(__file__).resolve().parents[1]
RECIPES = sorted((REPO / "jobs" / "configs").glob("*.yaml"))
ACCEL = sorted((REPO / "jobs" / "configs" / "accelerate").glob("*.yaml"))


def test_defaults_are_the_paper_recipe():
    cfg = TrainConfig()
    cfg.model.sam_checkpoint = "weights/mobile_sam.pt"  # MobileSAM weights have no default location
    cfg.validate()
    assert cfg.optim.name == "adam" and cfg.optim.lr == 1e-4
    assert cfg.train.epochs == 100 and cfg.schedule.warmup_epochs == 5
    assert cfg.data.batch_size == 1
    assert cfg.model.max_depth == 80.0


def test_shipped_recipes():
    assert [p.name for p in RECIPES] == ["ddad.yaml", "nuscenes.yaml", "synthetic.yaml"]
    nus = load_config(REPO / "jobs/configs/nuscenes.yaml")
    ddad = load_config(REPO / "jobs/configs/ddad.yaml")
    syn = load_config(REPO / "jobs/configs/synthetic.yaml")
    for c in (nus, ddad):  # the paper's optimiser recipe in the real datasets' ones
        assert (c.optim.name, c.optim.lr, c.train.epochs, c.schedule.warmup_epochs, c.data.batch_size) == \
            ("adam", 1e-4, 100, 5.0, 1)
    # the CPU recipe: the same optimiser on a short schedule (docs/decisions.md)
    assert (syn.optim.name, syn.optim.lr, syn.train.epochs, syn.schedule.warmup_epochs, syn.data.batch_size) == \
        ("adam", 5e-4, 10, 0.25, 1)
    assert (nus.data.dataset, nus.model.max_depth) == ("nuscenes", 80.0)
    assert (ddad.data.dataset, ddad.model.max_depth) == ("ddad", 200.0)
    assert syn.data.dataset == "synthetic" and syn.model.sam_encoder == "tiny"
    # every key in the YAML is a real field: the parsed config written back contains the YAML
    for p in RECIPES:
        raw = yaml.safe_load(p.read_text())
        full = to_dict(load_config(p))

        def contained(a, b, where):
            for k, v in a.items():
                assert k in b, f"{p.name}: {where}{k}"
                if isinstance(v, dict):
                    contained(v, b[k], f"{where}{k}.")
                else:
                    assert b[k] == v or float(b[k]) == float(v), f"{p.name}: {where}{k}"

        contained(raw, full, "")


@pytest.mark.parametrize("path", ACCEL, ids=lambda p: p.name)
def test_accelerate_configs_parse(path):
    """accelerate's own loader (which refuses unknown keys) reads every shipped launch config."""
    from accelerate.commands.config.config_args import load_config_from_file

    c = load_config_from_file(str(path))
    expect = {
        "cpu.yaml": ("NO", 1, True, 1),
        "cpu_2proc.yaml": ("MULTI_GPU", 2, True, 1),
        "1gpu.yaml": ("NO", 1, False, 1),
        "8xh100_ddp.yaml": ("MULTI_GPU", 8, False, 1),
        "8xh100_zero2.yaml": ("DEEPSPEED", 8, False, 1),
        "multinode_2x8xh100.yaml": ("MULTI_GPU", 16, False, 2),
    }[path.name]
    assert (c.distributed_type.value, c.num_processes, c.use_cpu, c.num_machines) == expect
    if c.num_processes > 1:
        assert isinstance(c.main_process_port, int)  # TOOLCHAIN.md: the 2-process CPU path needs a fixed port
    if not c.use_cpu:
        assert c.mixed_precision in ("bf16", None) or c.distributed_type.value == "DEEPSPEED"
    if c.distributed_type.value == "DEEPSPEED":
        ds = REPO / c.deepspeed_config["deepspeed_config_file"]
        assert ds.is_file(), ds


def test_all_accelerate_configs_present():
    assert {p.name for p in ACCEL} == {"cpu.yaml", "cpu_2proc.yaml", "1gpu.yaml", "8xh100_ddp.yaml",
                                       "8xh100_zero2.yaml", "multinode_2x8xh100.yaml"}


def test_overrides_both_syntaxes_and_types():
    cfg = load_config(REPO / "jobs/configs/synthetic.yaml",
                      ["--set", "optim.lr=2e-4", "--train.max_steps", "7", "--eval.at_end=false",
                       "--optim.betas", "[0.8, 0.9]", "--model.focal_ref", "0.45", "--run", "r1",
                       "--data.jitter.p=0.25"])
    assert cfg.optim.lr == 2e-4 and isinstance(cfg.optim.lr, float)
    assert cfg.train.max_steps == 7 and cfg.eval.at_end is False
    assert cfg.optim.betas == (0.8, 0.9)
    assert cfg.model.focal_ref == 0.45 and cfg.run == "r1" and cfg.data.jitter.p == 0.25
    # integer given to a float field, "1e-4" (YAML 1.1 string) to a float field
    cfg = load_config(None, {"optim": {"lr": "1e-3", "max_grad_norm": 1}, "model": {"sam_checkpoint": "m.pt"}})
    assert cfg.optim.lr == 1e-3 and cfg.optim.max_grad_norm == 1.0


@pytest.mark.parametrize("args,needle", [
    (["--set", "optim.lrr=1"], "optim.lrr"),
    (["--nosuch.key", "1"], "nosuch"),
    (["--model.stst_chanels=8"], "model.stst_chanels"),
    (["--data.jitter.q=1"], "data.jitter.q"),
    (["--train.epochs", "many"], "train.epochs"),
    (["--eval.at_end", "maybe"], "eval.at_end"),
    (["--optim.betas", "[0.9]"], "optim.betas"),
    (["--optim.lr", "-1"], "optim.lr"),
    (["--train.mixed_precision", "fp8"], "train.mixed_precision"),
    (["--model.stst_heads", "3"], "stst_heads"),  # the model section's own validation, reported as a config error
    (["optim.lr=1"], "optim.lr=1"),
    (["--set", "optim.lr"], "--set"),
])
def test_bad_keys_and_values_are_refused_by_name(args, needle):
    with pytest.raises(ConfigError, match=needle.replace("[", r"\[").replace(".", r"\.")):
        load_config(REPO / "jobs/configs/synthetic.yaml", args)


def test_unknown_key_in_recipe_names_key_and_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("optim:\n  lr: 1.0e-4\n  momentum: 0.9\n")
    with pytest.raises(ConfigError, match=r"optim\.momentum.*bad\.yaml"):
        load_config(p)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.yaml")


def test_yaml_round_trip_and_flat_params(tmp_path):
    cfg = load_config(REPO / "jobs/configs/ddad.yaml", ["--optim.lr=3e-4", "--optim.betas=[0.5, 0.6]"])
    save_yaml(cfg, tmp_path / "c.yaml")
    assert load_config(tmp_path / "c.yaml") == cfg
    flat = flatten(cfg)
    assert flat["optim.lr"] == "0.0003"
    assert flat["model.max_depth"] == "200.0"
    assert flat["data.jitter.hue"] == str(cfg.data.jitter.hue)
    assert yaml.safe_load(flat["optim.betas"]) == [0.5, 0.6]
    assert all(isinstance(v, str) for v in flat.values())
    assert len(flat) == len(set(flat))
    # every leaf of the config is a param
    def leaves(d):
        return sum(leaves(v) if isinstance(v, dict) else 1 for v in d.values())
    assert len(flat) == leaves(to_dict(cfg))


def test_parse_overrides_nesting():
    assert parse_overrides(["--a.b.c=1", "--set", "a.d=x y", "--e", "[1, 2]"]) == \
        {"a": {"b": {"c": 1}, "d": "x y"}, "e": [1, 2]}
    with pytest.raises(ConfigError, match="section"):
        from_dict(TrainConfig, {"optim": 3})


def test_mobilesam_without_weights_is_refused_by_key():
    with pytest.raises(ConfigError, match="model.sam_checkpoint"):
        TrainConfig().validate()
    # the no-SAM ablation and the tiny stand-in need no SAM weights
    load_config(REPO / "jobs/configs/nuscenes.yaml", ["--set", "model.sam_checkpoint=null", "--set", "model.use_sam=false",
                                                      "--set", "loss.use_semantic=false"])
    with pytest.raises(ConfigError, match="model.sam_checkpoint"):
        load_config(REPO / "jobs/configs/nuscenes.yaml", ["--set", "model.sam_checkpoint=null"])


def test_missing_weight_file_fails_before_a_run_folder_exists(tmp_path, synthetic_shards):
    from pipeline.train.trainer import run

    shards = ["--set", f"data.shards={synthetic_shards.parent}", "--set", f"data.train_split={synthetic_shards.name}",
              "--set", f"data.val_split={synthetic_shards.name}"]  # shards are checked first: give some
    cfg = load_config(REPO / "jobs/configs/nuscenes.yaml", shards +
                      ["--set", f"model.resnet_weights={tmp_path / 'nope.pth'}", "--set", f"runs_dir={tmp_path / 'runs'}",
                       "--set", f"model.sam_checkpoint={tmp_path / 'missing_sam.pt'}"])
    with pytest.raises(ConfigError, match=r"model.sam_checkpoint.*missing_sam\.pt"):
        run(cfg)
    cfg.model.sam_checkpoint = None
    cfg.model.use_sam = False
    cfg.loss.use_semantic = False
    with pytest.raises(ConfigError, match=r"model.resnet_weights.*nope\.pth"):
        run(cfg)
    assert not (tmp_path / "runs").exists()


# --------------------------------------------------------------------------- the paper's ablations

ABLATIONS = {  # the switches of Tables III and IV, written down from the paper
    "t3-1": dict(use_stst=False, use_sam=False, use_depth_in_pose=False, use_semantic=False),
    "t3-2": dict(use_stst=True, use_sam=False, use_depth_in_pose=False, use_semantic=False),
    "t3-3": dict(use_stst=True, use_sam=True, use_depth_in_pose=False),
    "t3-4": dict(use_stst=True, use_sam=True, use_depth_in_pose=True),
    "t4-5": dict(use_depth=False),
    "t4-6": dict(use_curvature=False),
    "t4-7": dict(use_depth=True, use_curvature=True),
}
CPU_MODEL = ["--set", "model.sam_encoder=tiny", "--set", "model.sam_checkpoint=null", "--set", "model.resnet_weights=null",
             "--set", "model.stst_channels=32", "--set", "model.stst_height=4", "--set", "model.stst_width=6",
             "--set", "model.pose_channels=16"]


def _tiny_batch():
    import numpy as np
    import torch

    from pipeline.sources.synthetic import SyntheticSpec, SyntheticWorld
    p = SyntheticWorld(1, 2, 64, 64, seed=0, lidar_beams=8, lidar_azimuth_steps=128).render(SyntheticSpec(0, 1)).pair
    f = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float()[None]  # noqa: E731
    return {"images": f(p.images).permute(0, 1, 2, 5, 3, 4) / 255.0, "K": f(p.K), "E": f(p.E),
            "depth": f(p.depth)[:, :, :, None], "prior": f(p.prior)[:, :, :, None], "sky": f(p.sky)[:, :, :, None],
            "occ": torch.zeros(1, 6, 1, 64, 64), "has_depth": torch.tensor([True]), "has_prior": torch.tensor([True]),
            "has_sky": torch.tensor([True]), "has_occ": torch.tensor([False]), "depth_range": torch.tensor([[0.1, 80.0]])}


@pytest.mark.parametrize("recipe", ["nuscenes.yaml", "ddad.yaml", "synthetic.yaml"])
def test_every_recipe_with_every_ablation_builds_what_it_says_and_takes_a_step(recipe):
    """Each shipped recipe under each named ablation: the switches are the paper's (written down above),
    a switched-off module has no parameters, and (synthetic recipe) one optimiser step of the model on the loss runs at
    64x64 (the MobileSAM recipes with the tiny stand-in: no weight files here).  Catches an ablation file
    that flips the wrong switch, a module built although switched off, a combination that crashes."""
    import torch

    from semismd.losses import SemiSMDLoss
    from semismd.model import SemiSMD

    torch.set_num_threads(1)
    batch = _tiny_batch()
    for name, want in ABLATIONS.items():
        cfg = load_config(REPO / "jobs/configs" / recipe, ["--ablation", name, *CPU_MODEL])
        assert cfg.ablation == name
        for k, v in want.items():
            section = cfg.model if hasattr(cfg.model, k) else cfg.loss
            assert getattr(section, k) is v, (recipe, name, k)
        torch.manual_seed(0)
        model = SemiSMD(cfg.model)
        prefixes = {n.split(".")[0] for n, _ in model.named_parameters()}
        assert ("stst" in prefixes) == cfg.model.use_stst and ("adapter" in prefixes) == cfg.model.use_sam
        assert ("sam" in prefixes) == cfg.model.use_sam
        assert any(n.startswith("pose.align.") for n, _ in model.named_parameters()) == cfg.model.use_depth_in_pose
        if recipe != "synthetic.yaml":
            continue  # the step: once per ablation is enough (the recipes' models differ only in size here)
        out = model(batch["images"], batch["K"], batch["E"])
        total, terms = SemiSMDLoss(cfg.loss)(out, batch, model.sam_features if cfg.loss.use_semantic else None)
        opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], 1e-4)
        total.backward()
        opt.step()
        assert torch.isfinite(total) and sorted(terms["disabled"]) == sorted(
            k for k in ("depth", "curvature", "reprojection", "semantic") if not getattr(cfg.loss, f"use_{k}"))


@pytest.mark.parametrize("names", [pytest.param(["t3-1", "t4-5"]),
                                   pytest.param(sorted(ABLATIONS), marks=pytest.mark.slow)])
def test_each_ablation_trains_a_step_through_the_job_and_is_recorded_for_the_comparison(tmp_path, synthetic_shards,
                                                                                       names):
    """Through the trainer: ablations of the synthetic recipe run a step on synthetic shards and their
    names reach MLflow as the param `ablation` and the tag `recipe` (what compare_runs labels rows by).
    Two in the default suite (one per table), all seven with -m slow."""
    from mlflow import MlflowClient

    from pipeline.train.trainer import run

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    shards = ["--set", f"data.shards={synthetic_shards.parent}", "--set", f"data.train_split={synthetic_shards.name}",
              "--set", f"data.val_split={synthetic_shards.name}"]
    for name in names:
        cfg = load_config(REPO / "jobs/configs/synthetic.yaml", shards + [
            "--ablation", name, "--run", name, "--set", f"runs_dir={tmp_path / 'runs'}", "--set", "train.max_steps=1",
            "--set", "eval.at_end=false", "--set", "eval.every_steps=0", "--set", f"tracking.tracking_uri={uri}",
            "--set", "train.progress_bar=false", "--set", "data.num_workers=0"])
        res = run(cfg)
        assert res.status == "FINISHED" and res.step == 1
        r = MlflowClient(uri).get_run(res.mlflow_run_id)
        assert r.data.params["ablation"] == name and r.data.tags["recipe"] == name


def test_switch_combinations_that_cannot_run_are_refused_before_any_write(tmp_path, synthetic_shards, capsys):
    """model.use_sam=false with the semantic loss on crashed at the first step: the job refuses it with exit 2,
    naming the keys to change, before a run folder or an MLflow store exists.  The no-SAM
    instruction (--ablation t3-1, or both keys) runs."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("train_synthetic", REPO / "jobs" / "train_synthetic.py")
    job = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(job)
    base = ["--shards", str(synthetic_shards.parent), "--set", f"data.train_split={synthetic_shards.name}",
            "--set", f"data.val_split={synthetic_shards.name}", "--set", f"runs_dir={tmp_path / 'runs'}",
            "--set", f"tracking.tracking_uri=sqlite:///{tmp_path / 'mlflow.db'}", "--set", "train.max_steps=1",
            "--set", "eval.at_end=false", "--set", "eval.every_steps=0", "--set", "data.num_workers=0",
            "--set", "train.progress_bar=false"]
    bad = [["--set", "model.use_sam=false"],
           ["--set", "model.depth_head=monodepth2", "--set", "loss.num_scales=5"],
           ["--set", "loss.num_scales=7"]]
    for over in bad:
        rc = job.job_main(base + ["--run", "bad"] + over, recipe=REPO / "jobs/configs/synthetic.yaml",
                          shard_command=job.shard_command)
        err = capsys.readouterr().err
        assert rc == 2 and "config" in err, (over, err)
        assert not (tmp_path / "runs").exists() and not (tmp_path / "mlflow.db").exists()
        if over == bad[0]:
            assert "loss.use_semantic" in err  # the key to change is named
    for over in (["--ablation", "t3-1"], ["--set", "model.use_sam=false", "--set", "loss.use_semantic=false"]):
        rc = job.job_main(base + ["--run", over[1].replace("=", "-").replace(".", "-")] + over,
                          recipe=REPO / "jobs/configs/synthetic.yaml", shard_command=job.shard_command)
        assert rc == 0, capsys.readouterr().err
