"""The total LaserFlow training objective L_total = L_cls + lambda L_reg (paper Section III-C), plus an optional
heading term (``heading_weight``, 0 in the paper's objective)."""

from __future__ import annotations

import torch
from torch import nn

from lfplatform.curriculum.curricula import Curriculum
from lfplatform.data.batch import Batch
from lfplatform.losses.focal import NORMALIZERS, focal_loss
from lfplatform.losses.heading import heading_vector_loss
from lfplatform.errors import UserError, finite_real
from lfplatform.losses.laplace import LossInputError
from lfplatform.losses.motion_state import motion_state_loss
from lfplatform.losses.trajectory import BOX_GRADIENTS, MEAN_GRADIENTS, OBJECT_WEIGHTS, trajectory_loss
from lfplatform.model.outputs import HeadOutput


class LossConfigError(UserError, LossInputError):
    """A ``model.loss`` value the objective cannot use (one line, exit 2 from the CLI)."""


class LaserFlowLoss(nn.Module):
    """Focal classification loss plus lambda times the corner KL regression loss.

    The curriculum supplies the ground-truth scales b~_t and the per-step weights w_t for the current
    alpha; the caller (the AlphaAnnealing callback) keeps alpha up to date.

    Args:
        lambda_reg: weight lambda of the regression loss (paper: 4).
        gamma: focal-loss focusing parameter (paper: 2).
        uncertainty: False trains means only (the "No Uncertainty" ablation: L1 on the rotated corners).
        cls_normalizer: "valid" (the paper's mean over pixels) or "foreground" (RetinaNet's division by the
            foreground pixel count); see :func:`lfplatform.losses.focal.focal_loss`.
        object_weight, object_weight_cap: per-pixel regression weights, see
            :func:`lfplatform.losses.trajectory.trajectory_loss` ("object" is the paper's per-object average).
        mean_gradient: "kl" (the paper's) or "equalised" (every step's motion pushed as hard as the t = 0 box,
            same loss value), see :mod:`lfplatform.losses.trajectory`.
        box_gradient: "joint" (the paper's corner loss) or "disentangled" (centre, heading and dims each
            trained on their own corners with the other parts at the ground truth, same loss value).
        heading_weight: weight of the L1 term on the t = 0 rotation output (:mod:`lfplatform.losses.heading`),
            added to the total as is; 0 (the paper's objective) leaves it out of the gradient.
        centre_gradient_weight: with ``disentangled``, the box centres' gradient times this (same loss value).

    The paper's values are ``configs/model/loss/paper.yaml`` (lambda 4, valid, object); the CPU recipe is
    ``configs/model/loss/cpu.yaml``.
    """

    def __init__(
        self,
        lambda_reg: float = 4.0,
        gamma: float = 2.0,
        uncertainty: bool = True,
        cls_normalizer: str = "valid",
        object_weight: str = "object",
        object_weight_cap: int = 20,
        mean_gradient: str = "kl",
        box_gradient: str = "joint",
        heading_weight: float = 0.0,
        centre_gradient_weight: float = 1.0,
        motion_state_weight: float = 0.0,
        motion_state_threshold: float = 1.0,
    ) -> None:
        super().__init__()
        if not finite_real(lambda_reg) >= 0:
            raise LossConfigError(f"model.loss.lambda_reg must be a finite number >= 0, got {lambda_reg!r}")
        if not finite_real(gamma) >= 0:
            raise LossConfigError(f"model.loss.gamma must be a finite number >= 0, got {gamma!r}")
        self.lambda_reg = float(lambda_reg)
        self.gamma = float(gamma)
        self.uncertainty = bool(uncertainty)
        if cls_normalizer not in NORMALIZERS:
            raise LossConfigError(f"model.loss.cls_normalizer must be one of {', '.join(NORMALIZERS)}, got {cls_normalizer!r}")
        if object_weight not in OBJECT_WEIGHTS:
            raise LossConfigError(f"model.loss.object_weight must be one of {', '.join(OBJECT_WEIGHTS)}, got {object_weight!r}")
        if int(object_weight_cap) < 1:
            raise LossConfigError(f"model.loss.object_weight_cap must be >= 1 point, got {object_weight_cap}")
        if mean_gradient not in MEAN_GRADIENTS:
            raise LossConfigError(f"model.loss.mean_gradient must be one of {', '.join(MEAN_GRADIENTS)}, got {mean_gradient!r}")
        if box_gradient not in BOX_GRADIENTS:
            raise LossConfigError(f"model.loss.box_gradient must be one of {', '.join(BOX_GRADIENTS)}, got {box_gradient!r}")
        if not finite_real(heading_weight) >= 0:
            raise LossConfigError(f"model.loss.heading_weight must be a finite weight >= 0, got {heading_weight!r}")
        self.heading_weight = float(heading_weight)
        if not finite_real(centre_gradient_weight) > 0:
            raise LossConfigError(
                f"model.loss.centre_gradient_weight must be a finite weight > 0, got {centre_gradient_weight!r}"
            )
        if box_gradient == "joint" and centre_gradient_weight != 1.0:
            raise LossConfigError(
                "model.loss.centre_gradient_weight needs model.loss.box_gradient=disentangled; set it to 1 or "
                "choose disentangled"
            )
        self.centre_gradient_weight = float(centre_gradient_weight)
        if not finite_real(motion_state_weight) >= 0:
            raise LossConfigError(f"model.loss.motion_state_weight must be a finite weight >= 0, got {motion_state_weight!r}")
        if not finite_real(motion_state_threshold) > 0:
            raise LossConfigError(
                f"model.loss.motion_state_threshold must be a finite number of metres > 0, got {motion_state_threshold!r}"
            )
        self.motion_state_weight = float(motion_state_weight)
        self.motion_state_threshold = float(motion_state_threshold)
        self.cls_normalizer = cls_normalizer
        self.mean_gradient, self.box_gradient = mean_gradient, box_gradient
        self.object_weight, self.object_weight_cap = object_weight, int(object_weight_cap)

    def forward(
        self, out: HeadOutput, batch: Batch, cls_target: torch.Tensor, curriculum: Curriculum
    ) -> dict[str, torch.Tensor]:
        """Compute the losses of one batch.

        Args:
            out: head outputs, logits (B, C, H, W) and regression maps with T+1 steps.
            batch: the batch the outputs were computed from.
            cls_target: (B, H, W) int64 head-class index of each current-sweep pixel (0 background).
            curriculum: provides ``gt_scale(device)`` and ``step_weights(device)``, each (T+1,).

        Returns:
            "total", "cls", "reg", "heading": scalars; "reg_t": (T+1,) unweighted regression loss per step.
            "heading" is computed (and logged) whatever its weight.
        """
        device = out.logits.device
        cls = focal_loss(out.logits, cls_target, batch.valid[:, 0], gamma=self.gamma, normalizer=self.cls_normalizer)
        reg, reg_t = trajectory_loss(
            out,
            batch,
            cls_target,
            gt_scale=curriculum.gt_scale(device),
            step_weights=curriculum.step_weights(device),
            uncertainty=self.uncertainty,
            object_weight=self.object_weight,
            object_weight_cap=self.object_weight_cap,
            mean_gradient=self.mean_gradient,
            box_gradient=self.box_gradient,
            centre_gradient_weight=self.centre_gradient_weight,
        )
        heading = heading_vector_loss(out, batch, cls_target, self.object_weight, self.object_weight_cap)
        total = cls + self.lambda_reg * reg
        if self.heading_weight > 0:
            total = total + self.heading_weight * heading
        losses = {"total": total, "cls": cls, "reg": reg, "heading": heading, "reg_t": reg_t}
        if out.moving_logit is not None:
            losses["motion_state"] = motion_state_loss(
                out, batch, cls_target, self.motion_state_threshold, self.object_weight, self.object_weight_cap
            )
            if self.motion_state_weight > 0:
                losses["total"] = total + self.motion_state_weight * losses["motion_state"]
        elif self.motion_state_weight > 0:
            raise LossConfigError(
                "model.loss.motion_state_weight > 0 needs a head with a moving logit; set head.motion_state=true"
            )
        return losses

    def extra_repr(self) -> str:
        return (
            f"lambda_reg={self.lambda_reg}, gamma={self.gamma}, uncertainty={self.uncertainty}, "
            f"cls_normalizer={self.cls_normalizer}, object_weight={self.object_weight}, cap={self.object_weight_cap}, "
            f"mean_gradient={self.mean_gradient}, box_gradient={self.box_gradient}, heading_weight={self.heading_weight}, "
            f"centre_gradient_weight={self.centre_gradient_weight}, motion_state_weight={self.motion_state_weight}, "
            f"motion_state_threshold={self.motion_state_threshold}"
        )
