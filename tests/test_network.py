"""The LaserFlow network: fusions, backbone, heads and their composition from the shipped configs."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from lfplatform.data.batch import Batch
from lfplatform.data.sensor import SensorSpec
from lfplatform.geometry.projection import project_to_pixels
from lfplatform.geometry.trajectories import decode_trajectories
from lfplatform.model.backbone import RangeUNet
from lfplatform.model.blocks import NetworkInputError
from lfplatform.model.fusion import EarlyFusion, LateFusion, ProposedFusion, ego_motion_features
from lfplatform.model.heads import MulticlassHead, VehicleHead
from lfplatform.model.network import LaserFlowNet, build_network
from lfplatform.model.warp import warp_to_current_frame
from lfplatform.model.fusion.base import Fusion, SweepFusion
from lfplatform.registry import FUSION, RegistryError

from conftest import group_config

B, SWEEPS, H, W, STEPS = 2, 3, 8, 64, 4
SENSOR = SensorSpec("test8", tuple(np.linspace(8.0, -20.0, H)), W, max_range=60.0)
SMALL_BACKBONE = {"channels": 8, "num_stages": 3, "blocks_per_stage": 1}


def _pose(yaw: float, dx: float, dy: float) -> torch.Tensor:
    pose = torch.eye(4)
    pose[:2, :2] = torch.tensor([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    pose[0, 3], pose[1, 3] = dx, dy
    return pose


def make_batch(seed: int = 0, channels: int = 3) -> Batch:
    """B samples of SWEEPS sweeps, points at pixel centres, ego driving forward ~1 m per sweep."""
    gen = torch.Generator().manual_seed(seed)
    rows, cols = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    azimuth = math.pi - (cols + 0.5) * 2 * math.pi / W
    elevation = SENSOR.elevations()[rows]
    ranges = 3.0 + 40.0 * torch.rand(B, SWEEPS, H, W, generator=gen)
    valid = torch.rand(B, SWEEPS, H, W, generator=gen) < 0.8
    xyz = torch.stack(
        [ranges * torch.cos(elevation) * torch.cos(azimuth), ranges * torch.cos(elevation) * torch.sin(azimuth),
         ranges * torch.sin(elevation)], dim=-1,
    ) * valid[..., None]
    intensity = torch.rand(B, SWEEPS, H, W, generator=gen)
    planes = [ranges * valid, intensity * valid, valid.float()]
    planes += [torch.rand(B, SWEEPS, H, W, generator=gen) * valid for _ in range(channels - 3)]
    poses = torch.stack(
        [torch.stack([_pose(0.02 * s * (b + 1), 1.0 * s, 0.1 * s * b) for s in range(SWEEPS)]) for b in range(B)]
    )
    names = ("range", "intensity", "valid", "height", "on_road")[:channels]
    return Batch(
        images=torch.stack(planes, dim=2), xyz=xyz, valid=valid, sweep_to_current=poses,
        cls=torch.zeros(B, H, W, dtype=torch.long), obj_index=torch.full((B, H, W), -1),
        boxes=torch.zeros(B, 1, STEPS, 5), box_valid=torch.zeros(B, 1, STEPS, dtype=torch.bool),
        box_class=torch.zeros(B, 1, dtype=torch.long), frame_id=[f"s{b}" for b in range(B)], channel_names=names,
    )


@pytest.mark.parametrize("head_name", ["vehicle", "multiclass"])
@pytest.mark.parametrize("fusion_name", FUSION.names())
def test_shapes_and_every_parameter_gets_a_finite_gradient(fusion_name, head_name):
    torch.manual_seed(0)
    batch = make_batch(channels=5)
    fusion_cfg, head_cfg = group_config("fusion", fusion_name), group_config("head", head_name)
    assert fusion_cfg["name"] == fusion_name and head_cfg["name"] == head_name
    net = build_network(
        OmegaConf.create(fusion_cfg), SMALL_BACKBONE, head_cfg,
        in_channels=5, num_sweeps=SWEEPS, num_time_steps=STEPS, sensor=SENSOR,
    )
    out = net(batch)
    num_classes = len(net.classes)
    assert num_classes == (2 if head_name == "vehicle" else 4)
    assert out.logits.shape == (B, num_classes, H, W)
    assert out.log_dims.shape == (B, 2, H, W)
    for name in ("displacement", "rotation", "log_scale"):
        assert getattr(out, name).shape == (B, STEPS, 2, H, W)
    loss = sum((torch.randn_like(t) * t).sum() for t in vars(out).values() if t is not None)
    loss.backward()
    for name, parameter in net.named_parameters():
        assert parameter.grad is not None, f"{name} got no gradient"
        assert torch.isfinite(parameter.grad).all(), f"{name} has a non-finite gradient"
    assert sum(p.grad.abs().sum() for p in net.fusion.parameters()) > 0
    assert isinstance(net.fusion, Fusion) and net.fusion.sensor is SENSOR and net.fusion.num_sweeps == SWEEPS


@pytest.mark.parametrize("fusion_name", [n for n in FUSION.names() if issubclass(FUSION.get(n), SweepFusion)])
def test_sweep_fusion_forward_is_its_three_named_steps(fusion_name):
    """encode -> transform_previous -> warp_and_concatenate, the steps streaming inference calls one by one."""
    torch.manual_seed(0)
    batch = make_batch()
    options = {k: v for k, v in group_config("fusion", fusion_name).items() if k != "name"}
    fusion = FUSION.get(fusion_name)(3, SWEEPS, SENSOR, **options).eval()
    assert fusion.supports_streaming
    with torch.no_grad():
        features = fusion.encode(batch.images.flatten(0, 1)).unflatten(0, (B, SWEEPS))
        assert features.shape == (B, SWEEPS, fusion.feature_channels, H, W)
        xyz, valid, poses = batch.previous_geometry()
        previous = fusion.transform_previous(features[:, 1:].flatten(0, 1), xyz, valid, poses)
        stepwise = fusion.warp_and_concatenate(features[:, 0], previous, xyz, valid, poses)
        whole = fusion(batch)
    assert whole.shape == (B, fusion.out_channels, H, W)
    torch.testing.assert_close(stepwise, whole)


def test_previous_geometry_flattens_the_previous_sweeps_sample_by_sample():
    batch = make_batch()
    xyz, valid, poses = batch.previous_geometry()
    assert xyz.shape == (B * (SWEEPS - 1), H, W, 3) and valid.shape == (B * (SWEEPS - 1), H, W)
    assert poses.shape == (B * (SWEEPS - 1), 4, 4)
    assert torch.equal(xyz[SWEEPS - 1], batch.xyz[1, 1]) and torch.equal(valid[1], batch.valid[0, 2])
    assert torch.equal(poses[2 * (SWEEPS - 1) - 1], batch.sweep_to_current[1, SWEEPS - 1])


def test_proposed_output_is_current_features_then_warped_features_and_masks():
    torch.manual_seed(0)
    batch = make_batch()
    fusion = ProposedFusion(3, SWEEPS, SENSOR, channels=6).eval()
    calls = []
    fusion.feature_net.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))
    fused = fusion(batch)
    assert calls == [B * SWEEPS]  # the shared feature CNN runs once over all sweeps
    assert fusion.out_channels == 6 + (SWEEPS - 1) * 7 == fused.shape[1]
    prev_xyz, prev_valid, prev_poses = batch.previous_geometry()
    _, mask = warp_to_current_frame(
        torch.zeros(B * (SWEEPS - 1), 1, H, W), prev_xyz, prev_valid, prev_poses, SENSOR.elevations(), W
    )
    mask = mask.reshape(B, SWEEPS - 1, H, W)
    for s in range(SWEEPS - 1):
        start = 6 + s * 7
        assert torch.equal(fused[:, start + 6], mask[:, s])
        assert (fused[:, start : start + 6] * (1 - mask[:, s : s + 1]) == 0).all()
    assert 0.5 < mask.mean() < 1.0


@pytest.mark.parametrize("fusion_cls", [ProposedFusion, LateFusion])
def test_range_change_is_the_moved_previous_range_minus_the_current_range(fusion_cls):
    torch.manual_seed(0)
    batch = make_batch()
    fusion = fusion_cls(3, SWEEPS, SENSOR, channels=6, range_change=True).eval()
    with torch.no_grad():
        fused = fusion(batch)
    assert fusion.out_channels == 6 + (SWEEPS - 1) * 8 == fused.shape[1]
    prev_xyz, prev_valid, prev_poses = batch.previous_geometry()
    rotation, translation = prev_poses[:, :3, :3].numpy(), prev_poses[:, None, None, :3, 3].numpy()
    moved = np.einsum("nij,nhwj->nhwi", rotation, prev_xyz.numpy()) + translation
    moved_range = torch.from_numpy(np.linalg.norm(moved, axis=-1)).float().unsqueeze(1)
    warped_range, mask = warp_to_current_frame(moved_range, prev_xyz, prev_valid, prev_poses, SENSOR.elevations(), W)
    current_range = batch.images[:, 0, 0]
    for s in range(SWEEPS - 1):
        start = 6 + s * 8
        landed = mask.reshape(B, SWEEPS - 1, H, W)[:, s]
        both = (landed > 0) & (current_range > 0)
        expected = torch.where(both, warped_range.reshape(B, SWEEPS - 1, H, W)[:, s] - current_range, 0.0)
        assert torch.equal(fused[:, start + 6], landed)
        assert torch.allclose(fused[:, start + 7], expected.clamp(-5.0, 5.0), atol=1e-4)
        assert both.float().mean() > 0.4 and (expected.abs() < 5.0).any() and (expected.abs() > 5.0).any()


def test_range_change_and_warp_keep_float32_geometry_under_bf16_autocast():
    torch.manual_seed(0)
    batch = make_batch()
    fusion = ProposedFusion(3, SWEEPS, SENSOR, channels=6, range_change=True).eval()
    with torch.no_grad():
        exact = fusion(batch)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = fusion(batch)
    for s in range(SWEEPS - 1):  # the same points land on the same pixels, with the same range change
        mask, change = 6 + s * 8 + 6, 6 + s * 8 + 7
        assert torch.equal(low[:, mask].float(), exact[:, mask])
        assert torch.equal(low[:, change].float(), exact[:, change])


def test_early_fusion_range_change_is_the_rendered_range_minus_the_current_range():
    batch = make_batch()
    plain, with_change = EarlyFusion(3, SWEEPS, SENSOR), EarlyFusion(3, SWEEPS, SENSOR, range_change=True)
    rendered, extended = plain.render_previous_sweeps(batch), with_change.render_previous_sweeps(batch)
    assert extended.shape == (B, 4 * (SWEEPS - 1), H, W) and with_change(batch).shape == (B, 16, H, W)
    current_range = batch.images[:, 0, 0]
    for s in range(SWEEPS - 1):
        torch.testing.assert_close(extended[:, 4 * s : 4 * s + 3], rendered[:, 3 * s : 3 * s + 3])
        landed = rendered[:, 3 * s + 2] > 0
        both = landed & (current_range > 0)
        expected = torch.where(both, rendered[:, 3 * s] - current_range, 0.0).clamp(-5.0, 5.0)
        torch.testing.assert_close(extended[:, 4 * s + 3], expected)
        assert both.float().mean() > 0.4
    with pytest.raises(NetworkInputError, match="EarlyFusion: range_change must be true or false, got 1"):
        EarlyFusion(3, SWEEPS, SENSOR, range_change=1)


def test_range_change_moves_with_the_current_range_and_needs_a_previous_sweep():
    batch = make_batch()
    fusion = ProposedFusion(3, SWEEPS, SENSOR, channels=6, range_change=True).eval()
    farther = dataclasses.replace(batch, images=batch.images.clone())
    farther.images[:, 0, 0] += 0.5 * batch.valid[:, 0]  # every current surface 0.5 m farther away
    with torch.no_grad():
        change, moved_change = fusion(batch)[:, 6 + 7], fusion(farther)[:, 6 + 7]
    unclipped = (change != 0) & (change.abs() < 4.0)
    assert unclipped.sum() > 20
    assert torch.allclose(moved_change[unclipped], change[unclipped] - 0.5, atol=1e-4)
    with pytest.raises(NetworkInputError, match="range_change reads the range from input channel 0, but the batch's"):
        fusion(dataclasses.replace(batch, channel_names=("intensity", "range", "valid")))
    with pytest.raises(NetworkInputError, match="range_change .* needs num_sweeps >= 2, got 1"):
        ProposedFusion(3, 1, SENSOR, range_change=True)
    with pytest.raises(NetworkInputError, match="range_change must be true or false, got 'yes'"):
        LateFusion(3, SWEEPS, SENSOR, range_change="yes")


def test_ego_motion_features_reference_numbers():
    xyz = torch.zeros(1, 1, 4, 3)
    xyz[0, 0, 0] = torch.tensor([0.0, 5.0, 1.0])  # azimuth +90 deg
    xyz[0, 0, 1] = torch.tensor([-3.0, 0.0, 0.0])  # azimuth 180 deg
    valid = torch.tensor([[[True, True, False, False]]])
    pose = _pose(0.3, 2.0, 0.5).unsqueeze(0)
    local = ego_motion_features(xyz, valid, pose, "local")[0, :, 0]  # (2, W)
    global_ = ego_motion_features(xyz, valid, pose, "global")[0, :, 0]
    assert torch.allclose(global_, torch.tensor([[2.0] * 4, [0.5] * 4]))
    assert torch.allclose(local[:, 0], torch.tensor([0.5, -2.0]), atol=1e-6)  # R_90^T (2, 0.5)
    assert torch.allclose(local[:, 1], torch.tensor([-2.0, -0.5]), atol=1e-6)
    # empty pixels use the column centre: column 2 of 4 is centred at azimuth pi - 2.5 * pi / 2 = -pi / 4
    c = math.cos(-math.pi / 4)
    assert torch.allclose(local[:, 2], torch.tensor([c * 2.0 - c * 0.5, c * 2.0 + c * 0.5]), atol=1e-6)
    assert torch.allclose(local.norm(dim=0), global_.norm(dim=0))
    with pytest.raises(NetworkInputError, match="ego_motion_frame"):
        ego_motion_features(xyz, valid, pose, "world")


def test_global_ego_motion_option_changes_transformer_input_and_output():
    torch.manual_seed(0)
    batch = make_batch()
    local = ProposedFusion(3, SWEEPS, SENSOR, channels=6).eval()
    global_ = ProposedFusion(3, SWEEPS, SENSOR, channels=6, ego_motion_frame="global").eval()
    global_.load_state_dict(local.state_dict())
    inputs = {}
    for tag, fusion in (("local", local), ("global", global_)):
        fusion.transformer.register_forward_hook(lambda m, i, o, tag=tag: inputs.__setitem__(tag, i[0]))
    out_local, out_global = local(batch), global_(batch)
    assert inputs["local"].shape == (B * (SWEEPS - 1), 6 + 2, H, W)
    assert torch.equal(inputs["local"][:, :6], inputs["global"][:, :6])  # same sweep features
    assert not torch.allclose(inputs["local"][:, 6:], inputs["global"][:, 6:])
    assert torch.equal(out_local[:, :6], out_global[:, :6])  # the current sweep is not transformed
    assert not torch.allclose(out_local[:, 6:], out_global[:, 6:])


def test_late_fusion_has_no_transformer_and_single_sweep_is_current_features():
    late = LateFusion(3, SWEEPS, SENSOR, channels=4)
    assert late.transformer is None and late.out_channels == 4 + 2 * 5
    single = ProposedFusion(3, 1, SENSOR, channels=4)
    batch = make_batch()
    one_sweep = Batch(**{**vars(batch), "images": batch.images[:, :1], "xyz": batch.xyz[:, :1],
                         "valid": batch.valid[:, :1], "sweep_to_current": batch.sweep_to_current[:, :1]})
    assert single(one_sweep).shape == (B, 4, H, W) and single.out_channels == 4


def test_early_fusion_renders_previous_point_where_the_projection_predicts():
    batch = make_batch()
    batch.valid[:, 1:] = False
    batch.xyz[:, 1:] = 0.0
    batch.images[:, 1:] = 0.0
    point = torch.tensor([12.0, -7.0, -1.5])
    batch.valid[1, 1, 5, 20] = True
    batch.xyz[1, 1, 5, 20] = point
    batch.images[1, 1, :, 5, 20] = torch.tensor([point.norm(), 0.7, 1.0])
    pose = batch.sweep_to_current[1, 1]
    moved = pose[:3, :3] @ point + pose[:3, 3]
    row, col, r = project_to_pixels(moved, SENSOR.elevations(), W)
    fusion = EarlyFusion(3, SWEEPS, SENSOR)
    rendered = fusion.render_previous_sweeps(batch)
    assert rendered.shape == (B, 3 * (SWEEPS - 1), H, W)
    assert torch.allclose(rendered[1, :3, row, col], torch.stack([r, torch.tensor(0.7), torch.tensor(1.0)]))
    assert (rendered[1, :3, row, col] != 0).all() and r != point.norm()
    assert torch.count_nonzero(rendered) == 3
    assert fusion(batch).shape == (B, 16, H, W)


def test_backbone_keeps_rows_and_rejects_indivisible_width():
    backbone = RangeUNet(5, channels=8, num_stages=3)
    assert backbone.total_stride == 8 and backbone.out_channels == 8
    shapes = []
    for module in backbone.modules():
        if isinstance(module, torch.nn.Conv2d | torch.nn.ConvTranspose2d):
            module.register_forward_hook(lambda m, i, o: shapes.append(tuple(o.shape[-2:])))
    out = backbone(torch.randn(2, 5, H, W))
    assert out.shape == (2, 8, H, W)
    assert {h for h, _ in shapes} == {H}
    assert min(w for _, w in shapes) == W // 8
    with pytest.raises(NetworkInputError, match="not divisible by the backbone's total column stride 8"):
        backbone(torch.randn(2, 5, H, 60))
    with pytest.raises(NetworkInputError, match="num_stages"):
        RangeUNet(5, num_stages=0)


def test_head_initial_outputs_follow_the_priors():
    torch.manual_seed(0)
    for head_cls in (VehicleHead, MulticlassHead):
        head = head_cls(16, STEPS)
        out = head(torch.randn(2, 16, H, W))
        foreground = torch.softmax(out.logits, dim=1)[:, 1:]
        assert torch.allclose(foreground.mean(dim=(0, 2, 3)), torch.full((len(head.classes) - 1,), 0.01), atol=3e-3)
        assert torch.allclose(out.log_dims.mean(dim=(0, 2, 3)), torch.log(torch.tensor([4.5, 1.9])), atol=0.05)
        assert out.log_scale.abs().mean() < 0.1 and out.displacement.abs().mean() < 0.1
        assert torch.allclose(out.rotation[:, :, 0].mean(), torch.tensor(1.0), atol=0.05)
    assert MulticlassHead.classes == ("background", "vehicle", "pedestrian", "bicycle")
    with pytest.raises(NetworkInputError, match="prior_probability"):
        MulticlassHead(16, STEPS, prior_probability=0.5)


def test_head_rotation_init_frees_only_the_current_heading():
    features = torch.randn(2, 16, H, W, generator=torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    along_ray = VehicleHead(16, STEPS)(features).rotation  # (B, T+1, 2, H, W)
    torch.manual_seed(0)
    free = VehicleHead(16, STEPS, rotation_init="zero")(features).rotation
    half_angle = lambda rotation: 0.5 * torch.atan2(rotation[:, :, 1], rotation[:, :, 0])  # noqa: E731
    # azimuth: every t = 0 box along its ray; zero: headings relative to the ray spread over the half turn
    assert half_angle(along_ray)[:, 0].abs().mean() < 0.05
    assert half_angle(free)[:, 0].abs().mean() > 0.5
    assert (half_angle(free)[:, 0] > 0.5).any() and (half_angle(free)[:, 0] < -0.5).any()
    # the later steps' increments start at no turn either way
    for rotation in (along_ray, free):
        assert half_angle(rotation)[:, 1:].abs().mean() < 0.05
    with pytest.raises(NetworkInputError, match="rotation_init must be one of azimuth, zero, got 'random'"):
        VehicleHead(16, STEPS, rotation_init="random")


def test_head_initial_offset_starts_each_centre_behind_its_point_along_the_ray():
    torch.manual_seed(0)
    head = VehicleHead(16, STEPS, initial_offset=1.6).eval()
    # zero features: the hidden layer gives 0 (batch norm at its initial running statistics, ReLU), so every
    # output is its bias
    out = head(torch.zeros(1, 16, H, W))
    assert torch.allclose(out.displacement[:, 0, 0], torch.full((1, H, W), 1.6))
    assert torch.equal(out.displacement[:, 0, 1], torch.zeros(1, H, W))
    assert torch.equal(out.displacement[:, 1:], torch.zeros_like(out.displacement[:, 1:]))
    xy, azimuth = torch.tensor([[3.0, 4.0]]), torch.tensor([math.atan2(4.0, 3.0)])
    tracks = decode_trajectories(xy, azimuth, out.log_dims[:, :, 0, 0], out.displacement[:, :, :, 0, 0],
                                 out.rotation[:, :, :, 0, 0], out.log_scale[:, :, :, 0, 0])
    # the point lies 5 m out; its box's centre starts 1.6 m further out along the same ray, at every step
    assert torch.allclose(tracks.centers[0], torch.tensor([[3.0, 4.0]]) * 6.6 / 5.0, atol=1e-5)
    assert torch.equal(VehicleHead(16, STEPS).eval()(torch.zeros(1, 16, H, W)).displacement,
                       torch.zeros(1, STEPS, 2, H, W))
    for bad in (-0.5, float("nan")):
        with pytest.raises(NetworkInputError, match="initial_offset must be a finite number of metres >= 0"):
            VehicleHead(16, STEPS, initial_offset=bad)


def test_head_motion_scale_keeps_the_initial_outputs_and_scales_only_the_motion_rows():
    features = torch.randn(2, 16, H, W, generator=torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    plain = VehicleHead(16, STEPS)
    torch.manual_seed(0)
    scaled = VehicleHead(16, STEPS, motion_scale=4.0)
    out_plain, out_scaled = plain(features), scaled(features)
    for name in ("logits", "log_dims", "displacement", "rotation", "log_scale"):
        assert torch.allclose(getattr(out_scaled, name), getattr(out_plain, name), atol=1e-6), name
    # the forecast increments move 4x as far per unit change of their weights; the t = 0 offset does not
    regressor = scaled.regression_branch[-1]
    motion_row, offset_row = 2 + 2, 2  # d^x_1, d^x_0 (outputs: log dims, then displacement per step and axis)
    for row, expected in ((motion_row, 4.0), (offset_row, 1.0)):
        scaled.zero_grad()
        step, axis = divmod(row - 2, 2)
        scaled(features).displacement[:, step, axis].sum().backward()
        hidden = scaled.regression_branch[:-1](features).sum(dim=(0, 2, 3))
        assert torch.allclose(regressor.weight.grad[row, :, 0, 0], expected * hidden, rtol=1e-4)
    with pytest.raises(NetworkInputError, match="motion_scale must be a finite number of metres > 0"):
        VehicleHead(16, STEPS, motion_scale=0.0)


def test_head_separate_motion_branch_starts_as_the_shared_one_and_keeps_the_gradients_apart():
    features = torch.randn(2, 16, H, W, generator=torch.Generator().manual_seed(0))
    shared, separate = VehicleHead(16, STEPS).eval(), VehicleHead(16, STEPS, motion_branch="separate").eval()
    zeros = torch.zeros(1, 16, H, W)  # every output is its bias (see the initial-offset test)
    for name in ("logits", "log_dims", "displacement", "rotation", "log_scale"):
        assert torch.equal(getattr(separate(zeros), name), getattr(shared(zeros), name)), name
    out = separate.train()(features)
    assert out.displacement.shape == (2, STEPS, 2, H, W) and out.log_scale.shape == (2, STEPS, 2, H, W)
    # the forecast rows (t >= 1) train only the motion branch, the t = 0 box only the regression branch
    for rows, trained, untouched in ((slice(1, None), separate.motion_branch, separate.regression_branch),
                                     (slice(0, 1), separate.regression_branch, separate.motion_branch)):
        separate.zero_grad()
        out = separate(features)
        sum(getattr(out, name)[:, rows].square().sum() for name in ("displacement", "rotation", "log_scale")).backward()
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in trained.parameters())
        assert all(p.grad is None or not p.grad.any() for p in untouched.parameters())
    # a head without forecast steps has nothing to separate
    assert VehicleHead(16, 1, motion_branch="separate").motion_branch is None
    with pytest.raises(NetworkInputError, match="motion_branch must be one of shared, separate, got 'own'"):
        VehicleHead(16, STEPS, motion_branch="own")


@pytest.mark.parametrize("motion_branch", ["shared", "separate"])
def test_head_motion_state_adds_one_logit_and_leaves_the_other_outputs_alone(motion_branch):
    features = torch.randn(2, 16, H, W, generator=torch.Generator().manual_seed(0))
    plain = VehicleHead(16, STEPS, motion_branch=motion_branch).eval()
    head = VehicleHead(16, STEPS, motion_branch=motion_branch, motion_state=True).eval()
    # the logit is one more row of the layer that predicts the forecasts; the other rows load the plain head's weights
    state = head.state_dict()
    for name, value in plain.state_dict().items():
        state[name] = torch.cat([value, state[name][value.shape[0]:]]) if value.shape != state[name].shape else value
    head.load_state_dict(state)
    out, reference = head(features), plain(features)
    for name in ("logits", "log_dims", "displacement", "rotation", "log_scale"):
        assert torch.equal(getattr(out, name), getattr(reference, name)), name
    assert reference.moving_logit is None and out.moving_logit.shape == (2, H, W)
    assert out.moving_logit.abs().max() < 0.5  # starts near p = 0.5, like the other small-weight outputs
    forecast_layer = (head.regression_branch if motion_branch == "shared" else head.motion_branch)[-1]
    head.zero_grad()
    head(features).moving_logit.sum().backward()
    assert forecast_layer.weight.grad[-1].abs().sum() > 0 and not forecast_layer.weight.grad[:-1].any()
    assert not any(p.grad is not None and p.grad.any() for p in head.class_branch.parameters())
    with pytest.raises(NetworkInputError, match="motion_state must be true or false, got 'yes'"):
        VehicleHead(16, STEPS, motion_state="yes")
    with pytest.raises(NetworkInputError, match="motion_state needs forecast steps"):
        VehicleHead(16, 1, motion_state=True)


def test_build_network_rejects_bad_configs_and_mismatched_batches(monkeypatch):
    kwargs = dict(in_channels=3, num_sweeps=SWEEPS, num_time_steps=STEPS, sensor=SENSOR)
    with pytest.raises(NetworkInputError, match=r"unknown option\(s\) \['kernels'\] for fusion 'late'"):
        build_network({"name": "late", "kernels": 3}, SMALL_BACKBONE, {"name": "vehicle"}, **kwargs)
    with pytest.raises(NetworkInputError, match="needs a 'name' key"):
        build_network({"channels": 16}, SMALL_BACKBONE, {"name": "vehicle"}, **kwargs)
    with pytest.raises(RegistryError, match="unknown fusion 'bev'"):
        build_network({"name": "bev"}, SMALL_BACKBONE, {"name": "vehicle"}, **kwargs)
    with pytest.raises(NetworkInputError, match="ego_motion_frame"):
        build_network({"name": "proposed", "ego_motion_frame": "world"}, SMALL_BACKBONE, {"name": "vehicle"}, **kwargs)
    monkeypatch.setitem(FUSION._objects, "plain_module", torch.nn.Identity)
    monkeypatch.setitem(FUSION._origins, "plain_module", "a test")
    with pytest.raises(NetworkInputError, match="'plain_module' .*not a subclass of lfplatform.model.fusion.Fusion"):
        build_network({"name": "plain_module"}, SMALL_BACKBONE, {"name": "vehicle"}, **kwargs)
    net = build_network({"name": "early"}, SMALL_BACKBONE, {"name": "vehicle"}, **kwargs)
    assert isinstance(net, LaserFlowNet)
    with pytest.raises(NetworkInputError, match="built for in_channels=3"):
        net(make_batch(channels=5))
    with pytest.raises(NetworkInputError, match="the backbone takes"):
        LaserFlowNet(ProposedFusion(3, SWEEPS, SENSOR), RangeUNet(5), VehicleHead(64, STEPS))
