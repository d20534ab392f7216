"""An auxiliary moving / parked classifier (``model.loss.motion_state_weight``; not in the paper).

The trajectory loss is an L1 / Laplace loss, so while the network cannot tell a moving car from a parked one its
best forecast is the conditional median, and with 45-62 % of the vehicles parked that is no motion: the forecast
gradients of moving and parked cars (and of cars moving in different directions) cancel through the weights
their pixels share. This term gives the same pixels a direction-free, non-cancelling target instead: does the
pixel's object move at least ``threshold`` metres from t = 0 within the horizon? It is a binary cross-entropy on
the head's ``moving_logit`` (``head.motion_state=true``), over the foreground pixels whose object has a ground
truth box at the last step (so that "parked" is known), each pixel weighted as in L_reg.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from lfplatform.data.batch import Batch
from lfplatform.losses.laplace import LossInputError
from lfplatform.losses.trajectory import foreground_pixels, object_pixel_weights
from lfplatform.model.outputs import HeadOutput


def moving_targets(boxes: torch.Tensor, box_valid: torch.Tensor, threshold: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Which objects move: boxes (..., T+1, 5) and box_valid (..., T+1) -> (moving, known), each (...) bool.

    moving: the centre lies >= threshold metres from its t = 0 position at some valid step; known: the object
    has a box at t = 0 and at the last step, so that a parked object is told from one whose future is unseen.
    """
    travelled = torch.linalg.vector_norm(boxes[..., 0:2] - boxes[..., :1, 0:2], dim=-1)
    travelled = torch.where(box_valid, travelled, torch.zeros_like(travelled))
    moving = travelled.amax(dim=-1) >= threshold
    return moving, box_valid[..., 0] & box_valid[..., -1]


def motion_state_loss(
    out: HeadOutput,
    batch: Batch,
    cls_target: torch.Tensor,
    threshold: float = 1.0,
    object_weight: str = "object",
    object_weight_cap: int = 20,
) -> torch.Tensor:
    """Binary cross-entropy between the head's moving logit and whether each foreground pixel's object moves.

    Args:
        out: head outputs with ``moving_logit`` (B, H, W).
        batch: supplies obj_index (B, H, W), valid, boxes (B, N, T+1, 5), box_valid (B, N, T+1).
        cls_target: (B, H, W) head-class index; pixels with class > 0 and obj_index >= 0 are foreground.
        threshold: metres from the t = 0 centre that make an object moving.
        object_weight, object_weight_cap: per-pixel weights as in
            :func:`lfplatform.losses.trajectory.trajectory_loss`.

    Returns:
        scalar: the weighted mean over the foreground pixels whose object's motion is known; 0, still attached
        to the logit, without any.
    """
    if out.moving_logit is None:
        raise LossInputError("motion_state_loss: the head has no moving logit; build it with head.motion_state=true")
    num_objects = batch.boxes.shape[1]
    b_idx, row, col, obj = foreground_pixels(batch, cls_target)
    logit = out.moving_logit[b_idx, row, col].float()
    moving, known = moving_targets(batch.boxes[b_idx, obj].float(), batch.box_valid[b_idx, obj], threshold)
    weight = object_pixel_weights(b_idx * num_objects + obj, batch.boxes.shape[0] * num_objects, object_weight,
                                  object_weight_cap, logit.dtype) * known.to(logit)
    per_pixel = F.binary_cross_entropy_with_logits(logit, moving.to(logit), reduction="none")
    return (weight * per_pixel).sum() / weight.sum().clamp_min(1.0)
