"""Dashboard figures: RGB uint8 images whose content follows the inputs, and the logger plumbing."""

from __future__ import annotations

from types import SimpleNamespace

import lightning as L
import numpy as np
import pytest
import torch
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from lfplatform.data.batch import Batch
from lfplatform.data.structures import CLASS_NAMES
from lfplatform.evaluation import CLASS_RGB, class_colors
from lfplatform.evaluation.dashboard_figures import DashboardFigures
from lfplatform.evaluation.figures import (
    FigureInputError,
    bev_figure,
    calibration_figure,
    log_calibration_figure,
    log_validation_figures,
    range_image_figure,
    send_image,
)
from lfplatform.metrics import TrajectoryCalibration
from lfplatform.model.outputs import HeadOutput
from lfplatform.training.module import EvaluationResults

CLASSES = ("background", "vehicle", "pedestrian")
HEIGHT, WIDTH, STEPS = 8, 96, 4


def colour_pixels(image: np.ndarray, name: str, tolerance: int = 6) -> int:
    """How many pixels show the class colour of ``name`` exactly (within a few levels)."""
    rgb = np.round(np.asarray(CLASS_RGB[name]) * 255).astype(int)
    return int((np.abs(image.astype(int) - rgb).max(axis=-1) <= tolerance).sum())


def assert_image(image: np.ndarray) -> None:
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    assert image.shape[0] > 100 and image.shape[1] > 100
    assert image.std() > 5 and len(np.unique(image.reshape(-1, 3), axis=0)) > 20


def objects(count: int, label: int, steps: int = STEPS, offset: float = 0.0) -> dict[str, torch.Tensor]:
    start = torch.tensor([[8.0 + offset, 4.0]]) + torch.arange(count).float().unsqueeze(1) * torch.tensor([0.0, 6.0])
    velocity = torch.tensor([2.0, 0.5])
    trajectory = start.unsqueeze(1) + velocity * torch.arange(steps).float().view(1, -1, 1)
    growth = 0.3 * (1.0 + torch.arange(steps).float()).view(1, -1, 1)
    return {
        "boxes": torch.cat([start, torch.tensor([[4.5, 1.9, 0.24]]).expand(count, 3)], dim=1),
        "scores": torch.linspace(0.9, 0.5, count),
        "labels": torch.full((count,), label, dtype=torch.int64),
        "trajectory": trajectory,
        "yaw": torch.full((count, steps), 0.24),
        "scale": growth * torch.tensor([1.0, 0.5]).expand(count, steps, 2),
        "valid": torch.ones(count, steps, dtype=torch.bool),
    }


def test_class_colors_fixed_for_known_names_and_distinct_for_unknown():
    colors = class_colors(("vehicle", "truck", "bus", "truck"))
    assert np.allclose(colors[0], CLASS_RGB["vehicle"])
    assert not np.allclose(colors[1], colors[2]) and np.allclose(colors[1], colors[3])


def test_range_image_figure_draws_the_predicted_and_ground_truth_class_maps():
    images = torch.rand(3, HEIGHT, WIDTH, generator=torch.Generator().manual_seed(0))
    images[2] = 1.0
    vehicle_everywhere = torch.zeros(len(CLASSES), HEIGHT, WIDTH)
    vehicle_everywhere[1] = 1.0
    only_vehicle = range_image_figure(images, ("range", "intensity", "valid"), vehicle_everywhere, CLASSES)
    assert_image(only_vehicle)
    assert colour_pixels(only_vehicle, "vehicle") > 5000
    assert colour_pixels(only_vehicle, "pedestrian") == 0

    gt = torch.full((HEIGHT, WIDTH), 2)
    with_truth = range_image_figure(images, ("range", "intensity", "valid"), vehicle_everywhere, CLASSES, gt)
    assert with_truth.shape[0] > only_vehicle.shape[0]  # one more row
    assert colour_pixels(with_truth, "pedestrian") > 5000


