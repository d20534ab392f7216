"""Motion-forecast L2 error at a fixed detection recall (paper Section IV, after SpAGNN)."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch

from lfplatform.metrics.matching import FrameMatchedMetric, MetricInputError, resolve_classes, resolve_per_class
from lfplatform.metrics.roi import RegionOfInterest

DEFAULT_RECALLS: dict[str, float] = {"vehicle": 0.8, "pedestrian": 0.8, "bicycle": 0.6}


def time_indices(times: Sequence[float], time_step: float) -> list[int]:
    """Trajectory index of each requested time, round(time / time_step); times must be multiples of the step."""
    if not time_step > 0:
        raise MetricInputError(f"time_step must be positive seconds, got {time_step}")
    indices = []
    for time in times:
        steps = float(time) / time_step
        if steps < 0 or abs(steps - round(steps)) > 1e-6:
            raise MetricInputError(
                f"time {time} s is not a non-negative multiple of time_step {time_step} s; pick times on the grid"
            )
        indices.append(int(round(steps)))
    if not indices:
        raise MetricInputError("times is empty; pass the horizons to report, e.g. (0.0, 1.0, 3.0)")
    return indices


def l2_at_recall(
    scores: torch.Tensor,
    true_positive: torch.Tensor,
    errors: torch.Tensor,
    valid: torch.Tensor,
    num_ground_truth: int,
    target_recall: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mean L2 of the true positives above the score threshold where detection recall first reaches the target.

    The threshold is the score of the detection (in descending score order) at which recall first reaches
    ``target_recall``; every detection with a score >= that threshold is kept (ties included). If the recall is
    never reached, all detections are kept and the threshold is the lowest score.

    Args:
        scores: (D,) detection confidences of one class.
        true_positive: (D,) whether each detection matched.
        errors: (D, K) centre L2 error at each reported time (meaningless where not valid).
        valid: (D, K) true positive with a valid ground-truth position at that time.
        num_ground_truth: ground truths of the class.
        target_recall: recall in (0, 1].

    Returns:
        (K,) mean L2 (NaN where no valid true positive), () recall reached, () score threshold
        (NaN recall without ground truth, NaN threshold without detections), all float64.
    """
    device = scores.device
    nan = torch.tensor(float("nan"), dtype=torch.float64, device=device)
    if num_ground_truth <= 0:
        return torch.full((errors.shape[1],), float("nan"), dtype=torch.float64, device=device), nan, nan.clone()
    if scores.numel() == 0:
        zero = torch.tensor(0.0, dtype=torch.float64, device=device)
        return torch.full((errors.shape[1],), float("nan"), dtype=torch.float64, device=device), zero, nan
    order = torch.argsort(scores, descending=True, stable=True)
    sorted_scores = scores[order].to(torch.float64)
    cumulative_tp = torch.cumsum(true_positive[order].to(torch.float64), 0)
    # The tolerance makes e.g. 4 of 5 count as reaching 0.8 despite rounding of 0.8 * 5.
    reached = cumulative_tp >= target_recall * num_ground_truth - 1e-9
    first = int(torch.argmax(reached.to(torch.int64))) if bool(reached.any()) else scores.numel() - 1
    threshold = sorted_scores[first]
    selected = scores.to(torch.float64) >= threshold
    recall = true_positive[selected].to(torch.float64).sum() / num_ground_truth
    use = valid[selected].to(torch.float64)
    total = (errors[selected].to(torch.float64) * use).sum(0)
    count = use.sum(0)
    mean = torch.where(count > 0, total / count.clamp_min(1.0), torch.full_like(total, float("nan")))
    return mean, recall, threshold


