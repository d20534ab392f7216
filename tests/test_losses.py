"""Tests of the LaserFlow training objectives: Laplace KL, focal loss, corner trajectory loss, total loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from lfplatform.curriculum import NoCurriculum, UncertaintyCurriculum
from lfplatform.data.batch import Batch
from lfplatform.geometry.trajectories import decode_trajectories, encode_trajectories
from lfplatform.geometry.boxes import rotation_2d
from lfplatform.losses import (
    LaserFlowLoss,
    LossInputError,
    focal_loss,
    heading_vector_loss,
    laplace_kl,
    motion_state_loss,
    moving_targets,
    trajectory_loss,
)
from lfplatform.model.outputs import HeadOutput


# --------------------------------------------------------------------------------------------- Laplace KL


def _kl_by_integration(mu_gt: float, b_gt: float, mu: float, b: float) -> float:
    x = np.linspace(-80.0, 80.0, 2_000_001)
    log_p = -math.log(2 * b_gt) - np.abs(x - mu_gt) / b_gt
    log_q = -math.log(2 * b) - np.abs(x - mu) / b
    return float(np.trapz(np.exp(log_p) * (log_p - log_q), x))


@pytest.mark.parametrize(
    "mu_gt, b_gt, mu, b",
    [(0.3, 0.5, -0.7, 1.2), (0.0, 2.0, 1.0, 0.3), (1.5, 0.2, 1.5, 0.9), (-2.0, 1.0, 3.0, 4.0)],
)
def test_laplace_kl_matches_numerical_integration(mu_gt, b_gt, mu, b):
    value = laplace_kl(torch.tensor(mu_gt, dtype=torch.float64), b_gt, torch.tensor(mu, dtype=torch.float64), b)
    assert value.item() == pytest.approx(_kl_by_integration(mu_gt, b_gt, mu, b), rel=1e-5, abs=1e-7)


def test_laplace_kl_zero_for_equal_distributions_and_positive_otherwise():
    mu = torch.tensor([0.0, 1.0, -3.0])
    b = torch.tensor([0.1, 1.0, 5.0])
    assert torch.allclose(laplace_kl(mu, b, mu, b), torch.zeros(3), atol=1e-7)
    assert (laplace_kl(mu, b, mu + 0.2, b * 1.5) > 0).all()


def test_laplace_kl_broadcasts_and_log_b_matches_b():
    mu_gt = torch.zeros(4, 1)
    mu = torch.linspace(-1, 1, 3)
    b = torch.tensor([0.2, 0.5, 1.0])
    by_scale = laplace_kl(mu_gt, 0.3, mu, b)
    by_log = laplace_kl(mu_gt, 0.3, mu, log_b=torch.log(b))
    assert by_scale.shape == (4, 3)
    assert torch.allclose(by_scale, by_log)


def test_laplace_kl_gradient_matches_closed_form():
    mu_gt = torch.tensor([0.0, 0.5, -1.0, 2.0], dtype=torch.float64)
    b_gt = torch.tensor([0.3, 1.0, 0.05, 2.0], dtype=torch.float64)
    b = torch.tensor([0.7, 0.4, 1.5, 2.0], dtype=torch.float64)
    mu = torch.tensor([0.4, -0.2, -0.9, 7.0], dtype=torch.float64, requires_grad=True)
    laplace_kl(mu_gt, b_gt, mu, b).sum().backward()
    error = (mu - mu_gt).detach()
    closed_form = torch.sign(error) / b * (1 - torch.exp(-error.abs() / b_gt))
    assert torch.allclose(mu.grad, closed_form, rtol=1e-10)


def test_laplace_kl_is_stable_at_extremes():
    mu_gt = torch.zeros(3)
    b_gt = torch.full((3,), 1e-6, requires_grad=True)
    mu = torch.tensor([1e4, -1e4, 0.0], requires_grad=True)
    log_b = torch.tensor([0.0, math.log(1e-6), math.log(1e-6)], requires_grad=True)
    value = laplace_kl(mu_gt, b_gt, mu, log_b=log_b)
    value.sum().backward()
    for tensor in (value, mu.grad, b_gt.grad, log_b.grad):
        assert torch.isfinite(tensor).all()
    # exp(-d / b~) underflows to 0: KL = log(b / b~) + d / b - 1.
    assert value[0].item() == pytest.approx(math.log(1e6) + 1e4 - 1, rel=1e-6)
    assert value[1].item() == pytest.approx(1e10, rel=1e-5)
    assert value[2].item() == pytest.approx(0.0, abs=1e-6)
    assert mu.grad[0].item() == pytest.approx(1.0)


def test_laplace_kl_rejects_bad_scales():
    with pytest.raises(LossInputError, match="b_gt must be > 0"):
        laplace_kl(torch.zeros(2), torch.tensor([1.0, 0.0]), torch.zeros(2), torch.ones(2))
    with pytest.raises(LossInputError, match="predicted scale b must be > 0"):
        laplace_kl(torch.zeros(2), 1.0, torch.zeros(2), torch.tensor([1.0, -1.0]))
    with pytest.raises(LossInputError, match="exactly one of b"):
        laplace_kl(torch.zeros(2), 1.0, torch.zeros(2), torch.ones(2), log_b=torch.zeros(2))
    assert issubclass(LossInputError, ValueError)


# --------------------------------------------------------------------------------------------- focal loss


def test_focal_loss_matches_hand_computation():
    logits = torch.tensor([[1.0, 2.0, 0.0], [0.5, -1.0, 3.0], [0.0, 0.0, 0.0]]).T.reshape(1, 3, 1, 3)
    target = torch.tensor([[[1, 0, 2]]])
    valid = torch.tensor([[[True, True, False]]])
    expected = []
    for pixel, cls in ((0, 1), (1, 0)):
        z = logits[0, :, 0, pixel].tolist()
        p = math.exp(z[cls]) / sum(math.exp(v) for v in z)
        expected.append(-((1 - p) ** 2) * math.log(p))
    assert focal_loss(logits, target, valid, gamma=2.0).item() == pytest.approx(sum(expected) / 2, rel=1e-6)


def test_focal_loss_with_gamma_zero_is_cross_entropy_over_valid_pixels():
    generator = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 4, 3, 5, generator=generator)
    target = torch.randint(0, 4, (2, 3, 5), generator=generator)
    valid = torch.rand(2, 3, 5, generator=generator) > 0.4
    reference = F.cross_entropy(logits.permute(0, 2, 3, 1)[valid], target[valid])
    assert focal_loss(logits, target, valid, gamma=0.0).item() == pytest.approx(reference.item(), rel=1e-6)


def test_focal_loss_ignores_invalid_pixels_and_down_weights_easy_ones():
    generator = torch.Generator().manual_seed(1)
    logits = torch.randn(1, 3, 2, 4, generator=generator)
    target = torch.randint(0, 3, (1, 2, 4), generator=generator)
    valid = torch.ones(1, 2, 4, dtype=torch.bool)
    valid[0, 1] = False
    changed_logits, changed_target = logits.clone(), target.clone()
    changed_logits[0, :, 1] = 50.0 * torch.randn(3, 4, generator=generator)
    changed_target[0, 1] = -7  # garbage where there is no point
    assert focal_loss(logits, target, valid).item() == pytest.approx(
        focal_loss(changed_logits, changed_target, valid).item()
    )
    assert focal_loss(logits, target, valid, gamma=2.0) < focal_loss(logits, target, valid, gamma=0.0)


def test_focal_loss_without_valid_pixels_is_zero_and_attached():
    logits = torch.randn(1, 2, 2, 2, requires_grad=True)
    loss = focal_loss(logits, torch.zeros(1, 2, 2, dtype=torch.long), torch.zeros(1, 2, 2, dtype=torch.bool))
    loss.backward()
    assert loss.item() == 0.0 and logits.grad is not None and torch.isfinite(logits.grad).all()


def test_focal_loss_gamma_zero_gradient_is_finite_at_certainty():
    logits = torch.tensor([[200.0, -200.0]]).reshape(1, 2, 1, 1).requires_grad_()
    focal_loss(logits, torch.zeros(1, 1, 1, dtype=torch.long), torch.ones(1, 1, 1, dtype=torch.bool), 0.0).backward()
    assert torch.isfinite(logits.grad).all()


def test_focal_loss_rejects_bad_input():
    logits = torch.zeros(1, 3, 2, 2)
    valid = torch.ones(1, 2, 2, dtype=torch.bool)
    with pytest.raises(LossInputError, match=r"\[0, 3\)"):
        focal_loss(logits, torch.full((1, 2, 2), 3), valid)
    with pytest.raises(LossInputError, match="must be \\(B, H, W\\)"):
        focal_loss(logits, torch.zeros(1, 2, 3, dtype=torch.long), valid)
    with pytest.raises(LossInputError, match="int64"):
        focal_loss(logits, torch.zeros(1, 2, 2, dtype=torch.int32), valid)
    with pytest.raises(LossInputError, match="gamma"):
        focal_loss(logits, torch.zeros(1, 2, 2, dtype=torch.long), valid, gamma=-1.0)


# --------------------------------------------------------------------------------------- trajectory loss

NUM_STEPS = 3
HEIGHT, WIDTH = 2, 8


def _object_track(x: float, y: float, yaw: float, speed: float, yaw_rate: float, length=4.0, width=1.8):
    """(T+1, 5) boxes of an object moving along its heading."""
    t = torch.arange(NUM_STEPS, dtype=torch.float32)
    yaws = yaw + yaw_rate * t
    xs = x + speed * t * math.cos(yaw)
    ys = y + speed * t * math.sin(yaw)
    return torch.stack([xs, ys, torch.full_like(t, length), torch.full_like(t, width), yaws], dim=-1)


def _make_case(tracks, pixels, scale=0.05, batch_size=1):
    """Batch + perfect HeadOutput (leaf tensors) for objects ``tracks`` and foreground ``pixels``.

    Args:
        tracks: list per sample of lists of (T+1, 5) tracks.
        pixels: list of (sample, row, col, object index); each pixel's point lies near its object's centre.
        scale: predicted Laplace scale b (both axes, all steps).
    """
    num_objects = max(len(t) for t in tracks)
    boxes = torch.zeros(batch_size, num_objects, NUM_STEPS, 5)
    box_valid = torch.zeros(batch_size, num_objects, NUM_STEPS, dtype=torch.bool)
    box_class = torch.zeros(batch_size, num_objects, dtype=torch.long)
    for b, sample_tracks in enumerate(tracks):
        for k, track in enumerate(sample_tracks):
            boxes[b, k], box_valid[b, k], box_class[b, k] = track, True, 1
    xyz = torch.zeros(batch_size, 1, HEIGHT, WIDTH, 3)
    valid = torch.zeros(batch_size, 1, HEIGHT, WIDTH, dtype=torch.bool)
    cls = torch.zeros(batch_size, HEIGHT, WIDTH, dtype=torch.long)
    obj_index = torch.full((batch_size, HEIGHT, WIDTH), -1, dtype=torch.long)
    log_dims = torch.zeros(batch_size, 2, HEIGHT, WIDTH)
    displacement = torch.zeros(batch_size, NUM_STEPS, 2, HEIGHT, WIDTH)
    rotation = torch.zeros(batch_size, NUM_STEPS, 2, HEIGHT, WIDTH)
    rotation[:, :, 0] = 1.0
    for b, row, col, k in pixels:
        offset = torch.tensor([0.3 * (col % 3) - 0.3, 0.2 * row - 0.1])
        point = boxes[b, k, 0, :2] + offset
        xyz[b, 0, row, col] = torch.tensor([point[0], point[1], 0.5])
        valid[b, 0, row, col], cls[b, row, col], obj_index[b, row, col] = True, 1, k
        azimuth = torch.atan2(point[1], point[0]).reshape(1)
        ld, disp, rot = encode_trajectories(
            point.reshape(1, 2), azimuth, boxes[b, k, :, :2][None], boxes[b, k, :, 4][None], boxes[b, k, 0, 2:4][None]
        )
        log_dims[b, :, row, col], displacement[b, :, :, row, col], rotation[b, :, :, row, col] = ld[0], disp[0], rot[0]
    batch = Batch(
        images=torch.zeros(batch_size, 1, 3, HEIGHT, WIDTH),
        xyz=xyz,
        valid=valid,
        sweep_to_current=torch.eye(4).expand(batch_size, 1, 4, 4).clone(),
        cls=cls,
        obj_index=obj_index,
        boxes=boxes,
        box_valid=box_valid,
        box_class=box_class,
    )
    out = HeadOutput(
        logits=torch.zeros(batch_size, 2, HEIGHT, WIDTH, requires_grad=True),
        log_dims=log_dims.requires_grad_(),
        displacement=displacement.requires_grad_(),
        rotation=rotation.requires_grad_(),
        log_scale=torch.full((batch_size, NUM_STEPS, 2, HEIGHT, WIDTH), math.log(scale), requires_grad=True),
    )
    return batch, out


def _shift_along_track(out, batch, pixel, step, along, cross):
    """Move the predicted centre at ``step`` (and so all later ones) by (along, cross) in the object's frame."""
    b, row, col, k = pixel
    yaw = batch.boxes[b, k, step, 4]
    world = rotation_2d(yaw) @ torch.tensor([along, cross])
    azimuth = torch.atan2(batch.xyz[b, 0, row, col, 1], batch.xyz[b, 0, row, col, 0])
    with torch.no_grad():
        out.displacement[b, step, :, row, col] += rotation_2d(azimuth).T @ world


