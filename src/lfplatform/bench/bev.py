"""A bird's-eye-view (BEV) comparison network for the range-scaling benchmark (forward cost only).

FaF-style early fusion: the points of the S+1 sweeps are moved into the current sensor frame and voxelised
into an occupancy grid over [-R, R] x [-R, R] x [z_min, z_max); every (sweep, height slice) pair becomes one
input channel, so the network sees (S+1) * Z channels on a G x G grid, G = ceil(2 R / resolution) rounded up
to a multiple of the backbone's total stride.

The backbone mirrors :class:`lfplatform.model.backbone.RangeUNet` block for block (same
:class:`~lfplatform.model.blocks.ResidualBlock`, same channels, stages and blocks per stage), except that a
BEV grid is square, so down- and up-sampling act on both axes instead of on columns only. The same
prediction head (:class:`~lfplatform.model.heads.VehicleHead`) runs on every cell. The dense convolutions
cost in proportion to G^2, i.e. to the square of the range, whatever the number of points.

This network is never trained in lfplatform; it exists to measure what a BEV design of comparable depth
and width costs at a given range.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from lfplatform.model.blocks import NetworkInputError, ResidualBlock, require_positive_int
from lfplatform.model.heads import VehicleHead
from lfplatform.model.outputs import HeadOutput


class BEVConfigError(ValueError):
    """A BEV grid or network option is out of range; the message names the option and the fix."""


@dataclass(frozen=True)
class BEVGrid:
    """A square BEV occupancy grid centred on the current sensor.

    Attributes:
        range_m: R, the grid covers x and y in [-R, R) (side 2 R) before padding.
        resolution_m: cell side in metres.
        z_min, z_max: height band in the sensor frame, metres (the sensor sits ~1.8 m above the ground).
        height_slices: Z, equal slices of the height band, one input channel each per sweep.
        stride: the cell count per side is padded up to a multiple of this (the backbone's total stride).
    """

    range_m: float
    resolution_m: float
    z_min: float = -2.5
    z_max: float = 2.5
    height_slices: int = 10
    stride: int = 1

    def __post_init__(self) -> None:
        if not self.range_m > 0 or not self.resolution_m > 0:
            raise BEVConfigError(
                f"BEV range_m and resolution_m must be > 0, got {self.range_m} and {self.resolution_m}"
            )
        if not self.z_max > self.z_min:
            raise BEVConfigError(f"BEV z_max ({self.z_max}) must exceed z_min ({self.z_min})")
        require_positive_int(self.height_slices, "height_slices", "BEVGrid")
        require_positive_int(self.stride, "stride", "BEVGrid")

    @property
    def cells(self) -> int:
        """G, cells per side (padded to a multiple of ``stride``); the grid spans [-R, -R + G res)."""
        raw = math.ceil(2.0 * self.range_m / self.resolution_m - 1e-9)
        return self.stride * math.ceil(raw / self.stride)


def voxelize_sweeps(points: Sequence[torch.Tensor], sweep_to_current: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
    """Multi-sweep occupancy grid, sweeps stacked as height-slice channels (FaF-style early fusion).

    Args:
        points: S+1 tensors (N_s, >=3), each sweep's points x, y, z in its own sensor frame (extra columns
            ignored), current sweep first.
        sweep_to_current: (S+1, 4, 4) P_0 P_s^-1 of each sweep.
        grid: the grid.

    Returns:
        (1, (S+1) Z, G, G) float32 on the points' device: channel s Z + k is 1 where sweep s has a point in
        height slice k; cell [i, j] covers x in [-R + i res, -R + (i + 1) res), y likewise with j.
    """
    if not points:
        raise BEVConfigError("voxelize_sweeps needs the points of at least one sweep")
    if tuple(sweep_to_current.shape) != (len(points), 4, 4):
        raise BEVConfigError(
            f"sweep_to_current must be ({len(points)}, 4, 4) for {len(points)} sweeps, got "
            f"{tuple(sweep_to_current.shape)}"
        )
    device = points[0].device
    counts = torch.tensor([p.shape[0] for p in points], device=device)
    sweep_index = torch.repeat_interleave(torch.arange(len(points), device=device), counts)
    xyz = torch.cat([p[:, :3].to(torch.float32) for p in points])
    poses = sweep_to_current.to(device, torch.float32)[sweep_index]  # (N, 4, 4)
    moved = torch.einsum("nij,nj->ni", poses[:, :3, :3], xyz) + poses[:, :3, 3]

    g, z = grid.cells, grid.height_slices
    ix = torch.floor((moved[:, 0] + grid.range_m) / grid.resolution_m).long()
    iy = torch.floor((moved[:, 1] + grid.range_m) / grid.resolution_m).long()
    iz = torch.floor((moved[:, 2] - grid.z_min) / (grid.z_max - grid.z_min) * z).long()
    inside = (ix >= 0) & (ix < g) & (iy >= 0) & (iy < g) & (iz >= 0) & (iz < z)
    inside &= (moved[:, 0].abs() < grid.range_m) & (moved[:, 1].abs() < grid.range_m)
    channel = sweep_index * z + iz
    flat = ((channel * g + ix) * g + iy)[inside]
    occupancy = torch.zeros(len(points) * z * g * g, device=device)
    occupancy[flat] = 1.0
    return occupancy.view(1, len(points) * z, g, g)


class SquareStrideResidualBlock(ResidualBlock):
    """:class:`ResidualBlock` whose stride acts on both axes: (N, in, G, G) -> (N, out, G / s, G / s)."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__(in_channels, out_channels, column_stride=stride)
        if stride != 1:
            self.conv1.stride = (stride, stride)
            self.skip[0].stride = (stride, stride)


