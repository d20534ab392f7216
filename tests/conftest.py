"""Shared test fixtures. Every test runs with W&B disabled and its own dataset cache."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

# The suite runs CLI subprocesses and DDP ranks beside its own process on few cores: OpenMP threads sleep at
# barriers instead of spinning (lfplatform/__init__.py; set before anything here imports torch).
os.environ.setdefault("LFPLATFORM_OMP_PASSIVE", "1")

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
LFPLATFORM = str(Path(sys.executable).with_name("lfplatform"))

# Overrides that make a CLI run take seconds: a tiny simulated dataset and model, few steps.
TINY_RUN = [
    "data.source.num_scenes.train=2",
    "data.source.num_scenes.val=1",
    "data.source.num_scenes.test=1",
    "data.source.sim.num_sweeps=14",
    "data.source.workers=1",
    "data.batch_size=2",
    "data.num_workers=0",
    "model.backbone.channels=8",
    "model.backbone.num_stages=2",
    "trainer.max_steps=4",
    "trainer.val_check_interval=4",
    "trainer.limit_val_batches=2",
    "trainer.log_every_n_steps=1",
    "logger=csv",
]


def group_config(group: str, name: str) -> dict:
    """The shipped config ``<group>/<name>.yaml``, from lfplatform's configs or an installed plugin's."""
    from omegaconf import OmegaConf

    from hydra_plugins.lfplatform_searchpath.lfplatform_searchpath import plugin_config_folders

    folders = [REPO / "configs"] + [folder for _, folder in plugin_config_folders()]
    for folder in folders:
        path = folder / group / f"{name}.yaml"
        if path.is_file():
            return OmegaConf.to_container(OmegaConf.load(path))
    raise FileNotFoundError(f"no {group}/{name}.yaml in {[str(f) for f in folders]}")


@pytest.fixture(autouse=True)
def _wandb_disabled(monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "disabled")
    monkeypatch.delenv("LFPLATFORM_COMMAND", raising=False)


@pytest.fixture(scope="session")
def dataset_cache(tmp_path_factory) -> Path:
    """One simulated-data cache for the whole session, so CLI tests generate each tiny dataset once."""
    return tmp_path_factory.mktemp("lfplatform-cache")


def run_cli(args: list[str], cwd: Path, cache: Path, timeout: float = 600, env: dict | None = None):
    """Run the installed `lfplatform` command in a subprocess; returns the CompletedProcess."""
    full_env = {**os.environ, "WANDB_MODE": "disabled", "LFPLATFORM_CACHE": str(cache), **(env or {})}
    full_env.pop("LFPLATFORM_COMMAND", None)
    return subprocess.run(
        [LFPLATFORM, *args], cwd=cwd, env=full_env, capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture(scope="session")
def trained_checkpoint(dataset_cache, tmp_path_factory):
    """(checkpoint path, module, data module) of a tiny model trained for 2 steps in-process and saved as
    `lfplatform fit` saves last.ckpt."""
    import lightning as L
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from lfplatform import configs_dir
    from lfplatform.training import commands

    overrides = ["fusion=proposed", "curriculum=uncertainty", "head=vehicle", "data=sim_small",
                 f"data.source.cache_dir={dataset_cache}",
                 *[item for item in TINY_RUN if not item.startswith(("trainer.", "logger="))]]
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=configs_dir(), version_base="1.3"):
        cfg = compose(config_name="lfplatform", overrides=overrides)
    GlobalHydra.instance().clear()
    L.seed_everything(0)
    datamodule = commands.build_datamodule(cfg)
    module = commands.build_module(cfg, datamodule)
    trainer = L.Trainer(max_steps=2, limit_val_batches=0, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, accelerator="cpu")
    trainer.fit(module, datamodule=datamodule)
    path = tmp_path_factory.mktemp("trained") / "last.ckpt"
    trainer.save_checkpoint(str(path))
    return path, module.eval(), datamodule
