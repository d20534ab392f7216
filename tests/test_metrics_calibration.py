"""TrajectoryCalibration: samples from the predicted Laplace are calibrated; too-small scales are over-confident."""

from __future__ import annotations

import math

import pytest
import torch

from lfplatform.geometry.boxes import rotation_2d
from lfplatform.metrics import MetricInputError, TrajectoryCalibration, laplace_cdf

STEPS = 4
PER_FRAME = 36
FRAMES = 40


def laplace_frames(scale_factor: float, seed: int = 0, invalid_last_step: bool = False):
    """Frames of objects on a 20 m grid whose ground-truth trajectories are drawn from the predicted Laplace.

    The predicted scale is the true one times ``scale_factor`` (1 = calibrated). Scales are anisotropic
    (along-track 1.5 m * (k + 1), cross-track 0.2 m * (k + 1)) and yaws random, so a wrong track-frame rotation
    shows up as miscalibration.
    """
    generator = torch.Generator().manual_seed(seed)
    side = int(math.sqrt(PER_FRAME))
    grid = torch.stack(torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij"), -1).reshape(-1, 2)
    centres = grid.float() * 20.0 - 50.0
    preds, targets = [], []
    for _ in range(FRAMES):
        yaw0 = (torch.rand(PER_FRAME, generator=generator) * 2 - 1) * math.pi
        yaw = yaw0.unsqueeze(1) + 0.1 * torch.arange(STEPS).float()
        velocity = torch.stack([torch.cos(yaw0), torch.sin(yaw0)], -1) * 5.0
        pred_trajectory = centres.unsqueeze(1) + velocity.unsqueeze(1) * 0.5 * torch.arange(STEPS).float().view(1, -1, 1)
        step_scale = (torch.arange(STEPS).float() + 1.0).view(1, STEPS, 1)
        true_scale = torch.tensor([1.5, 0.2]).view(1, 1, 2) * step_scale
        true_scale = true_scale.expand(PER_FRAME, STEPS, 2)
        uniform = torch.rand(PER_FRAME, STEPS, 2, generator=generator) - 0.5
        local = -true_scale * torch.sign(uniform) * torch.log1p(-2 * uniform.abs())  # Laplace(0, b) samples
        gt_trajectory = pred_trajectory + torch.einsum("nsij,nsj->nsi", rotation_2d(yaw), local)
        gt_trajectory[:, 0] = pred_trajectory[:, 0]  # identical boxes now, so every pair matches
        boxes = torch.cat([centres, torch.tensor([[4.0, 2.0]]).expand(PER_FRAME, 2), yaw0.unsqueeze(1)], 1)
        valid = torch.ones(PER_FRAME, STEPS, dtype=torch.bool)
        if invalid_last_step:
            valid[::2, -1] = False
        preds.append({"boxes": boxes, "scores": torch.rand(PER_FRAME, generator=generator),
                      "labels": torch.ones(PER_FRAME, dtype=torch.int64), "trajectory": pred_trajectory,
                      "yaw": yaw, "scale": true_scale * scale_factor})
        # The ground-truth box is the predicted one translated by the Laplace sample (same yaw, same size), so
        # every corner has the centre's error and corners and centres give the same calibration.
        targets.append({"boxes": boxes, "labels": torch.ones(PER_FRAME, dtype=torch.int64),
                        "trajectory": gt_trajectory, "valid": valid, "yaw": yaw})
    return preds, targets


def test_laplace_cdf_reference_values():
    scale = torch.tensor(2.0)
    assert laplace_cdf(torch.tensor(0.0), scale).item() == pytest.approx(0.5)
    assert laplace_cdf(torch.tensor(2.0), scale).item() == pytest.approx(1 - 0.5 / math.e)
    assert laplace_cdf(torch.tensor(-2.0), scale).item() == pytest.approx(0.5 / math.e)


def test_samples_from_predicted_laplace_lie_on_diagonal():
    preds, targets = laplace_frames(1.0)
    metric = TrajectoryCalibration(time_steps=STEPS, num_bins=10)
    for start in range(0, FRAMES, 8):
        metric.update(preds[start : start + 8], targets[start : start + 8])
    result = metric.compute()
    samples = FRAMES * PER_FRAME
    assert result["expected"].shape == (10,) and result["observed"].shape == (2, STEPS, 10)
    assert result["num_samples"].tolist() == [4 * samples] * STEPS  # four corners per box
    assert torch.allclose(result["expected"], torch.linspace(0.05, 0.95, 10, dtype=torch.float64))
    # Step 0 has zero error: every CDF value is exactly 0.5.
    assert result["observed"][:, 0].tolist() == [[0.0] * 5 + [1.0] * 5] * 2
    future = result["observed"][:, 1:]
    sampling_sd = math.sqrt(0.25 / samples)
    assert (future - result["expected"]).abs().max().item() < 5 * sampling_sd
    for axis in ("along", "cross"):
        for step in range(1, STEPS):
            assert result[f"miscalibration/{axis}/t{step}"].item() < 2.5 * sampling_sd


def test_too_small_scale_is_over_confident():
    preds, targets = laplace_frames(0.25)
    metric = TrajectoryCalibration(time_steps=STEPS, num_bins=10)
    metric.update(preds, targets)
    result = metric.compute()
    future = result["observed"][:, 1:]
    expected = result["expected"]
    # Values pile up at the tails: more than expected below low levels, fewer than expected below high levels.
    low, high = expected < 0.3, expected > 0.7
    assert (future[..., low] > expected[low] + 0.1).all()
    assert (future[..., high] < expected[high] - 0.1).all()
    assert result["miscalibration/along/t3"].item() > 0.15
    calibrated = TrajectoryCalibration(time_steps=STEPS, num_bins=10)
    calibrated.update(*laplace_frames(1.0))
    reference = calibrated.compute()
    # Step 0 has zero error in both (a step function), so the overall score differs through the future steps.
    assert result["miscalibration"].item() > reference["miscalibration"].item() + 0.1
    assert reference["miscalibration"].item() == pytest.approx(
        (reference["observed"] - reference["expected"]).abs().mean().item()
    )


def test_invalid_steps_and_unmatched_detections_are_excluded():
    preds, targets = laplace_frames(1.0, seed=3, invalid_last_step=True)
    preds[0] = {**preds[0], "boxes": preds[0]["boxes"] + torch.tensor([5.0, 0, 0, 0, 0])}  # frame 0: no matches
    metric = TrajectoryCalibration(time_steps=STEPS)
    metric.update(preds, targets)
    result = metric.compute()
    matched = 4 * (FRAMES - 1) * PER_FRAME  # four corners per box
    assert result["num_samples"].tolist() == [matched] * (STEPS - 1) + [matched // 2]


def test_no_samples_gives_nan_and_bad_shapes_error():
    metric = TrajectoryCalibration(time_steps=STEPS)
    metric.update([], [])
    result = metric.compute()
    assert torch.isnan(result["observed"]).all() and math.isnan(result["miscalibration"].item())
    preds, targets = laplace_frames(1.0)
    with pytest.raises(MetricInputError, match="time_steps=5"):
        TrajectoryCalibration(time_steps=5).update(preds[:1], targets[:1])
    with pytest.raises(MetricInputError, match="positive Laplace scales"):
        metric.update([{**preds[0], "scale": -preds[0]["scale"]}], targets[:1])
    with pytest.raises(MetricInputError, match="lacks 'yaw'"):
        metric.update([{k: v for k, v in preds[0].items() if k != "yaw"}], targets[:1])


def test_corners_and_centres_agree_for_translated_boxes():
    preds, targets = laplace_frames(1.0, seed=3)
    corners, centres = TrajectoryCalibration(time_steps=STEPS), TrajectoryCalibration(time_steps=STEPS, points="centres")
    corners.update(preds, targets)
    centres.update(preds, targets)
    a, b = corners.compute(), centres.compute()
    assert torch.allclose(a["observed"], b["observed"], atol=1e-6, equal_nan=True)
    assert a["num_samples"].tolist() == [4 * n for n in b["num_samples"].tolist()]


def test_corner_calibration_pairs_corners_modulo_a_half_turn():
    """A ground truth that is the predicted box turned by 180 deg is the same box: zero corner error, CDF 0.5."""
    preds, targets = laplace_frames(1.0, seed=4)
    for pred, target in zip(preds, targets):
        target["trajectory"] = pred["trajectory"].clone()
        target["yaw"] = pred["yaw"] + math.pi
    metric = TrajectoryCalibration(time_steps=STEPS, num_bins=10)
    metric.update(preds, targets)
    observed = metric.compute()["observed"]
    assert observed.tolist() == [[[0.0] * 5 + [1.0] * 5] * STEPS] * 2


def test_corner_errors_from_a_wrong_size_are_seen_only_by_corners():
    """A box 1 m too long moves the front and back corners along-track; the centre does not see it."""
    preds, targets = laplace_frames(1.0, seed=5)
    for pred, target in zip(preds, targets):
        target["trajectory"] = pred["trajectory"].clone()
        target["boxes"] = target["boxes"].clone()
        target["boxes"][:, 2] += 1.0
    corners, centres = TrajectoryCalibration(time_steps=STEPS, num_bins=10), TrajectoryCalibration(
        time_steps=STEPS, num_bins=10, points="centres")
    corners.update(preds, targets)
    centres.update(preds, targets)
    assert centres.compute()["miscalibration/along/t1"].item() == pytest.approx(0.25)  # all CDF values exactly 0.5
    along = corners.compute()["observed"][0, 1]
    # half the corners err by +0.5 m, half by -0.5 m, with b = 3 m at step 1: CDF 0.5 -/+ 0.5 (1 - exp(-1/6))
    low = 0.5 - 0.5 * (1 - math.exp(-0.5 / 3.0))
    expected = torch.tensor([(0.5 if level >= low else 0.0) + (0.5 if level >= 1 - low else 0.0)
                             for level in (torch.arange(10) + 0.5).div(10).tolist()], dtype=torch.float64)
    assert torch.allclose(along, expected)