def _square_stack(in_channels: int, out_channels: int, num_blocks: int, stride: int = 1) -> nn.Sequential:
    blocks = [SquareStrideResidualBlock(in_channels, out_channels, stride)]
    blocks += [ResidualBlock(out_channels, out_channels) for _ in range(num_blocks - 1)]
    return nn.Sequential(*blocks)


class SquareUpsample(nn.Sequential):
    """Transposed convolution doubling both axes, BN, ReLU: (N, in, G, G) -> (N, out, 2 G, 2 G)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(
            nn.ConvTranspose2d(in_channels, out_channels, kernel_size=2, stride=2, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )


class BEVUNet(nn.Module):
    """The BEV counterpart of RangeUNet: same blocks, channels, stages and blocks per stage.

    forward: (B, in_channels, G, G) -> (B, channels, G, G); G must be divisible by ``total_stride``.
    """

    def __init__(self, in_channels: int, channels: int = 64, num_stages: int = 4, blocks_per_stage: int = 2) -> None:
        super().__init__()
        self.in_channels = require_positive_int(in_channels, "in_channels", "BEVUNet")
        require_positive_int(channels, "channels", "BEVUNet")
        require_positive_int(num_stages, "num_stages", "BEVUNet")
        require_positive_int(blocks_per_stage, "blocks_per_stage", "BEVUNet")
        self.stem = _square_stack(in_channels, channels, blocks_per_stage)
        self.encoder = nn.ModuleList(
            _square_stack(channels, channels, blocks_per_stage, stride=2) for _ in range(num_stages)
        )
        self.upsample = nn.ModuleList(SquareUpsample(channels, channels) for _ in range(num_stages))
        self.decoder = nn.ModuleList(_square_stack(2 * channels, channels, blocks_per_stage) for _ in range(num_stages))
        self.total_stride = 2**num_stages
        self.out_channels = channels

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        if grid.ndim != 4 or grid.shape[1] != self.in_channels:
            raise NetworkInputError(f"BEVUNet: expected input (B, {self.in_channels}, G, G), got {tuple(grid.shape)}")
        if grid.shape[-1] % self.total_stride or grid.shape[-2] % self.total_stride:
            raise NetworkInputError(
                f"BEVUNet: grid {tuple(grid.shape[-2:])} is not divisible by the total stride {self.total_stride}; "
                f"build the BEVGrid with stride={self.total_stride}"
            )
        x = self.stem(grid)
        skips = []
        for stage in self.encoder:
            skips.append(x)
            x = stage(x)
        for level in reversed(range(len(self.encoder))):
            x = self.decoder[level](torch.cat([self.upsample[level](x), skips[level]], dim=1))
        return x


class BEVNet(nn.Module):
    """Occupancy grid -> BEVUNet -> VehicleHead, the BEV network of the range-scaling comparison.

    Args:
        num_sweeps: S+1 sweeps stacked as channels.
        num_time_steps: T+1 predicted steps of the head.
        height_slices: Z slices per sweep.
        channels, num_stages, blocks_per_stage: as the range-view backbone (:class:`RangeUNet`).
        head_channels: hidden channels of the head's branches.

    forward: (B, (S+1) Z, G, G) occupancy -> HeadOutput over the G x G cells.
    """

    def __init__(
        self,
        num_sweeps: int,
        num_time_steps: int,
        height_slices: int = 10,
        channels: int = 64,
        num_stages: int = 4,
        blocks_per_stage: int = 2,
        head_channels: int = 64,
    ) -> None:
        super().__init__()
        require_positive_int(num_sweeps, "num_sweeps", "BEVNet")
        require_positive_int(height_slices, "height_slices", "BEVNet")
        self.backbone = BEVUNet(num_sweeps * height_slices, channels, num_stages, blocks_per_stage)
        self.head = VehicleHead(channels, num_time_steps, hidden_channels=head_channels)

    @property
    def total_stride(self) -> int:
        return self.backbone.total_stride

    def forward(self, occupancy: torch.Tensor) -> HeadOutput:
        return self.head(self.backbone(occupancy))
