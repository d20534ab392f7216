"""The training loop on the small simulated preset: every curriculum learns, and the loss guard skips bad steps."""

from __future__ import annotations

import lightning as L
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from lfplatform.cli import _config_dir
from lfplatform.curriculum.callback import AlphaAnnealing
from lfplatform.training import commands

SMALL_PRESET = [
    "data=sim_small",
    "data.source.num_scenes.train=2",
    "data.source.num_scenes.val=1",
    "data.source.num_scenes.test=1",
    "data.source.sim.num_sweeps=40",
    "data.source.workers=1",
    "data.num_workers=0",
    "data.batch_size=2",
    "model.backbone.channels=16",
    "model.backbone.num_stages=2",
    "model.scheduler.warmup_steps=5",
]


def _build(curriculum: str, cache):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=_config_dir(), version_base="1.3"):
        cfg = compose(
            config_name="lfplatform",
            overrides=["+fusion=proposed", f"+curriculum={curriculum}", "+head=vehicle", *SMALL_PRESET,
                       f"data.source.cache_dir={cache}"],
        )
    datamodule = commands.build_datamodule(cfg)
    return datamodule, commands.build_module(cfg, datamodule)


class _LossRecorder(L.Callback):
    def __init__(self) -> None:
        self.losses: list[float] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.losses.append(float(outputs["loss"]))


@pytest.mark.slow
@pytest.mark.parametrize("curriculum", ["none", "weight", "uncertainty"])
def test_fifty_steps_lower_the_loss(curriculum, dataset_cache):
    L.seed_everything(0)
    datamodule, module = _build(curriculum, dataset_cache)
    recorder = _LossRecorder()
    # The same 4 batches every epoch: 50 steps must fit them, whatever the curriculum does to the targets.
    trainer = L.Trainer(max_steps=50, limit_train_batches=4, limit_val_batches=0, logger=False,
                        enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False,
                        callbacks=[recorder, AlphaAnnealing()], gradient_clip_val=10.0)
    trainer.fit(module, datamodule=datamodule)
    assert len(recorder.losses) == 50
    first, last = sum(recorder.losses[:5]) / 5, sum(recorder.losses[-5:]) / 5
    assert last <= 0.7 * first, (curriculum, first, last)


def test_nonfinite_loss_step_is_skipped_and_counted(dataset_cache):
    datamodule, module = _build("uncertainty", dataset_cache)
    datamodule.setup("fit")
    batch = next(iter(datamodule.train_dataloader()))
    batch.images[0, 0, 0, 0, 0] = float("nan")  # one poisoned input pixel makes the loss NaN

    class _Trainer:  # the attributes training_step reads, without a fit loop
        world_size = 1
        strategy = None

    module._trainer = None
    module.trainer = _Trainer()  # type: ignore[assignment]
    module.log = lambda *args, **kwargs: None  # type: ignore[method-assign]
    assert module.training_step(batch, 0) is None
    assert module.skipped_steps == 1
    batch.images[0, 0, 0, 0, 0] = 0.0
    assert torch.isfinite(module.training_step(batch, 0))
