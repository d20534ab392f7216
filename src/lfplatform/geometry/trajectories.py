"""The paper's Section III-B parameterisation, both ways: per-point regression outputs <-> box trajectories.

For a LiDAR point at BEV position (x, y) with azimuth theta:

    c_0 = [x, y] + R_theta [d^x_0, d^y_0]             phi_0 = theta + 1/2 atan2(w^y_0, w^x_0)
    c_t = c_{t-1} + R_theta [d^x_t, d^y_t]            phi_t = phi_{t-1} + 1/2 atan2(w^y_t, w^x_t)
    (l, w) = exp(log_dims)                             b_t = exp(s_t)  (along-track, cross-track)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from lfplatform.geometry.boxes import rotation_2d


@dataclass
class Trajectories:
    """Box trajectories of P points (or objects) over T+1 steps, in the current sensor frame.

    Attributes:
        centers: (P, T+1, 2) BEV centres c_t.
        yaw: (P, T+1) orientations phi_t (radians).
        dims: (P, 2) length and width, constant over time.
        scale: (P, T+1, 2) Laplace scales b_t along- and cross-track (metres).
    """

    centers: torch.Tensor
    yaw: torch.Tensor
    dims: torch.Tensor
    scale: torch.Tensor


def decode_trajectories(
    xy: torch.Tensor,
    azimuth: torch.Tensor,
    log_dims: torch.Tensor,
    displacement: torch.Tensor,
    rotation: torch.Tensor,
    log_scale: torch.Tensor,
) -> Trajectories:
    """Decode per-point outputs into trajectories.

    Args:
        xy: (P, 2) point positions in the BEV of the current frame.
        azimuth: (P,) the point's azimuth theta.
        log_dims: (P, 2) log length, log width.
        displacement: (P, T+1, 2) (d^x_t, d^y_t) in the point's azimuth frame.
        rotation: (P, T+1, 2) (w^x_t, w^y_t) ~ (cos 2 omega_t, sin 2 omega_t), need not be normalised.
        log_scale: (P, T+1, 2) (s^x_t, s^y_t) = log b_t.
    """
    rot = rotation_2d(azimuth).unsqueeze(1)  # (P, 1, 2, 2)
    steps = torch.einsum("ptij,ptj->pti", rot, displacement)  # R_theta d_t
    centers = xy.unsqueeze(1) + torch.cumsum(steps, dim=1)
    half_angles = 0.5 * torch.atan2(rotation[..., 1], rotation[..., 0])
    yaw = azimuth.unsqueeze(1) + torch.cumsum(half_angles, dim=1)
    return Trajectories(centers=centers, yaw=yaw, dims=torch.exp(log_dims), scale=torch.exp(log_scale))


def wrap_half_turn(angle: torch.Tensor) -> torch.Tensor:
    """Wrap an angle into [-pi/2, pi/2): boxes are symmetric under a half turn."""
    return torch.remainder(angle + 0.5 * math.pi, math.pi) - 0.5 * math.pi


def encode_trajectories(
    xy: torch.Tensor, azimuth: torch.Tensor, centers: torch.Tensor, yaw: torch.Tensor, dims: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Inverse of :func:`decode_trajectories` for ground truth (no scales).

    Args:
        xy: (P, 2), azimuth: (P,) as in decoding.
        centers: (P, T+1, 2), yaw: (P, T+1), dims: (P, 2) target trajectories.

    Returns:
        log_dims (P, 2), displacement (P, T+1, 2), rotation (P, T+1, 2) as the network should predict them.
        Orientation increments are wrapped into [-pi/2, pi/2), so decoded yaws equal the targets modulo pi.
    """
    previous = torch.cat([xy.unsqueeze(1), centers[:, :-1]], dim=1)
    world_steps = centers - previous
    rot_t = rotation_2d(azimuth).transpose(-1, -2).unsqueeze(1)  # R_theta^T
    displacement = torch.einsum("ptij,ptj->pti", rot_t, world_steps)
    previous_yaw = torch.cat([azimuth.unsqueeze(1), yaw[:, :-1]], dim=1)
    increment = wrap_half_turn(yaw - previous_yaw)
    rotation = torch.stack([torch.cos(2 * increment), torch.sin(2 * increment)], dim=-1)
    return torch.log(dims), displacement, rotation
