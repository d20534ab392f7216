"""Feature warping (paper Sec. III-A): move per-pixel features of a previous sweep into the current image frame.

Each valid pixel of a previous sweep carries a point x; x' = P_0 P_s^-1 x is projected into the current range
image with the shared convention of :mod:`lfplatform.geometry.projection`. When several points land on one
pixel the one with the smallest r' = |x'| wins (exact ties: the lowest source pixel index). Pixels where no
point lands get zero features and mask 0.
"""

from __future__ import annotations

import torch

from lfplatform.geometry.projection import (
    azimuth_to_column,
    elevation_to_row,
    nearest_point_per_pixel,
    spherical_coordinates,
)
from lfplatform.model.blocks import NetworkInputError


def transform_points(xyz: torch.Tensor, sweep_to_current: torch.Tensor) -> torch.Tensor:
    """Apply one SE(3) matrix per image: xyz (N, H, W, 3), sweep_to_current (N, 4, 4) -> (N, H, W, 3)."""
    rotation = sweep_to_current[:, :3, :3].to(xyz.dtype)
    translation = sweep_to_current[:, :3, 3].to(xyz.dtype)
    return torch.einsum("nij,nhwj->nhwi", rotation, xyz) + translation[:, None, None, :]


def elevation_limits(beam_elevations: torch.Tensor) -> tuple[float, float]:
    """(lowest, highest) elevation in radians still assigned to a beam: the table widened by half the spacing
    of its outermost beam pairs. A single-beam table accepts every elevation."""
    if beam_elevations.shape[0] < 2:
        return float("-inf"), float("inf")
    top_half_spacing = 0.5 * float(beam_elevations[0] - beam_elevations[1])
    bottom_half_spacing = 0.5 * float(beam_elevations[-2] - beam_elevations[-1])
    return float(beam_elevations[-1]) - bottom_half_spacing, float(beam_elevations[0]) + top_half_spacing


def _limit_tensors(beam_elevations: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`elevation_limits` as 0-d tensors on the table's device: nothing is read back to the host, so a
    caller without precomputed limits neither waits for the device nor stops ``torch.export`` at a
    data-dependent ``float()``."""
    if beam_elevations.shape[0] < 2:
        infinity = beam_elevations.new_tensor(float("inf"))
        return -infinity, infinity
    top, bottom = beam_elevations[0], beam_elevations[-1]
    return bottom - 0.5 * (beam_elevations[-2] - bottom), top + 0.5 * (top - beam_elevations[1])


def _check_shapes(
    features: torch.Tensor, xyz: torch.Tensor, valid: torch.Tensor, sweep_to_current: torch.Tensor,
    beam_elevations: torch.Tensor, width: int,
) -> None:
    if features.ndim != 4:
        raise NetworkInputError(f"warp: features must be (N, C, H, W), got shape {tuple(features.shape)}")
    n, _, h, w = features.shape
    if tuple(xyz.shape) != (n, h, w, 3):
        raise NetworkInputError(f"warp: xyz must be (N, H, W, 3) = {(n, h, w, 3)}, got {tuple(xyz.shape)}")
    if tuple(valid.shape) != (n, h, w):
        raise NetworkInputError(f"warp: valid must be (N, H, W) = {(n, h, w)}, got {tuple(valid.shape)}")
    if tuple(sweep_to_current.shape) != (n, 4, 4):
        raise NetworkInputError(
            f"warp: sweep_to_current must be (N, 4, 4) = {(n, 4, 4)}, got {tuple(sweep_to_current.shape)}"
        )
    if tuple(beam_elevations.shape) != (h,):
        raise NetworkInputError(
            f"warp: beam_elevations must hold one elevation per image row ({h}), got {tuple(beam_elevations.shape)}"
        )
    if width != w:
        raise NetworkInputError(f"warp: width {width} differs from the feature maps' width {w}; pass W")


def warp_to_current_frame(
    features: torch.Tensor,
    xyz: torch.Tensor,
    valid: torch.Tensor,
    sweep_to_current: torch.Tensor,
    beam_elevations: torch.Tensor,
    width: int,
    limits: tuple[float, float] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp N previous-sweep feature maps into their current sweep's image frame.

    Args:
        features: (N, C, H, W) features of each previous sweep in its own image frame.
        xyz: (N, H, W, 3) point of each pixel in its own sweep's sensor frame.
        valid: (N, H, W) bool, the pixel holds a point.
        sweep_to_current: (N, 4, 4) P_0 P_s^-1 of each image.
        beam_elevations: (H,) radians, row order (row 0 highest) of the current sensor.
        width: W, columns per revolution of the current image.
        limits: ``elevation_limits(beam_elevations)`` as Python floats, computed once by the caller; None
            computes them here as tensors (no read back to the host, see :func:`_limit_tensors`).

    Returns:
        warped (N, C, H, W): features of the nearest point landing on each current pixel, 0 where none does;
        differentiable w.r.t. ``features``.
        mask (N, 1, H, W): 1.0 where a point landed, else 0.0 (dtype of ``features``).

    Points whose elevation lies more than half a beam spacing outside the beam table, and points that land on
    the sensor origin, are dropped.
    """
    _check_shapes(features, xyz, valid, sweep_to_current, beam_elevations, width)
    n, c, h, w = features.shape
    num_pixels = n * h * w
    # float32 geometry even under autocast, whose bf16 einsum would move points by decimetres at 50 m
    with torch.no_grad(), torch.autocast(features.device.type, enabled=False):
        moved = transform_points(xyz.detach().float(), sweep_to_current.detach().float())
        ranges, azimuths, elevations = spherical_coordinates(moved)
        rows = elevation_to_row(elevations, beam_elevations.to(moved.device, torch.float32))
        cols = azimuth_to_column(azimuths, w)
        lowest, highest = _limit_tensors(beam_elevations.to(moved.device, torch.float32)) if limits is None else limits
        kept = valid.bool() & (ranges > 0) & (elevations >= lowest) & (elevations <= highest)
        image_index = torch.arange(n, device=features.device).view(n, 1, 1)
        target = ((image_index * h + rows) * w + cols).reshape(-1)
        winner = nearest_point_per_pixel(target, ranges.reshape(-1), kept.reshape(-1), num_pixels)
    flat = features.permute(0, 2, 3, 1).reshape(num_pixels, c)
    padded = torch.cat([flat, flat.new_zeros(1, c)], dim=0)  # row num_pixels = "nothing landed"
    warped = padded[winner].reshape(n, h, w, c).permute(0, 3, 1, 2)
    mask = (winner < num_pixels).to(features.dtype).reshape(n, 1, h, w)
    return warped, mask

