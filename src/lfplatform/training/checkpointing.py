"""``checkpoints/last.ckpt``: the latest training state, at every validation and every N optimiser steps.

Lightning's ``ModelCheckpoint(save_last=True, monitor=...)`` rewrites last.ckpt only when the monitored metric
improves, so a run killed after validations at steps 3, 6 and 9 would resume from step 3. :class:`LastCheckpoint`
writes it at the end of every validation of ``fit`` (not the sanity check), every ``every_n_steps`` optimiser
steps when set (``checkpoint_every_n_steps``), and at the end of ``fit``; the best-``val/loss`` checkpoint stays
with ``ModelCheckpoint``. A ``fast_dev_run`` (``debug=fdr``) writes none, as Lightning's own checkpoints do not: its
one-batch state would otherwise become the newest last.ckpt that ``ckpt_path=last`` picks.

Each write goes to a hidden temporary beside last.ckpt that rank 0 renames onto it, so a kill during a write
leaves the previous last.ckpt whole (a leftover temporary is overwritten by the next write).

:class:`TrainingCounters` keeps the module's running counters (``skipped_steps``: steps skipped for a
non-finite loss) in every checkpoint, so that a resumed run goes on counting instead of starting from 0.
"""

from __future__ import annotations

import os
from pathlib import Path

import lightning as L
from lightning.pytorch.callbacks import Callback, Checkpoint

LAST = "last.ckpt"


def save_last_checkpoint(trainer: L.Trainer, dirpath: str | os.PathLike) -> Path | None:
    """Write the trainer's full state to ``dirpath/last.ckpt`` atomically; call it on every rank (DDP). A
    ``fast_dev_run`` writes nothing and gets None."""
    if trainer.fast_dev_run:
        return None
    target = Path(dirpath) / LAST
    temporary = target.with_name(f".{LAST}.partial")
    # every rank calls it; rank 0 writes, then all meet at a barrier. The full training state (optimiser, loops):
    # weights_only=False here is about what is saved, not how it is read (always weights_only=True).
    trainer.save_checkpoint(str(temporary), weights_only=False)
    if trainer.is_global_zero:
        with open(temporary, "rb") as stream:
            os.fsync(stream.fileno())
        os.replace(temporary, target)
    trainer.strategy.barrier("lfplatform.last_checkpoint.replace")
    return target


class LastCheckpoint(Checkpoint):
    """Keeps ``dirpath/last.ckpt`` the latest state of ``fit`` (see the module docstring).

    Args:
        dirpath: the run's checkpoint folder.
        every_n_steps: also write it every that many optimiser steps (None or 0: at validations only).
    """

    def __init__(self, dirpath: str | os.PathLike, every_n_steps: int | None = None) -> None:
        super().__init__()
        if every_n_steps is not None and (isinstance(every_n_steps, bool) or not isinstance(every_n_steps, int)
                                          or every_n_steps < 0):
            raise ValueError(f"checkpoint_every_n_steps must be an integer >= 0 or null, got {every_n_steps!r}")
        self.dirpath = Path(dirpath)
        self.every_n_steps = int(every_n_steps or 0)
        self._step_saved = -1

    def save(self, trainer: L.Trainer) -> Path | None:
        path = save_last_checkpoint(trainer, self.dirpath)
        self._step_saved = trainer.global_step
        return path

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        if self.every_n_steps and step > 0 and step % self.every_n_steps == 0 and step != self._step_saved:
            self.save(trainer)

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or trainer.state.fn != "fit":
            return
        self.save(trainer)


class TrainingCounters(Callback):
    """Saves the module's counters (:data:`COUNTERS`) under ``checkpoint["lfplatform_counters"]`` and restores
    them when a run resumes from that checkpoint (checkpoints without them leave the counters as they are)."""

    KEY = "lfplatform_counters"
    COUNTERS = ("skipped_steps",)

    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict) -> None:
        checkpoint[self.KEY] = {name: int(getattr(pl_module, name)) for name in self.COUNTERS if hasattr(pl_module, name)}

    def on_load_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict) -> None:
        for name, value in (checkpoint.get(self.KEY) or {}).items():
            if name in self.COUNTERS and hasattr(pl_module, name):
                setattr(pl_module, name, int(value))
