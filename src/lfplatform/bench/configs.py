"""The benchmark's configs, composed by Hydra from the package's config dir as ``lfplatform fit`` composes them."""

from __future__ import annotations

import copy
import functools
from collections.abc import Sequence
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from lfplatform import configs_dir
from lfplatform.data.samples import SampleBuilder
from lfplatform.model.network import LaserFlowNet, build_network


@functools.lru_cache(maxsize=16)
def _composed(overrides: tuple[str, ...]) -> DictConfig:
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=configs_dir(), version_base=None):
        return compose(config_name="lfplatform", overrides=list(overrides))


def compose_config(overrides: Sequence[str] = ()) -> DictConfig:
    """The primary config (configs/lfplatform.yaml) as ``lfplatform fit`` composes it, with ``overrides``
    (a copy: the caller may change it)."""
    return copy.deepcopy(_composed(tuple(overrides)))


def composed(key: str, overrides: Sequence[str] = ()) -> dict[str, Any]:
    """One node of the composed config (``model``, ``fusion``, ``data``, ...) as a resolved plain dict."""
    return OmegaConf.to_container(compose_config(overrides)[key], resolve=True)


def model_config(name: str) -> dict[str, Any]:
    """configs/model/<name>.yaml with its defaults list merged in (paper extends small; the model/loss group)."""
    return composed("model", [f"model={name}"])


def build_rv_network(model: str, fusion: str, builder: SampleBuilder, seed: int) -> LaserFlowNet:
    """The range-view network of ``configs/model/<model>.yaml`` with the shipped fusion and vehicle head."""
    cfg = compose_config([f"model={model}", f"fusion={fusion}", "head=vehicle"])
    torch.manual_seed(seed)
    return build_network(
        OmegaConf.to_container(cfg.fusion, resolve=True), OmegaConf.to_container(cfg.model.backbone, resolve=True),
        OmegaConf.to_container(cfg.head, resolve=True), in_channels=builder.in_channels,
        num_sweeps=builder.num_sweeps, num_time_steps=builder.time_steps, sensor=builder.sensor,
    )  # fmt: skip
