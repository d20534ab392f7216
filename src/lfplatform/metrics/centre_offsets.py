"""Whether each object pixel knows where on its object it lies: its predicted t = 0 centre offset against the true.

Every pixel predicts the offset (d^x_0, d^y_0) from its own point to its object's centre, radial and tangential
to its ray (the paper's Eq. for c_0 with theta the point's azimuth). The least-squares slope of the predicted on
the true offset over the objects' pixels says how much of the within-object geometry the network has learned:

- slope 1: each pixel's offset follows where on the object it lies (a pixel on the near face of a car seen
  end-on predicts half a length, one on its far side less);
- slope 0: every pixel predicts the same offset, and the decoder's cluster centre (the weighted mean of the
  pixels' centres) is the visible points' centroid shifted by that offset, whatever the object's view.

The boxes' centre error, which holds most of the AP lost at 0.7 IoU on the CPU budgets (docs/results.md), follows
the radial slope; it is logged as ``pixels/centre_offset_slope_radial`` (and ``_tangential``) at every validation.
"""

from __future__ import annotations

from typing import Any

import torch
from torchmetrics import Metric

from lfplatform.geometry.boxes import rotation_2d

AXES: tuple[str, str] = ("radial", "tangential")


def object_pixels(batch: Any, pixel_label: torch.Tensor, min_points: int | None, label: int | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Indices (b, row, col, obj), each (P,), of the current sweep's valid pixels on a labelled object that exists
    at t = 0 and has at least ``min_points`` LiDAR points in its box (None, or a batch without point counts:
    every object); ``label``: that head class only, None: every foreground class."""
    pixels = batch.valid[:, 0] & (batch.obj_index >= 0)
    pixels &= (pixel_label > 0) if label is None else (pixel_label == label)
    b, row, col = torch.nonzero(pixels, as_tuple=True)
    obj = batch.obj_index[b, row, col]
    keep = batch.box_valid[b, obj, 0]
    if min_points is not None and batch.box_points is not None:
        keep &= batch.box_points[b, obj] >= min_points
    return b[keep], row[keep], col[keep], obj[keep]


def pixel_centre_offsets(
    out: Any, batch: Any, pixel_label: torch.Tensor, min_points: int | None, label: int | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The t = 0 centre offset each pixel of a kept object predicts, against the true one, in the pixel's ray frame.

    Args:
        out: the network's HeadOutput for the batch.
        batch: its Batch (xyz, valid, obj_index (B, H, W), boxes, box_valid, box_points (B, K) or None).
        pixel_label: (B, H, W) head-class index of each pixel (0: background).
        min_points, label: which objects' pixels, as :func:`object_pixels`.

    Returns:
        points (P,): LiDAR points in the pixel's box at t = 0 (0 where the batch has no counts);
        true (P, 2), predicted (P, 2): offset from the pixel's point to its box's centre, (radial, tangential) in
        metres, radial along the pixel's ray (the head's d^x_0, d^y_0). Float64.
    """
    b, row, col, obj = object_pixels(batch, pixel_label, min_points, label)
    counts = batch.box_points[b, obj] if batch.box_points is not None else torch.zeros_like(obj)
    xy = batch.xyz[b, 0, row, col, :2].to(torch.float64)
    to_ray = rotation_2d(torch.atan2(xy[:, 1], xy[:, 0])).transpose(-1, -2)  # (P, 2, 2): BEV -> radial, tangential
    true = (to_ray @ (batch.boxes[b, obj, 0, :2].to(torch.float64) - xy).unsqueeze(-1)).squeeze(-1)
    predicted = out.at_pixels(b, row, col)["displacement"][:, 0].to(torch.float64)
    return counts.to(torch.float64), true, predicted


def offset_slope(predicted: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """Least-squares slope of predicted on true per column of (P, A) tensors: (A,), NaN where true does not vary."""
    spread = true - true.mean(dim=0)
    variance = (spread * spread).sum(dim=0)
    covariance = (spread * (predicted - predicted.mean(dim=0))).sum(dim=0)
    return torch.where(variance > 0, covariance / variance.clamp_min(1e-300), torch.full_like(variance, torch.nan))


class CentreOffsetSlope(Metric):
    """Slope of the predicted on the true t = 0 centre offset (radial, tangential) over all pixels seen.

    Kept as sums (count, sum of true, of predicted, of true^2, of true x predicted, float64), so the result is
    the slope over the union of the batches and exact under DDP. ``compute`` returns {"radial": slope,
    "tangential": slope} as 0-dim tensors, NaN before any pixel with a spread of true offsets.
    """

    full_state_update = False

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        for name in ("sum_true", "sum_predicted", "sum_true_squared", "sum_product"):
            self.add_state(name, default=torch.zeros(len(AXES), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, true: torch.Tensor, predicted: torch.Tensor) -> None:
        """true, predicted: (P, 2) offsets (radial, tangential) in metres, as :func:`pixel_centre_offsets` gives."""
        if true.shape != predicted.shape or true.dim() != 2 or true.shape[1] != len(AXES):
            raise ValueError(f"true and predicted must both be (P, 2), got {tuple(true.shape)} and {tuple(predicted.shape)}")
        true, predicted = true.to(torch.float64), predicted.to(torch.float64)
        self.count += true.shape[0]
        self.sum_true += true.sum(dim=0)
        self.sum_predicted += predicted.sum(dim=0)
        self.sum_true_squared += (true * true).sum(dim=0)
        self.sum_product += (true * predicted).sum(dim=0)

    def compute(self) -> dict[str, torch.Tensor]:
        count = self.count.clamp_min(1.0)
        variance = self.sum_true_squared - self.sum_true * self.sum_true / count
        covariance = self.sum_product - self.sum_true * self.sum_predicted / count
        # Below this the true offsets do not vary (one pixel, or one point seen many times): no slope to fit.
        varies = variance > 1e-12 * self.sum_true_squared.clamp_min(1e-12)
        slope = torch.where(varies, covariance / variance.clamp_min(1e-300), torch.full_like(variance, torch.nan))
        return {axis: slope[i] for i, axis in enumerate(AXES)}
