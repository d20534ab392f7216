"""Every option of every config group composes, alone and with the appended groups."""

from pathlib import Path

import pytest
from omegaconf import OmegaConf
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from lfplatform import configs_dir

CONFIG_DIR = Path(configs_dir())


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONFIG_DIR / group).glob("*.yaml"))


def _compose(overrides: list[str]):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name="lfplatform", overrides=overrides, return_hydra_config=True)


@pytest.mark.parametrize(
    "group", ["data", "model", "trainer", "logger", "callbacks", "experiment", "debug", "fusion", "curriculum", "head",
              "hydra/launcher"]
)
def test_every_option_composes(group):
    options = _options(group)
    assert options, f"config group {group} is empty"
    for option in options:
        cfg = _compose([f"{group}={option}"])
        job = {k: v for k, v in cfg.items() if k != "hydra"}
        resolved = OmegaConf.to_container(OmegaConf.create(job), resolve=not (group == "data" and option in ("mcap", "nuscenes")))
        assert resolved["fusion"]["name"] and resolved["head"]["name"] and resolved["curriculum"]["name"]
        if group in ("fusion", "curriculum", "head"):
            assert cfg[group]["name"] == option


def test_the_simbench_cpu_experiment_is_the_measured_command():
    """experiment=simbench_cpu is the command of docs/results.md's 3,000-step run, and only that."""
    cfg = _compose(["experiment=simbench_cpu"])
    measured = _compose(["data=simbench", "trainer.max_steps=3000", "trainer.val_check_interval=500",
                         "trainer.limit_val_batches=1.0", "checkpoint_every_n_steps=100", "evaluation.log_images=0"])
    strip = lambda c: OmegaConf.to_container(OmegaConf.create({k: v for k, v in c.items() if k != "hydra"}))
    assert strip(cfg) == strip(measured)
    assert cfg.data.source.num_scenes.train == 64 and cfg.fusion.range_change is True


def test_experiment_selects_paper_presets():
    cfg = _compose(["experiment=paper_atg4d"])
    assert cfg.model.backbone.channels == 64
    assert cfg.data.sensor == "hdl64e"
    assert cfg.trainer.accelerator == "gpu"
    # the paper's fusion, whichever builtin fusion is chosen; the platform's default adds the range change
    assert cfg.fusion.range_change is False
    assert _compose(["experiment=paper_atg4d", "fusion=early"]).fusion.range_change is False
    assert _compose([]).fusion.range_change is True
    assert "range_change" not in _compose(["experiment=paper_nuscenes_like", "fusion=gated", "~fusion.range_change"]).fusion


def test_slurm_launcher_follows_trainer_devices():
    cfg = _compose(["hydra/launcher=slurm", "trainer=ddp", "trainer.devices=4", "trainer.num_nodes=2"])
    assert cfg.hydra.launcher.tasks_per_node == 4
    assert cfg.hydra.launcher.nodes == 2


def test_network_groups_are_in_the_defaults_list():
    cfg = _compose([])
    assert (cfg.fusion.name, cfg.curriculum.name, cfg.head.name) == ("proposed", "uncertainty", "vehicle")
    assert cfg.hydra.runtime.choices.fusion == "proposed"
    assert _compose(["fusion=early", "head=multiclass"]).fusion.name == "early"


def test_loggers_and_callbacks_are_target_configs_with_settable_arguments():
    cfg = _compose(["logger.entity=team", "logger.tags=[a,b]", "callbacks.best_checkpoint.monitor=val/loss"])
    assert cfg.logger._target_ == "lightning.pytorch.loggers.WandbLogger"
    assert cfg.logger.entity == "team" and list(cfg.logger.tags) == ["a", "b"]
    assert cfg.callbacks.best_checkpoint.monitor == "val/loss"
    default = _compose([]).callbacks.best_checkpoint
    assert (default.monitor, default.mode) == ("val/AP/vehicle", "max")  # the headline AP, not val/loss
    assert _compose(["logger=csv"]).logger in (None, {})


def test_debug_fdr_is_a_fast_dev_run_on_a_tiny_dataset():
    cfg = _compose(["debug=fdr"])
    assert cfg.trainer.fast_dev_run is True
    assert cfg.data.source.num_scenes.train <= 2 and cfg.model.backbone.channels <= 8