# Object 2 heads > 90 deg away from its points' azimuth: its prediction decodes to gt yaw - pi.
TRACKS = [
    [
        _object_track(10.0, 3.0, 0.4, 1.5, 0.1),
        _object_track(-6.0, 8.0, 2.5, 0.8, -0.2),
        _object_track(12.0, -4.0, 2.0, 1.0, 0.15),
    ]
]


def test_perfect_prediction_with_matching_scales_gives_zero_loss():
    pixels = [(0, 0, 1, 0), (0, 0, 2, 0), (0, 1, 5, 1), (0, 1, 6, 2)]
    batch, out = _make_case(TRACKS, pixels, scale=0.01)
    point = batch.xyz[0, 0, 1, 6]
    decoded = decode_trajectories(
        point[None, :2], torch.atan2(point[1], point[0])[None], out.log_dims[0, :, 1, 6][None],
        out.displacement[0, :, :, 1, 6][None], out.rotation[0, :, :, 1, 6][None], out.log_scale[0, :, :, 1, 6][None],
    )
    assert torch.allclose(decoded.yaw[0], batch.boxes[0, 2, :, 4] - math.pi, atol=1e-5)  # the half-turn case
    loss, per_step = trajectory_loss(out, batch, batch.cls, gt_scale=torch.full((NUM_STEPS,), 0.01))
    assert loss.item() == pytest.approx(0.0, abs=1e-4)
    assert torch.allclose(per_step, torch.zeros(NUM_STEPS), atol=1e-4)
    l1, _ = trajectory_loss(out, batch, batch.cls, uncertainty=False)
    assert l1.item() == pytest.approx(0.0, abs=1e-4)


