"""The core install stays light: wandb and SLURM are extras, zstandard is declared, and the test extra holds
every optional package the tests use; without wandb a run logs to csv."""

from __future__ import annotations

import importlib.util
import logging
import re
import tomllib

from omegaconf import OmegaConf

from conftest import REPO
from lfplatform.training import commands


def _names(requirements: list[str]) -> set[str]:
    return {re.split(r"[<>=!~\[; ]", item, maxsplit=1)[0].lower() for item in requirements}


def test_core_dependencies_and_extras():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    core, extras = _names(project["dependencies"]), project["optional-dependencies"]
    assert "zstandard" in core  # data/mcap imports it
    assert not {"wandb", "hydra-submitit-launcher", "onnx", "onnxruntime"} & core
    assert _names(extras["wandb"]) == {"wandb"} and _names(extras["slurm"]) == {"hydra-submitit-launcher"}
    assert _names(extras["export"]) == {"onnx", "onnxruntime", "onnxscript"}
    # CI installs .[test,nuscenes]: the test extra brings what the export, logger and launcher tests import
    assert _names(extras["export"]) | _names(extras["wandb"]) | _names(extras["slurm"]) <= _names(extras["test"])


def test_without_wandb_a_run_logs_to_csv(tmp_path, monkeypatch, caplog):
    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real_find_spec(name, *a))
    cfg = OmegaConf.create({"logger": {"_target_": "lightning.pytorch.loggers.WandbLogger", "project": "p",
                                       "mode": "auto"}})
    with caplog.at_level(logging.INFO, logger="lfplatform"):
        loggers = commands.build_loggers(cfg, tmp_path)
    assert [type(logger).__name__ for logger in loggers] == ["ResumableCSVLogger"]
    assert "pip install 'lfplatform[wandb]'" in caplog.text
