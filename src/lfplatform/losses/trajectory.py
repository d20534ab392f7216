"""The paper's regression loss L_reg: KL divergence between Laplace distributions on box corners over time.

For every foreground pixel (head class > 0 with an object index) the per-pixel outputs are decoded into a
box trajectory (:func:`lfplatform.geometry.trajectories.decode_trajectories`, with theta the point's own
azimuth atan2(y, x)), and the four BEV corners of the predicted and ground-truth boxes are compared at every
step t = 0..T where the ground truth exists:

- Frame. The corner errors at step t are rotated by R_{phi_t}^T, phi_t the *predicted* orientation at t, so x
  is along-track and y cross-track; b^x_t scales the x errors and b^y_t the y errors of all four corners.
  phi_t is detached for this rotation: it only picks the axes in which the scales are measured. With a
  gradient through it the network could lower the loss by turning the frame until the error falls on the
  axis with the larger predicted scale instead of correcting the box (the corners themselves still carry
  the full gradient of phi_t).
- Symmetry. The head predicts orientations modulo a half turn (increments in (-90, 90] deg) and a box is
  unchanged by a half turn, but its corner order is not. Each pixel's prediction is therefore matched, per
  step, to whichever of gt yaw and gt yaw + pi is closer to its predicted yaw (the nearest representative
  modulo pi), so corner k of the prediction is compared with the geometrically corresponding GT corner.
- Averaging. The divergence is averaged over the 8 dimensions (4 corners x 2) and over the (object, step)
  pairs where the GT box is valid. Each pixel of an object gets weight 1 / (number of the object's
  foreground pixels), so every object counts once, whatever its point count: near, densely sampled
  objects do not drown far, sparse ones. This is the paper's 1 / (T N D) sum over objects
  (``object_weight="object"``). Two alternatives, for recipes that should not spend the regression signal on
  nearly empty objects: ``"capped"`` gives each pixel 1 / max(n, cap), so an object with n >= cap points
  counts once and a sparser one n / cap times; ``"pixel"`` gives every foreground pixel weight 1 (dense objects
  dominate). The loss is normalised by the total weight either way, so its scale does not change.
- Mean gradient over the horizon. The KL's gradient on a predicted mean is 1 / b times a factor in [0, 1), and
  the predicted scales grow with the horizon (about 0.3 m at t = 0 against several metres at 3 s while the
  forecast is still poor), so the late means learn an order of magnitude slower than the t = 0 box, and
  slower still the worse they are: a wide b is the cheap answer to a large error. ``mean_gradient="kl"`` is
  the paper's divergence as it stands; ``"equalised"`` adds, for each step t, the KL's gradient scaled by
  b_t / b_0 - 1 (per axis, both detached) on the motion of steps 1..t only (the increments d_s and the
  orientation changes), so that every step's motion is pushed as hard as the t = 0 box is at the same error,
  while the t = 0 box (centre, heading, dims) keeps the paper's gradient: c_t = c_0 + sum_s R d_s, and a 3 s
  error of a moving car says nothing about where it is now. The loss value and the gradients on the scales
  are the paper's either way (the added term is zero in value), so the fixed points of means and scales are
  unchanged; only the relative learning rates differ, as with beta-NLL (Seitzer et al., ICLR 2022).
- Box gradient. The corners couple the box's parts: while the heading is uncertain, a shorter box moves its
  corners less under a heading error (and the cross-track scale is the smaller, so those errors weigh more),
  and the joint corner loss (``box_gradient="joint"``, the paper's) pulls the dims below the truth.
  ``"disentangled"`` keeps the loss value and the scales' gradients, but takes each part's gradient from the
  corners of that part with the others at the ground truth: the centres' with the true dims and heading, the
  heading's with the true centres and dims, the dims' with the true centres and heading (the disentangled
  loss of MonoDIS, Simonelli et al., ICCV 2019). With ``equalised`` the motion's boosted gradient is split the
  same way.
"""

from __future__ import annotations

import math

import torch

from lfplatform.data.batch import Batch
from lfplatform.errors import finite_real
from lfplatform.geometry.boxes import box_corners, rotation_2d
from lfplatform.geometry.projection import spherical_coordinates
from lfplatform.geometry.trajectories import decode_trajectories
from lfplatform.losses.laplace import LossInputError, laplace_kl_from_log_scales
from lfplatform.model.outputs import HeadOutput