def test_loss_is_invariant_to_points_per_object():
    pixels = [(0, 0, 1, 0), (0, 1, 5, 1)]
    shifts = [(1, 0.4, -0.1), (2, 0.0, 0.3)]  # (step, along, cross) per pixel
    gt_scale = torch.full((NUM_STEPS,), 0.05)
    batch, out = _make_case(TRACKS, pixels)
    for pixel, shift in zip(pixels, shifts):
        _shift_along_track(out, batch, pixel, *shift)
    loss, per_step = trajectory_loss(out, batch, batch.cls, gt_scale)

    # Duplicate object 0's pixel (point and prediction) into three more pixels.
    for target_col in (2, 3, 7):
        for name in ("log_dims", "displacement", "rotation", "log_scale"):
            tensor = getattr(out, name)
            with torch.no_grad():
                tensor[..., 0, target_col] = tensor[..., 0, 1]
        batch.xyz[0, 0, 0, target_col] = batch.xyz[0, 0, 0, 1]
        batch.valid[0, 0, 0, target_col] = True
        batch.cls[0, 0, target_col] = 1
        batch.obj_index[0, 0, target_col] = 0
    loss_dup, per_step_dup = trajectory_loss(out, batch, batch.cls, gt_scale)
    assert loss_dup.item() == pytest.approx(loss.item(), rel=1e-6)
    assert torch.allclose(per_step_dup, per_step, rtol=1e-6)

    # Every object counts once: the loss is the mean of the single-object losses.
    singles = []
    for pixel, shift in zip(pixels, shifts):
        batch_one, out_one = _make_case(TRACKS, [pixel])
        _shift_along_track(out_one, batch_one, pixel, *shift)
        singles.append(trajectory_loss(out_one, batch_one, batch_one.cls, gt_scale)[0].item())
    assert loss.item() == pytest.approx(sum(singles) / 2, rel=1e-5)


