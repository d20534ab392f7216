"""KL divergence between two Laplace distributions (paper Section III-C, after Meyer & Thakurdesai's
LaserNet KL):

    D_KL(Laplace(mu~, b~) || Laplace(mu, b)) = log(b / b~) + (b~ exp(-|mu - mu~| / b~) + |mu - mu~|) / b - 1

Its derivative with respect to the predicted mean is sign(mu - mu~) / b * (1 - exp(-|mu - mu~| / b~)):
errors well below the ground-truth scale b~ are hardly pushed, errors well above it get the full 1 / b.
"""

from __future__ import annotations

import torch


class LossInputError(ValueError):
    """A loss got inputs of the wrong shape, type or range; the message names the fix."""


def laplace_kl_from_log_scales(
    mu_gt: torch.Tensor, log_b_gt: torch.Tensor, mu: torch.Tensor, log_b: torch.Tensor
) -> torch.Tensor:
    """D_KL(Laplace(mu_gt, exp(log_b_gt)) || Laplace(mu, exp(log_b))), elementwise with broadcasting.

    Works on log scales: the ratio b~ / b is exp(log b~ - log b) and the term b~ exp(-d / b~) / b is one
    exponential, exp(log b~ - log b - d / b~), which underflows cleanly to 0 (with a zero gradient) for
    huge errors d or tiny b~. Value and gradient stay finite as long as d / b and d / b~ are representable
    (float32: b down to ~1e-30 for metre-sized errors). No input checks (hot path).

    Args:
        mu_gt, log_b_gt, mu, log_b: broadcastable tensors (any shape); scales as natural logs.

    Returns:
        The divergence, of the broadcast shape, >= 0.
    """
    error = torch.abs(mu - mu_gt)
    inv_b_gt = torch.exp(-log_b_gt)
    log_ratio = log_b - log_b_gt
    return log_ratio + torch.exp(-log_ratio - error * inv_b_gt) + error * torch.exp(-log_b) - 1.0


def laplace_kl(
    mu_gt: torch.Tensor,
    b_gt: torch.Tensor | float,
    mu: torch.Tensor,
    b: torch.Tensor | float | None = None,
    *,
    log_b: torch.Tensor | None = None,
) -> torch.Tensor:
    """D_KL(Laplace(mu_gt, b_gt) || Laplace(mu, b)), elementwise with broadcasting.

    Pass the predicted scale either as ``b`` or, better when the network predicts log b (as the LaserFlow
    head does), as ``log_b`` so that no exp/log round trip can under- or overflow.

    Args:
        mu_gt: ground-truth mean, any shape broadcastable with the others.
        b_gt: ground-truth scale (> 0), tensor or number.
        mu: predicted mean.
        b: predicted scale (> 0); exactly one of ``b`` and ``log_b``.
        log_b: natural log of the predicted scale.

    Returns:
        The divergence, of the broadcast shape.

    Raises:
        LossInputError: both or neither of ``b`` / ``log_b`` given, or a scale that is not positive.
    """
    if (b is None) == (log_b is None):
        raise LossInputError("laplace_kl needs exactly one of b (predicted scale) or log_b (its log); pass one")
    reference = mu if isinstance(mu, torch.Tensor) else torch.as_tensor(mu)
    b_gt = torch.as_tensor(b_gt, dtype=reference.dtype, device=reference.device)
    if bool((b_gt <= 0).any()):
        raise LossInputError("laplace_kl: ground-truth scale b_gt must be > 0; clamp it, e.g. b_gt.clamp_min(1e-6)")
    if log_b is None:
        b = torch.as_tensor(b, dtype=reference.dtype, device=reference.device)
        if bool((b <= 0).any()):
            raise LossInputError("laplace_kl: predicted scale b must be > 0; predict log b and pass log_b instead")
        log_b = torch.log(b)
    return laplace_kl_from_log_scales(mu_gt, torch.log(b_gt), mu, log_b)
