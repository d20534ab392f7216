"""Rotated-BEV average precision (paper Section IV): greedy matching per frame, all-point interpolated AP."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch

from lfplatform.metrics.matching import (
    DEFAULT_IOU_THRESHOLDS,
    FrameMatchedMetric,
    resolve_classes,
    resolve_per_class,
)
from lfplatform.metrics.roi import RegionOfInterest


def average_precision(scores: torch.Tensor, true_positive: torch.Tensor, num_ground_truth: int) -> torch.Tensor:
    """Area under the all-point interpolated precision-recall curve (VOC 2010+).

    Precision is made monotone (each point takes the best precision at any higher recall) and summed over the
    recall steps. Detections with equal scores form one operating point, so the result does not depend on the
    order in which tied detections arrive (e.g. from different DDP ranks).

    Args:
        scores: (D,) confidences of all detections of one class, over all frames.
        true_positive: (D,) whether each detection matched a ground truth.
        num_ground_truth: ground truths of that class over all frames.

    Returns:
        () float64 AP in [0, 1]; NaN when there is no ground truth, 0 when there are no detections.
    """
    if num_ground_truth <= 0:
        return torch.tensor(float("nan"), dtype=torch.float64, device=scores.device)
    if scores.numel() == 0:
        return torch.tensor(0.0, dtype=torch.float64, device=scores.device)
    order = torch.argsort(scores, descending=True, stable=True)
    sorted_scores = scores[order]
    hits = true_positive[order].to(torch.float64)
    cumulative_tp = torch.cumsum(hits, 0)
    cumulative_fp = torch.cumsum(1.0 - hits, 0)
    last_of_score = torch.ones_like(sorted_scores, dtype=torch.bool)
    last_of_score[:-1] = sorted_scores[1:] != sorted_scores[:-1]
    cumulative_tp, cumulative_fp = cumulative_tp[last_of_score], cumulative_fp[last_of_score]
    precision = cumulative_tp / (cumulative_tp + cumulative_fp)
    recall = cumulative_tp / float(num_ground_truth)
    envelope = torch.flip(torch.cummax(torch.flip(precision, [0]), 0).values, [0])
    recall_steps = torch.diff(recall, prepend=recall.new_zeros(1))
    return (recall_steps * envelope).sum()


class BEVAveragePrecision(FrameMatchedMetric):
    """Average precision of rotated BEV boxes per class.

    Args:
        iou_threshold: one IoU for all classes, a class name -> IoU dict, or None for the paper's defaults
            (vehicle 0.7, pedestrian 0.5, bicycle 0.5). A detection is a true positive at IoU >= threshold.
        classes: class names mapped to label ids by position (classes[0] -> label 1, classes[1] -> label 2, ...),
            or an explicit name -> label id dict. Labels of other classes are ignored on both sides.
        roi: RegionOfInterest (or preset name / config dict); ground truth and detections whose BEV centre lies
            outside are dropped before matching. None keeps everything.

    ``update(preds, targets)`` takes lists with one dict per frame: preds {boxes (N, 5) (x, y, l, w, yaw),
    scores (N,), labels (N,)}, targets {boxes (M, 5), labels (M,)}; an optional "frame_id" de-duplicates frames
    seen twice. ``compute()`` returns {"AP/<class name>": () float64 AP} (the key every table, log and
    results file uses); a class without ground truth gets NaN.
    """

    higher_is_better = True

    def __init__(
        self,
        iou_threshold: float | Mapping[str, float] | None = None,
        classes: Sequence[str] | Mapping[str, int] = ("vehicle",),
        roi: RegionOfInterest | str | Mapping[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        class_ids = resolve_classes(classes)
        thresholds = resolve_per_class(iou_threshold, class_ids, DEFAULT_IOU_THRESHOLDS, "iou_threshold")
        super().__init__(
            class_ids,
            thresholds,
            roi,
            {"score": ((), torch.float32), "tp": ((), torch.int64), "class": ((), torch.int64)},
            **kwargs,
        )

    def _detection_rows(
        self,
        pred: Mapping[str, torch.Tensor],
        target: Mapping[str, torch.Tensor],
        pred_class: torch.Tensor,
        matched: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        return {"score": pred["scores"].float(), "tp": (matched >= 0).long(), "class": pred_class}

    def compute(self) -> dict[str, torch.Tensor]:
        states = self.deduplicated_states()
        scores, hits, labels = states["det_score"], states["det_tp"], states["det_class"]
        gt_count = states["frame_gt_count"].sum(0)
        return {
            f"AP/{name}": average_precision(scores[labels == index], hits[labels == index], int(gt_count[index]))
            for index, name in enumerate(self.class_names)
        }
