"""Rotated boxes in the bird's-eye view, as (x, y, l, w, yaw)."""

from __future__ import annotations

import torch


def rotation_2d(angle: torch.Tensor) -> torch.Tensor:
    """R_angle for each angle: (...) -> (..., 2, 2), so that R @ v rotates v counter-clockwise."""
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def box_corners(centers: torch.Tensor, dims: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """The four BEV corners, counter-clockwise starting front-left.

    Args:
        centers: (..., 2) box centres.
        dims: (..., 2) length (along yaw) and width.
        yaw: (...) heading, radians.

    Returns:
        (..., 4, 2) corners.
    """
    half = 0.5 * dims
    signs = torch.tensor([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]], dtype=dims.dtype, device=dims.device)
    local = half.unsqueeze(-2) * signs  # (..., 4, 2)
    rotated = torch.einsum("...ij,...kj->...ki", rotation_2d(yaw), local)
    return rotated + centers.unsqueeze(-2)
