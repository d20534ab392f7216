"""Calibration of the predicted Laplace trajectories (the paper's Fig. 4, following LaserNet-KL).

For every matched detection and time step, the ground-truth centre error is rotated into the predicted track
frame (x along the predicted yaw: along-track; y: cross-track) and passed through the predicted Laplace CDF per
axis. A calibrated model makes those CDF values uniform on (0, 1), so the observed fraction of values <= p equals
the expected confidence p. Over-confident scales (too small) pile the values up near 0 and 1.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch

from lfplatform.geometry.boxes import rotation_2d
from lfplatform.metrics.matching import FrameMatchedMetric, MetricInputError, resolve_classes, resolve_per_class
from lfplatform.metrics.roi import RegionOfInterest

AXES: tuple[str, str] = ("along", "cross")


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
    metres); targets add "trajectory" (M, S, 2) and "valid" (M, S). Every matched detection counts, whatever its
    score; ground-truth steps marked invalid are skipped. Centres are compared (not corners).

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
        **kwargs: Any,
    ) -> None:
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
            {"cdf": ((2, self.time_steps), torch.float32), "valid": ((self.time_steps,), torch.int64)},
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
        if target["trajectory"].shape[0] == 0:
            return {
                "cdf": torch.zeros(count, 2, self.time_steps),
                "valid": torch.zeros(count, self.time_steps, dtype=torch.int64),
            }
        gt_row = matched.clamp_min(0)
        cdf = track_frame_cdf(
            pred["trajectory"].to(torch.float64),
            pred["yaw"].to(torch.float64),
            pred["scale"].to(torch.float64),
            target["trajectory"][gt_row].to(torch.float64),
        )
        valid = target["valid"][gt_row].bool() & (matched >= 0).unsqueeze(1)
        return {"cdf": cdf.float(), "valid": valid.long()}

    def compute(self) -> dict[str, torch.Tensor]:
        states = self.deduplicated_states()
        cdf, valid = states["det_cdf"], states["det_valid"].bool()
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
