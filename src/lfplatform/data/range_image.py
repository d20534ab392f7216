"""Range images: one sweep's points scattered onto the sensor's H x W grid (rows = beams, columns = azimuth).

Rows come from the ring index when the sensor reports one (row = H - 1 - ring, since ring 0 is the lowest
beam and row 0 the highest), otherwise from the nearest beam elevation; points above the highest or below
the lowest beam go to the outermost row (see :func:`lfplatform.geometry.projection.elevation_to_row`).
Columns come from azimuth. When several points fall on one pixel the nearest one is kept.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
import torch

from lfplatform.data.sensor import SensorSpec
from lfplatform.geometry.projection import (
    azimuth_to_column,
    elevation_to_row,
    nearest_point_per_pixel,
    spherical_coordinates,
)

BASE_CHANNELS: tuple[str, ...] = ("range", "intensity", "valid")
MAP_CHANNELS: tuple[str, ...] = ("height_above_ground", "on_road")


class RangeImageError(ValueError):
    """Points, rings or extra fields that cannot form a range image."""


@dataclass
class RangeImage:
    """One sweep in the range view. Empty pixels hold 0 (and -1 in ``point_index``).

    Attributes:
        range: (H, W) float32 distance of the kept point from the sensor, metres.
        intensity: (H, W) float32 intensity of the kept point.
        valid: (H, W) bool the pixel holds a point.
        xyz: (H, W, 3) float32 sensor-frame position of the kept point.
        point_index: (H, W) int64 index of the kept point in the input array, -1 where empty.
        num_input_points: N, the length of the input point array (extra fields must have this length).
    """

    range: torch.Tensor
    intensity: torch.Tensor
    valid: torch.Tensor
    xyz: torch.Tensor
    point_index: torch.Tensor
    num_input_points: int

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.range.shape[0]), int(self.range.shape[1])

    def gather(self, per_point: np.ndarray | torch.Tensor, fill: float = 0.0) -> torch.Tensor:
        """Per-pixel values of a per-point (N, ...) array through ``point_index``; ``fill`` where empty.

        Returns (H, W, ...) in the dtype of ``per_point``.
        """
        values = torch.as_tensor(per_point)
        if values.shape[0] != self.num_input_points:
            raise RangeImageError(
                f"per-point array has {values.shape[0]} rows but the range image was built from "
                f"{self.num_input_points} points; pass one value per input point"
            )
        padding = torch.full((1,) + tuple(values.shape[1:]), fill, dtype=values.dtype)
        padded_index = torch.where(self.valid, self.point_index, self.num_input_points)
        return torch.cat([values, padding], dim=0)[padded_index]

    def channels(self, extra_fields: Mapping[str, np.ndarray | torch.Tensor] | None = None) -> torch.Tensor:
        """(C, H, W) float32 input channels: range, intensity, valid, then each extra field in the order given.

        Args:
            extra_fields: per-point (N,) arrays by name (e.g. ``height_above_ground``, ``on_road``), gathered
                onto the pixels via ``point_index``.
        """
        planes = [self.range, self.intensity, self.valid.to(torch.float32)]
        for name, values in (extra_fields or {}).items():
            if torch.as_tensor(values).dim() != 1:
                raise RangeImageError(f"extra field '{name}' must be a per-point (N,) array")
            planes.append(self.gather(values).to(torch.float32))
        return torch.stack(planes, dim=0)


def _as_float_tensor(points: np.ndarray | torch.Tensor) -> torch.Tensor:
    tensor = torch.as_tensor(points)
    if tensor.dim() != 2 or tensor.shape[1] < 4:
        raise RangeImageError(
            f"points must have shape (N, >=4) holding x, y, z, intensity, got {tuple(tensor.shape)}"
        )
    return tensor[:, :4].to(torch.float32)


def build_range_image(
    points: np.ndarray | torch.Tensor, sensor: SensorSpec, ring: np.ndarray | torch.Tensor | None = None
) -> RangeImage:
    """Scatter a sweep onto the sensor's range image.

    Args:
        points: (N, >=4) x, y, z, intensity in the sensor frame (numpy or torch; extra columns ignored).
        sensor: the LiDAR; its ``elevations_deg`` (row order) and ``width`` fix the H x W grid.
        ring: optional (N,) beam index per point, 0 = lowest beam.

    Points with non-finite coordinates or intensity, or a range outside [min_range, max_range], are dropped.
    """
    xyzi = _as_float_tensor(points)
    num_points = int(xyzi.shape[0])
    height, width = sensor.height, sensor.width
    xyz = xyzi[:, :3]
    distance, azimuth, elevation = spherical_coordinates(xyz)

    keep = torch.isfinite(xyzi).all(dim=1) & (distance >= sensor.min_range) & (distance <= sensor.max_range)
    if ring is not None:
        ring_t = torch.as_tensor(ring).reshape(-1)
        if ring_t.shape[0] != num_points:
            raise RangeImageError(f"ring has {ring_t.shape[0]} entries for {num_points} points; pass one per point")
        ring_t = ring_t.to(torch.int64)
        bad = keep & ((ring_t < 0) | (ring_t >= height))
        if bool(bad.any()):
            raise RangeImageError(
                f"ring indices must lie in [0, {height}) for sensor '{sensor.name}' ({height} beams), "
                f"got {int(ring_t[bad][0])}; pick the sensor that recorded the sweep"
            )
        rows = height - 1 - ring_t
    else:
        rows = elevation_to_row(elevation, sensor.elevations())
    cols = azimuth_to_column(azimuth, width)

    winner = nearest_point_per_pixel(rows * width + cols, distance, keep, height * width).view(height, width)
    valid = winner < num_points
    point_index = torch.where(valid, winner, -1)
    # Empty pixels read a padding row of zeros appended after the N points (also safe for N = 0).
    per_point = torch.zeros(num_points + 1, 5)
    per_point[:num_points, 0] = distance
    per_point[:num_points, 1] = xyzi[:, 3]
    per_point[:num_points, 2:] = xyz
    padded = per_point[winner]
    return RangeImage(
        range=padded[..., 0],
        intensity=padded[..., 1],
        valid=valid,
        xyz=padded[..., 2:5].contiguous(),
        point_index=point_index,
        num_input_points=num_points,
    )