def test_range_image_figure_blacks_out_empty_pixels():
    images = torch.rand(2, HEIGHT, WIDTH)
    probs = torch.zeros(len(CLASSES), HEIGHT, WIDTH)
    probs[1] = 1.0
    all_full = range_image_figure(images, ("range", "intensity"), probs, CLASSES)
    none_valid = range_image_figure(images, ("range", "intensity"), probs, CLASSES, valid=torch.zeros(HEIGHT, WIDTH, dtype=torch.bool))
    assert colour_pixels(all_full, "vehicle") > 5000
    assert colour_pixels(none_valid, "vehicle") == 0


def test_range_image_figure_rejects_mismatched_inputs():
    images = torch.rand(3, HEIGHT, WIDTH)
    probs = torch.rand(len(CLASSES), HEIGHT, WIDTH)
    with pytest.raises(FigureInputError, match="channel_names"):
        range_image_figure(images, ("range", "intensity"), probs, CLASSES)
    with pytest.raises(FigureInputError, match="class_probs must be"):
        range_image_figure(images, ("range", "intensity", "valid"), probs[:2], CLASSES)
    with pytest.raises(FigureInputError, match="gt_cls values"):
        range_image_figure(images, ("range", "intensity", "valid"), probs, CLASSES, torch.full((HEIGHT, WIDTH), 7))


def test_bev_figure_draws_boxes_forecasts_and_uncertainty_in_class_colours():
    points = torch.randn(2000, 2, generator=torch.Generator().manual_seed(1)) * 12
    empty = bev_figure(points, None, None, CLASSES)
    assert_image(empty)
    assert colour_pixels(empty, "vehicle") == 0 and colour_pixels(empty, "pedestrian") == 0

    pred = objects(3, label=1)
    gt = objects(2, label=2, offset=-20.0)
    gt["valid"][1, 2:] = False
    drawn = bev_figure(points, gt, pred, CLASSES)
    assert_image(drawn)
    assert colour_pixels(drawn, "vehicle") > 100
    assert colour_pixels(drawn, "pedestrian") > 50


def test_bev_figure_min_score_hides_low_scoring_predictions_and_checks_shapes():
    points = torch.zeros(0, 2)
    pred = objects(2, label=1)
    pred["scores"] = torch.tensor([0.2, 0.1])
    hidden = bev_figure(points, None, pred, CLASSES, extent=(-30.0, 30.0, -30.0, 30.0), min_score=0.5)
    shown = bev_figure(points, None, pred, CLASSES, extent=(-30.0, 30.0, -30.0, 30.0))
    assert colour_pixels(hidden, "vehicle") == 0 < colour_pixels(shown, "vehicle")
    bad = objects(2, label=1)
    bad["scale"] = bad["scale"][:, :2]
    with pytest.raises(FigureInputError, match="scale must be"):
        bev_figure(points, None, bad, CLASSES)
    with pytest.raises(FigureInputError, match="labels must be class indices"):
        bev_figure(points, objects(1, label=5), None, CLASSES)
    with pytest.raises(FigureInputError, match="extent"):
        bev_figure(points, None, None, CLASSES, extent=(10.0, -10.0, -5.0, 5.0))


def calibration_results() -> dict[str, torch.Tensor]:
    """TrajectoryCalibration.compute() of matched detections whose errors come from the predicted Laplace."""
    generator = torch.Generator().manual_seed(3)
    metric = TrajectoryCalibration(time_steps=STEPS, num_bins=10, classes=("vehicle",))
    pred = objects(20, label=1)
    pred["boxes"][:, 1] = torch.arange(20).float() * 8.0
    pred["trajectory"] = pred["trajectory"] + pred["boxes"][:, None, :2] - pred["trajectory"][:, :1]
    uniform = torch.rand(20, STEPS, 2, generator=generator) - 0.5
    noise = -torch.sign(uniform) * torch.log1p(-2 * uniform.abs()) * pred["scale"]  # Laplace(0, scale) samples
    noise[:, 0] = 0.0
    target = {"boxes": pred["boxes"], "labels": pred["labels"], "trajectory": pred["trajectory"] + noise,
              "valid": torch.ones(20, STEPS, dtype=torch.bool), "yaw": pred["yaw"]}
    metric.update([pred], [target])
    return metric.compute()


