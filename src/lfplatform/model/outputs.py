"""What the prediction head returns."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class HeadOutput:
    """Per-pixel outputs for a batch of B current-sweep images of H x W pixels, C classes, T+1 steps.

    Attributes:
        logits: (B, C, H, W) class logits (index 0 is background).
        log_dims: (B, 2, H, W) log length and log width of the object box (constant over time).
        displacement: (B, T+1, 2, H, W) (d^x_t, d^y_t) in the pixel's azimuth frame.
        rotation: (B, T+1, 2, H, W) (cos 2 omega_t, sin 2 omega_t), unnormalised.
        log_scale: (B, T+1, 2, H, W) (s^x_t, s^y_t) = log b_t along- and cross-track.
        moving_logit: (B, H, W) logit that the pixel's object moves within the horizon (``head.motion_state``),
            else None.
    """

    logits: torch.Tensor
    log_dims: torch.Tensor
    displacement: torch.Tensor
    rotation: torch.Tensor
    log_scale: torch.Tensor
    moving_logit: torch.Tensor | None = None

    def at_pixels(self, b: torch.Tensor, row: torch.Tensor, col: torch.Tensor) -> dict[str, torch.Tensor]:
        """Gather the regression outputs at P pixels (indices (P,) each) as per-point tensors:
        log_dims (P, 2), displacement (P, T+1, 2), rotation (P, T+1, 2), log_scale (P, T+1, 2)."""
        return {
            "log_dims": self.log_dims[b, :, row, col],
            "displacement": self.displacement[b, :, :, row, col],
            "rotation": self.rotation[b, :, :, row, col],
            "log_scale": self.log_scale[b, :, :, row, col],
        }