@pytest.mark.parametrize("along, cross", [(0.3, 0.0), (0.0, 0.3)])
def test_along_and_cross_track_errors_use_their_own_scale(along, cross):
    pixel = (0, 0, 1, 0)
    batch, out = _make_case(TRACKS, [pixel])
    _shift_along_track(out, batch, pixel, NUM_STEPS - 1, along, cross)  # only the last step moves
    b_x, b_y, b_gt = 0.2, 0.7, 0.05
    with torch.no_grad():
        out.log_scale[:, :, 0] = math.log(b_x)
        out.log_scale[:, :, 1] = math.log(b_y)
    loss, per_step = trajectory_loss(out, batch, batch.cls, torch.full((NUM_STEPS,), b_gt))
    def kl(error: float, b: float) -> float:
        return laplace_kl(torch.tensor(0.0), b_gt, torch.tensor(error), torch.tensor(b)).item()

    # Mean over 4 corners x 2 axes; every corner carries the same along- and cross-track error.
    expected_last = (kl(along, b_x) + kl(cross, b_y)) / 2
    expected_still = (kl(0.0, b_x) + kl(0.0, b_y)) / 2
    assert per_step[-1].item() == pytest.approx(expected_last, rel=1e-4)
    assert torch.allclose(per_step[:-1], torch.full((NUM_STEPS - 1,), expected_still), rtol=1e-4, atol=1e-6)
    assert loss.item() == pytest.approx(per_step.mean().item(), rel=1e-5)

    l1, l1_step = trajectory_loss(out, batch, batch.cls, uncertainty=False)
    assert l1_step[-1].item() == pytest.approx((along + cross) / 2, rel=1e-4)
    assert l1.item() == pytest.approx((along + cross) / 2 / NUM_STEPS, rel=1e-4)


def test_invalid_steps_are_ignored_and_step_weights_apply():
    pixel = (0, 0, 1, 0)
    batch, out = _make_case(TRACKS, [pixel, (0, 1, 5, 1)])
    _shift_along_track(out, batch, pixel, 2, 5.0, 0.0)
    batch.box_valid[0, 0, 2] = False
    loss, per_step = trajectory_loss(out, batch, batch.cls, uncertainty=False)
    assert loss.item() == pytest.approx(0.0, abs=1e-4)
    _shift_along_track(out, batch, pixel, 1, 0.2, 0.0)  # moves steps 1 and 2; step 2 is not labelled
    weights = torch.tensor([0.5, 2.0, 0.5])
    loss, per_step = trajectory_loss(out, batch, batch.cls, step_weights=weights, uncertainty=False)
    # Step 1: two objects valid, one with L1 0.1 -> 0.05. Pairs valid: 2 + 2 + 1 = 5.
    assert per_step[1].item() == pytest.approx(0.05, rel=1e-4)
    assert loss.item() == pytest.approx(2.0 * 0.1 / 5, rel=1e-4)


def test_no_foreground_gives_zero_loss_attached_to_every_output():
    for uncertainty in (True, False):
        batch, out = _make_case(TRACKS, [])
        loss, per_step = trajectory_loss(out, batch, batch.cls, torch.full((NUM_STEPS,), 0.05), uncertainty=uncertainty)
        loss.backward()
        assert loss.item() == 0.0 and per_step.shape == (NUM_STEPS,)
        for name in ("log_dims", "displacement", "rotation", "log_scale"):
            assert getattr(out, name).grad is not None, name


def test_trajectory_loss_rejects_inconsistent_inputs():
    batch, out = _make_case(TRACKS, [(0, 0, 1, 0)])
    with pytest.raises(LossInputError, match="gt_scale must have shape"):
        trajectory_loss(out, batch, batch.cls, torch.full((NUM_STEPS + 1,), 0.05))
    with pytest.raises(LossInputError, match="needs gt_scale"):
        trajectory_loss(out, batch, batch.cls)
    with pytest.raises(LossInputError, match="cls_target must be"):
        trajectory_loss(out, batch, batch.cls[:, :1], torch.full((NUM_STEPS,), 0.05))
    batch.obj_index[0, 0, 1] = 5
    with pytest.raises(LossInputError, match="obj_index reaches 5"):
        trajectory_loss(out, batch, batch.cls, torch.full((NUM_STEPS,), 0.05))


# ----------------------------------------------------------------------------------------- total loss


def test_laserflow_loss_combines_terms_with_curriculum():
    pixel = (0, 0, 1, 0)
    batch, out = _make_case(TRACKS, [pixel, (0, 1, 5, 1)], scale=1.5)
    _shift_along_track(out, batch, pixel, 1, 0.3, 0.1)
    curriculum = UncertaintyCurriculum(NUM_STEPS)
    curriculum.set_alpha(0.5)
    losses = LaserFlowLoss(lambda_reg=4.0, gamma=2.0)(out, batch, batch.cls, curriculum)
    assert set(losses) == {"total", "cls", "reg", "heading", "reg_t"} and losses["reg_t"].shape == (NUM_STEPS,)
    cls = focal_loss(out.logits, batch.cls, batch.valid[:, 0], 2.0)
    reg, _ = trajectory_loss(out, batch, batch.cls, curriculum.gt_scale())
    assert losses["cls"].item() == pytest.approx(cls.item())
    assert losses["reg"].item() == pytest.approx(reg.item())
    assert losses["total"].item() == pytest.approx(cls.item() + 4.0 * reg.item())
    # A wider ground truth on the later steps lowers their loss (for a non-underestimating prediction).
    assert losses["reg"] < LaserFlowLoss()(out, batch, batch.cls, NoCurriculum(NUM_STEPS))["reg"]
    losses["total"].backward()
    assert all(torch.isfinite(t.grad).all() for t in (out.logits, out.displacement, out.log_scale))


def test_laserflow_loss_validates_parameters():
    with pytest.raises(LossInputError, match="lambda_reg"):
        LaserFlowLoss(lambda_reg=-1.0)
    with pytest.raises(LossInputError, match="gamma"):
        LaserFlowLoss(gamma=-0.5)


# ------------------------------------------------------------------------------ the CPU recipe's switches


