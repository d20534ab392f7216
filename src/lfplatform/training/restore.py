"""A LaserFlowModule rebuilt from a run config alone: no data source is opened, no Hydra app runs.

A checkpoint that ``lfplatform fit`` wrote stores the resolved run config under
``hyper_parameters["config"]``; its ``data`` section (sensor, sweeps, forecast steps, channels) fixes the
network's input layout and its ``fusion``, ``head``, ``curriculum``, ``model`` and ``evaluation`` sections the
rest. :func:`module_from_config` builds the module from such a config and an input layout (the training commands
pass their data module, which has the same attributes); :func:`module_from_checkpoint` reads a checkpoint (with
``torch.load(weights_only=True)``), rebuilds the module from its config and loads the weights.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

import torch

from lfplatform.data.sensor import SensorSpec
from lfplatform.errors import CheckpointError


class InputLayout(Protocol):
    """What the network's construction needs to know about its input (a SampleBuilder or the data module)."""

    sensor: SensorSpec
    in_channels: int
    num_sweeps: int
    time_steps: int
    future_interval: float


def layout_from_config(data_cfg: Mapping[str, Any]):
    """The :class:`~lfplatform.data.samples.SampleBuilder` of a run's ``data`` config (sensor, num_sweeps,
    future_steps, future_interval, map_channels), labels not required: the input layout of its network."""
    from lfplatform.data.datamodule import resolve_sensor
    from lfplatform.data.samples import SampleBuilder

    keys = ("num_sweeps", "future_steps", "future_interval", "map_channels")
    options = {key: data_cfg[key] for key in keys if key in data_cfg}
    return SampleBuilder(resolve_sensor(data_cfg["sensor"]), labels_required=False, **options)


def module_from_config(config: Mapping[str, Any], layout: InputLayout, runtime: Mapping[str, Any] | None = None):
    """The LaserFlowModule of a resolved run config (plain dicts) for inputs of ``layout``.

    Args:
        config: the run config as ``OmegaConf.to_container(cfg, resolve=True)`` gives it (sections fusion,
            curriculum, head, model, evaluation; trainer.runtime when ``runtime`` is None).
        layout: sensor, in_channels, num_sweeps, time_steps and future_interval of the input.
        runtime: speed-only settings (:class:`~lfplatform.model.runtime.RuntimeConfig` fields); None takes
            ``config["trainer"]["runtime"]``.
    """
    from lfplatform.losses import LaserFlowLoss
    from lfplatform.model.network import build_network
    from lfplatform.model.runtime import RuntimeConfig, configure_network
    from lfplatform.registry import CURRICULUM
    from lfplatform.training.module import LaserFlowModule

    model_cfg = dict(config["model"])
    network = build_network(
        config["fusion"],
        model_cfg["backbone"],
        config["head"],
        in_channels=layout.in_channels,
        num_sweeps=layout.num_sweeps,
        num_time_steps=layout.time_steps,
        sensor=layout.sensor,
    )
    if runtime is None:
        runtime = (config.get("trainer") or {}).get("runtime")
    configure_network(network, RuntimeConfig.from_config(runtime))
    curriculum_cfg = dict(config["curriculum"])
    curriculum = CURRICULUM.get(curriculum_cfg.pop("name"))(num_time_steps=layout.time_steps, **curriculum_cfg)
    return LaserFlowModule(
        network,
        curriculum,
        LaserFlowLoss(**model_cfg["loss"]),
        network.head.classes,
        future_interval=layout.future_interval,
        optimizer=model_cfg["optimizer"],
        scheduler=model_cfg["scheduler"],
        postprocess=model_cfg["postprocess"],
        evaluation=dict(config["evaluation"]),
        config=dict(config),
    )


def inference_runtime(config: Mapping[str, Any]) -> dict[str, Any]:
    """The stored ``trainer.runtime`` without what belongs to the training process: the memory format is kept,
    torch's thread count is left alone and nothing is compiled."""
    runtime = dict((config.get("trainer") or {}).get("runtime") or {})
    runtime.update(intra_op_threads=0, loader_nice=0, compile=False)
    return runtime


def module_from_checkpoint(path: str | os.PathLike, map_location: str | torch.device | None = None, strict: bool = True):
    """The LaserFlowModule of a checkpoint that ``lfplatform fit`` wrote, with its weights, in eval mode.

    Read with ``torch.load(weights_only=True)``; raises :class:`~lfplatform.errors.CheckpointError` (one line)
    for a file that is no such checkpoint, holds pickled objects, or whose weights do not fit its config.
    """
    from lfplatform.training.commands import load_checkpoint, one_line_reason

    path = Path(path).expanduser()
    if not path.is_file():
        raise CheckpointError(f"ckpt_path={path}: no such checkpoint file")
    checkpoint = load_checkpoint(path)
    config = checkpoint["hyper_parameters"]["config"]
    missing = [key for key in ("data", "fusion", "curriculum", "head", "model", "evaluation") if key not in config]
    if missing:
        raise CheckpointError(
            f"ckpt_path={path}: its run config lacks {', '.join(missing)}; use a checkpoint that `lfplatform fit` wrote"
        )
    module = module_from_config(config, layout_from_config(config["data"]), runtime=inference_runtime(config))
    try:
        module.load_state_dict(checkpoint["state_dict"], strict=strict)
    except RuntimeError as exc:
        raise CheckpointError(
            f"ckpt_path={path}: its weights do not fit the model of its own config ({one_line_reason(exc)})"
        ) from exc
    if map_location is not None:
        module.to(map_location)
    return module.eval()
