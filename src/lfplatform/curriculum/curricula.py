"""Curricula over the ground-truth uncertainty of the trajectory loss (paper Section III-C, Eq. curriculum).

Every curriculum exposes, for the current annealing value alpha in [0, 1], the ground-truth Laplace scale
b~_t of each step t = 0..T (``gt_scale``) and a per-step loss weight w_t with mean 1 (``step_weights``).
Alpha starts at 1 and is annealed as alpha = exp(-beta k) by :class:`lfplatform.curriculum.AlphaAnnealing`.
Scales are in metres: the paper's eta = 100 cm and epsilon = 5 cm are ``eta=1.0, epsilon=0.05``.
"""

from __future__ import annotations

import math
import numbers

import torch

from lfplatform.errors import UserError
from lfplatform.registry import CURRICULUM


class CurriculumError(UserError, ValueError):
    """Invalid curriculum parameter; the message names the fix."""


class Curriculum:
    """Common base: parameters, alpha and the paper's b~_t(alpha) = alpha b^max_t + (1 - alpha) b^min_t,
    b^max_t = (t / T) eta + epsilon, b^min_t = epsilon.

    Args:
        num_time_steps: T+1, the number of predicted steps including t = 0.
        eta: extra ground-truth scale of the last step at alpha = 1, metres (>= 0).
        epsilon: ground-truth scale floor, metres (> 0).
        beta: decay rate of alpha = exp(-beta k) per optimizer step, or None to let the callback choose it
            so that alpha reaches 0.01 after ``anneal_fraction`` of the training steps.
        anneal_fraction: with beta None, the share of training after which alpha <= 0.01, in (0, 1] (paper:
            "alpha ~ 0 half-way through training", 0.5).
    """

    name: str = ""

    def __init__(self, num_time_steps: int, eta: float = 1.0, epsilon: float = 0.05, beta: float | None = None,
                 anneal_fraction: float = 0.5):
        if isinstance(num_time_steps, bool) or not isinstance(num_time_steps, numbers.Integral) or num_time_steps < 1:
            raise CurriculumError(f"num_time_steps (T+1) must be an int >= 1, got {num_time_steps!r}")
        if not (math.isfinite(eta) and eta >= 0):
            raise CurriculumError(f"eta must be a finite scale >= 0 in metres, got {eta!r}")
        if not (math.isfinite(epsilon) and epsilon > 0):
            raise CurriculumError(f"epsilon must be a finite scale > 0 in metres (paper: 0.05), got {epsilon!r}")
        if beta is not None and not (math.isfinite(beta) and beta > 0):
            raise CurriculumError(f"beta must be > 0 or null (derived from the training length), got {beta!r}")
        self.num_time_steps = int(num_time_steps)
        self.eta = float(eta)
        self.epsilon = float(epsilon)
        if not (math.isfinite(anneal_fraction) and 0.0 < anneal_fraction <= 1.0):
            raise CurriculumError(f"anneal_fraction must lie in (0, 1] (paper: 0.5), got {anneal_fraction!r}")
        self.beta = None if beta is None else float(beta)
        self.anneal_fraction = float(anneal_fraction)
        self._alpha = 1.0

    @property
    def alpha(self) -> float:
        return self._alpha

    def set_alpha(self, alpha: float) -> None:
        """Set the annealing value; must lie in [0, 1]."""
        self._alpha = self._validated_alpha(alpha)

    @staticmethod
    def _validated_alpha(alpha: float) -> float:
        alpha = float(alpha)
        if not 0.0 <= alpha <= 1.0:
            raise CurriculumError(f"alpha must lie in [0, 1], got {alpha}")
        return alpha

    def annealed_scale(self, alpha: float, device: torch.device | str | None = None) -> torch.Tensor:
        """(T+1,) float32 b~_t = alpha ((t / T) eta + epsilon) + (1 - alpha) epsilon (b^max_0 = epsilon if T = 0)."""
        steps = torch.arange(self.num_time_steps, dtype=torch.float32, device=device)
        fraction = steps / max(self.num_time_steps - 1, 1)
        b_max = fraction * self.eta + self.epsilon
        return alpha * b_max + (1.0 - alpha) * self.epsilon

    def gt_scale(self, device: torch.device | str | None = None) -> torch.Tensor:
        """(T+1,) float32 ground-truth scale b~_t for the current alpha."""
        return self.annealed_scale(self._alpha, device)

    def step_weights(self, device: torch.device | str | None = None) -> torch.Tensor:
        """(T+1,) float32 per-step loss weights, mean 1."""
        return torch.ones(self.num_time_steps, dtype=torch.float32, device=device)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(num_time_steps={self.num_time_steps}, eta={self.eta}, "
            f"epsilon={self.epsilon}, beta={self.beta}, alpha={self._alpha:.4g})"
        )


