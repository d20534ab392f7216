"""Tests of the uncertainty curricula, their configs and the alpha-annealing callback."""

from __future__ import annotations

import math
from pathlib import Path

import lightning
import pytest
import torch
from omegaconf import OmegaConf
from torch.utils.data import DataLoader, TensorDataset

from lfplatform.curriculum import (
    AlphaAnnealing,
    CurriculumError,
    NoCurriculum,
    UncertaintyCurriculum,
    WeightCurriculum,
    build_curriculum,
)
from lfplatform.registry import CURRICULUM

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs" / "curriculum"


@pytest.mark.parametrize(
    "alpha, expected",
    [
        (1.0, [0.05, 0.05 + 1 / 3, 0.05 + 2 / 3, 1.05]),
        (0.5, [0.05, 0.05 + 1 / 6, 0.05 + 1 / 3, 0.55]),
        (0.0, [0.05, 0.05, 0.05, 0.05]),
    ],
)
def test_uncertainty_curriculum_scales(alpha, expected):
    curriculum = UncertaintyCurriculum(num_time_steps=4, eta=1.0, epsilon=0.05)
    curriculum.set_alpha(alpha)
    assert torch.allclose(curriculum.gt_scale(), torch.tensor(expected), atol=1e-6)
    assert torch.equal(curriculum.step_weights(), torch.ones(4))


def test_curricula_start_at_the_paper_values():
    assert UncertaintyCurriculum(4).alpha == 1.0
    assert WeightCurriculum(4).alpha == 1.0
    assert NoCurriculum(4).alpha == 0.0
    assert torch.allclose(UncertaintyCurriculum(1).gt_scale(), torch.tensor([0.05]))  # T = 0: only t = 0


def test_no_curriculum_keeps_alpha_zero():
    curriculum = NoCurriculum(num_time_steps=5, epsilon=0.1)
    curriculum.set_alpha(0.7)
    assert curriculum.alpha == 0.0
    assert torch.allclose(curriculum.gt_scale(), torch.full((5,), 0.1))
    assert torch.equal(curriculum.step_weights(), torch.ones(5))
    with pytest.raises(CurriculumError, match=r"\[0, 1\]"):
        curriculum.set_alpha(1.5)


def test_weight_curriculum_weights():
    curriculum = WeightCurriculum(num_time_steps=4, eta=1.0, epsilon=0.05)
    for alpha in (1.0, 0.5, 0.0):
        curriculum.set_alpha(alpha)
        assert torch.allclose(curriculum.gt_scale(), torch.full((4,), 0.05))
        weights = curriculum.step_weights()
        assert weights.mean().item() == pytest.approx(1.0, rel=1e-6)
        assert (weights[1:] <= weights[:-1]).all()
    curriculum.set_alpha(1.0)
    raw = torch.tensor([1.0 / (1.0 + t / 3 * 1.0 / 0.05) for t in range(4)])
    assert torch.allclose(curriculum.step_weights(), raw / raw.mean(), rtol=1e-6)
    assert (curriculum.step_weights()[0] / curriculum.step_weights()[-1]).item() == pytest.approx(21.0, rel=1e-5)
    curriculum.set_alpha(0.0)
    assert torch.allclose(curriculum.step_weights(), torch.ones(4))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"num_time_steps": 0}, "num_time_steps"),
        ({"num_time_steps": 3, "epsilon": 0.0}, "epsilon"),
        ({"num_time_steps": 3, "eta": -1.0}, "eta"),
        ({"num_time_steps": 3, "beta": 0.0}, "beta"),
        ({"num_time_steps": 3, "anneal_fraction": 0.0}, "anneal_fraction must lie in"),
        ({"num_time_steps": 3, "anneal_fraction": 1.5}, "anneal_fraction must lie in"),
    ],
)
def test_curriculum_rejects_bad_parameters(kwargs, message):
    with pytest.raises(CurriculumError, match=message):
        UncertaintyCurriculum(**kwargs)
    assert issubclass(CurriculumError, ValueError)


def test_registry_and_configs_build_every_curriculum():
    assert {"none", "uncertainty", "weight"} <= set(CURRICULUM.names())
    for name, cls in (("none", NoCurriculum), ("uncertainty", UncertaintyCurriculum), ("weight", WeightCurriculum)):
        config = OmegaConf.load(CONFIG_DIR / f"{name}.yaml")
        assert config.name == name and config.eta == 1.0 and config.epsilon == 0.05 and config.beta is None
        assert config.anneal_fraction == 0.5  # the paper's
        curriculum = build_curriculum(config.name, 7, eta=config.eta, epsilon=config.epsilon, beta=config.beta)
        assert isinstance(curriculum, cls) and curriculum.num_time_steps == 7


# ------------------------------------------------------------------------------------------ the callback


class ToyModule(lightning.LightningModule):
    def __init__(self, curriculum):
        super().__init__()
        self.layer = torch.nn.Linear(2, 1)
        self.curriculum = curriculum
        self.seen: list[tuple[int, float]] = []

    def training_step(self, batch, batch_idx):
        self.seen.append((self.global_step, self.curriculum.alpha))
        return self.layer(batch[0]).pow(2).mean()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.01)


def _loader():
    return DataLoader(TensorDataset(torch.randn(4, 2)), batch_size=1)


def _trainer(tmp_path, max_epochs, **kwargs):
    return lightning.Trainer(
        accelerator="cpu",
        max_epochs=max_epochs,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
        num_sanity_val_steps=0,
        **kwargs,
    )


def test_alpha_follows_exponential_schedule_and_is_logged(tmp_path):
    module = ToyModule(UncertaintyCurriculum(3))
    trainer = _trainer(tmp_path, 2, callbacks=[AlphaAnnealing()], enable_checkpointing=False)
    trainer.fit(module, _loader())
    beta = math.log(100.0) / (0.5 * 8)
    assert [k for k, _ in module.seen] == list(range(8))
    assert [a for _, a in module.seen] == pytest.approx([math.exp(-beta * k) for k in range(8)])
    assert module.seen[4][1] == pytest.approx(0.01)  # half-way
    assert trainer.callback_metrics["curriculum/alpha"].item() == pytest.approx(math.exp(-beta * 7))


def test_anneal_fraction_sets_where_alpha_reaches_one_percent(tmp_path):
    module = ToyModule(UncertaintyCurriculum(3, anneal_fraction=0.25))
    _trainer(tmp_path, 2, callbacks=[AlphaAnnealing()], enable_checkpointing=False).fit(module, _loader())
    assert module.seen[2][1] == pytest.approx(0.01)  # a quarter of 8 steps


def test_explicit_beta_and_no_curriculum(tmp_path):
    module = ToyModule(UncertaintyCurriculum(3, beta=0.25))
    _trainer(tmp_path, 1, callbacks=[AlphaAnnealing()], enable_checkpointing=False).fit(module, _loader())
    assert [a for _, a in module.seen] == pytest.approx([math.exp(-0.25 * k) for k in range(4)])
    module = ToyModule(NoCurriculum(3))
    _trainer(tmp_path, 1, callbacks=[AlphaAnnealing()], enable_checkpointing=False).fit(module, _loader())
    assert [a for _, a in module.seen] == [0.0] * 4


def test_alpha_sequence_survives_checkpoint_resume(tmp_path):
    checkpoints = lightning.pytorch.callbacks.ModelCheckpoint(dirpath=tmp_path / "ckpt", save_top_k=-1)
    full = ToyModule(UncertaintyCurriculum(3))
    _trainer(tmp_path, 3, callbacks=[AlphaAnnealing(), checkpoints]).fit(full, _loader())
    first_epoch = sorted((tmp_path / "ckpt").glob("epoch=0-*.ckpt"))
    assert len(first_epoch) == 1
    resumed = ToyModule(UncertaintyCurriculum(3))
    resumed_checkpoints = lightning.pytorch.callbacks.ModelCheckpoint(dirpath=tmp_path / "ckpt2", save_top_k=-1)
    _trainer(tmp_path, 3, callbacks=[AlphaAnnealing(), resumed_checkpoints]).fit(
        resumed, _loader(), ckpt_path=first_epoch[0]
    )
    assert [k for k, _ in resumed.seen] == list(range(4, 12))
    assert resumed.seen == full.seen[4:]  # bit-identical: alpha depends on the restored step only


def test_callback_requires_a_curriculum(tmp_path):
    module = ToyModule(UncertaintyCurriculum(3))
    module.curriculum = None
    with pytest.raises(CurriculumError, match="pl_module.curriculum"):
        _trainer(tmp_path, 1, callbacks=[AlphaAnnealing()], enable_checkpointing=False).fit(module, _loader())
