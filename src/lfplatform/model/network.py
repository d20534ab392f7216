"""The full LaserFlow network (paper Fig. 3): fusion -> backbone -> heads, and its construction from configs."""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any

from omegaconf import DictConfig, OmegaConf
from torch import nn

from lfplatform.data.batch import Batch
from lfplatform.data.sensor import SensorSpec
from lfplatform.model.backbone import RangeUNet
from lfplatform.model.blocks import NetworkInputError
from lfplatform.model.fusion.base import Fusion
from lfplatform.model.outputs import HeadOutput
from lfplatform.registry import FUSION, HEAD


class LaserFlowNet(nn.Module):
    """sweeps -> per-sweep features -> transformer -> warp (the fusion) -> backbone -> heads.

    forward: Batch (images (B, S+1, C, H, W), ...) -> HeadOutput over the current sweep's H x W pixels.
    """

    def __init__(self, fusion: Fusion, backbone: RangeUNet, head: nn.Module) -> None:
        super().__init__()
        if fusion.out_channels != backbone.in_channels:
            raise NetworkInputError(
                f"LaserFlowNet: fusion gives {fusion.out_channels} channels but the backbone takes "
                f"{backbone.in_channels}; build the backbone with in_channels=fusion.out_channels"
            )
        self.fusion = fusion
        self.backbone = backbone
        self.head = head

    @property
    def classes(self) -> tuple[str, ...]:
        return tuple(self.head.classes)

    def forward(self, batch: Batch) -> HeadOutput:
        return self.head(self.backbone(self.fusion(batch)))


def _plain_options(cfg: Mapping[str, Any] | DictConfig, kind: str) -> dict[str, Any]:
    if isinstance(cfg, DictConfig):
        cfg = OmegaConf.to_container(cfg, resolve=True)
    if not isinstance(cfg, Mapping):
        raise NetworkInputError(f"{kind} config must be a mapping of options, got {type(cfg).__name__}")
    return dict(cfg)


def _construct(cls: type, args: tuple[Any, ...], options: dict[str, Any], what: str) -> Any:
    """cls(*args, **options) after checking the option names against the constructor's signature; the first
    len(args) parameters are filled by the builder and are not options."""
    parameters = dict(list(inspect.signature(cls).parameters.items())[len(args):])
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values())
    accepted = [n for n, p in parameters.items() if p.kind is not inspect.Parameter.VAR_KEYWORD]
    unknown = sorted(set(options) - set(accepted))
    if unknown and not takes_any:
        raise NetworkInputError(f"unknown option(s) {unknown} for {what}; accepted: {', '.join(accepted)}")
    return cls(*args, **options)


def build_network(
    fusion_cfg: Mapping[str, Any],
    backbone_cfg: Mapping[str, Any],
    head_cfg: Mapping[str, Any],
    *,
    in_channels: int,
    num_sweeps: int,
    num_time_steps: int,
    sensor: SensorSpec,
) -> LaserFlowNet:
    """Build the network from its three config groups.

    Args:
        fusion_cfg: ``name`` (a FUSION registry entry) plus that strategy's options.
        backbone_cfg: RangeUNet options (channels, num_stages, blocks_per_stage).
        head_cfg: ``name`` (a HEAD registry entry) plus that head's options.
        in_channels: C, input channels per sweep.
        num_sweeps: S+1, sweeps per sample including the current one.
        num_time_steps: T+1, predicted steps including t = 0.
        sensor: the LiDAR the data comes from.
    """
    fusion_options = _plain_options(fusion_cfg, "fusion")
    head_options = _plain_options(head_cfg, "head")
    backbone_options = _plain_options(backbone_cfg, "backbone")
    for kind, options in (("fusion", fusion_options), ("head", head_options)):
        if "name" not in options:
            raise NetworkInputError(f"{kind} config needs a 'name' key naming the registered {kind}")
    fusion_name, head_name = fusion_options.pop("name"), head_options.pop("name")
    fusion_cls, head_cls = FUSION.get(fusion_name), HEAD.get(head_name)
    if not (isinstance(fusion_cls, type) and issubclass(fusion_cls, Fusion)):
        raise NetworkInputError(
            f"fusion '{fusion_name}' (from {FUSION.origin(fusion_name)}) is not a subclass of "
            "lfplatform.model.fusion.Fusion; derive it from Fusion (or SweepFusion), see docs/plugins.md"
        )
    fusion = _construct(fusion_cls, (in_channels, num_sweeps, sensor), fusion_options, f"fusion '{fusion_name}'")
    backbone = _construct(RangeUNet, (fusion.out_channels,), backbone_options, "the backbone")
    head = _construct(head_cls, (backbone.out_channels, num_time_steps), head_options, f"head '{head_name}'")
    return LaserFlowNet(fusion, backbone, head)
