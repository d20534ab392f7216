"""Every option of every config group composes, alone and with the appended groups."""

from pathlib import Path

import pytest
from omegaconf import OmegaConf
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from lfplatform.cli import _config_dir

CONFIG_DIR = Path(_config_dir())
BASE = ["+fusion=proposed", "+curriculum=uncertainty", "+head=vehicle"]


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONFIG_DIR / group).glob("*.yaml"))


def _compose(overrides: list[str]):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name="lfplatform", overrides=overrides, return_hydra_config=True)


@pytest.mark.parametrize(
    "group", ["data", "model", "trainer", "logger", "experiment", "fusion", "curriculum", "head", "hydra/launcher"]
)
def test_every_option_composes(group):
    options = _options(group)
    assert options, f"config group {group} is empty"
    for option in options:
        appended = group in ("fusion", "curriculum", "head")
        base = [o for o in BASE if not o.startswith(f"+{group}=")]
        override = f"+{group}={option}" if appended else f"{group}={option}"
        cfg = _compose(base + [override])
        job = {k: v for k, v in cfg.items() if k != "hydra"}
        resolved = OmegaConf.to_container(OmegaConf.create(job), resolve=not (group == "data" and option in ("mcap", "nuscenes")))
        assert resolved["fusion"]["name"] and resolved["head"]["name"] and resolved["curriculum"]["name"]
        if appended:
            assert cfg[group]["name"] == option


def test_experiment_selects_paper_presets():
    cfg = _compose(BASE + ["experiment=paper_atg4d"])
    assert cfg.model.backbone.channels == 64
    assert cfg.data.sensor == "hdl64e"
    assert cfg.trainer.accelerator == "gpu"


def test_slurm_launcher_follows_trainer_devices():
    cfg = _compose(BASE + ["hydra/launcher=slurm", "trainer=ddp", "trainer.devices=4", "trainer.num_nodes=2"])
    assert cfg.hydra.launcher.tasks_per_node == 4
    assert cfg.hydra.launcher.nodes == 2