def test_focal_loss_foreground_normaliser_divides_the_same_sum_by_the_object_pixels():
    generator = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 3, 4, 5, generator=generator)
    target = torch.randint(0, 3, (2, 4, 5), generator=generator)
    target[0] = 0  # the first image is all background
    valid = torch.rand(2, 4, 5, generator=generator) > 0.3
    per_pixel_mean = focal_loss(logits, target, valid, gamma=2.0)
    foreground = focal_loss(logits, target, valid, gamma=2.0, normalizer="foreground")
    assert foreground.item() == pytest.approx(per_pixel_mean.item() * int(valid.sum()) / int((valid & (target > 0)).sum()))
    # an image without objects: the sum over its pixels, divided by 1
    only_background = focal_loss(logits[:1], target[:1], valid[:1], normalizer="foreground")
    p = torch.softmax(logits[:1], 1)[:, 0][valid[:1]]
    assert only_background.item() == pytest.approx((-(1 - p) ** 2 * torch.log(p)).sum().item(), rel=1e-5)
    with pytest.raises(LossInputError, match="normalizer must be one of valid, foreground"):
        focal_loss(logits, target, valid, normalizer="anchors")


def test_capped_and_pixel_object_weights():
    """Object 0 with 4 pixels and object 1 with 1: per object, capped (1 / max(n, cap)) and per pixel."""
    pixels = [(0, 0, 1, 0), (0, 0, 2, 0), (0, 0, 3, 0), (0, 0, 4, 0), (0, 1, 5, 1)]
    gt_scale = torch.full((NUM_STEPS,), 0.05)
    batch, out = _make_case(TRACKS, pixels)
    _shift_along_track(out, batch, (0, 1, 5, 1), 1, 0.5, 0.0)  # only object 1 errs
    single_error = trajectory_loss(out, batch, batch.cls, gt_scale, object_weight="pixel")[1]
    per_object, _ = trajectory_loss(out, batch, batch.cls, gt_scale)  # (0 + e) / 2 objects
    per_pixel, _ = trajectory_loss(out, batch, batch.cls, gt_scale, object_weight="pixel")  # e / 5 pixels
    capped, _ = trajectory_loss(out, batch, batch.cls, gt_scale, object_weight="capped", object_weight_cap=2)
    e = per_object.item() * 2
    assert per_pixel.item() == pytest.approx(e / 5, rel=1e-5)
    # cap 2: object 0 weighs 4 * 1/4 = 1, object 1 weighs 1 * 1/2 = 0.5
    assert capped.item() == pytest.approx(0.5 * e / 1.5, rel=1e-5)
    assert torch.isfinite(single_error).all()
    with pytest.raises(LossInputError, match="object_weight must be one of object, capped, pixel"):
        trajectory_loss(out, batch, batch.cls, gt_scale, object_weight="points")


def test_laserflow_loss_recipe_configs_and_their_errors():
    from lfplatform.losses import LaserFlowLoss

    with pytest.raises(LossInputError, match="model.loss.cls_normalizer must be one of valid, foreground"):
        LaserFlowLoss(cls_normalizer="all")
    with pytest.raises(LossInputError, match="model.loss.object_weight_cap must be >= 1"):
        LaserFlowLoss(object_weight="capped", object_weight_cap=0)
    recipe = LaserFlowLoss(lambda_reg=1.0, cls_normalizer="foreground", object_weight="capped")
    assert "cls_normalizer=foreground" in repr(recipe)


def test_equalised_mean_gradient_keeps_the_value_and_scale_gradients_and_rescales_the_means():
    """mean_gradient="equalised": same loss and d/d(log b); the last step's means pushed b_T / b_0 times harder."""
    pixels = [(0, 0, 1, 0), (0, 0, 2, 0), (0, 1, 5, 1)]
    gt_scale = torch.tensor([0.05, 0.3, 0.6])
    results = {}
    for mode in ("kl", "equalised"):
        batch, out = _make_case(TRACKS, pixels, scale=0.2)
        _shift_along_track(out, batch, (0, 1, 5, 1), NUM_STEPS - 1, 1.5, -0.4)  # only the last step errs
        with torch.no_grad():
            out.log_scale[:, NUM_STEPS - 1] += math.log(8.0)  # b_T = 8 b_0 on both axes
        loss, _ = trajectory_loss(out, batch, batch.cls, gt_scale, mean_gradient=mode)
        loss.backward()
        results[mode] = (loss.detach(), out.displacement.grad.clone(), out.log_scale.grad.clone())
    (loss_kl, disp_kl, scale_kl), (loss_eq, disp_eq, scale_eq) = results["kl"], results["equalised"]
    assert loss_eq.item() == pytest.approx(loss_kl.item(), rel=1e-6)
    assert torch.allclose(scale_eq, scale_kl, atol=1e-7)
    last = disp_kl[0, NUM_STEPS - 1, :, 1, 5]
    assert last.abs().max() > 1e-4
    assert torch.allclose(disp_eq[0, NUM_STEPS - 1, :, 1, 5], 8.0 * last, rtol=1e-4)
    with pytest.raises(LossInputError, match="mean_gradient must be one of kl, equalised"):
        trajectory_loss(out, batch, batch.cls, gt_scale, mean_gradient="l1")

    # A t = 0 offset errs at every step: the t = 0 outputs keep the KL's gradient, the motion gets more.
    grads = {}
    for mode in ("kl", "equalised"):
        batch, out = _make_case(TRACKS, pixels, scale=0.2)
        _shift_along_track(out, batch, (0, 1, 5, 1), 0, 0.7, 0.3)
        with torch.no_grad():
            out.log_scale[:, 1:] += math.log(4.0)
        trajectory_loss(out, batch, batch.cls, gt_scale, mean_gradient=mode)[0].backward()
        grads[mode] = (out.displacement.grad.clone(), out.log_dims.grad.clone(), out.rotation.grad.clone())
    (disp_kl, dims_kl, rot_kl), (disp_eq, dims_eq, rot_eq) = grads["kl"], grads["equalised"]
    assert torch.allclose(disp_eq[:, 0], disp_kl[:, 0], atol=1e-7)
    assert torch.allclose(dims_eq, dims_kl, atol=1e-7)
    assert torch.allclose(rot_eq[:, 0], rot_kl[:, 0], atol=1e-7)
    assert disp_kl[0, 1:, :, 1, 5].abs().max() > 1e-4
    assert (disp_eq[0, 1:, :, 1, 5].norm() - 4.0 * disp_kl[0, 1:, :, 1, 5].norm()).abs() < 1e-3 * disp_eq.norm()
    from lfplatform.losses import LaserFlowLoss

    with pytest.raises(LossInputError, match="model.loss.mean_gradient must be one of kl, equalised"):
        LaserFlowLoss(mean_gradient="beta")