def test_calibration_figure_from_metric_output_and_without_samples():
    results = calibration_results()
    assert_image(calibration_figure(results, time_step=0.5))
    empty = {"expected": results["expected"], "observed": torch.full_like(results["observed"], float("nan"))}
    assert_image(calibration_figure(empty))
    with pytest.raises(FigureInputError, match="observed must be"):
        calibration_figure({"expected": results["expected"], "observed": results["observed"][0]})
    with pytest.raises(FigureInputError, match="must hold 'expected'"):
        calibration_figure({"observed": results["observed"]})


class ImageRecorder:
    """A logger with WandbLogger's image interface."""

    def __init__(self) -> None:
        self.images: list[tuple[str, np.ndarray, int, list | None]] = []
        self.metrics: list[tuple[str, object, int | None]] = []

    def log_image(self, key, images, step=None, **kwargs):
        captions = kwargs.get("caption", [None] * len(images))
        assert len(captions) == len(images)  # WandbLogger wants one entry per image in every kwarg list
        self.images.extend((key, image, step, caption) for image, caption in zip(images, captions))

    def log_metrics(self, metrics, step=None):
        self.metrics.extend((key, value, step) for key, value in metrics.items())


def validation_inputs():
    generator = torch.Generator().manual_seed(5)
    batch_size, sweeps = 2, 2
    images = torch.rand(batch_size, sweeps, 3, HEIGHT, WIDTH, generator=generator)
    valid = torch.rand(batch_size, sweeps, HEIGHT, WIDTH, generator=generator) > 0.2
    images[:, :, 2] = valid.float()
    xyz = torch.randn(batch_size, sweeps, HEIGHT, WIDTH, 3, generator=generator) * 15
    cls = torch.randint(0, len(CLASS_NAMES), (batch_size, HEIGHT, WIDTH), generator=generator)
    batch = Batch(
        images=images, xyz=xyz, valid=valid, sweep_to_current=torch.eye(4).expand(batch_size, sweeps, 4, 4),
        cls=cls, obj_index=torch.full((batch_size, HEIGHT, WIDTH), -1), boxes=torch.zeros(batch_size, 1, STEPS, 5),
        box_valid=torch.zeros(batch_size, 1, STEPS, dtype=torch.bool), box_class=torch.zeros(batch_size, 1, dtype=torch.int64),
        frame_id=["scene:3", "scene:4"],
    )
    head = HeadOutput(
        logits=torch.randn(batch_size, len(CLASSES), HEIGHT, WIDTH, generator=generator),
        log_dims=torch.zeros(batch_size, 2, HEIGHT, WIDTH),
        displacement=torch.zeros(batch_size, STEPS, 2, HEIGHT, WIDTH),
        rotation=torch.zeros(batch_size, STEPS, 2, HEIGHT, WIDTH),
        log_scale=torch.zeros(batch_size, STEPS, 2, HEIGHT, WIDTH),
    )
    detections = [objects(2, label=1), objects(0, label=1)]
    targets = [objects(1, label=2, offset=-15.0), objects(0, label=1)]
    return batch, head, detections, targets


def fake_module(loggers, rank: int = 0):
    # class_lookup maps the global ids (background, vehicle, pedestrian, bicycle) to the head's classes.
    return SimpleNamespace(loggers=loggers, classes=CLASSES, class_lookup=torch.tensor([0, 1, 2, 0]),
                           global_step=7, global_rank=rank, future_interval=0.5)


