"""Per-frame objects from per-pixel head outputs: threshold, decode, cluster, fuse, suppress.

Fusing the points of one cluster (sums over its points i, separately at every step t):

    w_it  = 1 / (b^x_it b^y_it)                               uncertainty weight (inverse corner-scale product)
    c_t   = sum_i w_it c_it / sum_i w_it                      centre
    phi_t = 1/2 atan2(sum_i w_it sin 2 phi_it, sum_i w_it cos 2 phi_it)    mean on the doubled-angle circle
    b_t   = sum_i w_it b_it / sum_i w_it                      along/cross-track scales
    (l, w) = sum_i w_i0 (l_i, w_i) / sum_i w_i0               dimensions, with the t = 0 weights
    score = mean_i p_i                                        mean class probability of the cluster's points
            (score="probability", the paper's), or
    score = mean_i p_i (1 - exp(-r / b^x_0)) (1 - exp(-r / b^y_0))    (score="localised")

``localised`` multiplies the class probability by the probability, under the cluster's own predicted t = 0
Laplace distribution, that its corners lie within r = ``localisation_tolerance`` metres of the truth along and
across track: among equally confident clusters, those the network places tightly rank first. At a strict IoU
that ranking is most of the AP (on the CPU benchmark it doubled AP at 0.7, docs/results.md). It needs scales
the loss has trained: a model trained without uncertainty keeps ``probability``.

With a moving logit in the head (``head.motion_state``) every object also gets ``moving``, the mean over its
points of sigmoid(moving logit); with ``motion_gate`` > 0 an object whose ``moving`` is below the gate keeps its
t = 0 box for the whole horizon (trajectory and yaw held still, the scales as predicted): the regression's
forecasts give parked cars some motion of their own (docs/results.md), and the classifier can veto it.

The doubled-angle mean is only defined up to a half turn (points of one object may decode headings that
differ by pi). The heading at t = 0 takes the half turn that agrees with the weighted vote of the points'
full headings; later steps are unwrapped to be continuous with it. The mean probability (rather than the
max) keeps a single overconfident point from promoting a spurious cluster.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import torch

from lfplatform.decode.clustering import mean_shift_cluster
from lfplatform.decode.nms import batched_rotated_nms
from lfplatform.geometry.trajectories import decode_trajectories, wrap_half_turn
from lfplatform.model.outputs import HeadOutput


class DetectionInputError(ValueError):
    """Head outputs, points or parameters of detect_objects that do not fit together."""


SCORES = ("probability", "localised")


def resolve_postprocess(postprocess: Mapping[str, Any], uncertainty: bool) -> dict[str, Any]:
    """``model.postprocess`` as :func:`detect_objects` takes it: ``score: auto`` becomes ``localised`` when the
    loss trains the uncertainty (``model.loss.uncertainty``) and ``probability`` when it does not."""
    resolved = dict(postprocess)
    if resolved.get("score") == "auto":
        resolved["score"] = "localised" if uncertainty else "probability"
    return resolved


def _check_inputs(
    head: HeadOutput, xyz: torch.Tensor, valid: torch.Tensor, score_threshold: float, bandwidth: float,
    nms_iou: float, max_objects: int, score: str, localisation_tolerance: float, motion_gate: float,
) -> None:
    if head.logits.dim() != 4 or head.logits.shape[1] < 2:
        raise DetectionInputError(
            f"head.logits must be (B, C, H, W) with C >= 2 (background + classes), got {tuple(head.logits.shape)}"
        )
    batch, _, height, width = head.logits.shape
    if xyz.shape != (batch, height, width, 3):
        raise DetectionInputError(f"xyz must be (B, H, W, 3) = {(batch, height, width, 3)}, got {tuple(xyz.shape)}")
    if valid.shape != (batch, height, width) or valid.dtype != torch.bool:
        raise DetectionInputError(f"valid must be a bool (B, H, W) = {(batch, height, width)} mask")
    steps = head.displacement.shape[1] if head.displacement.dim() == 5 else -1
    expected = {
        "log_dims": (batch, 2, height, width),
        "displacement": (batch, steps, 2, height, width),
        "rotation": (batch, steps, 2, height, width),
        "log_scale": (batch, steps, 2, height, width),
    }
    for name, shape in expected.items():
        actual = tuple(getattr(head, name).shape)
        if actual != shape:
            raise DetectionInputError(f"head.{name} must be {shape} to match the logits, got {actual}")
    if not 0.0 <= score_threshold <= 1.0:
        raise DetectionInputError(f"score_threshold must lie in [0, 1], got {score_threshold}")
    if not bandwidth > 0:
        raise DetectionInputError(f"bandwidth must be > 0 metres, got {bandwidth}")
    if not 0.0 <= nms_iou <= 1.0:
        raise DetectionInputError(f"nms_iou must lie in [0, 1], got {nms_iou}")
    if max_objects < 0:
        raise DetectionInputError(f"max_objects must be >= 0, got {max_objects}")
    if score not in SCORES:
        raise DetectionInputError(f"score must be one of {', '.join(SCORES)}, got {score!r}")
    if not localisation_tolerance > 0:
        raise DetectionInputError(f"localisation_tolerance must be > 0 metres, got {localisation_tolerance}")
    if not 0.0 <= motion_gate <= 1.0:
        raise DetectionInputError(f"motion_gate must lie in [0, 1] (0: off), got {motion_gate}")
    if motion_gate > 0 and head.moving_logit is None:
        raise DetectionInputError("motion_gate > 0 needs a head with a moving logit (head.motion_state=true); set it to 0")
    if head.moving_logit is not None and tuple(head.moving_logit.shape) != (batch, height, width):
        raise DetectionInputError(
            f"head.moving_logit must be {(batch, height, width)} to match the logits, got {tuple(head.moving_logit.shape)}"
        )


def _segment_sum(values: torch.Tensor, segment: torch.Tensor, count: int) -> torch.Tensor:
    """Sum (P, ...) values into (count, ...) by the (P,) segment ids."""
    return values.new_zeros((count, *values.shape[1:])).index_add_(0, segment, values)


def _empty_frame(steps: int, dtype: torch.dtype, device: torch.device, moving: bool) -> dict[str, torch.Tensor]:
    frame = {
        "boxes": torch.zeros(0, 5, dtype=dtype, device=device),
        "scores": torch.zeros(0, dtype=dtype, device=device),
        "labels": torch.zeros(0, dtype=torch.int64, device=device),
        "trajectory": torch.zeros(0, steps, 2, dtype=dtype, device=device),
        "yaw": torch.zeros(0, steps, dtype=dtype, device=device),
        "scale": torch.zeros(0, steps, 2, dtype=dtype, device=device),
        "dims": torch.zeros(0, 2, dtype=dtype, device=device),
    }
    if moving:
        frame["moving"] = torch.zeros(0, dtype=dtype, device=device)
    return frame


@torch.no_grad()
def detect_objects(
    head: HeadOutput,
    xyz: torch.Tensor,
    valid: torch.Tensor,
    *,
    score_threshold: float = 0.1,
    bandwidth: float = 1.0,
    nms_iou: float = 0.5,
    max_objects: int = 200,
    score: str = "probability",
    localisation_tolerance: float = 0.2,
    motion_gate: float = 0.0,
) -> list[dict[str, torch.Tensor]]:
    """Objects of every frame of the batch (inference only: runs without autograd).

    Args:
        head: outputs for B frames, C classes (0 = background), H x W pixels, T+1 steps.
        xyz: (B, H, W, 3) sensor-frame point of each pixel of the current sweep.
        valid: (B, H, W) bool, pixels that hold a return.
        score_threshold: a pixel is foreground when its best non-background probability reaches this.
        bandwidth: mean-shift bandwidth (metres) on the predicted t = 0 centres.
        nms_iou: rotated-NMS IoU threshold, applied per class label.
        max_objects: at most this many objects per frame, highest scores first.
        score: ``probability`` (mean class probability) or ``localised`` (times the probability that the t = 0
            corners lie within ``localisation_tolerance`` metres along and across track; see the module doc).
        localisation_tolerance: r of the ``localised`` score, metres (> 0).
        motion_gate: objects whose ``moving`` probability is below this keep their t = 0 box at every step (0:
            off); needs the head's moving logit.

    Returns:
        B dicts, each with N objects in descending score order: boxes (N, 5) (x, y, l, w, yaw) at t = 0,
        scores (N,), labels (N,) int64 in [1, C), trajectory (N, T+1, 2), yaw (N, T+1), scale (N, T+1, 2),
        dims (N, 2), and with the head's moving logit moving (N,), the probability that the object moves.
    """
    _check_inputs(head, xyz, valid, score_threshold, bandwidth, nms_iou, max_objects, score, localisation_tolerance,
                  motion_gate)
    has_moving = head.moving_logit is not None
    batch, num_classes = head.logits.shape[:2]
    steps = head.displacement.shape[1]
    dtype, device = head.log_dims.dtype, head.logits.device

    probabilities = torch.softmax(head.logits, dim=1)
    best_probability, best_class = probabilities[:, 1:].max(dim=1)  # (B, H, W)
    foreground = valid & (best_probability >= score_threshold)
    frame, row, col = torch.nonzero(foreground, as_tuple=True)
    if frame.numel() == 0:
        return [_empty_frame(steps, dtype, device, has_moving) for _ in range(batch)]
    point_probability = best_probability[frame, row, col].to(dtype)
    point_label = best_class[frame, row, col] + 1

    xy = xyz[frame, row, col, :2].to(dtype)
    regression = head.at_pixels(frame, row, col)
    tracks = decode_trajectories(
        xy, torch.atan2(xy[:, 1], xy[:, 0]), regression["log_dims"], regression["displacement"],
        regression["rotation"], regression["log_scale"],
    )
    cluster = mean_shift_cluster(tracks.centers[:, 0], frame * num_classes + point_label, bandwidth)
    num_clusters = int(cluster.max()) + 1

    # Weights are exp(-(s^x + s^y)), shifted by the cluster's largest exponent so they cannot overflow.
    log_weight = -regression["log_scale"].sum(dim=-1)  # (P, T+1)
    largest = torch.full((num_clusters, steps), -math.inf, dtype=dtype, device=device).scatter_reduce(
        0, cluster.unsqueeze(1).expand(-1, steps), log_weight, reduce="amax"
    )
    weight = torch.exp(log_weight - largest[cluster])  # (P, T+1), the best point of each cluster weighs 1
    total_weight = _segment_sum(weight, cluster, num_clusters)

    centers = _segment_sum(weight.unsqueeze(-1) * tracks.centers, cluster, num_clusters) / total_weight.unsqueeze(-1)
    scale = _segment_sum(weight.unsqueeze(-1) * tracks.scale, cluster, num_clusters) / total_weight.unsqueeze(-1)
    dims = _segment_sum(weight[:, :1] * tracks.dims, cluster, num_clusters) / total_weight[:, :1]

    doubled = _segment_sum(
        weight.unsqueeze(-1) * torch.stack([torch.cos(2 * tracks.yaw), torch.sin(2 * tracks.yaw)], dim=-1),
        cluster, num_clusters,
    )
    axis = 0.5 * torch.atan2(doubled[..., 1], doubled[..., 0])  # (K, T+1), defined modulo pi
    heading_vote = _segment_sum(
        weight[:, 0:1] * torch.stack([torch.cos(tracks.yaw[:, 0]), torch.sin(tracks.yaw[:, 0])], dim=-1),
        cluster, num_clusters,
    )
    agrees = heading_vote[:, 0] * torch.cos(axis[:, 0]) + heading_vote[:, 1] * torch.sin(axis[:, 0]) >= 0
    start = torch.where(agrees, axis[:, 0], axis[:, 0] + math.pi)
    turns = wrap_half_turn(axis[:, 1:] - axis[:, :-1])
    yaw = torch.cat([start.unsqueeze(1), start.unsqueeze(1) + torch.cumsum(turns, dim=1)], dim=1)
    yaw = torch.remainder(yaw + math.pi, 2 * math.pi) - math.pi

    members = _segment_sum(torch.ones_like(point_probability), cluster, num_clusters)
    score_value = _segment_sum(point_probability, cluster, num_clusters) / members
    if score == "localised":
        within = 1.0 - torch.exp(-localisation_tolerance / scale[:, 0].clamp_min(1e-12))  # (K, 2) along, across
        score_value = score_value * within.prod(dim=1)
    if has_moving:
        moving = _segment_sum(torch.sigmoid(head.moving_logit[frame, row, col].to(dtype)), cluster, num_clusters) / members
        held = (moving < motion_gate).view(-1, 1)
        centers = torch.where(held.unsqueeze(-1), centers[:, :1].expand_as(centers), centers)
        yaw = torch.where(held, yaw[:, :1].expand_as(yaw), yaw)
    cluster_frame = torch.zeros(num_clusters, dtype=torch.int64, device=device).scatter_(0, cluster, frame)
    cluster_label = torch.zeros(num_clusters, dtype=torch.int64, device=device).scatter_(0, cluster, point_label)
    boxes = torch.cat([centers[:, 0], dims, yaw[:, :1]], dim=1)

    detections = []
    for index in range(batch):
        in_frame = torch.nonzero(cluster_frame == index).squeeze(1)
        if in_frame.numel() == 0:
            detections.append(_empty_frame(steps, dtype, device, has_moving))
            continue
        kept = in_frame[batched_rotated_nms(boxes[in_frame], score_value[in_frame], cluster_label[in_frame], nms_iou)]
        kept = kept[:max_objects]
        detections.append(
            {
                "boxes": boxes[kept],
                "scores": score_value[kept],
                "labels": cluster_label[kept],
                "trajectory": centers[kept],
                "yaw": yaw[kept],
                "scale": scale[kept],
                "dims": dims[kept],
                **({"moving": moving[kept]} if has_moving else {}),
            }
        )
    return detections
