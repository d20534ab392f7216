"""BEVAveragePrecision against an independent shapely reference, plus matching edge cases and RoIs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from lfplatform.metrics import (
    BEVAveragePrecision,
    MetricInputError,
    RegionOfInterest,
    RegionOfInterestError,
    average_precision,
    paper_table,
    results_to_json,
)


# ----------------------------------------------------------------------------------- independent reference
def shapely_polygon(box: np.ndarray) -> Polygon:
    x, y, length, width, yaw = box
    c, s = math.cos(yaw), math.sin(yaw)
    corners = []
    for dx, dy in ((0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5), (0.5, -0.5)):
        lx, ly = dx * length, dy * width
        corners.append((x + c * lx - s * ly, y + s * lx + c * ly))
    return Polygon(corners)


def shapely_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros((len(a), len(b)))
    for i, box_a in enumerate(a):
        pa = shapely_polygon(box_a)
        for j, box_b in enumerate(b):
            pb = shapely_polygon(box_b)
            inter = pa.intersection(pb).area
            out[i, j] = inter / (pa.area + pb.area - inter)
    return out


def reference_ap(frames, class_label: int, threshold: float, min_points: int | None = None) -> float:
    """Shapely IoU, greedy matching by descending score, VOC all-point AP; with ``min_points``, ground truths
    with fewer points are matched but ignored (a detection on one is dropped, they are not counted)."""
    records, num_gt = [], 0
    for pred, target in frames:
        pb, ps, pl = pred["boxes"].numpy(), pred["scores"].numpy(), pred["labels"].numpy()
        gb, gl = target["boxes"].numpy(), target["labels"].numpy()
        pb, ps = pb[pl == class_label], ps[pl == class_label]
        gb = gb[gl == class_label]
        ignored = np.zeros(len(gb), bool)
        if min_points is not None:
            ignored = target["num_points"].numpy()[gl == class_label] < min_points
        num_gt += int((~ignored).sum())
        iou = shapely_iou(pb, gb) if len(pb) and len(gb) else np.zeros((len(pb), len(gb)))
        taken = np.zeros(len(gb), bool)
        for i in np.argsort(-ps, kind="stable"):
            best, best_iou = -1, threshold
            for j in range(len(gb)):
                if not taken[j] and iou[i, j] >= best_iou and (best < 0 or iou[i, j] > iou[i, best]):
                    best, best_iou = j, iou[i, j]
            if best >= 0:
                taken[best] = True
            if best < 0 or not ignored[best]:
                records.append((ps[i], best >= 0))
    if num_gt == 0:
        return float("nan")
    records.sort(key=lambda r: -r[0])
    tp = np.cumsum([r[1] for r in records])
    fp = np.cumsum([not r[1] for r in records])
    rec = np.concatenate([[0.0], tp / num_gt, [1.0]])
    prec = np.concatenate([[0.0], tp / np.maximum(tp + fp, 1), [0.0]])
    for i in range(len(prec) - 2, -1, -1):
        prec[i] = max(prec[i], prec[i + 1])
    steps = np.where(rec[1:] != rec[:-1])[0]
    return float(np.sum((rec[steps + 1] - rec[steps]) * prec[steps + 1]))


# ------------------------------------------------------------------------------------------ generators
def random_frames(seed: int, num_frames: int = 6, labels=(1,)):
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(num_frames):
        m = int(rng.integers(0, 9))
        centres = rng.uniform(-40, 40, (m, 2))
        dims = np.stack([rng.uniform(3.5, 5.5, m), rng.uniform(1.6, 2.2, m)], 1)
        yaw = rng.uniform(-math.pi, math.pi, (m, 1))
        gt = np.concatenate([centres, dims, yaw], 1)
        gt_labels = rng.choice(labels, m)
        found = rng.uniform(size=m) < 0.8
        detected, det_labels = gt[found], gt_labels[found]
        jitter = np.concatenate(
            [rng.normal(0, 0.4, (len(detected), 2)), rng.normal(0, 0.3, (len(detected), 2)), rng.normal(0, 0.15, (len(detected), 1))], 1
        )
        noisy = detected + jitter
        noisy[:, 2:4] = np.abs(noisy[:, 2:4]) + 0.5
        duplicates = noisy[rng.uniform(size=len(noisy)) < 0.3] + rng.normal(0, 0.2, 5)
        duplicates[:, 2:4] = np.abs(duplicates[:, 2:4]) + 0.5
        k = int(rng.integers(0, 4))
        false = np.concatenate([rng.uniform(-40, 40, (k, 2)), rng.uniform(1.5, 5, (k, 2)), rng.uniform(-3, 3, (k, 1))], 1)
        boxes = np.concatenate([noisy, duplicates, false], 0)
        pred_labels = np.concatenate(
            [det_labels, rng.choice(labels, len(duplicates)), rng.choice(labels, k)]
        ).astype(np.int64)
        scores = rng.uniform(size=len(boxes))
        frames.append(
            (
                {"boxes": torch.tensor(boxes, dtype=torch.float32), "scores": torch.tensor(scores, dtype=torch.float32),
                 "labels": torch.tensor(pred_labels)},
                {"boxes": torch.tensor(gt, dtype=torch.float32), "labels": torch.tensor(gt_labels, dtype=torch.int64)},
            )
        )
    return frames


def run_metric(metric, frames, batch: int = 2):
    for start in range(0, len(frames), batch):
        chunk = frames[start : start + batch]
        metric.update([p for p, _ in chunk], [t for _, t in chunk])
    return metric.compute()


def empty_pred():
    return {"boxes": torch.zeros(0, 5), "scores": torch.zeros(0), "labels": torch.zeros(0, dtype=torch.int64)}


def empty_target():
    return {"boxes": torch.zeros(0, 5), "labels": torch.zeros(0, dtype=torch.int64)}


# ------------------------------------------------------------------------------------------------ tests
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_shapely_reference_single_class(seed):
    frames = random_frames(seed)
    result = run_metric(BEVAveragePrecision(iou_threshold=0.5), frames)
    expected = reference_ap([(p, t) for p, t in frames], 1, 0.5)
    assert result["AP/vehicle"].item() == pytest.approx(expected, abs=1e-9)
    assert 0.0 < expected < 1.0


@pytest.mark.parametrize("seed", [0, 1])
def test_difficulty_level_matches_reference_with_ignored_ground_truth(seed):
    frames = random_frames(seed + 10, num_frames=10)
    rng = np.random.default_rng(seed)
    for _, target in frames:
        target["num_points"] = torch.tensor(rng.integers(1, 12, target["boxes"].shape[0]), dtype=torch.int64)
    level_1 = run_metric(BEVAveragePrecision(iou_threshold=0.5, min_points=6), frames)["AP/vehicle"].item()
    level_2 = run_metric(BEVAveragePrecision(iou_threshold=0.5, min_points=1), frames)["AP/vehicle"].item()
    assert level_1 == pytest.approx(reference_ap(frames, 1, 0.5, min_points=6), abs=1e-9)
    assert level_2 == pytest.approx(reference_ap(frames, 1, 0.5), abs=1e-9)
    assert level_1 != pytest.approx(level_2)


def test_matches_shapely_reference_multiclass_default_thresholds():
    frames = random_frames(7, num_frames=8, labels=(1, 2, 3))
    metric = BEVAveragePrecision(classes=("vehicle", "pedestrian", "bicycle"))
    result = run_metric(metric, frames, batch=3)
    for name, label, threshold in (("vehicle", 1, 0.7), ("pedestrian", 2, 0.5), ("bicycle", 3, 0.5)):
        assert result[f"AP/{name}"].item() == pytest.approx(reference_ap(frames, label, threshold), abs=1e-9), name


def test_perfect_predictions_give_one_and_score_order_does_not_matter():
    frames = random_frames(3)
    perfect = [
        ({"boxes": t["boxes"].clone(), "scores": torch.rand(len(t["boxes"])), "labels": t["labels"].clone()}, t)
        for _, t in frames
    ]
    assert run_metric(BEVAveragePrecision(), perfect)["AP/vehicle"].item() == pytest.approx(1.0)
    # Shuffling detections within frames and frames within the run leaves AP unchanged.
    frames = random_frames(4)
    base = run_metric(BEVAveragePrecision(iou_threshold=0.5), frames)["AP/vehicle"]
    shuffled = []
    for pred, target in reversed(frames):
        order = torch.randperm(len(pred["scores"]))
        shuffled.append(({k: v[order] for k, v in pred.items()}, target))
    assert run_metric(BEVAveragePrecision(iou_threshold=0.5), shuffled)["AP/vehicle"] == pytest.approx(base.item(), abs=1e-12)


def test_shuffled_scores_lower_ap_like_reference():
    frames = random_frames(5)
    generator = torch.Generator().manual_seed(0)
    scrambled = [({**p, "scores": torch.rand(len(p["scores"]), generator=generator)}, t) for p, t in frames]
    value = run_metric(BEVAveragePrecision(iou_threshold=0.5), scrambled)["AP/vehicle"].item()
    assert value == pytest.approx(reference_ap(scrambled, 1, 0.5), abs=1e-9)


def test_duplicate_detection_is_false_positive():
    gt = torch.tensor([[0.0, 0.0, 4.0, 2.0, 0.0], [20.0, 5.0, 4.0, 2.0, 1.0]])
    pred = {
        "boxes": torch.stack([gt[0], gt[0], gt[1]]),
        "scores": torch.tensor([0.9, 0.8, 0.7]),
        "labels": torch.tensor([1, 1, 1]),
    }
    metric = BEVAveragePrecision()
    metric.update([pred], [{"boxes": gt, "labels": torch.tensor([1, 1])}])
    assert metric.det_tp[0].tolist() == [1, 0, 1]
    # PR points (1, 1/2), (1/2, 1/2), (2/3, 1): AP = 1/2 * 1 + 1/2 * 2/3.
    assert metric.compute()["AP/vehicle"].item() == pytest.approx(0.5 + 1.0 / 3.0)


def test_greedy_prefers_highest_iou_unmatched_gt():
    gt = torch.tensor([[0.0, 0.0, 4.0, 2.0, 0.0], [0.6, 0.0, 4.0, 2.0, 0.0]])
    pred = {"boxes": torch.tensor([[0.5, 0.0, 4.0, 2.0, 0.0]]), "scores": torch.tensor([0.5]), "labels": torch.tensor([1])}
    from lfplatform.metrics.matching import greedy_match
    from lfplatform.geometry.iou import bev_iou

    matched = greedy_match(bev_iou(pred["boxes"], gt), pred["scores"], torch.tensor([0]), torch.tensor([0, 0]), torch.tensor([0.5]))
    assert matched.tolist() == [1]


def test_empty_frames_and_classes_without_ground_truth():
    frames = random_frames(6)
    with_empty = frames + [
        (empty_pred(), empty_target()),
        (empty_pred(), frames[0][1]),  # missed ground truth
        (frames[1][0], empty_target()),  # only false positives
    ]
    metric = BEVAveragePrecision(iou_threshold=0.5, classes=("vehicle", "pedestrian"))
    result = run_metric(metric, with_empty)
    assert result["AP/vehicle"].item() == pytest.approx(reference_ap(with_empty, 1, 0.5), abs=1e-9)
    assert math.isnan(result["AP/pedestrian"].item())

    untouched = BEVAveragePrecision()
    untouched.update([], [])
    assert math.isnan(untouched.compute()["AP/vehicle"].item())
    no_detections = BEVAveragePrecision()
    no_detections.update([empty_pred()], [frames[0][1]])
    assert no_detections.compute()["AP/vehicle"].item() == 0.0


def test_average_precision_ties_form_one_operating_point():
    scores = torch.tensor([0.5, 0.5])
    ap_a = average_precision(scores, torch.tensor([1, 0]), 1)
    ap_b = average_precision(scores, torch.tensor([0, 1]), 1)
    assert ap_a.item() == pytest.approx(0.5) and ap_b.item() == pytest.approx(0.5)


def test_frame_ids_deduplicate_repeated_frames():
    frames = random_frames(8)
    once = run_metric(BEVAveragePrecision(iou_threshold=0.5), frames)["AP/vehicle"]
    tagged = [({**p, "frame_id": f"log/{i}"}, t) for i, (p, t) in enumerate(frames)]
    metric = BEVAveragePrecision(iou_threshold=0.5)
    twice = run_metric(metric, tagged + tagged[:3])
    assert twice["AP/vehicle"].item() == pytest.approx(once.item(), abs=1e-12)
    states = metric.deduplicated_states()
    assert states["frame_gt_count"].sum() == sum(len(t["boxes"]) for _, t in frames)
    untagged = BEVAveragePrecision(iou_threshold=0.5)
    run_metric(untagged, frames + frames[:3])
    assert untagged.deduplicated_states()["frame_gt_count"].sum() > states["frame_gt_count"].sum()


def test_class_mapping_by_position_or_dict():
    frames = random_frames(9, labels=(1, 2, 3))
    by_dict = run_metric(BEVAveragePrecision(iou_threshold=0.5, classes={"bicycle": 3}), frames)
    assert list(by_dict) == ["AP/bicycle"]
    assert by_dict["AP/bicycle"].item() == pytest.approx(reference_ap(frames, 3, 0.5), abs=1e-9)
    by_position = run_metric(BEVAveragePrecision(iou_threshold=0.5, classes=("a", "b")), frames)
    assert by_position["AP/b"].item() == pytest.approx(reference_ap(frames, 2, 0.5), abs=1e-9)


def test_roi_drops_outside_ground_truth_and_detections():
    gt = torch.tensor([[10.0, 0.0, 4.0, 2.0, 0.0], [60.0, 0.0, 4.0, 2.0, 0.0]])
    pred = {
        "boxes": torch.tensor([[10.0, 0.0, 4.0, 2.0, 0.0], [-60.0, 30.0, 4.0, 2.0, 0.0]]),
        "scores": torch.tensor([0.5, 0.9]),
        "labels": torch.tensor([1, 1]),
    }
    target = {"boxes": gt, "labels": torch.tensor([1, 1])}
    plain = BEVAveragePrecision()
    plain.update([pred], [target])
    assert plain.compute()["AP/vehicle"].item() == pytest.approx(0.25)  # FP first, then 1 of 2 GT
    nuscenes = BEVAveragePrecision(roi="nuscenes")
    nuscenes.update([pred], [target])
    assert nuscenes.compute()["AP/vehicle"].item() == pytest.approx(1.0)


def test_region_of_interest_shapes_and_configs():
    xy = torch.tensor([[72.0, 40.0], [72.1, 0.0], [0.0, -40.1], [-119.0, 10.0], [100.0, 70.0]])
    assert RegionOfInterest.from_config("atg4d").contains(xy).tolist() == [True, False, False, False, False]
    assert RegionOfInterest.from_config("full").contains(xy).tolist() == [True, True, True, True, False]
    assert RegionOfInterest.from_config({"kind": "rectangle", "length": 300, "width": 150}).contains(xy).all()
    assert RegionOfInterest.from_config({"preset": "nuscenes"}) == RegionOfInterest.rectangle(100, 100)
    assert RegionOfInterest.from_config({"kind": "circle", "diameter": 240}) == RegionOfInterest.circle(240)
    with pytest.raises(RegionOfInterestError, match="unknown RoI preset"):
        RegionOfInterest.from_config("kitti")
    with pytest.raises(RegionOfInterestError, match="diameter"):
        RegionOfInterest.from_config({"kind": "circle"})
    with pytest.raises(RegionOfInterestError, match="positive"):
        RegionOfInterest.rectangle(-1, 2)
    with pytest.raises(RegionOfInterestError, match=r"\(N, 2\)"):
        RegionOfInterest.circle(10).contains(torch.zeros(3))


def test_bad_input_errors():
    metric = BEVAveragePrecision()
    target = {"boxes": torch.zeros(1, 5) + 1, "labels": torch.ones(1, dtype=torch.int64)}
    with pytest.raises(MetricInputError, match="prediction frames"):
        metric.update([empty_pred()], [])
    with pytest.raises(MetricInputError, match=r"\[0, 1, 3, 4, 6\]"):
        metric.update([{**empty_pred(), "boxes": torch.zeros(0, 7)}], [target])
    with pytest.raises(MetricInputError, match="lacks 'scores'"):
        metric.update([{"boxes": torch.zeros(0, 5), "labels": torch.zeros(0)}], [target])
    with pytest.raises(MetricInputError, match="one dict per frame"):
        metric.update(empty_pred(), target)
    with pytest.raises(MetricInputError, match="no default iou_threshold"):
        BEVAveragePrecision(classes=("truck",))
    with pytest.raises(MetricInputError, match="lacks classes"):
        BEVAveragePrecision(iou_threshold={"vehicle": 0.7}, classes=("vehicle", "pedestrian"))
    with pytest.raises(MetricInputError, match="frame_id"):
        metric.update([{**empty_pred(), "frame_id": 1.5}], [target])


def test_paper_table_and_json(tmp_path):
    results = {"AP/vehicle": torch.tensor(0.845), "vehicle/l2@0.0s": torch.tensor(0.19),
               "vehicle/l2@1.0s": torch.tensor(0.31), "vehicle/l2@3.0s": torch.tensor(0.994)}
    table = paper_table(results, ("vehicle",))
    lines = table.strip().splitlines()
    assert lines[0] == "| Method | AP (%) 0.7 IoU | L2 (cm) 0.0 s | L2 (cm) 1.0 s | L2 (cm) 3.0 s |"
    assert lines[2] == "| LaserFlow | 84.5 | 19 | 31 | 99 |"
    assert paper_table({"vehicle": 0.845}, ("vehicle",)).splitlines()[2].startswith("| LaserFlow | - |")  # one spelling
    multi = paper_table({"Vehicle Only": results, "Multi-Class": {**results, "AP/pedestrian": torch.tensor(float("nan"))}},
                        ("vehicle", "pedestrian"))
    assert "Pedestrian AP (%) 0.5 IoU" in multi.splitlines()[0]
    assert multi.splitlines()[2].endswith("| - | - | - | - |")
    text = results_to_json({**results, "AP/pedestrian": torch.tensor(float("nan")), "observed": torch.ones(2, 2)},
                           tmp_path / "out" / "metrics.json")
    assert '"AP/pedestrian": null' in text
    assert (tmp_path / "out" / "metrics.json").read_text().strip() == text
