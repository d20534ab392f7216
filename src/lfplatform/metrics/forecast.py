"""Motion-forecast L2 error at a fixed detection recall (paper Section IV, after SpAGNN)."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import math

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


def _masked_mean(values: torch.Tensor, use: torch.Tensor) -> torch.Tensor:
    """(K,) float64 mean of (D, K) ``values`` over the rows where ``use`` (D, K) holds; NaN where none does."""
    weights = use.to(torch.float64)
    count = weights.sum(0)
    total = (values.to(torch.float64) * weights).sum(0)
    return torch.where(count > 0, total / count.clamp_min(1.0), torch.full_like(total, float("nan")))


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
    return _masked_mean(errors[selected], valid[selected].bool()), recall, threshold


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

    At the same operating point it also splits the true positives by the motion of their ground truth: *moving*
    when the ground-truth centre moves at least ``moving_threshold`` metres from t = 0 at some valid step up to the
    last reported time, else *static*. Per class and time: f"{cls}/l2@{t}s/{subset}" for subset moving / static,
    the zero-motion reference (the t = 0 box held still) f"{cls}/l2@{t}s/zero_motion[_moving|_static]" on the same
    pairs, and the mean displacement from t = 0 of the prediction and of the ground truth,
    f"{cls}/displacement@{t}s/{subset}_{pred|true}", which shows a forecast stuck at the median (zero for parked
    cars, too short for moving ones).

    The t = 0 boxes of the same true positives give the localisation errors that decide AP at a strict IoU:
    f"{cls}/box_error/heading_deg" (mean absolute heading error in degrees, modulo 180 since a BEV box is
    symmetric under a half turn), f"{cls}/box_error/length" and f"{cls}/box_error/width" (mean signed
    predicted - true size, metres: a negative length says the boxes come out short). The centre error is
    f"{cls}/l2@0.0s". These are errors of boxes that already match at ``iou_threshold``, so they understate how
    far off the unmatched detections are.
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
        moving_threshold: float = 1.0,
        **kwargs: Any,
    ) -> None:
        class_ids = resolve_classes(classes)
        if not float(moving_threshold) > 0:
            raise MetricInputError(f"moving_threshold must be positive metres, got {moving_threshold}")
        self.moving_threshold = float(moving_threshold)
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
                "l2_zero": ((horizons,), torch.float32),
                "disp_pred": ((horizons,), torch.float32),
                "disp_true": ((horizons,), torch.float32),
                "moving": ((), torch.int64),
                "heading_error": ((), torch.float32),
                "length_error": ((), torch.float32),
                "width_error": ((), torch.float32),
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
        zeros = torch.zeros(count, index.shape[0])
        if target["trajectory"].shape[0] == 0:
            errors, zero_errors, pred_disp, true_disp = zeros, zeros, zeros, zeros
            valid = torch.zeros(count, index.shape[0], dtype=torch.bool)
            moving = torch.zeros(count, dtype=torch.int64)
            box_errors = torch.zeros(count, 3)
        else:
            gt_boxes = target["boxes"][gt_row].to(torch.float64)  # (N, 5)
            pred_boxes = pred["boxes"].to(torch.float64)
            heading = torch.remainder(pred_boxes[:, 4] - gt_boxes[:, 4] + math.pi / 2, math.pi) - math.pi / 2
            box_errors = torch.stack([heading.abs(), pred_boxes[:, 2] - gt_boxes[:, 2], pred_boxes[:, 3] - gt_boxes[:, 3]], 1)
            box_errors = torch.where(is_tp.unsqueeze(1), box_errors, torch.zeros_like(box_errors))
            gt_trajectory = target["trajectory"][gt_row].to(torch.float64)  # (N, T+1, 2)
            gt_valid = target["valid"][gt_row].bool()
            pred_trajectory = pred["trajectory"].to(torch.float64)
            gt_centres, pred_centres = gt_trajectory[:, index], pred_trajectory[:, index]  # (N, K, 2)
            errors = torch.linalg.vector_norm(pred_centres - gt_centres, dim=-1)
            zero_errors = torch.linalg.vector_norm(pred_trajectory[:, :1] - gt_centres, dim=-1)
            pred_disp = torch.linalg.vector_norm(pred_centres - pred_trajectory[:, :1], dim=-1)
            true_disp = torch.linalg.vector_norm(gt_centres - gt_trajectory[:, :1], dim=-1)
            valid = gt_valid[:, index] & is_tp.unsqueeze(1)
            horizon = max(self.time_index) + 1
            travelled = torch.linalg.vector_norm(gt_trajectory[:, :horizon] - gt_trajectory[:, :1], dim=-1)
            travelled = torch.where(gt_valid[:, :horizon], travelled, torch.zeros_like(travelled))
            moving = (travelled.amax(dim=1) >= self.moving_threshold).long()
            errors, zero_errors, pred_disp, true_disp = (
                torch.where(valid, value, torch.zeros_like(value)) for value in (errors, zero_errors, pred_disp, true_disp)
            )
        return {
            "score": pred["scores"].float(),
            "tp": is_tp.long(),
            "class": pred_class,
            "l2": errors.float(),
            "l2_valid": valid.long(),
            "l2_zero": zero_errors.float(),
            "disp_pred": pred_disp.float(),
            "disp_true": true_disp.float(),
            "moving": moving,
            "heading_error": box_errors[:, 0].float(),
            "length_error": box_errors[:, 1].float(),
            "width_error": box_errors[:, 2].float(),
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
            selected = states["det_score"][mine].to(torch.float64) >= threshold  # none when threshold is NaN
            use = states["det_l2_valid"][mine].bool() & selected.unsqueeze(1)  # (D, K)
            is_moving = states["det_moving"][mine].bool().unsqueeze(1)
            moving, static = use & is_moving, use & ~is_moving
            rows = [("l2@{}s/zero_motion", "l2_zero", use)]
            for subset, mask in (("moving", moving), ("static", static)):
                rows += [
                    (f"l2@{{}}s/{subset}", "l2", mask),
                    (f"l2@{{}}s/zero_motion_{subset}", "l2_zero", mask),
                    (f"displacement@{{}}s/{subset}_pred", "disp_pred", mask),
                    (f"displacement@{{}}s/{subset}_true", "disp_true", mask),
                ]
            for pattern, field, mask in rows:
                per_time = _masked_mean(states[f"det_{field}"][mine], mask)
                for position, time in enumerate(self.times):
                    results[f"{name}/" + pattern.format(time)] = per_time[position]
            matched = selected & states["det_tp"][mine].bool()
            for key, field, unit in (("heading_deg", "heading_error", 180.0 / math.pi), ("length", "length_error", 1.0),
                                     ("width", "width_error", 1.0)):
                mean_error = _masked_mean(states[f"det_{field}"][mine].unsqueeze(1), matched.unsqueeze(1))[0]
                results[f"{name}/box_error/{key}"] = mean_error * unit
            results[f"{name}/recall"] = recall
            results[f"{name}/score_threshold"] = threshold
        return results


__all__ = ["DEFAULT_RECALLS", "ForecastL2AtRecall", "l2_at_recall", "time_indices"]