OBJECT_WEIGHTS = ("object", "capped", "pixel")
MEAN_GRADIENTS = ("kl", "equalised")
BOX_GRADIENTS = ("joint", "disentangled")


def _check_inputs(out: HeadOutput, batch: Batch, cls_target: torch.Tensor, gt_scale: torch.Tensor | None,
                  step_weights: torch.Tensor | None) -> int:
    """Validate shapes; returns the number of steps T+1."""
    batch_size, _, height, width = out.logits.shape
    if tuple(cls_target.shape) != (batch_size, height, width):
        raise LossInputError(
            f"trajectory_loss: cls_target must be (B, H, W) = {(batch_size, height, width)} like the logits, "
            f"got {tuple(cls_target.shape)}"
        )
    if tuple(batch.obj_index.shape) != (batch_size, height, width):
        raise LossInputError(
            f"trajectory_loss: batch.obj_index is {tuple(batch.obj_index.shape)} but the head output is "
            f"{(batch_size, height, width)}; the head must predict at the current sweep's resolution"
        )
    num_steps = out.displacement.shape[1]
    if batch.boxes.shape[2] != num_steps:
        raise LossInputError(
            f"trajectory_loss: the head predicts {num_steps} steps but batch.boxes has {batch.boxes.shape[2]}; "
            "set the head's number of time steps to the data's T+1"
        )
    for name, value in (("gt_scale", gt_scale), ("step_weights", step_weights)):
        if value is not None and tuple(value.shape) != (num_steps,):
            raise LossInputError(
                f"trajectory_loss: {name} must have shape (T+1,) = ({num_steps},), got {tuple(value.shape)}; "
                "build the curriculum with num_time_steps = T+1"
            )
    return num_steps


