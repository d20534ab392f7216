"""The network as a function of tensors only, the form that ONNX and ``torch.export`` take.

    images (B, S+1, C, H, W) float32, xyz (B, S+1, H, W, 3) float32, valid (B, S+1, H, W) bool,
    sweep_to_current (B, S+1, 4, 4) float32 (the paper's P_0 P_s^-1, sweep 0 the current one)
    -> logits (B, K, H, W), log_dims (B, 2, H, W), displacement, rotation, log_scale (B, T+1, 2, H, W)
       [, moving_logit (B, H, W) for a head with ``head.motion_state``]

The same tensors as a :class:`~lfplatform.data.batch.Batch` of the training code (built for raw sweeps by
:func:`lfplatform.inference.batch_from_sweeps`), and the fields of :class:`~lfplatform.model.outputs.HeadOutput`
in that order. Decoding (clustering, NMS) stays outside: it is data-dependent by nature.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from lfplatform.data.batch import Batch
from lfplatform.model.network import LaserFlowNet

INPUT_NAMES = ("images", "xyz", "valid", "sweep_to_current")
OUTPUT_NAMES = ("logits", "log_dims", "displacement", "rotation", "log_scale")
MOVING_OUTPUT = "moving_logit"


class TensorNetwork(nn.Module):
    """``LaserFlowNet`` with tensor inputs and a tuple of tensor outputs (see the module docstring)."""

    def __init__(self, network: LaserFlowNet, channel_names: Sequence[str]) -> None:
        super().__init__()
        self.network = network
        self.channel_names = tuple(channel_names)
        moving = getattr(network.head, "motion_state", False)
        self.output_names: tuple[str, ...] = OUTPUT_NAMES + ((MOVING_OUTPUT,) if moving else ())

    def forward(self, images: torch.Tensor, xyz: torch.Tensor, valid: torch.Tensor,
                sweep_to_current: torch.Tensor) -> tuple[torch.Tensor, ...]:
        b, _, _, h, w = images.shape
        # The network reads the sweeps only; the target fields of a Batch are empty placeholders here.
        no_objects = images.new_zeros((b, 0), dtype=torch.int64)
        batch = Batch(
            images=images, xyz=xyz, valid=valid, sweep_to_current=sweep_to_current,
            cls=images.new_zeros((b, h, w), dtype=torch.int64), obj_index=images.new_zeros((b, h, w), dtype=torch.int64),
            boxes=images.new_zeros((b, 0, 1, 5)), box_valid=no_objects.bool().unsqueeze(-1), box_class=no_objects,
            channel_names=self.channel_names,
        )
        out = self.network(batch)
        return tuple(getattr(out, name) for name in self.output_names)