def test_log_validation_figures_reach_tensorboard_and_wandb_style_loggers_and_skip_csv(tmp_path):
    tensorboard = TensorBoardLogger(tmp_path / "tb", name="run")
    csv = CSVLogger(tmp_path / "csv", name="run")
    recorder = ImageRecorder()
    log_validation_figures(fake_module([csv, tensorboard, recorder]), *validation_inputs())
    tensorboard.experiment.flush()

    events = EventAccumulator(tensorboard.log_dir, size_guidance={"images": 0})
    events.Reload()
    assert sorted(events.Tags()["images"]) == ["val/bev", "val/range_image"]
    for key, shape in ((key, image.shape) for key, image, _, _ in recorder.images):
        (event,) = events.Images(key)
        assert event.step == 7 and (event.height, event.width) == shape[:2]
    assert [(key, step, caption) for key, _, step, caption in recorder.images] == [
        ("val/range_image", 7, "scene:3"), ("val/bev", 7, "scene:3"),
    ]
    for _, image, _, _ in recorder.images:
        assert_image(image)
    assert not list((tmp_path / "csv").rglob("*.png"))


def test_log_validation_figures_only_on_rank_zero_and_stage_prefix():
    recorder = ImageRecorder()
    log_validation_figures(fake_module([recorder], rank=1), *validation_inputs())
    assert recorder.images == []
    log_validation_figures(fake_module([recorder]), *validation_inputs(), stage="test")
    assert [key for key, *_ in recorder.images] == ["test/range_image", "test/bev"]


def test_log_calibration_figure_and_send_image_count(tmp_path):
    recorder = ImageRecorder()
    log_calibration_figure(fake_module([recorder, CSVLogger(tmp_path, name="run")]), calibration_results())
    ((key, image, step, _),) = recorder.images
    assert key == "val/calibration" and step == 7
    assert_image(image)
    assert send_image([CSVLogger(tmp_path, name="run")], "val/x", image, 0) == 0


class FigureSource(L.LightningModule):
    """Evaluates like LaserFlowModule: each step returns the figure inputs, each epoch sets evaluation_results."""

    def __init__(self, loggers) -> None:
        super().__init__()
        self.fake = fake_module(loggers)
        self.classes, self.class_lookup, self.future_interval = self.fake.classes, self.fake.class_lookup, 0.5
        self.evaluation_results = None
        self.steps = 0

    @property
    def loggers(self):
        return self.fake.loggers

    def _step(self) -> dict:
        self.steps += 1
        _, head, detections, targets = validation_inputs()
        return {"head_output": head, "detections": detections, "targets": targets}

    def validation_step(self, batch, batch_idx):
        return self._step()

    def test_step(self, batch, batch_idx):
        return self._step()

    def on_validation_epoch_end(self):
        self.evaluation_results = EvaluationResults("val", self.global_step, {}, calibration_results())

    def on_test_epoch_end(self):
        self.evaluation_results = EvaluationResults("test", self.global_step, {}, calibration_results())


@pytest.mark.parametrize("batches", [0, 2])
def test_dashboard_figures_callback_sends_the_first_batches_and_the_calibration_of_each_epoch(tmp_path, batches):
    recorder = ImageRecorder()
    module = FigureSource([recorder])
    trainer = L.Trainer(logger=False, callbacks=[DashboardFigures(batches)], limit_val_batches=3, limit_test_batches=3,
                        enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path)
    loader = torch.utils.data.DataLoader(range(4), collate_fn=lambda _: validation_inputs()[0])
    trainer.validate(module, loader, verbose=False)
    trainer.test(module, loader, verbose=False)
    assert module.steps == 6
    expected = ["val/range_image", "val/bev"] * batches + ["val/calibration"] if batches else []
    expected += (["test/range_image", "test/bev"] * batches + ["test/calibration"]) if batches else []
    assert [key for key, *_ in recorder.images] == expected
    assert [key for key, *_ in recorder.metrics] == (["val/frame_3d", "test/frame_3d"] if batches else [])


def test_dashboard_figures_rejects_a_bad_count():
    with pytest.raises(ValueError, match="evaluation.log_images"):
        DashboardFigures(-1)