def _turn_heading(out, pixel, step, angle):
    """Turn the predicted heading at ``step`` (and so all later ones) by ``angle`` radians."""
    b, row, col, _ = pixel
    with torch.no_grad():
        out.rotation[b, step, :, row, col] = rotation_2d(torch.tensor(2.0 * angle)) @ out.rotation[b, step, :, row, col]


@pytest.mark.parametrize("uncertainty, mean_gradient", [(True, "kl"), (True, "equalised"), (False, "kl")])
def test_disentangled_box_gradient_keeps_the_value_and_does_not_shrink_the_dims(uncertainty, mean_gradient):
    """box_gradient="disentangled": the joint loss's value and scale gradients; a heading error alone makes the
    joint corner loss pull the (correct) length down, while the disentangled gradient leaves the dims alone."""
    pixel = (0, 0, 1, 0)
    gt_scale = torch.full((NUM_STEPS,), 0.2)
    results = {}
    for mode in ("joint", "disentangled"):
        batch, out = _make_case(TRACKS, [pixel], scale=0.2)  # predicted b = gt b: the KL is flat at zero error
        # the truth's dims are the decoded prediction bit for bit: exp(log(l)) can differ from l by an ulp, and
        # the L1's sign gradient of such a residual is not zero (whether it is depends on the CPU's exp and log)
        batch.boxes[0, 0, :, 2:4] = torch.exp(out.log_dims[0, :, 0, 1]).detach()
        _turn_heading(out, pixel, 0, math.radians(8.0))
        loss, per_step = trajectory_loss(out, batch, batch.cls, gt_scale if uncertainty else None,
                                         uncertainty=uncertainty, mean_gradient=mean_gradient, box_gradient=mode)
        loss.backward()
        results[mode] = (loss.detach(), per_step.detach(), out.log_dims.grad[0, :, 0, 1].clone(),
                         out.log_scale.grad.clone(), out.rotation.grad[0, 0, :, 0, 1].clone())
    (loss_j, step_j, dims_j, scale_j, rot_j), (loss_d, step_d, dims_d, scale_d, rot_d) = results.values()
    assert loss_d.item() == pytest.approx(loss_j.item(), rel=1e-6) and loss_j.item() > 1e-3
    assert torch.allclose(step_d, step_j, rtol=1e-6)
    assert torch.allclose(scale_d, scale_j, atol=1e-7)
    if uncertainty:  # (the L1's sign gradients of the eight corner errors happen to cancel here)
        assert dims_j[0] > 1e-3  # descent shortens the box
    assert dims_d.abs().max() < 1e-5
    assert rot_d.abs().max() > 1e-3  # the heading is still corrected


def test_disentangled_box_gradient_equals_the_joint_one_when_only_the_centre_errs():
    pixels = [(0, 0, 1, 0), (0, 1, 5, 1)]
    gt_scale = torch.full((NUM_STEPS,), 0.2)
    grads = {}
    for mode in ("joint", "disentangled"):
        batch, out = _make_case(TRACKS, pixels, scale=0.2)
        _shift_along_track(out, batch, (0, 1, 5, 1), 0, 0.6, -0.3)
        trajectory_loss(out, batch, batch.cls, gt_scale, box_gradient=mode)[0].backward()
        grads[mode] = (out.displacement.grad.clone(), out.log_dims.grad.clone(), out.rotation.grad.clone())
    for joint, disentangled in zip(grads["joint"], grads["disentangled"]):
        assert torch.allclose(disentangled, joint, atol=1e-5)
    assert grads["joint"][0].abs().max() > 1e-3
    batch, out = _make_case(TRACKS, pixels)
    with pytest.raises(LossInputError, match="box_gradient must be one of joint, disentangled"):
        trajectory_loss(out, batch, batch.cls, gt_scale, box_gradient="monodis")
    from lfplatform.losses import LaserFlowLoss

    with pytest.raises(LossInputError, match="model.loss.box_gradient must be one of joint, disentangled"):
        LaserFlowLoss(box_gradient="separate")


@pytest.mark.parametrize("mean_gradient", ["kl", "equalised"])
def test_centre_gradient_weight_scales_the_centres_gradient_only(mean_gradient):
    """centre_gradient_weight w: same loss value and scale, heading and dims gradients; the displacements'
    gradient (the centre track's) times w."""
    pixels = [(0, 0, 1, 0), (0, 1, 5, 1)]
    gt_scale = torch.full((NUM_STEPS,), 0.2)
    results = {}
    for weight in (1.0, 3.0):
        batch, out = _make_case(TRACKS, pixels, scale=0.2)
        _shift_along_track(out, batch, (0, 1, 5, 1), 0, 0.6, -0.3)
        _shift_along_track(out, batch, (0, 0, 1, 0), 2, -0.4, 0.2)
        _turn_heading(out, (0, 0, 1, 0), 0, math.radians(6.0))
        with torch.no_grad():
            out.log_dims[0, 0, 1, 5] += 0.1
        loss, _ = trajectory_loss(out, batch, batch.cls, gt_scale, mean_gradient=mean_gradient,
                                  box_gradient="disentangled", centre_gradient_weight=weight)
        loss.backward()
        results[weight] = (loss.detach(), out.displacement.grad.clone(), out.rotation.grad.clone(),
                           out.log_dims.grad.clone(), out.log_scale.grad.clone())
    (loss_1, disp_1, rot_1, dims_1, scale_1), (loss_3, disp_3, rot_3, dims_3, scale_3) = results.values()
    assert loss_3.item() == pytest.approx(loss_1.item(), rel=1e-6)
    assert disp_1.abs().max() > 1e-3 and rot_1.abs().max() > 1e-3 and dims_1.abs().max() > 1e-3
    assert torch.allclose(disp_3, 3.0 * disp_1, atol=1e-6)
    for unchanged_3, unchanged_1 in ((rot_3, rot_1), (dims_3, dims_1), (scale_3, scale_1)):
        assert torch.allclose(unchanged_3, unchanged_1, atol=1e-7)
    batch, out = _make_case(TRACKS, pixels)
    with pytest.raises(LossInputError, match="centre_gradient_weight needs box_gradient=disentangled"):
        trajectory_loss(out, batch, batch.cls, gt_scale, box_gradient="joint", centre_gradient_weight=2.0)
    with pytest.raises(LossInputError, match="centre_gradient_weight must be a finite weight > 0"):
        trajectory_loss(out, batch, batch.cls, gt_scale, box_gradient="disentangled", centre_gradient_weight=0.0)
    with pytest.raises(LossInputError, match="model.loss.centre_gradient_weight needs model.loss.box_gradient"):
        LaserFlowLoss(box_gradient="joint", centre_gradient_weight=2.0)


