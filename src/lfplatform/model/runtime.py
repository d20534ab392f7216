"""How the network runs, not what it computes: memory format, CPU threads and ``torch.compile``.

These settings change speed only. The FLOPs, the architecture and the parameters are the same whatever they
are, and the outputs agree to float tolerance (channels-last convolutions sum in another order). They live
in the trainer config (``trainer.runtime``, configs/trainer/cpu.yaml) because they belong to the machine, not
to the model:

- ``channels_last``: store the convolution weights (and so every activation, which follows the weights) as
  NHWC. oneDNN's convolutions and PyTorch's batch norm are NHWC-native on CPU; in NCHW every convolution
  reorders its input and output and batch norm runs a slower strided kernel.
- ``intra_op_threads``: torch's intra-op threads of the training process; 0 leaves torch's default (one per
  core). ``loader_nice``: niceness the DataLoader workers add to themselves, so that on a machine with as
  many cores as intra-op threads the workers fill the gaps instead of pre-empting one of the threads of a
  parallel region (which stalls the other at the region's barrier). The data module applies it
  (``LaserFlowDataModule.loader_worker_nice``, :class:`lfplatform.data.datamodule.LoaderWorkerInit`).
- ``compile``: ``torch.compile`` (inductor) of the network's forward, in place: parameter names and
  checkpoints are unchanged. ``compile_mode`` is passed on (``default``, ``reduce-overhead``,
  ``max-autotune``).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from lfplatform.model.blocks import NetworkInputError

log = logging.getLogger(__name__)

COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")


@dataclasses.dataclass(frozen=True)
class RuntimeConfig:
    """Speed-only settings of the network and the training process (see the module docstring)."""

    channels_last: bool = True
    intra_op_threads: int = 0
    loader_nice: int = 0
    compile: bool = False
    compile_mode: str = "default"

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any] | None) -> "RuntimeConfig":
        """From ``trainer.runtime`` (a mapping of the fields above; missing keys keep their defaults)."""
        options = dict(cfg or {})
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(options) - set(names))
        if unknown:
            raise NetworkInputError(f"trainer.runtime: unknown option(s) {unknown}; accepted: {', '.join(names)}")
        config = cls(**options)
        for name in ("channels_last", "compile"):
            if not isinstance(getattr(config, name), bool):
                raise NetworkInputError(f"trainer.runtime.{name} must be true or false, got {getattr(config, name)!r}")
        for name, low in (("intra_op_threads", 0), ("loader_nice", 0)):
            value = getattr(config, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low or value > 64:
                raise NetworkInputError(f"trainer.runtime.{name} must be an integer in [{low}, 64], got {value!r}")
        if config.compile_mode not in COMPILE_MODES:
            raise NetworkInputError(
                f"trainer.runtime.compile_mode must be one of {', '.join(COMPILE_MODES)}, got {config.compile_mode!r}"
            )
        return config


def is_channels_last(tensor: torch.Tensor) -> bool:
    """True for a 4-d tensor stored NHWC (and not also NCHW-contiguous, as a one-channel or 1 x 1 map is)."""
    return tensor.dim() == 4 and tensor.is_contiguous(memory_format=torch.channels_last) and not tensor.is_contiguous()


def memory_format_of(network: nn.Module) -> torch.memory_format:
    """channels_last if the network's 4-d convolution weights are stored NHWC, else contiguous_format."""
    for module in network.modules():
        if isinstance(module, (nn.Conv2d, nn.ConvTranspose2d)):
            weight = module.weight
            if weight.dim() == 4 and weight.shape[1] > 1 and weight.is_contiguous(memory_format=torch.channels_last):
                return torch.channels_last
            return torch.contiguous_format
    return torch.contiguous_format


# Below this many output channels in a spatial (k > 1) convolution, training NHWC on this CPU build of torch
# corrupts the heap in the backward pass (a U-Net of 8 or 12 channels with its head: "double free or
# corruption", 16, 20, 24 and 32 channels train fine), so such networks stay NCHW.
NHWC_MIN_CHANNELS = 16


def channels_last_supported(network: nn.Module) -> bool:
    """False when a spatial convolution of ``network`` has fewer than NHWC_MIN_CHANNELS output channels."""
    return all(
        module.out_channels >= NHWC_MIN_CHANNELS
        for module in network.modules()
        if isinstance(module, (nn.Conv2d, nn.ConvTranspose2d)) and max(module.kernel_size) > 1
    )


def set_memory_format(network: nn.Module, channels_last: bool) -> nn.Module:
    """Store the network's 4-d parameters and buffers NHWC (``channels_last``) or NCHW, in place. A network that
    :func:`channels_last_supported` rejects stays NCHW, with a warning."""
    if channels_last and not channels_last_supported(network):
        log.warning(
            "trainer.runtime.channels_last: a convolution has fewer than %d channels, for which NHWC training "
            "crashes on this CPU build of torch; the network runs NCHW (the same results, slower)",
            NHWC_MIN_CHANNELS,
        )
        channels_last = False
    network.to(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
    return network


def apply_threads(config: RuntimeConfig) -> None:
    """Set torch's intra-op threads of this process (``intra_op_threads`` > 0; 0 keeps the default)."""
    if config.intra_op_threads > 0 and torch.get_num_threads() != config.intra_op_threads:
        torch.set_num_threads(config.intra_op_threads)


def configure_network(network: nn.Module, config: RuntimeConfig | Mapping[str, Any] | None) -> nn.Module:
    """Apply ``config`` to ``network`` (in place, also returned): memory format, threads, compile."""
    if not isinstance(config, RuntimeConfig):
        config = RuntimeConfig.from_config(config)
    set_memory_format(network, config.channels_last)
    apply_threads(config)
    if config.compile:
        network.compile(mode=None if config.compile_mode == "default" else config.compile_mode)
    return network
