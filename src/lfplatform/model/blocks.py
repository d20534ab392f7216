"""Convolutional building blocks of the LaserFlow network (paper Fig. 3).

All blocks keep the number of rows: striding and upsampling act on columns only, because a range image is
much wider than it is tall.
"""

from __future__ import annotations

import torch
from torch import nn

from lfplatform.errors import UserError


class NetworkInputError(UserError, ValueError):
    """A tensor or option handed to the network has the wrong shape or value; the message says how to fix it."""


def require_positive_int(value: object, name: str, owner: str) -> int:
    """Return ``value`` if it is an int >= 1, else raise a one-line :class:`NetworkInputError`."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise NetworkInputError(f"{owner}: {name} must be an integer >= 1, got {value!r}")
    return value


class ConvBNReLU(nn.Sequential):
    """3x3 (or ``kernel_size``) convolution, batch norm, ReLU: (N, in, H, W) -> (N, out, H, W)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3) -> None:
        super().__init__(
            nn.Conv2d(in_channels, out_channels, kernel_size, padding=kernel_size // 2, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )


class ResidualBlock(nn.Module):
    """conv-BN-ReLU-conv-BN plus skip, then ReLU (Fig. 3c).

    (N, in_channels, H, W) -> (N, out_channels, H, W / column_stride). The skip is a 1x1 conv + BN when the
    channel count or the column resolution changes, the identity otherwise.
    """

    def __init__(self, in_channels: int, out_channels: int, column_stride: int = 1) -> None:
        super().__init__()
        stride = (1, column_stride)
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        if in_channels != out_channels or column_stride != 1:
            self.skip: nn.Module = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False), nn.BatchNorm2d(out_channels)
            )
        else:
            self.skip = nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        residual = self.bn2(self.conv2(self.relu(self.bn1(self.conv1(x)))))
        return self.relu(residual + self.skip(x))


def residual_stack(in_channels: int, out_channels: int, num_blocks: int, column_stride: int = 1) -> nn.Sequential:
    """``num_blocks`` residual blocks; the first maps in -> out channels and applies the column stride."""
    blocks = [ResidualBlock(in_channels, out_channels, column_stride)]
    blocks += [ResidualBlock(out_channels, out_channels) for _ in range(num_blocks - 1)]
    return nn.Sequential(*blocks)


class ColumnUpsample(nn.Sequential):
    """Transposed convolution doubling the columns, BN, ReLU: (N, in, H, W) -> (N, out, H, 2W)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(
            nn.ConvTranspose2d(in_channels, out_channels, kernel_size=(1, 2), stride=(1, 2), bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )
