"""Precision-recall curves per class and the hp_metric sent to TensorBoard after a validation."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from lfplatform.evaluation.validation_dashboard import (
    MAX_CURVE_POINTS,
    ValidationDashboard,
    precision_recall_curve,
)
from lfplatform.metrics.ap import BEVAveragePrecision, average_precision


def test_curve_points_and_area_equal_the_ap():
    curve = precision_recall_curve(torch.tensor([0.6, 0.9, 0.7, 0.8]), torch.tensor([0, 1, 1, 0]), 3)
    np.testing.assert_allclose(curve["precision"], [1.0, 0.5, 2 / 3, 0.5])
    np.testing.assert_allclose(curve["recall"], [1 / 3, 1 / 3, 2 / 3, 2 / 3])
    assert curve["fn"].tolist() == [2, 2, 1, 1]
    generator = torch.Generator().manual_seed(0)
    scores = torch.rand(150, generator=generator)
    hits = (torch.rand(150, generator=generator) < scores).long()
    curve = precision_recall_curve(scores, hits, 120)
    envelope = np.maximum.accumulate(curve["precision"][::-1])[::-1]
    area = float(np.sum(np.diff(curve["recall"], prepend=0.0) * envelope))
    assert area == pytest.approx(float(average_precision(scores, hits, 120)), abs=1e-9)
    thinned = precision_recall_curve(torch.rand(5000, generator=generator), torch.ones(5000, dtype=torch.long), 5000)
    assert len(thinned["recall"]) <= MAX_CURVE_POINTS and thinned["recall"][-1] == 1.0


def _metric() -> BEVAveragePrecision:
    metric = BEVAveragePrecision(iou_threshold=0.5, classes=("vehicle", "pedestrian"))
    truth = torch.tensor([[0.0, 0.0, 4.0, 2.0, 0.0], [10.0, 0.0, 4.0, 2.0, 0.0], [0.0, 10.0, 1.0, 1.0, 0.0]])
    preds = torch.tensor([[0.0, 0.0, 4.0, 2.0, 0.0], [20.0, 0.0, 4.0, 2.0, 0.0], [0.0, 10.0, 1.0, 1.0, 0.0]])
    metric.update([{"boxes": preds, "scores": torch.tensor([0.9, 0.8, 0.7]), "labels": torch.tensor([1, 1, 2])}],
                  [{"boxes": truth, "labels": torch.tensor([1, 1, 2])}])
    return metric


def test_curves_and_hp_metric_reach_tensorboard(tmp_path):
    from lightning.pytorch.loggers import TensorBoardLogger
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.util import tensor_util

    logger = TensorBoardLogger(save_dir=str(tmp_path), name="tb", version="")
    metric = _metric()
    ap = {key: float(value) for key, value in metric.compute().items()}
    assert ap["AP/vehicle"] == pytest.approx(0.5)
    module = SimpleNamespace(ap_metrics={"all": metric}, headline_level="all",
                             classes=("background", "vehicle", "pedestrian"), evaluation_results=SimpleNamespace(metrics=ap))
    trainer = SimpleNamespace(sanity_checking=False, world_size=1, is_global_zero=True, loggers=[logger],
                              global_step=7)
    callback = ValidationDashboard()
    callback.on_validation_epoch_end(trainer, module)
    callback.on_validation_end(trainer, module)
    logger.experiment.flush()
    events = EventAccumulator(str(tmp_path / "tb"), size_guidance={"tensors": 0, "scalars": 0})
    events.Reload()
    assert {"val/pr_curve/vehicle", "val/pr_curve/pedestrian"} <= set(events.Tags()["tensors"])
    vehicle = events.Tensors("val/pr_curve/vehicle")[0]
    assert vehicle.step == 7
    # rows: tp, fp, tn, fn, precision, recall; columns by rising threshold (lowest score first)
    values = tensor_util.make_ndarray(vehicle.tensor_proto)
    np.testing.assert_allclose(values[4], [0.5, 1.0], atol=1e-6)
    np.testing.assert_allclose(values[5], [0.5, 0.5], atol=1e-6)
    hp = events.Scalars("hp_metric")
    assert [(e.step, e.value) for e in hp] == [(7, pytest.approx(0.5))]


def test_nothing_sent_at_the_sanity_check_or_without_an_ap(tmp_path):
    from lightning.pytorch.loggers import TensorBoardLogger

    logger = TensorBoardLogger(save_dir=str(tmp_path), name="tb", version="")
    sent = []
    logger.experiment.add_pr_curve_raw = lambda *args, **kwargs: sent.append(args[0])
    logger.log_metrics = lambda metrics, step: sent.append(metrics)
    module = SimpleNamespace(ap_metrics={"all": _metric()}, headline_level="all",
                             classes=("background", "vehicle", "pedestrian"), evaluation_results=SimpleNamespace(metrics={"AP/vehicle": math.nan}))
    trainer = SimpleNamespace(sanity_checking=True, world_size=1, is_global_zero=True, loggers=[logger], global_step=0)
    ValidationDashboard().on_validation_epoch_end(trainer, module)
    trainer.sanity_checking = False
    ValidationDashboard().on_validation_end(trainer, module)  # NaN headline: no ground truth of the class
    assert sent == []


def test_every_trainer_gets_the_dashboard_callback():
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from lfplatform import configs_dir
    from lfplatform.training import commands

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=configs_dir(), version_base="1.3"):
        cfg = compose(config_name="lfplatform", overrides=["data=sim_small", "logger=csv"])
    GlobalHydra.instance().clear()
    for command in ("fit", "validate"):
        trainer = commands.build_trainer(cfg, commands.Path("/tmp") / "lfplatform-dashboard-test", command)
        assert sum(isinstance(c, ValidationDashboard) for c in trainer.callbacks) == 1


def test_curves_reach_wandb_as_line_plots(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    from lightning.pytorch.loggers import WandbLogger

    from lfplatform.evaluation.validation_dashboard import class_curves, send_curves

    monkeypatch.setenv("WANDB_MODE", "offline")
    logger = WandbLogger(save_dir=str(tmp_path), mode="offline", project="lfplatform-test")
    logged = []
    monkeypatch.setattr(logger, "log_metrics", lambda metrics, step: logged.append((metrics, step)))
    assert send_curves([logger], "val", class_curves(_metric()), step=3) == 2
    assert [sorted(metrics) for metrics, _ in logged] == [["val/pr_curve/vehicle"], ["val/pr_curve/pedestrian"]]
    plot = logged[0][0]["val/pr_curve/vehicle"]
    assert plot.table.columns == ["recall", "precision"] and plot.table.data == [[0.5, 1.0], [0.5, 0.5]]
