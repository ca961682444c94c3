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
    for c in (nus, ddad, syn):  # the paper's optimiser recipe in every one
        assert (c.optim.name, c.optim.lr, c.train.epochs, c.schedule.warmup_epochs, c.data.batch_size) == \
            ("adam", 1e-4, 100, 5.0, 1)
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
