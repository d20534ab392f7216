"""results_nusc.json and the devkit's detection evaluation on the tiny nuScenes dataset of test_nuscenes.py.

Perfect predictions (the ground truth submitted as detections) must load with the devkit's own loader and
score AP 1 for every class present; the test-time callback is driven with a data module's real batches.
"""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

pytest.importorskip("nuscenes.nuscenes")
from nuscenes.eval.common.loaders import load_prediction  # noqa: E402
from nuscenes.eval.detection.data_classes import DetectionBox  # noqa: E402

from lfplatform.data import LaserFlowDataModule  # noqa: E402
from lfplatform.evaluation.nuscenes_eval import evaluate_submission, logged_metrics  # noqa: E402
from lfplatform.evaluation.nuscenes_export import (  # noqa: E402
    boxes_with_heights,
    submission_boxes,
    write_submission,
)
from lfplatform.evaluation.nuscenes_results import NuScenesResults  # noqa: E402
from lfplatform.sources.nuscenes import NuScenesSource  # noqa: E402
from test_nuscenes import (  # noqa: E402
    CAR_SIZE_LWH,
    CAR_VELOCITY,
    EGO_YAW,
    KEYFRAMES,
    SENSOR,
    VERSION,
    _compose,
    write_dataset,
)

HEAD_CLASSES = ["background", "vehicle", "pedestrian", "bicycle"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("nuscenes-eval"))


@pytest.fixture(scope="module")
def source(dataset):
    return NuScenesSource(SENSOR, dataset, version=VERSION)


def _ground_truth_submission(source, mapping_classes=HEAD_CLASSES) -> dict:
    scene = source.load("scene-0061")
    results = {}
    for index in KEYFRAMES:
        record = source.sweep_record("scene-0061", index)
        labels = scene.labels[index]
        names = [mapping_classes[c] for c in labels.class_id]
        results[record["sample_token"]] = submission_boxes(
            record["sample_token"], labels.boxes.astype(np.float64), labels.velocity.astype(np.float64),
            np.ones(len(names)), names, scene.sweeps[index].sensor_to_world)
    return results


def test_perfect_predictions_load_with_the_devkit_and_score_ap_one(source, tmp_path):
    results = _ground_truth_submission(source)
    path = tmp_path / "results_nusc.json"
    write_submission(path, results)
    boxes, meta = load_prediction(str(path), 500, DetectionBox)
    assert meta["use_lidar"] and not meta["use_camera"]
    assert sorted(boxes.sample_tokens) == [f"sample{k}" for k in range(len(KEYFRAMES))]
    # the submitted car is the annotation in the global frame: centre, (w, l, h), heading and velocity
    nusc = source.nusc
    car = next(b for b in boxes["sample1"] if b.detection_name == "car")
    annotation = nusc.get("sample_annotation", "ann0_1")
    np.testing.assert_allclose(car.translation, annotation["translation"], atol=1e-4)
    np.testing.assert_allclose(car.size, annotation["size"], atol=1e-5)
    np.testing.assert_allclose(np.abs(np.dot(car.rotation, annotation["rotation"])), 1.0, atol=1e-6)
    np.testing.assert_allclose(car.velocity, CAR_VELOCITY[:2], atol=1e-4)
    assert car.attribute_name == "vehicle.moving"
    assert {b.detection_name for b in boxes["sample1"]} == {"car", "pedestrian", "bicycle"}  # the motorcycle

    summary = evaluate_submission(nusc, path, HEAD_CLASSES[1:], "devkit", tmp_path)
    assert json.loads((tmp_path / "metrics_summary.json").read_text())["mean_ap"] == pytest.approx(summary["mean_ap"])
    assert summary["eval_samples"] == len(KEYFRAMES)
    assert set(summary["mean_dist_aps"]) == {"car", "pedestrian", "bicycle"}
    for name, ap in summary["mean_dist_aps"].items():
        assert ap == pytest.approx(1.0, abs=1e-6), name
    assert summary["mean_ap"] == pytest.approx(1.0, abs=1e-6)
    assert summary["tp_errors"]["trans_err"] < 1e-3 and summary["tp_errors"]["scale_err"] < 1e-3
    assert summary["tp_errors"]["orient_err"] < 1e-3
    assert summary["tp_errors"]["attr_err"] < 1e-6  # moving car, standing pedestrian, riderless motorcycle
    assert summary["label_tp_errors"]["car"]["vel_err"] < 1e-3
    # the devkit gives velocity error 1 where no true velocity exists (the motorcycle is annotated once)
    assert summary["label_tp_errors"]["bicycle"]["vel_err"] == 1.0
    assert summary["nd_score"] == pytest.approx((5 * 1.0 + 4 + (1 - 1 / 3)) / 10, abs=1e-5)
    values = logged_metrics(summary)
    assert values["nusc/mAP"] == pytest.approx(1.0, abs=1e-6) and {"nusc/NDS", "nusc/mATE", "nusc/mAAE"} <= set(values)


def test_wrong_boxes_lower_the_score(source, tmp_path):
    results = _ground_truth_submission(source)
    for boxes in results.values():
        for box in boxes:
            box["translation"][0] += 1.5  # within the 2 and 4 m thresholds only
    path = tmp_path / "results_nusc.json"
    write_submission(path, results)
    summary = evaluate_submission(source.nusc, path, HEAD_CLASSES[1:], "devkit")
    assert summary["mean_ap"] == pytest.approx(0.5, abs=1e-6)
    assert summary["tp_errors"]["trans_err"] == pytest.approx(1.5, abs=1e-3)
    write_submission(path, {token: [] for token in results})  # a model that detects nothing
    assert evaluate_submission(source.nusc, path, HEAD_CLASSES[1:], "devkit")["mean_ap"] == 0.0


