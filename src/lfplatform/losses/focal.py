"""The paper's classification loss L_cls: a per-pixel softmax focal loss (Lin et al., RetinaNet).

    L_cls = 1 / N_valid * sum_{valid pixels i} -(1 - p_{i, c~_i})^gamma log p_{i, c~_i}

The paper normalises by H W, the whole range image. We only have targets at pixels that hold a LiDAR point
(empty pixels have no class), so the sum runs over valid pixels and is normalised by their count; with a
dense image this is the paper's formula, and a sparse one is not down-weighted by its empty pixels.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from lfplatform.losses.laplace import LossInputError


def focal_loss(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, gamma: float = 2.0) -> torch.Tensor:
    """Softmax focal loss over the valid pixels of a batch of range images.

    Args:
        logits: (B, C, H, W) class logits, index 0 background.
        target: (B, H, W) int64 class index in [0, C) of each pixel (ignored where not valid).
        valid: (B, H, W) bool pixels that hold a point and so have a target.
        gamma: focusing parameter >= 0; gamma = 0 gives the cross-entropy.

    Returns:
        Scalar: mean over valid pixels (0, still attached to ``logits``, when no pixel is valid).

    Raises:
        LossInputError: wrong shapes or dtypes, negative gamma, or a valid pixel's target outside [0, C).
    """
    if logits.dim() != 4:
        raise LossInputError(f"focal_loss: logits must be (B, C, H, W), got shape {tuple(logits.shape)}")
    batch, num_classes, height, width = logits.shape
    expected = (batch, height, width)
    if tuple(target.shape) != expected or tuple(valid.shape) != expected:
        raise LossInputError(
            f"focal_loss: target and valid must be (B, H, W) = {expected} to match logits, "
            f"got {tuple(target.shape)} and {tuple(valid.shape)}"
        )
    if target.dtype != torch.int64:
        raise LossInputError(f"focal_loss: target must be int64 class indices, got {target.dtype}; use target.long()")
    if valid.dtype != torch.bool:
        raise LossInputError(f"focal_loss: valid must be a bool mask, got {valid.dtype}; use valid.bool()")
    if gamma < 0:
        raise LossInputError(f"focal_loss: gamma must be >= 0, got {gamma}")
    target = torch.where(valid, target, torch.zeros_like(target))
    if target.numel() and (int(target.min()) < 0 or int(target.max()) >= num_classes):
        raise LossInputError(
            f"focal_loss: valid targets must lie in [0, {num_classes}) (the head's classes); map other classes to 0"
        )
    log_probs = F.log_softmax(logits.float(), dim=1)
    log_p_target = log_probs.gather(1, target.unsqueeze(1)).squeeze(1)  # (B, H, W)
    # 1 - p computed as -expm1(log p): exact for p close to 1, where the focal factor matters most.
    focal_factor = torch.pow(-torch.expm1(log_p_target), gamma)
    per_pixel = -focal_factor * log_p_target
    num_valid = valid.sum().clamp_min(1)
    return torch.where(valid, per_pixel, torch.zeros_like(per_pixel)).sum() / num_valid
