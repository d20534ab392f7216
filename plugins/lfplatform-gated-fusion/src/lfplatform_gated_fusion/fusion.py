"""Gated late fusion: per-sweep features (shared weights) are warped into the current frame, and a learned
per-pixel gate decides how much of each warped sweep to keep, given the current sweep's features."""

from __future__ import annotations

import torch
from torch import nn

from lfplatform.data.batch import Batch
from lfplatform.data.sensor import SensorSpec
from lfplatform.model.warp import warp_to_current_frame


class GatedFusion(nn.Module):
    """Fusion interface of lfplatform: ``(in_channels, num_sweeps, sensor, **options)``, ``out_channels``,
    ``forward(batch) -> (B, out_channels, H, W)``."""

    def __init__(self, in_channels: int, num_sweeps: int, sensor: SensorSpec, channels: int = 16) -> None:
        super().__init__()
        self.num_sweeps = num_sweeps
        self.register_buffer("beam_elevations", sensor.elevations(), persistent=False)
        self.width = sensor.width
        self.features = nn.Sequential(
            nn.Conv2d(in_channels, channels, 3, padding=1),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, padding=1),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
        )
        self.gate = nn.Conv2d(2 * channels + 1, 1, 3, padding=1)
        self.out_channels = channels * num_sweeps + (num_sweeps - 1)

    def forward(self, batch: Batch) -> torch.Tensor:
        b, s, c, h, w = batch.images.shape
        features = self.features(batch.images.reshape(b * s, c, h, w)).reshape(b, s, -1, h, w)
        current = features[:, 0]
        if s == 1:
            return current
        previous = features[:, 1:].reshape(b * (s - 1), -1, h, w)
        warped, mask = warp_to_current_frame(
            previous,
            batch.xyz[:, 1:].reshape(b * (s - 1), h, w, 3),
            batch.valid[:, 1:].reshape(b * (s - 1), h, w),
            batch.sweep_to_current[:, 1:].reshape(b * (s - 1), 4, 4),
            self.beam_elevations,
            self.width,
        )
        repeated_current = current.unsqueeze(1).expand(-1, s - 1, -1, -1, -1).reshape_as(warped)
        gate = torch.sigmoid(self.gate(torch.cat([repeated_current, warped, mask], dim=1)))
        gated = (gate * warped).reshape(b, -1, h, w)
        return torch.cat([current, gated, mask.reshape(b, s - 1, h, w)], dim=1)
