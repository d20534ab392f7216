"""Gated late fusion: per-sweep features (shared weights) are warped into the current frame, and a learned
per-pixel gate decides how much of each warped sweep to keep, given the current sweep's features."""

from __future__ import annotations

import torch
from torch import nn

from lfplatform.data.sensor import SensorSpec
from lfplatform.model.fusion import SweepFusion


class GatedFusion(SweepFusion):
    """Shared per-sweep CNN (``encode``), then per previous sweep: warp, gate, multiply (``warp_and_concatenate``).

    Being a :class:`SweepFusion`, it streams: ``lfplatform predict`` encodes each sweep once and reuses it.

    Args:
        channels: F, kernels of each convolution.

    out_channels = F (S+1) + S: current features, the S gated warped maps, then the S warp masks.
    """

    def __init__(self, in_channels: int, num_sweeps: int, sensor: SensorSpec, channels: int = 16) -> None:
        super().__init__(in_channels, num_sweeps, sensor)
        self.features = nn.Sequential(
            nn.Conv2d(in_channels, channels, 3, padding=1),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, padding=1),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
        )
        self.gate = nn.Conv2d(2 * channels + 1, 1, 3, padding=1)
        self.feature_channels = channels
        self.out_channels = channels * num_sweeps + (num_sweeps - 1)

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """(N, C, H, W) -> (N, F, H, W)."""
        return self.features(images)

    def warp_and_concatenate(
        self,
        current: torch.Tensor,
        previous: torch.Tensor,
        xyz: torch.Tensor,
        valid: torch.Tensor,
        sweep_to_current: torch.Tensor,
    ) -> torch.Tensor:
        """current (B, F, H, W), previous (B S, F, H, W) -> (B, F (S+1) + S, H, W)."""
        b, _, h, w = current.shape
        num_previous = previous.shape[0] // b
        if num_previous == 0:
            return current
        warped, mask = self.warp_previous(previous, xyz, valid, sweep_to_current, w)
        repeated_current = current.unsqueeze(1).expand(-1, num_previous, -1, -1, -1).reshape_as(warped)
        gate = torch.sigmoid(self.gate(torch.cat([repeated_current, warped, mask], dim=1)))
        gated = (gate * warped).reshape(b, -1, h, w)
        return torch.cat([current, gated, mask.reshape(b, num_previous, h, w)], dim=1)
