"""An extra term on the t = 0 heading, off in the paper's objective (``model.loss.heading_weight``).

The corner loss is a function of the decoded heading phi_0 = theta + 1/2 atan2(w^y_0, w^x_0) only, and boxes are
symmetric under a half turn, so it peaks at 90 degrees of heading error in a ridge: a pixel just short of it is
turned one way, a pixel just past it the other way. Cars seen side-on look alike to the network, so through the
weights their pixels share those opposite pushes cancel (and with ``head.rotation_init=azimuth`` such pixels
start on the ridge). This term regresses the rotation output itself onto the truth's doubled-angle vector with
an L1 loss,

    l = (|w^x_0 - cos 2 omega*| + |w^y_0 - sin 2 omega*|) / 2,    omega* = phi*_0 - theta (modulo a half turn),

in which both sides of the ridge have the same target, (-1, 0) for a car at right angles to the ray: its
gradient pulls the output towards the target, through the origin when the two are opposite. Its minimum is the
corner loss's (the true heading), and it keeps |w_0| near 1, where atan2 is well conditioned.
"""

from __future__ import annotations

import torch

from lfplatform.data.batch import Batch
from lfplatform.geometry.projection import spherical_coordinates
from lfplatform.geometry.trajectories import wrap_half_turn
from lfplatform.losses.trajectory import foreground_pixels, object_pixel_weights
from lfplatform.model.outputs import HeadOutput


def heading_vector_loss(
    out: HeadOutput,
    batch: Batch,
    cls_target: torch.Tensor,
    object_weight: str = "object",
    object_weight_cap: int = 20,
) -> torch.Tensor:
    """L1 between the t = 0 rotation output and the truth's (cos 2 omega*, sin 2 omega*), over the foreground.

    Args:
        out: head outputs; rotation (B, T+1, 2, H, W).
        batch: supplies xyz (current sweep), obj_index (B, H, W), boxes (B, N, T+1, 5), box_valid (B, N, T+1).
        cls_target: (B, H, W) head-class index; pixels with class > 0 and obj_index >= 0 are foreground.
        object_weight, object_weight_cap: per-pixel weights as in
            :func:`lfplatform.losses.trajectory.trajectory_loss`, so objects count as they do in L_reg.

    Returns:
        scalar: the weighted mean over the foreground pixels whose object has a box at t = 0; 0, still attached
        to the rotation output, without any.
    """
    num_objects = batch.boxes.shape[1]
    b_idx, row, col, obj = foreground_pixels(batch, cls_target)
    rotation = out.at_pixels(b_idx, row, col)["rotation"][:, 0].float()  # (P, 2)
    _, azimuth, _ = spherical_coordinates(batch.xyz[b_idx, 0, row, col].float())
    relative = wrap_half_turn(batch.boxes[b_idx, obj, 0, 4].float() - azimuth)
    target = torch.stack([torch.cos(2.0 * relative), torch.sin(2.0 * relative)], dim=-1)
    weight = object_pixel_weights(b_idx * num_objects + obj, batch.boxes.shape[0] * num_objects, object_weight,
                                  object_weight_cap, rotation.dtype)
    weight = weight * batch.box_valid[b_idx, obj, 0].to(rotation)
    per_pixel = (rotation - target).abs().mean(dim=-1)
    return (weight * per_pixel).sum() / weight.sum().clamp_min(1.0)
