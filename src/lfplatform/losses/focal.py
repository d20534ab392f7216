"""The paper's classification loss L_cls: a per-pixel softmax focal loss (Lin et al., RetinaNet).

    L_cls = 1 / N_valid * sum_{valid pixels i} -(1 - p_{i, c~_i})^gamma log p_{i, c~_i}

The paper normalises by H W, the whole range image. We only have targets at pixels that hold a LiDAR point
(empty pixels have no class), so the sum runs over valid pixels and is normalised by their count; with a
dense image this is the paper's formula, and a sparse one is not down-weighted by its empty pixels.

``normalizer="foreground"`` divides the same sum by the number of valid foreground pixels instead (RetinaNet's
normalisation by the anchors assigned to objects). With 1-2 % foreground pixels the paper's mean is about 50x
smaller, and its gradient on the shared layers is dwarfed by lambda L_reg early in training (docs/results.md).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from lfplatform.losses.laplace import LossInputError


NORMALIZERS = ("valid", "foreground")


def focal_loss(
    logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, gamma: float = 2.0, normalizer: str = "valid"
) -> torch.Tensor:
    """Softmax focal loss over the valid pixels of a batch of range images.

    Args:
        logits: (B, C, H, W) class logits, index 0 background.
        target: (B, H, W) int64 class index in [0, C) of each pixel (ignored where not valid).
        valid: (B, H, W) bool pixels that hold a point and so have a target.
        gamma: focusing parameter >= 0; gamma = 0 gives the cross-entropy.
        normalizer: "valid" (the paper's mean over pixels) or "foreground" (sum over valid pixels divided by
            the number of valid foreground pixels, at least 1).

    Returns:
        Scalar: the normalised sum (0, still attached to ``logits``, when no pixel is valid).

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
    if normalizer not in NORMALIZERS:
        raise LossInputError(f"focal_loss: normalizer must be one of {', '.join(NORMALIZERS)}, got {normalizer!r}")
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
    counted = valid & (target > 0) if normalizer == "foreground" else valid
    return torch.where(valid, per_pixel, torch.zeros_like(per_pixel)).sum() / counted.sum().clamp_min(1)
