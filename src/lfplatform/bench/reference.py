"""Plain-numpy references the benchmark times the platform's own code against.

:func:`numpy_range_image` builds the nearest-point-per-pixel index of one sweep the textbook way: project
every point (float32, the same formulas as :mod:`lfplatform.geometry.projection`), ``np.lexsort`` by
(pixel, range) and keep the first point of every pixel's run. ``lfplatform bench`` reports
:func:`lfplatform.data.range_image.build_range_image` as a ratio to it (target <= 1.2x), and the tests hold
the two to the same winners.
"""

from __future__ import annotations

import numpy as np

from lfplatform.data.sensor import SensorSpec


def numpy_pixels(points: np.ndarray, sensor: SensorSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pixel index row * W + col, range, kept) of every point, float32 throughout."""
    xyzi = np.asarray(points, dtype=np.float32)[:, :4]
    xyz = xyzi[:, :3]
    distance = np.sqrt(np.einsum("ij,ij->i", xyz, xyz))
    azimuth = np.arctan2(xyz[:, 1], xyz[:, 0])
    elevation = np.arcsin(np.clip(xyz[:, 2] / np.maximum(distance, np.float32(1e-6)), -1.0, 1.0))
    ascending = np.deg2rad(np.asarray(sensor.elevations_deg, dtype=np.float32))[::-1]
    midpoints = np.float32(0.5) * (ascending[1:] + ascending[:-1])
    rows = sensor.height - 1 - np.searchsorted(midpoints, elevation, side="left")
    azimuth = np.where(np.isfinite(azimuth), azimuth, np.float32(0.0))  # non-finite points are dropped below
    cols = np.floor((np.float32(np.pi) - azimuth) / np.float32(2.0 * np.pi) * sensor.width).astype(np.int64)
    cols = np.remainder(cols, sensor.width)
    kept = np.isfinite(xyzi).all(axis=1) & (distance >= sensor.min_range) & (distance <= sensor.max_range)
    return rows * sensor.width + cols, distance, kept


def nearest_per_pixel(pixel: np.ndarray, distance: np.ndarray, kept: np.ndarray, num_pixels: int) -> np.ndarray:
    """(num_pixels,) index of the nearest kept point of every pixel (ties: the lowest index), -1 where none."""
    index = np.flatnonzero(kept)
    order = np.lexsort((distance[index], pixel[index]))  # by pixel, then range; stable for equal keys
    sorted_pixel = pixel[index][order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = sorted_pixel[1:] != sorted_pixel[:-1]
    winners = np.full(num_pixels, -1, dtype=np.int64)
    winners[sorted_pixel[first]] = index[order[first]]
    return winners


def numpy_range_image(points: np.ndarray, sensor: SensorSpec) -> np.ndarray:
    """(H, W) int64 point index of every pixel (-1 where empty): projection, lexsort, first of each run."""
    pixel, distance, kept = numpy_pixels(points, sensor)
    return nearest_per_pixel(pixel, distance, kept, sensor.height * sensor.width).reshape(sensor.height, sensor.width)
