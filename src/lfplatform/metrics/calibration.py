"""Calibration of the predicted Laplace trajectories (the paper's Fig. 4, following LaserNet-KL).

For every matched detection and time step, the ground-truth error of each of the four BEV box corners (the
paper calibrates corners, the quantity the scales are trained on; ``points="centres"`` uses the centre instead)
is rotated into the predicted track frame (x along the predicted yaw: along-track; y: cross-track) and passed
through the predicted Laplace CDF per axis. Corners are paired as in the loss: the ground-truth yaw is taken
modulo a half turn nearest to the predicted one, since a box is unchanged by a half turn but its corner order
is not. A calibrated model makes those CDF values uniform on (0, 1), so the observed fraction of values <= p equals
the expected confidence p. Over-confident scales (too small) pile the values up near 0 and 1.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch

import math

from lfplatform.geometry.boxes import box_corners, rotation_2d
from lfplatform.metrics.matching import FrameMatchedMetric, MetricInputError, resolve_classes, resolve_per_class
from lfplatform.metrics.roi import RegionOfInterest

AXES: tuple[str, str] = ("along", "cross")
POINTS = ("corners", "centres")


def laplace_cdf(error: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """CDF of Laplace(0, scale) at ``error`` (ground truth minus predicted mean), elementwise, same shape."""
    return 0.5 + 0.5 * torch.sign(error) * (1.0 - torch.exp(-error.abs() / scale))


def track_frame_cdf(
    pred_centres: torch.Tensor, pred_yaw: torch.Tensor, pred_scale: torch.Tensor, gt_centres: torch.Tensor
) -> torch.Tensor:
    """Laplace CDF of the ground truth in the predicted track frame.

    Args:
        pred_centres: (N, S, 2) predicted centres.
        pred_yaw: (N, S) predicted headings (radians).
        pred_scale: (N, S, 2) Laplace scales along- and cross-track (metres, > 0).
        gt_centres: (N, S, 2) ground-truth centres.

    Returns:
        (N, 2, S) CDF values, axis 0 along-track, axis 1 cross-track.
    """
    to_track = rotation_2d(-pred_yaw)  # (N, S, 2, 2)
    local_error = torch.einsum("nsij,nsj->nsi", to_track, gt_centres - pred_centres)
    return laplace_cdf(local_error, pred_scale).permute(0, 2, 1)


def track_frame_corner_cdf(
    pred_centres: torch.Tensor,
    pred_yaw: torch.Tensor,
    pred_dims: torch.Tensor,
    pred_scale: torch.Tensor,
    gt_centres: torch.Tensor,
    gt_yaw: torch.Tensor,
    gt_dims: torch.Tensor,
) -> torch.Tensor:
    """Laplace CDF of the ground-truth box corners in the predicted track frame.

    Args:
        pred_centres, gt_centres: (N, S, 2); pred_yaw, gt_yaw: (N, S) radians; pred_dims, gt_dims: (N, 2)
            length and width (constant over time); pred_scale: (N, S, 2) Laplace scales along/cross-track.

    Returns:
        (N, 4, 2, S) CDF values per corner, axis 0 along-track, axis 1 cross-track.
    """
    steps = pred_centres.shape[1]
    gt_yaw = gt_yaw + math.pi * torch.round((pred_yaw - gt_yaw) / math.pi)
    pred_corners = box_corners(pred_centres, pred_dims.unsqueeze(1).expand(-1, steps, -1), pred_yaw)  # (N, S, 4, 2)
    gt_corners = box_corners(gt_centres, gt_dims.unsqueeze(1).expand(-1, steps, -1), gt_yaw)
    to_track = rotation_2d(-pred_yaw).unsqueeze(2)  # (N, S, 1, 2, 2)
    local_error = torch.einsum("nskij,nskj->nski", to_track, gt_corners - pred_corners)  # (N, S, 4, 2)
    return laplace_cdf(local_error, pred_scale.unsqueeze(2)).permute(0, 2, 3, 1)


def observed_fractions(cdf: torch.Tensor, valid: torch.Tensor, levels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Fraction of valid CDF values <= each level, per axis and step.

    Args:
        cdf: (D, 2, S) CDF values.
        valid: (D, S) which rows count at each step.
        levels: (K,) expected confidence levels in (0, 1).

    Returns:
        (2, S, K) observed fractions (NaN at steps without samples) and (S,) sample counts.
    """
    axes, steps = cdf.shape[1], cdf.shape[2]
    count = valid.to(torch.int64).sum(0)  # (S,)
    # Invalid entries go above every level, then a sorted search counts the values <= each level.
    masked = torch.where(valid.unsqueeze(1), cdf, torch.full_like(cdf, 2.0))
    ordered = torch.sort(masked.permute(1, 2, 0), dim=-1).values  # (2, S, D)
    query = levels.to(ordered.dtype).expand(axes, steps, -1).contiguous()
    below = torch.searchsorted(ordered.contiguous(), query, right=True).to(torch.float64)
    total = count.to(torch.float64).view(1, steps, 1)
    observed = torch.where(total > 0, below / total.clamp_min(1.0), torch.full_like(below, float("nan")))
    return observed, count


