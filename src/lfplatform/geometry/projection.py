"""Spherical projection of sensor-frame points onto range-image rows and columns.

Conventions (shared by range-image building, early fusion and feature warping):

- Column from azimuth theta = atan2(y, x): the sensor sweeps clockwise seen from above, column 0 starts
  at theta = +pi (straight behind, turning through the left side first) and columns advance as theta
  decreases: ``col = floor((pi - theta) / (2 pi) * W)`` wrapped into [0, W).
- Row from elevation phi = asin(z / r) against the beam table, which is stored in row order: row 0 is the
  highest beam. The nearest beam elevation wins.
- Several points on one pixel: the smallest range wins, the lowest point index among equal ranges
  (:func:`nearest_point_per_pixel`). Which points take part is the caller's rule: range images keep every
  point in the sensor's range limits (the outermost beams take the elevations beyond the table), warping
  drops points more than half a beam spacing outside the table.
"""

from __future__ import annotations

import math

import torch


def azimuth_to_column(azimuth: torch.Tensor, width: int) -> torch.Tensor:
    """Column index of each azimuth (radians), int64 in [0, width). Any shape."""
    col = torch.floor((math.pi - azimuth) / (2.0 * math.pi) * width).long()
    return torch.remainder(col, width)


def column_to_azimuth(col: torch.Tensor, width: int) -> torch.Tensor:
    """Azimuth (radians) at the centre of each column. Any shape."""
    return math.pi - (col.to(torch.float32) + 0.5) * (2.0 * math.pi / width)


def elevation_to_row(elevation: torch.Tensor, beam_elevations: torch.Tensor) -> torch.Tensor:
    """Row of the nearest beam for each elevation.

    Args:
        elevation: any shape, radians.
        beam_elevations: (H,) radians in row order (strictly decreasing: row 0 is the highest beam).

    Returns:
        int64 rows in [0, H), same shape as ``elevation``.
    """
    ascending = torch.flip(beam_elevations, dims=[0]).to(elevation.dtype)
    midpoints = 0.5 * (ascending[1:] + ascending[:-1])
    index_ascending = torch.bucketize(elevation.contiguous(), midpoints)
    return beam_elevations.shape[0] - 1 - index_ascending


def spherical_coordinates(xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(..., 3) points -> range r, azimuth theta = atan2(y, x), elevation phi = asin(z / r), each (...)."""
    r = torch.linalg.vector_norm(xyz, dim=-1)
    theta = torch.atan2(xyz[..., 1], xyz[..., 0])
    phi = torch.asin(torch.clamp(xyz[..., 2] / r.clamp_min(1e-6), -1.0, 1.0))
    return r, theta, phi


def project_to_pixels(
    xyz: torch.Tensor, beam_elevations: torch.Tensor, width: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Project (..., 3) sensor-frame points: returns rows (...), columns (...) and ranges (...).

    Points farther than half a beam spacing above the highest or below the lowest beam are still assigned
    to the outermost row; callers that must drop them compare elevations themselves.
    """
    r, theta, phi = spherical_coordinates(xyz)
    return elevation_to_row(phi, beam_elevations), azimuth_to_column(theta, width), r


def nearest_point_per_pixel(
    pixel: torch.Tensor, distance: torch.Tensor, keep: torch.Tensor, num_pixels: int
) -> torch.Tensor:
    """The point that each pixel shows, without sorting: per pixel the smallest distance (scatter amin), then
    among the points at that distance the lowest index (a second scatter amin), i.e. the first point of the
    pixel's run in a stable sort by (pixel, distance).

    Args:
        pixel: (P,) int64 flat pixel index of each point (any value where ``keep`` is False).
        distance: (P,) float distance of each point.
        keep: (P,) bool, the point takes part.
        num_pixels: pixels of the flat image(s).

    Returns:
        (num_pixels,) int64 index of the winning point, P where no kept point lands.
    """
    num_points = pixel.shape[0]  # not int(): under torch.export the point count stays symbolic (batch x pixels)
    device = pixel.device
    # Points left out go to one extra slot past the last pixel, which is discarded at the end.
    slot = torch.where(keep, pixel, num_pixels)
    distance = torch.where(keep, distance, torch.inf)
    nearest = torch.full((num_pixels + 1,), torch.inf, dtype=distance.dtype, device=device)
    nearest = nearest.scatter_reduce(0, slot, distance, reduce="amin", include_self=True)
    candidate = torch.where(keep & (distance == nearest[slot]), torch.arange(num_points, device=device), num_points)
    winner = torch.full((num_pixels + 1,), num_points, dtype=torch.int64, device=device)
    return winner.scatter_reduce(0, slot, candidate, reduce="amin", include_self=True)[:num_pixels]
