"""Lightning callback that anneals the curriculum's alpha = exp(-beta k) over optimizer steps k."""

from __future__ import annotations

import math
from typing import Any

import lightning

from lfplatform.curriculum.curricula import Curriculum, CurriculumError

ALPHA_AT_END_OF_ANNEALING = 0.01


class AlphaAnnealing(lightning.Callback):
    """Before every training batch set ``pl_module.curriculum``'s alpha to exp(-beta k), k = trainer.global_step.

    beta is the curriculum's ``beta`` when set, else ln(100) / (anneal_fraction * trainer.estimated_stepping_batches),
    so alpha <= 0.01 from that share of training on (default 0.5: the paper's "alpha ~ 0 half-way"). The value in
    use is logged as "curriculum/alpha".

    Stateless by design: alpha is a function of the global step alone, and Lightning restores the global step
    from a checkpoint, so a resumed run sees exactly the alpha sequence of an uninterrupted one without the
    callback saving anything (the training length must be the same for a derived beta to be the same).
    """

    def setup(self, trainer: lightning.Trainer, pl_module: lightning.LightningModule, stage: str) -> None:
        curriculum = getattr(pl_module, "curriculum", None)
        if not isinstance(curriculum, Curriculum):
            raise CurriculumError(
                f"AlphaAnnealing needs pl_module.curriculum to be a Curriculum, got {type(curriculum).__name__}; "
                "set it in the LightningModule's __init__ (lfplatform.curriculum.build_curriculum)"
            )

    @staticmethod
    def decay_rate(curriculum: Curriculum, trainer: lightning.Trainer) -> float:
        """beta: the curriculum's own, else derived from the trainer's total number of optimizer steps."""
        if curriculum.beta is not None:
            return curriculum.beta
        total_steps = float(trainer.estimated_stepping_batches)
        if not math.isfinite(total_steps) or total_steps <= 0:
            raise CurriculumError(
                f"cannot derive beta from a training length of {total_steps} steps; set max_steps or "
                "max_epochs on the Trainer, or give the curriculum an explicit beta"
            )
        return math.log(1.0 / ALPHA_AT_END_OF_ANNEALING) / (curriculum.anneal_fraction * total_steps)

    def on_train_batch_start(
        self, trainer: lightning.Trainer, pl_module: lightning.LightningModule, batch: Any, batch_idx: int
    ) -> None:
        curriculum: Curriculum = pl_module.curriculum
        beta = self.decay_rate(curriculum, trainer)
        curriculum.set_alpha(math.exp(-beta * trainer.global_step))
        pl_module.log("curriculum/alpha", curriculum.alpha, on_step=True, on_epoch=False, batch_size=1)