# ------------------------------------------------------------------------------------ the heading term


def _set_heading(out, batch, pixel, error: float) -> None:
    """Make the pixel's t = 0 rotation output decode to its object's true yaw + ``error`` (radians)."""
    b, row, col, k = pixel
    azimuth = math.atan2(float(batch.xyz[b, 0, row, col, 1]), float(batch.xyz[b, 0, row, col, 0]))
    relative = float(batch.boxes[b, k, 0, 4]) + error - azimuth
    with torch.no_grad():
        out.rotation[b, 0, :, row, col] = torch.tensor([math.cos(2 * relative), math.sin(2 * relative)])


def test_heading_term_is_the_l1_to_the_doubled_angle_target_per_object():
    pixels = [(0, 0, 1, 0), (0, 0, 2, 0), (0, 1, 5, 1), (0, 1, 6, 2)]
    batch, out = _make_case(TRACKS, pixels)
    assert heading_vector_loss(out, batch, batch.cls).item() == pytest.approx(0.0, abs=1e-6)
    with torch.no_grad():
        out.rotation[0, 0, :, 0, 1] = torch.tensor([0.6, 0.8])  # one of object 0's two pixels
        out.rotation[0, 1:, :, 0, 1] = 7.0  # later steps are not this term's
    x, y = (float(v) for v in batch.xyz[0, 0, 0, 1, :2])
    relative = float(batch.boxes[0, 0, 0, 4]) - math.atan2(y, x)
    pixel_loss = (abs(0.6 - math.cos(2 * relative)) + abs(0.8 - math.sin(2 * relative))) / 2
    # objects count once: (pixel_loss / 2 + 0 + 0) / 3 objects
    assert heading_vector_loss(out, batch, batch.cls).item() == pytest.approx(pixel_loss / 6, rel=1e-5)
    assert heading_vector_loss(out, batch, batch.cls, object_weight="pixel").item() == pytest.approx(
        pixel_loss / 4, rel=1e-5)
    batch.box_valid[0, 0, 0] = False  # object 0 has no box at t = 0: only objects 1 and 2 count
    assert heading_vector_loss(out, batch, batch.cls).item() == pytest.approx(0.0, abs=1e-6)


def test_heading_term_pushes_both_sides_of_the_quarter_turn_the_same_way():
    """A car at right angles to the ray, two of its pixels predicted 89 and 91 degrees off: the corner loss
    turns them in opposite directions (through one shared weight the pushes cancel); the heading term pulls both
    at their common doubled-angle target."""
    tracks = [[_object_track(10.0, 0.0, math.pi / 2, 0.0, 0.0)]]
    pixels = [(0, 0, 1, 0), (0, 1, 5, 0)]
    batch, out = _make_case(tracks, pixels, scale=0.3)
    for pixel, error in zip(pixels, (math.radians(89.0), math.radians(91.0))):
        _set_heading(out, batch, pixel, error)
    gt_scale = torch.full((NUM_STEPS,), 0.3)
    corner = torch.autograd.grad(trajectory_loss(out, batch, batch.cls, gt_scale)[0], out.rotation)[0]
    heading = torch.autograd.grad(heading_vector_loss(out, batch, batch.cls), out.rotation)[0]
    corner_pair = [corner[0, 0, :, row, col] for _, row, col, _ in pixels]
    heading_pair = [heading[0, 0, :, row, col] for _, row, col, _ in pixels]
    assert torch.dot(*corner_pair) < -0.9 * corner_pair[0].norm() * corner_pair[1].norm()  # opposite
    assert (corner_pair[0] + corner_pair[1]).norm() < 0.2 * corner_pair[0].norm()
    # the outputs sit near (1, 0), the target of both near (-1, 0): both are pulled down in w^x, through the origin
    for (_, row, col, _), gradient in zip(pixels, heading_pair):
        assert out.rotation[0, 0, 0, row, col] > 0.99 and gradient[0] > 0
    assert (heading_pair[0] + heading_pair[1]).norm() > heading_pair[0].norm()


def test_laserflow_loss_adds_the_weighted_heading_term():
    pixels = [(0, 0, 1, 0), (0, 1, 5, 1)]
    batch, out = _make_case(TRACKS, pixels, scale=0.3)
    _set_heading(out, batch, pixels[0], math.radians(40.0))
    curriculum = NoCurriculum(NUM_STEPS)
    paper = LaserFlowLoss()(out, batch, batch.cls, curriculum)
    assert paper["heading"].item() > 0.1
    assert paper["total"].item() == pytest.approx((paper["cls"] + 4.0 * paper["reg"]).item(), rel=1e-6)
    weighted = LaserFlowLoss(heading_weight=0.5)(out, batch, batch.cls, curriculum)
    assert weighted["total"].item() == pytest.approx((paper["total"] + 0.5 * paper["heading"]).item(), rel=1e-6)
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(LossInputError, match="model.loss.heading_weight must be a finite weight >= 0"):
            LaserFlowLoss(heading_weight=bad)