class ForecastL2AtRecall(FrameMatchedMetric):
    """Centre L2 error of matched detections at chosen horizons, at a fixed detection recall per class.

    Args:
        recall: target recall, one float or a class name -> recall dict; None for the paper's ATG4D defaults
            (vehicle 0.8, pedestrian 0.8, bicycle 0.6). nuScenes evaluation uses 0.6.
        iou_threshold: IoU for a detection to count as a true positive (the paper uses 0.5).
        times: horizons in seconds to report; index round(time / time_step) into the trajectories.
        time_step: seconds between trajectory steps.
        classes: as in :class:`~lfplatform.metrics.ap.BEVAveragePrecision` (by position from label 1, or a dict).
        roi: RegionOfInterest (or preset / config dict) applied to ground truth and detections by BEV centre.

    ``update`` frames: preds add "trajectory" (N, T+1, 2) predicted centres; targets add "trajectory"
    (M, T+1, 2) and "valid" (M, T+1) (ground truth observed at that step). ``compute()`` returns per class
    f"{cls}/l2@{t}s" (metres), f"{cls}/recall" (the recall actually reached; below the target when the detector
    never reaches it, in which case all detections are used) and f"{cls}/score_threshold".
    """

    higher_is_better = False
    pred_keys = ("trajectory",)
    target_keys = ("trajectory", "valid")

    def __init__(
        self,
        recall: float | Mapping[str, float] | None = None,
        iou_threshold: float = 0.5,
        times: Sequence[float] = (0.0, 1.0, 3.0),
        time_step: float = 0.5,
        classes: Sequence[str] | Mapping[str, int] = ("vehicle",),
        roi: RegionOfInterest | str | Mapping[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        class_ids = resolve_classes(classes)
        self.times = tuple(float(time) for time in times)
        self.time_step = float(time_step)
        self.time_index = time_indices(self.times, self.time_step)
        self.target_recall = resolve_per_class(recall, class_ids, DEFAULT_RECALLS, "recall")
        thresholds = resolve_per_class(float(iou_threshold), class_ids, {}, "iou_threshold")
        horizons = len(self.times)
        super().__init__(
            class_ids,
            thresholds,
            roi,
            {
                "score": ((), torch.float32),
                "tp": ((), torch.int64),
                "class": ((), torch.int64),
                "l2": ((horizons,), torch.float32),
                "l2_valid": ((horizons,), torch.int64),
            },
            **kwargs,
        )

    def _check_frame(self, pred: Mapping[str, torch.Tensor], target: Mapping[str, torch.Tensor], where: str) -> None:
        needed = max(self.time_index) + 1
        for name, trajectory in (("preds", pred["trajectory"]), ("targets", target["trajectory"])):
            if trajectory.ndim != 3 or trajectory.shape[2] != 2 or trajectory.shape[1] < needed:
                raise MetricInputError(
                    f"{name} 'trajectory' must be (K, T+1, 2) with T+1 >= {needed} steps for times {self.times} "
                    f"at time_step {self.time_step} s, got {tuple(trajectory.shape)} in {where}"
                )
        if tuple(target["valid"].shape) != tuple(target["trajectory"].shape[:2]):
            raise MetricInputError(
                f"targets 'valid' must be (M, T+1) like the trajectory's first two dims, got {tuple(target['valid'].shape)}"
            )

    def _detection_rows(
        self,
        pred: Mapping[str, torch.Tensor],
        target: Mapping[str, torch.Tensor],
        pred_class: torch.Tensor,
        matched: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        index = torch.tensor(self.time_index, dtype=torch.int64)
        is_tp = matched >= 0
        gt_row = matched.clamp_min(0)
        count = pred_class.shape[0]
        if target["trajectory"].shape[0] == 0:
            errors = torch.zeros(count, index.shape[0])
            valid = torch.zeros(count, index.shape[0], dtype=torch.bool)
        else:
            gt_centres = target["trajectory"][gt_row][:, index].to(torch.float64)  # (N, K, 2)
            pred_centres = pred["trajectory"][:, index].to(torch.float64)
            errors = torch.linalg.vector_norm(pred_centres - gt_centres, dim=-1)
            valid = target["valid"][gt_row][:, index].bool() & is_tp.unsqueeze(1)
            errors = torch.where(valid, errors, torch.zeros_like(errors))
        return {
            "score": pred["scores"].float(),
            "tp": is_tp.long(),
            "class": pred_class,
            "l2": errors.float(),
            "l2_valid": valid.long(),
        }

    def compute(self) -> dict[str, torch.Tensor]:
        states = self.deduplicated_states()
        gt_count = states["frame_gt_count"].sum(0)
        results: dict[str, torch.Tensor] = {}
        for index, name in enumerate(self.class_names):
            mine = states["det_class"] == index
            mean, recall, threshold = l2_at_recall(
                states["det_score"][mine],
                states["det_tp"][mine],
                states["det_l2"][mine],
                states["det_l2_valid"][mine],
                int(gt_count[index]),
                self.target_recall[name],
            )
            for position, time in enumerate(self.times):
                results[f"{name}/l2@{time}s"] = mean[position]
            results[f"{name}/recall"] = recall
            results[f"{name}/score_threshold"] = threshold
        return results


__all__ = ["DEFAULT_RECALLS", "ForecastL2AtRecall", "l2_at_recall", "time_indices"]
