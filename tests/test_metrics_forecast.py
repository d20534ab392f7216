"""ForecastL2AtRecall on constructed cases with known answers."""

from __future__ import annotations

import math

import pytest
import torch

from lfplatform.metrics import ForecastL2AtRecall, MetricInputError, l2_at_recall

STEPS = 7  # 0.0 .. 3.0 s at 0.5 s


def straight_tracks(count: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground truth: boxes (count, 5) 15 m apart, trajectories (count, STEPS, 2) moving +x at 2 m/s."""
    centres = torch.stack([torch.arange(count, dtype=torch.float32) * 15.0 - 30.0, torch.zeros(count)], 1)
    boxes = torch.cat([centres, torch.tensor([[4.0, 2.0, 0.0]]).expand(count, 3)], 1)
    times = torch.arange(STEPS, dtype=torch.float32) * 0.5
    trajectory = centres.unsqueeze(1) + torch.stack([2.0 * times, torch.zeros(STEPS)], -1)
    return boxes, trajectory


def constructed_case():
    """5 ground truths, detections on the first four with known errors, plus one false positive.

    Detection i (scores 0.9, 0.8, 0.7, 0.6) predicts GT i offset sideways by (i + 1) * 0.1 m * step index, so its
    L2 at step k is (i + 1) * 0.1 * k. The false positive (score 0.85) lies far from every object.
    """
    gt_boxes, gt_trajectory = straight_tracks(5)
    offsets = (torch.arange(4, dtype=torch.float32) + 1.0).view(4, 1, 1) * 0.1
    ramp = torch.arange(STEPS, dtype=torch.float32).view(1, STEPS, 1)
    pred_trajectory = gt_trajectory[:4] + torch.cat([torch.zeros(4, STEPS, 1), offsets * ramp], -1)
    fp_box = torch.tensor([[0.0, 40.0, 4.0, 2.0, 0.0]])
    fp_trajectory = fp_box[:, :2].unsqueeze(1).expand(1, STEPS, 2)
    pred = {
        "boxes": torch.cat([gt_boxes[:4], fp_box]),
        "scores": torch.tensor([0.9, 0.8, 0.7, 0.6, 0.85]),
        "labels": torch.ones(5, dtype=torch.int64),
        "trajectory": torch.cat([pred_trajectory, fp_trajectory]),
    }
    target = {
        "boxes": gt_boxes,
        "labels": torch.ones(5, dtype=torch.int64),
        "trajectory": gt_trajectory,
        "valid": torch.ones(5, STEPS, dtype=torch.bool),
    }
    return pred, target


def test_threshold_choice_and_errors_at_recall():
    pred, target = constructed_case()
    metric = ForecastL2AtRecall(recall=0.6)
    metric.update([pred], [target])
    result = metric.compute()
    # Recall 3/5 is first reached at the third true positive (score 0.7); the FP at 0.85 is above but not a TP.
    assert result["vehicle/score_threshold"].item() == pytest.approx(0.7)
    assert result["vehicle/recall"].item() == pytest.approx(0.6)
    assert result["vehicle/l2@0.0s"].item() == pytest.approx(0.0, abs=1e-6)
    assert result["vehicle/l2@1.0s"].item() == pytest.approx((0.1 + 0.2 + 0.3) / 3 * 2, abs=1e-5)
    assert result["vehicle/l2@3.0s"].item() == pytest.approx((0.1 + 0.2 + 0.3) / 3 * 6, abs=1e-5)


def test_recall_never_reached_uses_all_detections():
    pred, target = constructed_case()
    metric = ForecastL2AtRecall()  # vehicle default 0.8 = 4 of 5: reached at the last TP
    metric.update([pred], [target])
    assert metric.compute()["vehicle/score_threshold"].item() == pytest.approx(0.6)
    strict = ForecastL2AtRecall(recall=1.0)
    strict.update([pred], [target])
    result = strict.compute()
    assert result["vehicle/recall"].item() == pytest.approx(0.8)
    assert result["vehicle/score_threshold"].item() == pytest.approx(0.6)
    assert result["vehicle/l2@3.0s"].item() == pytest.approx((0.1 + 0.2 + 0.3 + 0.4) / 4 * 6, abs=1e-5)


def test_invalid_ground_truth_steps_are_skipped():
    pred, target = constructed_case()
    target["valid"][2, 6] = False  # third object unobserved at 3.0 s
    target["valid"][0, 2] = False
    metric = ForecastL2AtRecall(recall=0.6)
    metric.update([pred], [target])
    result = metric.compute()
    assert result["vehicle/l2@3.0s"].item() == pytest.approx((0.1 + 0.2) / 2 * 6, abs=1e-5)
    assert result["vehicle/l2@1.0s"].item() == pytest.approx((0.2 + 0.3) / 2 * 2, abs=1e-5)
    target["valid"][:, 6] = False
    metric.reset()
    metric.update([pred], [target])
    assert math.isnan(metric.compute()["vehicle/l2@3.0s"].item())


def test_ties_at_the_threshold_are_all_kept():
    errors = torch.tensor([[1.0], [3.0], [5.0]])
    mean, recall, threshold = l2_at_recall(
        torch.tensor([0.9, 0.5, 0.5]), torch.tensor([1, 1, 1]), errors, torch.ones(3, 1), 4, 0.5
    )
    assert threshold.item() == pytest.approx(0.5)
    assert recall.item() == pytest.approx(0.75)
    assert mean.item() == pytest.approx(3.0)


def test_frames_split_over_updates_and_missing_classes():
    pred, target = constructed_case()
    single = ForecastL2AtRecall(recall=0.6, classes=("vehicle", "pedestrian"))
    single.update([pred], [target])
    split = ForecastL2AtRecall(recall=0.6, classes=("vehicle", "pedestrian"))
    for index in range(5):
        keep_pred = torch.tensor([index < 4 and i == index or (index == 4 and i == 4) for i in range(5)])
        split.update(
            [{k: v[keep_pred] for k, v in pred.items()}],
            [{k: v[index : index + 1] for k, v in target.items()}],
        )
    a, b = single.compute(), split.compute()
    per_time = ["l2@{}s", "l2@{}s/zero_motion"] + [
        f"{kind}@{{}}s/{subset}{suffix}" for subset in ("moving", "static")
        for kind, suffix in (("l2", ""), ("l2", "_zero_motion"), ("displacement", "_pred"), ("displacement", "_true"))
    ]  # fmt: skip
    per_time = [p.replace("l2@{}s/moving_zero_motion", "l2@{}s/zero_motion_moving")
                .replace("l2@{}s/static_zero_motion", "l2@{}s/zero_motion_static") for p in per_time]
    keys = [p.format(t) for p in per_time for t in (0.0, 1.0, 3.0)] + ["recall", "score_threshold"]
    keys += [f"box_error/{name}" for name in ("heading_deg", "length", "width")]
    assert set(a) == {f"{c}/{k}" for c in ("vehicle", "pedestrian") for k in keys}
    for key in a:
        assert torch.allclose(a[key], b[key], equal_nan=True), key
    assert math.isnan(a["pedestrian/recall"].item()) and math.isnan(a["pedestrian/l2@1.0s"].item())


def test_no_detections_and_roi():
    _, target = constructed_case()
    none = {"boxes": torch.zeros(0, 5), "scores": torch.zeros(0), "labels": torch.zeros(0, dtype=torch.int64),
            "trajectory": torch.zeros(0, STEPS, 2)}
    metric = ForecastL2AtRecall()
    metric.update([none], [target])
    result = metric.compute()
    assert result["vehicle/recall"].item() == 0.0 and math.isnan(result["vehicle/score_threshold"].item())
    pred, target = constructed_case()
    # A 40 m wide square RoI keeps the objects at x = -15, 0, 15 (not -30, 30) and drops the FP at y = 40.
    roi_metric = ForecastL2AtRecall(recall=0.6, roi={"kind": "rectangle", "length": 40, "width": 40})
    roi_metric.update([pred], [target])
    result = roi_metric.compute()
    assert result["vehicle/recall"].item() == pytest.approx(2 / 3)
    assert result["vehicle/score_threshold"].item() == pytest.approx(0.7)
    assert result["vehicle/l2@3.0s"].item() == pytest.approx((0.2 + 0.3) / 2 * 6, abs=1e-5)


def test_bad_times_and_shapes():
    with pytest.raises(MetricInputError, match="multiple of time_step"):
        ForecastL2AtRecall(times=(0.7,))
    with pytest.raises(MetricInputError, match="recall"):
        ForecastL2AtRecall(recall=1.5)
    pred, target = constructed_case()
    metric = ForecastL2AtRecall()
    short = {**pred, "trajectory": pred["trajectory"][:, :4]}
    with pytest.raises(MetricInputError, match="T\\+1 >= 7"):
        metric.update([short], [target])
    with pytest.raises(MetricInputError, match="'valid'"):
        metric.update([pred], [{**target, "valid": target["valid"][:, :3]}])
    with pytest.raises(MetricInputError, match="lacks 'trajectory'"):
        metric.update([{k: v for k, v in pred.items() if k != "trajectory"}], [target])


def test_moving_and_static_subsets_and_zero_motion_reference():
    """GT 0 and 2 are parked, the others drive at 2 m/s; one operating point, split by the ground truth's motion."""
    pred, target = constructed_case()
    for row in (0, 2):
        target["trajectory"][row] = target["trajectory"][row, :1].expand(STEPS, 2)
        pred["trajectory"][row] = target["trajectory"][row] + torch.tensor([0.0, 0.3])
    metric = ForecastL2AtRecall(recall=0.8)  # 4 of 5: all four true positives
    metric.update([pred], [target])
    r = metric.compute()
    assert r["vehicle/l2@3.0s/static"].item() == pytest.approx(0.3, abs=1e-5)
    assert r["vehicle/l2@3.0s/moving"].item() == pytest.approx((0.2 + 0.4) / 2 * 6, abs=1e-5)
    assert r["vehicle/l2@3.0s"].item() == pytest.approx((0.3 + 0.3 + 1.2 + 2.4) / 4, abs=1e-5)
    # zero motion: the t = 0 prediction held still; a mover's GT is 6 m away at 3 s, a parked one's 0.3 m
    assert r["vehicle/l2@3.0s/zero_motion_moving"].item() == pytest.approx(6.0, abs=1e-5)
    assert r["vehicle/l2@3.0s/zero_motion_static"].item() == pytest.approx(0.3, abs=1e-5)
    assert r["vehicle/displacement@3.0s/moving_true"].item() == pytest.approx(6.0, abs=1e-5)
    assert r["vehicle/displacement@3.0s/static_true"].item() == pytest.approx(0.0, abs=1e-6)
    moving_pred = [math.hypot(6.0, (i + 1) * 0.1 * 6) for i in (1, 3)]
    assert r["vehicle/displacement@3.0s/moving_pred"].item() == pytest.approx(sum(moving_pred) / 2, abs=1e-5)
    assert r["vehicle/displacement@3.0s/static_pred"].item() == pytest.approx(0.0, abs=1e-6)


def test_difficulty_level_ignores_sparse_ground_truth():
    """With min_points, a GT below it is neither found nor missed, and a detection on it is no false positive."""
    pred, target = constructed_case()
    target["num_points"] = torch.tensor([50, 3, 50, 50, 2])  # GT 1 (detected, score 0.8) and GT 4 (missed) sparse
    level_1 = ForecastL2AtRecall(recall=1.0, min_points=6)
    level_1.update([pred], [target])
    r = level_1.compute()
    assert r["vehicle/recall"].item() == pytest.approx(1.0)  # 3 of the 3 LEVEL_1 objects
    assert r["vehicle/l2@3.0s"].item() == pytest.approx((0.1 + 0.3 + 0.4) / 3 * 6, abs=1e-5)
    with pytest.raises(MetricInputError, match="num_points"):
        ForecastL2AtRecall(min_points=6).update([pred], [{k: v for k, v in target.items() if k != "num_points"}])


def test_box_errors_of_the_matched_detections():
    """Heading error modulo a half turn and signed size errors, averaged over the true positives at the operating
    point only (the false positive and the detection below the threshold do not count)."""
    pred, target = constructed_case()
    boxes = pred["boxes"].clone()
    boxes[0, 4] = math.radians(10.0)
    boxes[1, 4] = math.pi - math.radians(20.0)  # a half turn from -20 degrees: 20 degrees off, not 160
    boxes[2, 4] = math.radians(5.0)
    boxes[0, 2] -= 0.4  # 3.6 m long instead of 4
    boxes[1, 3] += 0.2
    boxes[3, 4] = math.radians(30.0)  # score 0.6: below the threshold of recall 0.6
    boxes[4, 4] = 1.0  # the false positive
    metric = ForecastL2AtRecall(recall=0.6, iou_threshold=0.3)
    metric.update([{**pred, "boxes": boxes}], [target])
    r = metric.compute()
    assert r["vehicle/box_error/heading_deg"].item() == pytest.approx((10.0 + 20.0 + 5.0) / 3, abs=1e-3)
    assert r["vehicle/box_error/length"].item() == pytest.approx(-0.4 / 3, abs=1e-5)
    assert r["vehicle/box_error/width"].item() == pytest.approx(0.2 / 3, abs=1e-5)
    empty = ForecastL2AtRecall(recall=0.6)
    empty.update([{**pred, "boxes": pred["boxes"][:0], "scores": pred["scores"][:0], "labels": pred["labels"][:0],
                   "trajectory": pred["trajectory"][:0]}], [target])
    assert math.isnan(empty.compute()["vehicle/box_error/heading_deg"].item())