# --------------------------------------------------------------------------------------------- motion state


MOTION_TRACKS = [
    [
        _object_track(10.0, 3.0, 0.4, 0.0, 0.0),  # parked
        _object_track(-6.0, 8.0, 2.5, 0.4, 0.0),  # 0.8 m in the horizon
        _object_track(12.0, -4.0, 2.0, 1.0, 0.1),  # 2 m
    ]
]


def _with_moving_logit(out: HeadOutput, logit: torch.Tensor) -> HeadOutput:
    return HeadOutput(out.logits, out.log_dims, out.displacement, out.rotation, out.log_scale,
                      moving_logit=logit.clone().requires_grad_())


def test_moving_targets_use_the_largest_valid_distance_and_need_the_last_step():
    boxes = torch.stack([t for t in MOTION_TRACKS[0]])  # (3, T+1, 5)
    valid = torch.ones(3, NUM_STEPS, dtype=torch.bool)
    moving, known = moving_targets(boxes, valid, 1.0)
    assert moving.tolist() == [False, False, True] and known.all()
    assert moving_targets(boxes, valid, 0.5)[0].tolist() == [False, True, True]
    # a car that drives 3 m away and comes back moved, even though it ends where it started
    back = boxes[0].clone()
    back[1, 0] += 3.0
    assert moving_targets(back[None], valid[:1], 1.0)[0].item()
    valid[2, -1] = False  # object 2's future is unseen: its 1 m at step 1 still moves it, but it is not known
    moving, known = moving_targets(boxes, valid, 1.0)
    assert moving.tolist() == [False, False, True] and known.tolist() == [True, True, False]


def test_motion_state_loss_is_the_object_weighted_binary_cross_entropy():
    pixels = [(0, 0, 1, 0), (0, 0, 2, 0), (0, 1, 5, 1), (0, 1, 6, 2)]
    batch, out = _make_case(MOTION_TRACKS, pixels)
    logit = torch.zeros(1, HEIGHT, WIDTH)
    values = {(0, 1): 2.0, (0, 2): -1.0, (1, 5): 0.5, (1, 6): -3.0}
    for (row, col), value in values.items():
        logit[0, row, col] = value
    logit[0, 0, 7] = 50.0  # background: no term
    out = _with_moving_logit(out, logit)

    def bce(x: float, moving: bool) -> float:
        p = 1.0 / (1.0 + math.exp(-x))
        return -math.log(p if moving else 1.0 - p)

    # objects count once: object 0's two pixels weigh 1/2 each
    expected = ((bce(2.0, False) + bce(-1.0, False)) / 2 + bce(0.5, False) + bce(-3.0, True)) / 3
    assert motion_state_loss(out, batch, batch.cls).item() == pytest.approx(expected, rel=1e-5)
    per_pixel = (bce(2.0, False) + bce(-1.0, False) + bce(0.5, False) + bce(-3.0, True)) / 4
    assert motion_state_loss(out, batch, batch.cls, object_weight="pixel").item() == pytest.approx(per_pixel, rel=1e-5)
    assert motion_state_loss(out, batch, batch.cls, threshold=0.5).item() == pytest.approx(
        ((bce(2.0, False) + bce(-1.0, False)) / 2 + bce(0.5, True) + bce(-3.0, True)) / 3, rel=1e-5)
    gradient = torch.autograd.grad(motion_state_loss(out, batch, batch.cls), out.moving_logit)[0]
    assert gradient[0, 1, 6] < 0 and gradient[0, 0, 1] > 0 and gradient[0, 0, 7] == 0
    batch.box_valid[0, 0, -1] = False  # object 0's last box is unknown: only objects 1 and 2 count
    assert motion_state_loss(out, batch, batch.cls).item() == pytest.approx(
        (bce(0.5, False) + bce(-3.0, True)) / 2, rel=1e-5)
    with pytest.raises(LossInputError, match="head.motion_state=true"):
        motion_state_loss(_make_case(MOTION_TRACKS, pixels)[1], batch, batch.cls)


def test_laserflow_loss_adds_the_weighted_motion_state_term_and_needs_the_logit():
    pixels = [(0, 0, 1, 0), (0, 1, 5, 1), (0, 1, 6, 2)]
    batch, out = _make_case(MOTION_TRACKS, pixels, scale=0.3)
    curriculum = NoCurriculum(NUM_STEPS)
    plain = LaserFlowLoss()(out, batch, batch.cls, curriculum)
    assert "motion_state" not in plain
    with_logit = _with_moving_logit(out, torch.full((1, HEIGHT, WIDTH), 0.7))
    logged = LaserFlowLoss()(with_logit, batch, batch.cls, curriculum)  # weight 0: computed, not trained
    assert logged["total"].item() == pytest.approx(plain["total"].item(), rel=1e-6)
    assert logged["motion_state"].item() == pytest.approx(motion_state_loss(with_logit, batch, batch.cls).item())
    weighted = LaserFlowLoss(motion_state_weight=0.5)(with_logit, batch, batch.cls, curriculum)
    assert weighted["total"].item() == pytest.approx((plain["total"] + 0.5 * logged["motion_state"]).item(), rel=1e-6)
    with pytest.raises(LossInputError, match="motion_state_weight > 0 needs a head with a moving logit; set head.motion_state=true"):
        LaserFlowLoss(motion_state_weight=1.0)(out, batch, batch.cls, curriculum)
    for bad in (-1.0, float("nan")):
        with pytest.raises(LossInputError, match="model.loss.motion_state_weight must be a finite weight >= 0"):
            LaserFlowLoss(motion_state_weight=bad)
    with pytest.raises(LossInputError, match="model.loss.motion_state_threshold must be a finite number of metres > 0"):
        LaserFlowLoss(motion_state_threshold=0.0)