@CURRICULUM.register("uncertainty")
class UncertaintyCurriculum(Curriculum):
    """The paper's uncertainty curriculum: b~_t = alpha b^max_t + (1 - alpha) b^min_t, uniform weights.

    At alpha = 1 late steps get a wide ground truth, so only their large errors are corrected while the
    early steps, on which the later ones build, are refined first; as alpha -> 0 every step tends to epsilon.
    """

    name = "uncertainty"


@CURRICULUM.register("none")
class NoCurriculum(Curriculum):
    """The "No Learning Curriculum" ablation: alpha = 0 throughout, so b~_t = epsilon and uniform weights.

    ``set_alpha`` still validates its argument but keeps alpha at 0, so the annealing callback can drive any
    curriculum alike; it then logs the alpha actually in use, 0.
    """

    name = "none"

    def __init__(self, num_time_steps: int, eta: float = 1.0, epsilon: float = 0.05, beta: float | None = None,
                 anneal_fraction: float = 0.5):
        super().__init__(num_time_steps, eta, epsilon, beta, anneal_fraction)
        self._alpha = 0.0

    def set_alpha(self, alpha: float) -> None:
        self._validated_alpha(alpha)


@CURRICULUM.register("weight")
class WeightCurriculum(Curriculum):
    """The "Weight-based Curriculum" ablation: constant b~_t = epsilon and annealed per-step weights

        w_t(alpha) = (epsilon / b~_t(alpha)) / mean_s (epsilon / b~_s(alpha)),
        b~_t(alpha) = alpha ((t / T) eta + epsilon) + (1 - alpha) epsilon = epsilon + alpha (t / T) eta,

    i.e. w_t proportional to 1 / (1 + alpha (t / T) eta / epsilon), on the same alpha schedule: at alpha = 1
    step 0 weighs (eta + epsilon) / epsilon = 21 times step T (paper values), at alpha = 0 all weights are 1.

    Why this is the fair counterpart of the uncertainty curriculum: the gradient of the KL divergence on the
    predicted mean is dD/dmu = sgn(mu - mu~) / b (1 - exp(-|mu - mu~| / b~)), and the predicted scale that
    minimises the divergence is b* = |mu - mu~| + b~ exp(-|mu - mu~| / b~) >= b~, so a ground-truth scale b~_t
    lets the network settle on b >= b~_t and caps the mean gradient of step t at 1 / b~_t (reached for errors
    large against b~_t while b sits at that floor), against 1 / epsilon with the constant scale. The
    uncertainty curriculum thus damps step t's gradient by up to epsilon / b~_t(alpha); these weights apply that
    same factor, but uniformly to every error size, which is what "re-weighting the loss" means in the
    paper: the same emphasis on early steps, without the selective suppression of small errors that the
    paper credits for the uncertainty curriculum's advantage. The mean-1 normalisation keeps the overall
    regression magnitude equal to the "none" curriculum's, so lambda means the same in all three.
    """

    name = "weight"

    def gt_scale(self, device: torch.device | str | None = None) -> torch.Tensor:
        return torch.full((self.num_time_steps,), self.epsilon, dtype=torch.float32, device=device)

    def step_weights(self, device: torch.device | str | None = None) -> torch.Tensor:
        damping = self.epsilon / self.annealed_scale(self._alpha, device)
        return damping / damping.mean()


def build_curriculum(
    name: str, num_time_steps: int, eta: float = 1.0, epsilon: float = 0.05, beta: float | None = None
) -> Curriculum:
    """Instantiate the curriculum registered as ``name`` (builtins: none, uncertainty, weight)."""
    return CURRICULUM.get(name)(num_time_steps=num_time_steps, eta=eta, epsilon=epsilon, beta=beta)
