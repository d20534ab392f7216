"""Feature warping against a brute-force per-point loop, plus identity, gradient and input checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lfplatform.model.blocks import NetworkInputError
from lfplatform.model.warp import elevation_limits, transform_points, warp_to_current_frame

H, W = 8, 32
BEAMS_DEG = np.linspace(10.0, -20.0, H)


def _beams() -> torch.Tensor:
    return torch.deg2rad(torch.tensor(BEAMS_DEG, dtype=torch.float32))


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    yaw, pitch, roll = rng.uniform(-0.6, 0.6), rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05)
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    ry = np.array([[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0], [-math.sin(pitch), 0, math.cos(pitch)]])
    rx = np.array([[1, 0, 0], [0, math.cos(roll), -math.sin(roll)], [0, math.sin(roll), math.cos(roll)]])
    pose = np.eye(4)
    pose[:3, :3] = rz @ ry @ rx
    pose[:3, 3] = rng.uniform(-3.0, 3.0, size=3) * np.array([1.0, 1.0, 0.2])
    return pose


def _random_scene(seed: int, n: int, c: int = 3):
    """Random range images: points near each pixel's beam and column, some far off the beam table."""
    rng = np.random.default_rng(seed)
    rows, cols = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    azimuth = math.pi - (cols + rng.uniform(0, 1, size=(n, H, W))) * 2 * math.pi / W
    elevation = np.deg2rad(BEAMS_DEG[rows] + rng.uniform(-1.5, 1.5, size=(n, H, W)))
    off_table = rng.uniform(size=(n, H, W)) < 0.1
    elevation = np.where(off_table, np.deg2rad(rng.choice([-60.0, 45.0], size=(n, H, W))), elevation)
    ranges = rng.uniform(2.0, 40.0, size=(n, H, W))
    xyz = np.stack(
        [ranges * np.cos(elevation) * np.cos(azimuth), ranges * np.cos(elevation) * np.sin(azimuth),
         ranges * np.sin(elevation)], axis=-1,
    ).astype(np.float32)
    valid = rng.uniform(size=(n, H, W)) < 0.8
    xyz[~valid] = 0.0
    poses = np.stack([_random_pose(rng) for _ in range(n)]).astype(np.float32)
    features = rng.normal(size=(n, c, H, W)).astype(np.float32)
    return features, xyz, valid, poses


def _brute_force(features, xyz, valid, poses):
    """Per-point Python loop in float64: the reference the vectorised warp must match."""
    n, c, _, _ = features.shape
    beams = np.deg2rad(BEAMS_DEG)
    low = beams[-1] - 0.5 * (beams[-2] - beams[-1])
    high = beams[0] + 0.5 * (beams[0] - beams[1])
    warped = np.zeros_like(features, dtype=np.float64)
    mask = np.zeros((n, 1, H, W))
    collisions = 0
    for i in range(n):
        best = np.full((H, W), np.inf)
        for row in range(H):
            for col in range(W):
                if not valid[i, row, col]:
                    continue
                p = poses[i].astype(np.float64) @ np.append(xyz[i, row, col].astype(np.float64), 1.0)
                r = math.sqrt(p[0] ** 2 + p[1] ** 2 + p[2] ** 2)
                phi = math.asin(p[2] / r)
                if phi < low or phi > high:
                    continue
                theta = math.atan2(p[1], p[0])
                target_col = int(math.floor((math.pi - theta) / (2 * math.pi) * W)) % W
                target_row = int(np.argmin(np.abs(beams - phi)))
                if np.isfinite(best[target_row, target_col]):
                    collisions += 1
                if r < best[target_row, target_col]:
                    best[target_row, target_col] = r
                    warped[i, :, target_row, target_col] = features[i, :, row, col]
                    mask[i, 0, target_row, target_col] = 1.0
    return warped, mask, collisions