class TrajectoryCalibration(FrameMatchedMetric):
    """Observed vs expected CDF of the ground truth under the predicted Laplace, along- and cross-track.

    Args:
        time_steps: S, the number of trajectory steps including the current one (T+1); inputs must have it.
        num_bins: K expected confidence levels, the bin centres (k + 0.5) / K for k = 0..K-1.
        iou_threshold: IoU for a detection to be matched (one value for all classes).
        classes: as in :class:`~lfplatform.metrics.ap.BEVAveragePrecision`; matched pairs of all listed classes
            are pooled.
        roi: RegionOfInterest (or preset / config dict) applied by BEV centre.

    ``update`` frames: preds add "trajectory" (N, S, 2), "yaw" (N, S), "scale" (N, S, 2) (Laplace b along/cross,
    metres); targets add "trajectory" (M, S, 2), "valid" (M, S) and, for corners, "yaw" (M, S); the box length and
    width come from "boxes". Every matched detection counts, whatever its score; ground-truth steps marked
    invalid are skipped. ``points``: "corners" (the paper's, default: four CDF values per box and axis) or
    "centres".

    ``compute()`` returns "expected" (K,), "observed" (2, S, K) (axis 0 along-track), "num_samples" (S,),
    "miscalibration" the mean |observed - expected| over axes, steps and levels (steps without samples are
    skipped), and f"miscalibration/{along|cross}/t{step}" per axis and step.
    """

    higher_is_better = False
    pred_keys = ("trajectory", "yaw", "scale")
    target_keys = ("trajectory", "valid")

    def __init__(
        self,
        time_steps: int,
        num_bins: int = 20,
        iou_threshold: float = 0.5,
        classes: Sequence[str] | Mapping[str, int] = ("vehicle",),
        roi: RegionOfInterest | str | Mapping[str, Any] | None = None,
        points: str = "corners",
        **kwargs: Any,
    ) -> None:
        if points not in POINTS:
            raise MetricInputError(f"points must be one of {', '.join(POINTS)}, got {points!r}")
        self.points = points
        self.target_keys = ("trajectory", "valid", "yaw") if points == "corners" else ("trajectory", "valid")
        per_box = 4 if points == "corners" else 1
        if int(time_steps) < 1:
            raise MetricInputError(f"time_steps must be >= 1 (T+1 trajectory steps), got {time_steps}")
        if int(num_bins) < 1:
            raise MetricInputError(f"num_bins must be >= 1, got {num_bins}")
        class_ids = resolve_classes(classes)
        thresholds = resolve_per_class(float(iou_threshold), class_ids, {}, "iou_threshold")
        self.time_steps = int(time_steps)
        self.num_bins = int(num_bins)
        super().__init__(
            class_ids,
            thresholds,
            roi,
            {"cdf": ((per_box, 2, self.time_steps), torch.float32), "valid": ((self.time_steps,), torch.int64)},
            **kwargs,
        )

    def _check_frame(self, pred: Mapping[str, torch.Tensor], target: Mapping[str, torch.Tensor], where: str) -> None:
        steps = self.time_steps
        expected = {
            ("preds", "trajectory"): (pred["trajectory"], (steps, 2)),
            ("preds", "yaw"): (pred["yaw"], (steps,)),
            ("preds", "scale"): (pred["scale"], (steps, 2)),
            ("targets", "trajectory"): (target["trajectory"], (steps, 2)),
            ("targets", "valid"): (target["valid"], (steps,)),
        }
        if self.points == "corners":
            expected[("targets", "yaw")] = (target["yaw"], (steps,))
        for (side, key), (value, trailing) in expected.items():
            if tuple(value.shape[1:]) != trailing:
                raise MetricInputError(
                    f"{side} {key!r} must be (K, {', '.join(map(str, trailing))}) with time_steps={steps} "
                    f"(T+1, including t=0), got {tuple(value.shape)} in {where}"
                )
        if not bool((pred["scale"] > 0).all()):
            raise MetricInputError(f"preds 'scale' in {where} must be positive Laplace scales (exp of the log-scale output)")

    def _detection_rows(
        self,
        pred: Mapping[str, torch.Tensor],
        target: Mapping[str, torch.Tensor],
        pred_class: torch.Tensor,
        matched: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        count = pred_class.shape[0]
        per_box = 4 if self.points == "corners" else 1
        if target["trajectory"].shape[0] == 0:
            return {
                "cdf": torch.zeros(count, per_box, 2, self.time_steps),
                "valid": torch.zeros(count, self.time_steps, dtype=torch.int64),
            }
        gt_row = matched.clamp_min(0)
        f64 = {name: value.to(torch.float64) for name, value in pred.items() if value.is_floating_point()}
        if self.points == "corners":
            cdf = track_frame_corner_cdf(
                f64["trajectory"], f64["yaw"], f64["boxes"][:, 2:4], f64["scale"],
                target["trajectory"][gt_row].to(torch.float64), target["yaw"][gt_row].to(torch.float64),
                target["boxes"][gt_row, 2:4].to(torch.float64),
            )  # fmt: skip
        else:
            cdf = track_frame_cdf(
                f64["trajectory"], f64["yaw"], f64["scale"], target["trajectory"][gt_row].to(torch.float64)
            ).unsqueeze(1)
        valid = target["valid"][gt_row].bool() & (matched >= 0).unsqueeze(1)
        return {"cdf": cdf.float(), "valid": valid.long()}

    def compute(self) -> dict[str, torch.Tensor]:
        states = self.deduplicated_states()
        cdf, valid = states["det_cdf"], states["det_valid"].bool()  # (D, P, 2, S), (D, S)
        per_box = cdf.shape[1]
        cdf = cdf.reshape(-1, *cdf.shape[2:])  # every corner of every box a sample
        valid = valid.repeat_interleave(per_box, dim=0)
        expected = (torch.arange(self.num_bins, dtype=torch.float64, device=cdf.device) + 0.5) / self.num_bins
        observed, count = observed_fractions(cdf.to(torch.float64), valid, expected)
        gap = (observed - expected).abs()
        results: dict[str, torch.Tensor] = {
            "expected": expected,
            "observed": observed,
            "num_samples": count,
            "miscalibration": torch.nanmean(gap),
        }
        per_step = torch.nanmean(gap, dim=-1)  # (2, S)
        for axis, name in enumerate(AXES):
            for step in range(self.time_steps):
                results[f"miscalibration/{name}/t{step}"] = per_step[axis, step]
        return results