def foreground_pixels(batch: Batch, cls_target: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The current sweep's valid pixels with a head class > 0 and an object index: (b, row, col, obj), each (P,)."""
    foreground = (cls_target > 0) & (batch.obj_index >= 0) & batch.valid[:, 0]
    b_idx, row, col = torch.nonzero(foreground, as_tuple=True)
    return b_idx, row, col, batch.obj_index[b_idx, row, col]


def object_pixel_weights(flat_object: torch.Tensor, num_slots: int, object_weight: str, cap: int,
                         dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(P,) regression weight of each foreground pixel: 1 / n ("object"), 1 / max(n, cap) ("capped") or 1
    ("pixel"), n the foreground pixel count of its object; flat_object (P,) indexes the B x N object slots."""
    points_per_object = torch.bincount(flat_object, minlength=num_slots)[flat_object].to(dtype)
    if object_weight == "object":
        return 1.0 / points_per_object
    if object_weight == "capped":
        return 1.0 / points_per_object.clamp_min(float(cap))
    return torch.ones_like(points_per_object)


def trajectory_loss(
    out: HeadOutput,
    batch: Batch,
    cls_target: torch.Tensor,
    gt_scale: torch.Tensor | None = None,
    step_weights: torch.Tensor | None = None,
    uncertainty: bool = True,
    object_weight: str = "object",
    object_weight_cap: int = 20,
    mean_gradient: str = "kl",
    box_gradient: str = "joint",
    centre_gradient_weight: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """L_reg over the foreground pixels of a batch.

    Args:
        out: the head's outputs for B images of H x W pixels and T+1 steps.
        batch: supplies xyz (current sweep, for the pixels' positions and azimuths), obj_index, boxes,
            box_valid.
        cls_target: (B, H, W) int64 head-class index of each pixel; pixels with class > 0 and
            obj_index >= 0 are foreground.
        gt_scale: (T+1,) ground-truth Laplace scale b~_t in metres (the curriculum's ``gt_scale()``);
            required when ``uncertainty`` is True.
        step_weights: (T+1,) per-step weights w_t (the curriculum's ``step_weights()``); None for all ones.
        uncertainty: True for the KL divergence; False for the "No Uncertainty" ablation, an L1 loss on the
            same rotated corners without scales.
        object_weight: per-pixel weight: "object" (1 / n, n the object's foreground pixels: every object
            once), "capped" (1 / max(n, object_weight_cap)) or "pixel" (1).
        object_weight_cap: the cap of "capped", in points (>= 1).
        mean_gradient: "kl" (the paper's divergence) or "equalised" (step t's gradient on the motion of steps
            1..t scaled by b_t / b_0, the t = 0 box's as the KL's, same loss value; see the module docstring).
            Only with ``uncertainty``.
        box_gradient: "joint" (the paper's corner loss) or "disentangled" (each of centre, heading and dims
            gets the gradient of its own corners with the other parts at the ground truth; same loss value and
            scale gradients; see the module docstring).
        centre_gradient_weight: ``disentangled`` only: the centres' gradient (at every step) times this, the
            heading's and the dims' as they are; the loss value does not change. 1 with ``joint``.

    Returns:
        loss: scalar sum_{o,t} w_t v_ot l_ot / sum_{o,t} v_ot, l_ot the object's (pixel-averaged) loss at
            step t and v_ot its GT validity; 0, still attached to every regression output, without foreground.
        per_step: (T+1,) unweighted mean loss over the objects valid at each step (0 where none is),
            still attached to the graph (detach it before logging).

    Raises:
        LossInputError: inconsistent shapes, a missing gt_scale, or an obj_index beyond batch.boxes.
    """
    num_steps = _check_inputs(out, batch, cls_target, gt_scale, step_weights)
    if object_weight not in OBJECT_WEIGHTS:
        raise LossInputError(f"trajectory_loss: object_weight must be one of {', '.join(OBJECT_WEIGHTS)}, got {object_weight!r}")
    if int(object_weight_cap) < 1:
        raise LossInputError(f"trajectory_loss: object_weight_cap must be >= 1 point, got {object_weight_cap}")
    if mean_gradient not in MEAN_GRADIENTS:
        raise LossInputError(f"trajectory_loss: mean_gradient must be one of {', '.join(MEAN_GRADIENTS)}, got {mean_gradient!r}")
    if box_gradient not in BOX_GRADIENTS:
        raise LossInputError(f"trajectory_loss: box_gradient must be one of {', '.join(BOX_GRADIENTS)}, got {box_gradient!r}")
    if not finite_real(centre_gradient_weight) > 0:
        raise LossInputError(f"trajectory_loss: centre_gradient_weight must be a finite weight > 0, got {centre_gradient_weight}")
    if box_gradient == "joint" and centre_gradient_weight != 1.0:
        raise LossInputError(
            "trajectory_loss: centre_gradient_weight needs box_gradient=disentangled (the joint corners do not "
            "separate the centre's gradient); set it to 1 or use disentangled"
        )
    if uncertainty and gt_scale is None:
        raise LossInputError("trajectory_loss: uncertainty=True needs gt_scale (T+1,); pass curriculum.gt_scale()")
    num_objects = batch.boxes.shape[1]
    b_idx, row, col, obj = foreground_pixels(batch, cls_target)
    if obj.numel() and int(obj.max()) >= num_objects:
        raise LossInputError(
            f"trajectory_loss: obj_index reaches {int(obj.max())} but batch.boxes holds {num_objects} objects"
        )

    pred = {name: value.float() for name, value in out.at_pixels(b_idx, row, col).items()}
    xyz = batch.xyz[b_idx, 0, row, col].float()  # (P, 3)
    _, azimuth, _ = spherical_coordinates(xyz)
    traj = decode_trajectories(
        xyz[:, :2], azimuth, pred["log_dims"], pred["displacement"], pred["rotation"], pred["log_scale"]
    )
    pred_dims = traj.dims.unsqueeze(1).expand(-1, num_steps, -1)

    gt = batch.boxes[b_idx, obj].float()  # (P, T+1, 5)
    gt_valid = batch.box_valid[b_idx, obj]  # (P, T+1)
    pred_yaw = traj.yaw.detach()
    gt_yaw = gt[..., 4] + math.pi * torch.round((pred_yaw - gt[..., 4]) / math.pi)
    gt_centers, gt_dims = gt[..., 0:2], gt[..., 2:4]
    gt_corners = box_corners(gt_centers, gt_dims, gt_yaw)  # (P, T+1, 4, 2)
    # R^T a - R^T b = R^T (a - b): rotating the corner error is rotating both corner sets.
    to_track = rotation_2d(pred_yaw).transpose(-1, -2).unsqueeze(2)  # (P, T+1, 1, 2, 2)

    def track_error(centers: torch.Tensor, dims: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
        """(P, T+1, 4, 2) corner errors of the box (centers, dims, yaw), along / cross the predicted track."""
        return torch.einsum("ptkij,ptkj->ptki", to_track, box_corners(centers, dims, yaw) - gt_corners)

    def part_errors(centers: torch.Tensor, dims: torch.Tensor | None,
                    yaw: torch.Tensor) -> list[tuple[float, torch.Tensor]]:
        """(gradient weight, corner errors) whose gradients train the box: the joint box's, or one per part with
        the other parts at the ground truth (``disentangled``; dims None: the dims get no gradient)."""
        if box_gradient == "joint":
            return [(1.0, track_error(centers, dims, yaw))]
        parts = [(centre_gradient_weight, track_error(centers, gt_dims, gt_yaw)),
                 (1.0, track_error(gt_centers, gt_dims, yaw))]
        return parts + ([(1.0, track_error(gt_centers, dims, gt_yaw))] if dims is not None else [])

    def gradient_only(divergence, parts: list[tuple[float, torch.Tensor]]) -> torch.Tensor:
        """Zero in value; the gradient of ``divergence`` at each part's errors, times the part's weight."""
        return sum(weight * (divergence(e) - divergence(e.detach())) for weight, e in parts)

    error = track_error(traj.centers, pred_dims, traj.yaw)
    if uncertainty:
        log_b_gt = torch.log(gt_scale.to(error)).view(1, num_steps, 1, 1)
        log_b = pred["log_scale"].unsqueeze(2)  # (P, T+1, 1, 2)
        log_b_fixed = log_b.detach()
        zero = torch.zeros_like(error)

        def fixed_scale_divergence(e: torch.Tensor) -> torch.Tensor:
            return laplace_kl_from_log_scales(zero, log_b_gt, e, log_b_fixed)

        if box_gradient == "joint":
            per_dim = laplace_kl_from_log_scales(zero, log_b_gt, error, log_b)
        else:  # the joint divergence's value and scale gradients, the means' gradients per part
            per_dim = laplace_kl_from_log_scales(zero, log_b_gt, error.detach(), log_b) + gradient_only(
                fixed_scale_divergence, part_errors(traj.centers, pred_dims, traj.yaw))
        if mean_gradient == "equalised":
            boost = torch.exp(log_b_fixed - log_b_fixed[:, :1])  # b_t / b_0 per axis
            # The same corners with the t = 0 box (centre, yaw, dims) held fixed, so that the boosted gradient
            # reaches the motion increments of steps 1..t only: a late step's error says where the object goes,
            # not where it is now, and must not drag the t = 0 box (c_t = c_0 + sum_s R d_s).
            centers = traj.centers - traj.centers[:, :1] + traj.centers[:, :1].detach()
            yaw = traj.yaw - traj.yaw[:, :1] + traj.yaw[:, :1].detach()
            dims = pred_dims.detach() if box_gradient == "joint" else None
            # zero in value; its gradient is (b_t / b_0 - 1) times the KL's
            per_dim = per_dim + (boost - 1.0) * gradient_only(fixed_scale_divergence, part_errors(centers, dims, yaw))
    elif box_gradient == "joint":
        per_dim = torch.abs(error)
    else:
        per_dim = torch.abs(error.detach()) + gradient_only(torch.abs, part_errors(traj.centers, pred_dims, traj.yaw))
    per_point_step = per_dim.mean(dim=(2, 3))  # (P, T+1)

    per_pixel = object_pixel_weights(b_idx * num_objects + obj, batch.boxes.shape[0] * num_objects, object_weight,
                                     object_weight_cap, per_point_step.dtype)
    weight = gt_valid.to(per_point_step) * per_pixel.unsqueeze(1)  # (P, T+1)
    objects_per_step = weight.sum(dim=0)  # (T+1,) weighted objects valid at each step
    loss_per_step = (weight * per_point_step).sum(dim=0)  # (T+1,) summed over objects
    per_step = loss_per_step / objects_per_step.clamp_min(1.0)
    if step_weights is None:
        step_weights = torch.ones(num_steps, dtype=per_step.dtype, device=per_step.device)
    weighted = (step_weights.to(per_step) * loss_per_step).sum()
    loss = weighted / objects_per_step.sum().clamp_min(1.0)
    if not uncertainty:
        # The scales get no loss here; a zero term keeps the parameters behind them in the graph for DDP.
        loss = loss + 0.0 * out.log_scale.sum()
    return loss, per_step