def test_heights_from_the_points_in_the_footprint():
    boxes = torch.tensor([[0.0, 0.0, 4.0, 2.0, 0.0], [10.0, 0.0, 1.0, 1.0, 0.0]])
    xyz = torch.tensor([[[0.5, 0.2, -1.8], [1.0, -0.5, -0.2], [-1.0, 0.0, -1.0], [30.0, 0.0, -1.9]]])
    valid = torch.ones(1, 4, dtype=torch.bool)
    out = boxes_with_heights(boxes, ["vehicle", "pedestrian"], xyz, valid)
    np.testing.assert_allclose(out[0], [0.0, 0.0, -1.0, 4.0, 2.0, 1.6, 0.0], atol=1e-6)
    # no points in the second footprint: the pedestrian default height on the frame's ground
    ground = float(torch.quantile(xyz[0, :, 2], 0.05))
    np.testing.assert_allclose(out[1, [2, 5]], [ground + 0.875, 1.75], atol=1e-6)
    many = boxes_with_heights(boxes.repeat(20, 1), ["vehicle", "pedestrian"] * 20, xyz, valid)  # several chunks
    np.testing.assert_allclose(many, np.tile(out, (20, 1)), atol=1e-9)


def test_test_callback_writes_the_submission_and_logs_devkit_metrics(dataset, tmp_path):
    cfg = _compose(["data=nuscenes", f"data.root={dataset}", f"data.version={VERSION}", "data.num_workers=0",
                    "data.batch_size=2", "data.augment.enabled=false"])
    datamodule = LaserFlowDataModule.from_config(OmegaConf.to_container(cfg.data, resolve=True))
    logged = {}
    logger = SimpleNamespace(log_metrics=lambda values, step: logged.update(values))
    trainer = SimpleNamespace(datamodule=datamodule, world_size=1, is_global_zero=True, loggers=[logger],
                              global_step=3)
    module = SimpleNamespace(classes=tuple(HEAD_CLASSES), future_interval=0.5,
                             evaluation_results=SimpleNamespace(metrics={}))
    callback = NuScenesResults(tmp_path)
    callback.on_test_epoch_start(trainer, module)
    for batch_idx, batch in enumerate(datamodule.train_dataloader()):
        keep = batch.box_class > 0
        detections = [  # the batch's own boxes as detections (box_class is the global id = head index here)
            {"boxes": batch.boxes[b, keep[b], 0], "scores": torch.ones(int(keep[b].sum())),
             "labels": batch.box_class[b, keep[b]], "trajectory": batch.boxes[b, keep[b], :, :2]}
            for b in range(batch.batch_size)
        ]
        callback.on_test_batch_end(trainer, module, {"detections": detections}, batch, batch_idx)
    callback.on_test_end(trainer, module)
    submitted = json.loads((tmp_path / "results_nusc.json").read_text())["results"]
    assert sorted(submitted) == ["sample1", "sample2", "sample3", "sample4"]  # keyframes 12..42
    car = next(b for b in submitted["sample1"] if b["detection_name"] == "car")
    assert car["size"][:2] == pytest.approx([CAR_SIZE_LWH[1], CAR_SIZE_LWH[0]], abs=1e-4)
    assert (tmp_path / "metrics_summary.json").is_file()
    assert logged["test/nusc/mAP"] == pytest.approx(1.0, abs=1e-6) and math.isfinite(logged["test/nusc/NDS"])
    assert module.evaluation_results.metrics["nusc/mAP"] == logged["test/nusc/mAP"]
    assert EGO_YAW  # the frames are turned: the global-frame checks above go through sensor_to_world


def test_lfplatform_test_on_nuscenes_writes_results_and_devkit_metrics(dataset, tmp_path, monkeypatch):
    """A real Trainer.test with the trainer `lfplatform test` builds (the fixture's one scene is in
    mini_train, so the test split is pointed there)."""
    from lfplatform.sources import nuscenes as nuscenes_source
    from lfplatform.training import commands

    monkeypatch.setitem(nuscenes_source.VERSION_SPLITS["v1.0-mini"], "test", "mini_train")
    cfg = _compose(["data=nuscenes", f"data.root={dataset}", f"data.version={VERSION}", "data.num_workers=0",
                    "data.batch_size=2", "head=multiclass",
                    "model.backbone.channels=8", "model.backbone.num_stages=2"])
    datamodule = commands.build_datamodule(cfg)
    module = commands.build_module(cfg, datamodule)
    assert not any(isinstance(c, NuScenesResults) for c in commands.build_trainer(cfg, tmp_path, "fit").callbacks)
    trainer = commands.build_trainer(cfg, tmp_path, "test")
    assert any(isinstance(callback, NuScenesResults) for callback in trainer.callbacks)
    trainer.test(module, datamodule=datamodule, verbose=False)
    data = json.loads((tmp_path / "results_nusc.json").read_text())
    assert sorted(data["results"]) == ["sample1", "sample2", "sample3", "sample4"]
    load_prediction(str(tmp_path / "results_nusc.json"), 500, DetectionBox)  # the devkit accepts it
    summary = json.loads((tmp_path / "metrics_summary.json").read_text())
    assert set(summary["mean_dist_aps"]) == {"car", "pedestrian", "bicycle"}
    assert math.isfinite(module.evaluation_results.metrics["nusc/mAP"]) and math.isfinite(module.evaluation_results.metrics["nusc/NDS"])
