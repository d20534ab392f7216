"""The training loop on the small simulated preset: every curriculum learns, and the loss guard skips bad steps."""

from __future__ import annotations

import lightning as L
import pytest
import torch
from torch.utils.data import DataLoader
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from lfplatform import configs_dir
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
    "data.batch_size=1",
    "model.backbone.channels=16",
    "model.backbone.num_stages=2",
    "model.scheduler.warmup_steps=5",
    "model.scheduler.decay=constant",
    "model.optimizer.lr=5e-3",
]


def _build(curriculum: str, cache, *overrides: str):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=configs_dir(), version_base="1.3"):
        cfg = compose(
            config_name="lfplatform",
            overrides=[f"curriculum={curriculum}", *SMALL_PRESET,
                       f"data.source.cache_dir={cache}", *overrides],
        )
    datamodule = commands.build_datamodule(cfg)
    return datamodule, commands.build_module(cfg, datamodule)


def _mean_loss(module, batches) -> float:
    """Total loss over ``batches`` with the curriculum as it stands (batch-norm statistics of each batch)."""
    module.train()
    with torch.no_grad():
        return sum(float(module._losses(b)[1]["total"]) for b in batches) / len(batches)


@pytest.mark.slow
@pytest.mark.parametrize("curriculum", ["none", "weight", "uncertainty"])
def test_fifty_steps_lower_the_loss(curriculum, dataset_cache):
    """The curricula change the targets while they anneal, so the loss before and after training is compared
    under one objective: the curriculum's state at the end of training."""
    L.seed_everything(0)
    datamodule, module = _build(curriculum, dataset_cache)
    datamodule.setup("fit")
    loader = datamodule.train_dataloader()
    batches = [batch for _, batch in zip(range(2), loader)]
    initial = {k: v.clone() for k, v in module.state_dict().items()}
    # The same 2 samples every epoch: 50 steps must fit them.
    trainer = L.Trainer(max_steps=50, limit_train_batches=2, limit_val_batches=0, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        callbacks=[AlphaAnnealing()], gradient_clip_val=10.0)
    trainer.fit(module, train_dataloaders=DataLoader(batches, batch_size=None, collate_fn=lambda batch: batch))
    assert trainer.global_step == 50
    after = _mean_loss(module, batches)
    trained = {k: v.clone() for k, v in module.state_dict().items()}
    module.load_state_dict(initial)
    before = _mean_loss(module, batches)
    module.load_state_dict(trained)
    assert after <= 0.7 * before, (curriculum, module.curriculum.alpha, before, after)


def test_nonfinite_loss_step_is_skipped_and_counted(dataset_cache):
    datamodule, module = _build("uncertainty", dataset_cache)
    datamodule.setup("fit")
    batch = next(iter(datamodule.train_dataloader()))
    batch.images[0, 0, 0, 0, 0] = float("nan")  # one poisoned input pixel makes the loss NaN

    class _Trainer:  # the attributes training_step reads, without a fit loop
        world_size = 1
        global_step = 0

    module.trainer = _Trainer()  # type: ignore[assignment]
    module.log = lambda *args, **kwargs: None  # type: ignore[method-assign]
    assert module.training_step(batch, 0) is None
    assert module.skipped_steps == 1
    batch.images[0, 0, 0, 0, 0] = 0.0
    assert torch.isfinite(module.training_step(batch, 0))


@pytest.mark.slow
def test_motion_state_term_trains_the_moving_logit_and_validation_scores_it(dataset_cache):
    L.seed_everything(0)
    datamodule, module = _build("uncertainty", dataset_cache, "head.motion_state=true",
                                "model.loss.motion_state_weight=1.0", "diagnostics.grad_norm_every=10")
    datamodule.setup("fit")
    batches = [batch for _, batch in zip(range(2), datamodule.train_dataloader())]

    def motion_state_loss() -> float:
        module.train()
        with torch.no_grad():
            return sum(float(module._losses(b)[1]["motion_state"]) for b in batches) / len(batches)

    before = motion_state_loss()
    logged: dict[str, float] = {}

    class _Record(L.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            logged.update({k: float(v) for k, v in trainer.callback_metrics.items()})

    trainer = L.Trainer(max_steps=30, limit_train_batches=2, limit_val_batches=0, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        callbacks=[AlphaAnnealing(), _Record()], gradient_clip_val=10.0)
    loader = DataLoader(batches, batch_size=None, collate_fn=lambda batch: batch)
    trainer.fit(module, train_dataloaders=loader)
    assert motion_state_loss() <= 0.7 * before, before
    assert logged["train/grad_norm_shared_motion_state"] > 0 and "train/loss_motion_state" in logged
    L.Trainer(logger=False, enable_progress_bar=False, enable_model_summary=False).validate(
        module, dataloaders=loader, verbose=False)
    auc = module.evaluation_results.metrics["pixels/moving_auc"]
    assert 0.5 < auc <= 1.0, auc  # the two training samples, fitted
