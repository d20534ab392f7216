"""Greedy non-maximum suppression of rotated BEV boxes.

The greedy rule, for boxes sorted by descending score, is ``keep_i = not any(keep_j and iou_ij > threshold
for j < i)``. It is solved as a fixed point over the whole IoU matrix: starting from "keep all", each sweep
re-evaluates every box against the current keep set. Entry i is final after i sweeps and the fixed point is
unique, so the sweeps stop at the greedy answer, typically after a handful (the longest suppression chain).
"""

from __future__ import annotations

import torch

from lfplatform.geometry.iou import bev_iou


class NmsInputError(ValueError):
    """Boxes, scores or groups of inconsistent shapes, or a threshold outside [0, 1]."""


def _check(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float) -> None:
    if boxes.dim() != 2 or boxes.shape[1] != 5:
        raise NmsInputError(f"boxes must be (N, 5) rows of (x, y, l, w, yaw), got {tuple(boxes.shape)}")
    if scores.shape != (boxes.shape[0],):
        raise NmsInputError(f"scores must be (N,) = ({boxes.shape[0]},), got {tuple(scores.shape)}")
    if not 0.0 <= iou_threshold <= 1.0:
        raise NmsInputError(f"iou_threshold must lie in [0, 1], got {iou_threshold}")


def rotated_nms(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float) -> torch.Tensor:
    """Indices of the boxes that survive greedy NMS, in descending score order.

    Args:
        boxes: (N, 5) float (x, y, l, w, yaw).
        scores: (N,) float; ties keep the lower index first.
        iou_threshold: a box is suppressed by a kept, higher-scoring box when their IoU exceeds this.

    Returns:
        (K,) int64 indices into ``boxes``.
    """
    _check(boxes, scores, iou_threshold)
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.int64, device=boxes.device)
    order = torch.argsort(scores, descending=True, stable=True)
    ordered = boxes[order]
    overlaps = torch.triu(bev_iou(ordered, ordered) > iou_threshold, diagonal=1)  # [j, i]: j earlier than i
    keep = torch.ones(order.shape[0], dtype=torch.bool, device=boxes.device)
    while True:
        updated = ~(overlaps & keep.unsqueeze(1)).any(dim=0)
        if torch.equal(updated, keep):
            break
        keep = updated
    return order[keep]


def batched_rotated_nms(
    boxes: torch.Tensor, scores: torch.Tensor, groups: torch.Tensor, iou_threshold: float
) -> torch.Tensor:
    """NMS applied separately within each group (e.g. frame or class label).

    Args:
        boxes: (N, 5), scores: (N,) as in :func:`rotated_nms`.
        groups: (N,) int64 group id per box; boxes of different groups never suppress each other.

    Returns:
        (K,) int64 indices of the survivors of all groups, in descending score order.
    """
    _check(boxes, scores, iou_threshold)
    if groups.shape != scores.shape:
        raise NmsInputError(f"groups must be (N,) = ({boxes.shape[0]},), got {tuple(groups.shape)}")
    kept = []
    for group in torch.unique(groups):
        members = torch.nonzero(groups == group).squeeze(1)
        kept.append(members[rotated_nms(boxes[members], scores[members], iou_threshold)])
    if not kept:
        return torch.zeros(0, dtype=torch.int64, device=boxes.device)
    survivors = torch.cat(kept)
    return survivors[torch.argsort(scores[survivors], descending=True, stable=True)]
