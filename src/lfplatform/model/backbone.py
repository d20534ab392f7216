"""The U-Net style range-view backbone (paper Fig. 3b): residual blocks, column-only down/up-sampling."""

from __future__ import annotations

import torch
from torch import nn

from lfplatform.model.blocks import ColumnUpsample, NetworkInputError, require_positive_int, residual_stack


class RangeUNet(nn.Module):
    """Encoder-decoder over columns; rows stay constant throughout.

    Level 0 runs ``blocks_per_stage`` residual blocks at full resolution; each of the ``num_stages`` encoder
    stages halves the columns (first block strided (1, 2)); each decoder stage doubles them with a (1, 2)
    transposed convolution, concatenates the encoder map of that resolution and merges with residual blocks.
    Every convolution has ``channels`` kernels (64 in the paper).

    Args:
        in_channels: F_in of the fused input map.
        channels: kernels per convolution, also out_channels.
        num_stages: downsampling stages; total column stride 2 ** num_stages.
        blocks_per_stage: residual blocks per stage (encoder and decoder).

    forward: (B, in_channels, H, W) -> (B, channels, H, W); W must be divisible by ``total_stride``.
    """

    def __init__(self, in_channels: int, channels: int = 64, num_stages: int = 3, blocks_per_stage: int = 1) -> None:
        super().__init__()
        self.in_channels = require_positive_int(in_channels, "in_channels", "RangeUNet")
        require_positive_int(channels, "channels", "RangeUNet")
        require_positive_int(num_stages, "num_stages", "RangeUNet")
        require_positive_int(blocks_per_stage, "blocks_per_stage", "RangeUNet")
        self.stem = residual_stack(in_channels, channels, blocks_per_stage)
        self.encoder = nn.ModuleList(
            residual_stack(channels, channels, blocks_per_stage, column_stride=2) for _ in range(num_stages)
        )
        # upsample[i] and decoder[i] bring level i + 1 back to level i
        self.upsample = nn.ModuleList(ColumnUpsample(channels, channels) for _ in range(num_stages))
        self.decoder = nn.ModuleList(
            residual_stack(2 * channels, channels, blocks_per_stage) for _ in range(num_stages)
        )
        self.total_stride = 2**num_stages
        self.out_channels = channels

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if features.ndim != 4 or features.shape[1] != self.in_channels:
            raise NetworkInputError(
                f"RangeUNet: expected input (B, {self.in_channels}, H, W), got {tuple(features.shape)}"
            )
        width = features.shape[-1]
        if width % self.total_stride != 0:
            raise NetworkInputError(
                f"RangeUNet: image width {width} is not divisible by the backbone's total column stride "
                f"{self.total_stride}; use a width that is a multiple of {self.total_stride} or fewer num_stages"
            )
        x = self.stem(features)
        skips = []
        for stage in self.encoder:
            skips.append(x)
            x = stage(x)
        for level in reversed(range(len(self.encoder))):
            x = self.decoder[level](torch.cat([self.upsample[level](x), skips[level]], dim=1))
        return x