def _warp(features, xyz, valid, poses):
    return warp_to_current_frame(
        torch.from_numpy(features), torch.from_numpy(xyz), torch.from_numpy(valid), torch.from_numpy(poses),
        _beams(), W,
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_brute_force_loop(seed):
    features, xyz, valid, poses = _random_scene(seed, n=3)
    warped, mask = _warp(features, xyz, valid, poses)
    expected_warped, expected_mask, collisions = _brute_force(features, xyz, valid, poses)
    assert collisions > 10, "the random scene must exercise the nearest-range rule"
    assert 0 < expected_mask.sum() < expected_mask.size
    np.testing.assert_array_equal(mask.numpy(), expected_mask)
    np.testing.assert_allclose(warped.numpy(), expected_warped, rtol=0, atol=0)


def test_identity_pose_keeps_points_on_their_own_pixel():
    n = 2
    rng = np.random.default_rng(5)
    rows, cols = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    azimuth = math.pi - (cols + 0.5) * 2 * math.pi / W
    elevation = np.deg2rad(BEAMS_DEG[rows])
    ranges = rng.uniform(2.0, 40.0, size=(n, H, W))
    xyz = np.stack(
        [ranges * np.cos(elevation) * np.cos(azimuth), ranges * np.cos(elevation) * np.sin(azimuth),
         ranges * np.sin(elevation) * np.ones_like(ranges)], axis=-1,
    ).astype(np.float32)
    valid = rng.uniform(size=(n, H, W)) < 0.7
    features = rng.normal(size=(n, 4, H, W)).astype(np.float32)
    poses = np.tile(np.eye(4, dtype=np.float32), (n, 1, 1))
    warped, mask = _warp(features, xyz, valid, poses)
    np.testing.assert_array_equal(mask.numpy()[:, 0], valid.astype(np.float32))
    np.testing.assert_array_equal(warped.numpy(), features * valid[:, None])


def test_gradient_flows_from_landing_pixel_back_to_source_pixel():
    features, xyz, valid, poses = _random_scene(3, n=2)
    features_t = torch.from_numpy(features).double().requires_grad_(True)
    warped, mask = warp_to_current_frame(
        features_t, torch.from_numpy(xyz), torch.from_numpy(valid), torch.from_numpy(poses), _beams(), W
    )
    assert warped.dtype == torch.float64 and mask.dtype == torch.float64
    weights = torch.randn_like(warped)
    (warped * weights).sum().backward()
    grad = features_t.grad
    # Each landed pixel's weight reaches exactly one source pixel; losers and dropped points get zero.
    assert torch.allclose(grad.sum(dim=(2, 3)), (weights * mask).sum(dim=(2, 3)))
    receives_gradient = (grad != 0).any(dim=1)
    assert receives_gradient.sum() == mask.sum()
    assert not receives_gradient[~torch.from_numpy(valid)].any()
    torch.autograd.gradcheck(
        lambda f: warp_to_current_frame(
            f, torch.from_numpy(xyz), torch.from_numpy(valid), torch.from_numpy(poses), _beams(), W
        )[0],
        (torch.from_numpy(features[:, :1]).double().requires_grad_(True),),
    )


def test_transform_points_applies_rotation_then_translation():
    xyz = torch.tensor([[[[1.0, 0.0, 0.0]]]])
    pose = torch.eye(4).unsqueeze(0)
    pose[0, :2, :2] = torch.tensor([[0.0, -1.0], [1.0, 0.0]])  # +90 deg yaw
    pose[0, :3, 3] = torch.tensor([10.0, 0.0, 1.0])
    assert torch.allclose(transform_points(xyz, pose), torch.tensor([[[[10.0, 1.0, 1.0]]]]))


def test_elevation_limits_widen_table_by_half_spacing():
    beams = torch.deg2rad(torch.tensor([2.0, 0.0, -4.0]))
    low, high = elevation_limits(beams)
    assert math.isclose(low, math.radians(-6.0), rel_tol=1e-6)
    assert math.isclose(high, math.radians(3.0), rel_tol=1e-6)


def test_point_just_beyond_half_spacing_is_dropped():
    beams = _beams()
    spacing = float(beams[0] - beams[1])
    elevations = torch.tensor([float(beams[0]) + 0.45 * spacing, float(beams[0]) + 0.55 * spacing])
    xyz = torch.stack([10 * torch.cos(elevations), torch.zeros(2), 10 * torch.sin(elevations)], -1)
    xyz = xyz.view(2, 1, 1, 3).expand(2, H, W, 3).contiguous()
    valid = torch.zeros(2, H, W, dtype=torch.bool)
    valid[:, 0, 0] = True
    _, mask = warp_to_current_frame(torch.ones(2, 1, H, W), xyz, valid, torch.eye(4).expand(2, 4, 4), beams, W)
    assert mask[0].sum() == 1 and mask[0, 0, 0, W // 2] == 1  # azimuth 0 -> column W / 2, top row
    assert mask[1].sum() == 0


def test_bad_shapes_raise_clear_errors():
    features = torch.zeros(1, 2, H, W)
    xyz, valid, poses = torch.zeros(1, H, W, 3), torch.zeros(1, H, W, dtype=torch.bool), torch.eye(4)[None]
    with pytest.raises(NetworkInputError, match="xyz must be"):
        warp_to_current_frame(features, xyz[..., :2], valid, poses, _beams(), W)
    with pytest.raises(NetworkInputError, match="sweep_to_current must be"):
        warp_to_current_frame(features, xyz, valid, poses[0], _beams(), W)
    with pytest.raises(NetworkInputError, match="one elevation per image row"):
        warp_to_current_frame(features, xyz, valid, poses, _beams()[:3], W)
    with pytest.raises(NetworkInputError, match="width"):
        warp_to_current_frame(features, xyz, valid, poses, _beams(), W * 2)
