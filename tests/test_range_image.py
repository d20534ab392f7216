"""Range-image construction: real nuScenes and KITTI sweeps, collisions, filtering, SE(3) helpers."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from lfplatform.data.range_image import RangeImageError, build_range_image
from lfplatform.data.sensor import SensorSpec
from lfplatform.geometry.projection import azimuth_to_column
from lfplatform.geometry.se3 import PoseError, compose, invert_se3, make_se3, relative_pose, rotation_z, transform_points

SHARED_DATA = Path(__file__).parents[1] / ".." / "shared" / "data"
NUSCENES_DIR = SHARED_DATA / "nuscenes-demo"
KITTI_FILE = SHARED_DATA / "kitti-demo" / "000008.bin"


def _nuscenes_points() -> np.ndarray:
    files = sorted(NUSCENES_DIR.glob("*.pcd.bin")) if NUSCENES_DIR.is_dir() else []
    if not files:
        pytest.skip("nuScenes demo sweep not available")
    return np.fromfile(files[0], dtype=np.float32).reshape(-1, 5)


def test_nuscenes_rows_from_ring_and_round_trip():
    points = _nuscenes_points()
    sensor = SensorSpec.preset("hdl32e")
    image = build_range_image(points, sensor, ring=points[:, 4].astype(np.int16))
    assert image.shape == (32, 1024)

    rows, cols = torch.nonzero(image.valid, as_tuple=True)
    index = image.point_index[rows, cols]
    ring = torch.from_numpy(points[:, 4]).long()
    assert torch.equal(rows, 31 - ring[index])
    xyz = torch.from_numpy(points[:, :3])
    assert torch.equal(image.xyz[rows, cols], xyz[index])
    assert torch.equal(image.intensity[rows, cols], torch.from_numpy(points[:, 3])[index])
    assert torch.equal(cols, azimuth_to_column(torch.atan2(xyz[index, 1], xyz[index, 0]), 1024))
    assert torch.allclose(image.range[rows, cols], torch.linalg.vector_norm(xyz[index], dim=1))

    distance = np.linalg.norm(points[:, :3], axis=1)
    candidates = int(((distance > 1.0) & (distance <= sensor.max_range)).sum())
    assert image.valid.sum().item() >= 0.9 * candidates
    # every kept point is the nearest among the points that fall on its pixel
    pixel = (31 - ring) * 1024 + azimuth_to_column(torch.atan2(xyz[:, 1], xyz[:, 0]), 1024)
    usable = torch.from_numpy((distance >= sensor.min_range) & (distance <= sensor.max_range))
    nearest = torch.full((32 * 1024,), float("inf")).scatter_reduce(
        0, pixel[usable], torch.from_numpy(distance)[usable], reduce="amin"
    )
    assert torch.allclose(image.range.view(-1)[image.valid.view(-1)], nearest[image.valid.view(-1)])
    assert not image.valid.view(-1)[torch.isinf(nearest)].any()
    assert (image.point_index[~image.valid] == -1).all()


def test_kitti_rows_from_elevation():
    if not KITTI_FILE.is_file():
        pytest.skip("KITTI demo sweep not available")
    points = np.fromfile(KITTI_FILE, dtype=np.float32).reshape(-1, 4)
    sensor = SensorSpec.preset("hdl64e")
    image = build_range_image(points, sensor)
    assert image.shape == (64, 2048)
    rows, cols = torch.nonzero(image.valid, as_tuple=True)
    index = image.point_index[rows, cols]
    assert image.valid.sum().item() > 0.8 * len(points)

    # Independent reference: the beam with the nearest elevation by brute force over the table.
    xyz = points[:, :3].astype(np.float64)
    elevation = np.degrees(np.arcsin(xyz[:, 2] / np.linalg.norm(xyz, axis=1)))
    beams = np.asarray(sensor.elevations_deg)
    nearest_beam = np.abs(elevation[:, None] - beams[None, :]).argmin(axis=1)
    assert np.mean(np.abs(rows.numpy() - nearest_beam[index.numpy()]) <= 1) > 0.99

    # KITTI stores each laser's points in scan order (azimuth increasing); a jump back starts the next laser.
    # The nominal beam table only approximates KITTI's calibration: most points of one laser share its row.
    azimuth = np.arctan2(xyz[:, 1], xyz[:, 0])
    laser = np.concatenate([[0], np.cumsum(np.diff(azimuth) < -0.3)])
    kept_laser = laser[index.numpy()]
    kept_rows = rows.numpy()
    median_row = np.array([np.median(kept_rows[kept_laser == k]) for k in range(laser.max() + 1)])
    # (KITTI's laser order interleaves the two blocks slightly, so neighbours may swap by one row)
    assert np.all(np.diff(median_row) >= -1), "rows must descend with the lasers' scan order"
    assert median_row[-1] - median_row[0] >= 40
    assert np.mean(np.abs(kept_rows - median_row[kept_laser]) <= 1) > 0.9


def test_nearest_point_wins_on_collision_and_filtering():
    sensor = SensorSpec("tiny", (10.0, 0.0, -10.0), 8, max_range=50.0, min_range=1.0)
    points = np.array(
        [
            [10.0 * math.cos(0.40), 10.0 * math.sin(0.40), 0.0, 0.1],  # row 1, column of azimuth 0.4: far
            [5.0 * math.cos(0.41), 5.0 * math.sin(0.41), 0.0, 0.2],  # same pixel: nearer, wins
            [7.0 * math.cos(0.39), 7.0 * math.sin(0.39), 0.0, 0.3],  # same pixel
            [0.5, 0.0, 0.0, 0.4],  # closer than min_range: dropped
            [60.0, 0.0, 0.0, 0.5],  # beyond max_range: dropped
            [np.nan, 1.0, 0.0, 0.6],  # non-finite: dropped
            [-4.0, 0.0, -1.0, 0.7],  # behind, below
        ],
        dtype=np.float32,
    )
    image = build_range_image(points, sensor)
    assert image.valid.sum().item() == 2
    col_front = int(azimuth_to_column(torch.tensor(0.4), 8))
    assert image.point_index[1, col_front].item() == 1
    assert image.range[1, col_front].item() == pytest.approx(5.0, rel=1e-6)
    assert image.intensity[1, col_front].item() == pytest.approx(0.2)
    assert image.point_index[2, 0].item() == 6  # azimuth pi -> column 0, elevation -14 deg -> lowest row
    assert torch.isfinite(image.xyz).all()

    channels = image.channels({"height_above_ground": np.arange(7, dtype=np.float32)})
    assert channels.shape == (4, 3, 8)
    assert channels[3, 1, col_front].item() == 1.0
    assert channels[3, 2, 0].item() == 6.0
    assert torch.equal(channels[2], image.valid.float())
    assert channels[3][~image.valid].abs().sum() == 0

    # torch input gives the same image
    torch_image = build_range_image(torch.from_numpy(points), sensor)
    assert torch.equal(torch_image.point_index, image.point_index)


def test_bad_inputs_raise_clear_errors():
    sensor = SensorSpec.preset("small")
    with pytest.raises(RangeImageError, match=r"\(N, >=4\)"):
        build_range_image(np.zeros((5, 3), dtype=np.float32), sensor)
    points = np.tile(np.array([[10.0, 0.0, 0.0, 1.0]], dtype=np.float32), (3, 1))
    with pytest.raises(RangeImageError, match="ring indices"):
        build_range_image(points, sensor, ring=np.array([0, 5, 40]))
    with pytest.raises(RangeImageError, match="one per point"):
        build_range_image(points, sensor, ring=np.array([0, 5]))
    image = build_range_image(points, sensor)
    with pytest.raises(RangeImageError, match="one value per input point"):
        image.channels({"on_road": np.zeros(4, dtype=np.float32)})


def test_empty_sweep_gives_empty_image():
    sensor = SensorSpec.preset("small")
    image = build_range_image(np.zeros((0, 4), dtype=np.float32), sensor)
    assert image.shape == (32, 512)
    assert not image.valid.any()
    assert (image.point_index == -1).all()


def test_se3_round_trips():
    rng = np.random.default_rng(3)
    pose = make_se3(rotation_z(0.7) @ _rotation_x(0.2), rng.normal(size=3))
    other = make_se3(rotation_z(-2.1), rng.normal(size=3))
    points = rng.normal(size=(20, 3))
    assert np.allclose(invert_se3(pose) @ pose, np.eye(4), atol=1e-12)
    assert np.allclose(transform_points(transform_points(points, pose), invert_se3(pose)), points, atol=1e-12)
    assert np.allclose(compose(pose, other), pose @ other)
    # relative pose maps the other frame's points to the current frame through the world
    world = transform_points(points, other)
    assert np.allclose(transform_points(points, relative_pose(pose, other)), transform_points(world, invert_se3(pose)))
    torch_pose = torch.from_numpy(pose)
    assert torch.allclose(invert_se3(torch_pose), torch.from_numpy(invert_se3(pose)))
    batched = torch.stack([torch_pose, torch.from_numpy(other)])
    assert torch.allclose(invert_se3(batched) @ batched, torch.eye(4, dtype=torch.float64).expand(2, 4, 4), atol=1e-12)
    moved = transform_points(torch.from_numpy(points).float(), pose)
    assert moved.dtype == torch.float32
    assert torch.allclose(moved, torch.from_numpy(transform_points(points, pose)).float(), atol=1e-5)
    with pytest.raises(PoseError, match="4, 4"):
        invert_se3(np.eye(3))


def _rotation_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def test_nearest_point_per_pixel_matches_the_numpy_lexsort_reference():
    """Many points per pixel, exact range ties, dropped points: the same winner as a lexsort by (pixel, range)."""
    from lfplatform.bench.reference import numpy_range_image

    sensor = SensorSpec("ref8", tuple(np.linspace(10.0, -20.0, 8)), 64, max_range=50.0)
    gen = np.random.default_rng(3)
    n = 6000
    rows, cols = gen.integers(0, 8, n), gen.integers(0, 64, n)
    # well inside each pixel (no boundary ambiguity between float32 formulas); exact ties from duplicates below
    azimuth = np.pi - (cols + 0.5 + gen.uniform(-0.3, 0.3, n)) * 2 * np.pi / 64
    elevation = np.deg2rad(np.linspace(10.0, -20.0, 8)[rows] + gen.uniform(-0.5, 0.5, n))
    distance = gen.uniform(0.5, 60.0, n)  # some below min_range, some beyond max_range
    points = np.stack([distance * np.cos(elevation) * np.cos(azimuth), distance * np.cos(elevation) * np.sin(azimuth),
                       distance * np.sin(elevation), gen.uniform(0, 1, n)], axis=1).astype(np.float32)
    points[n // 2:: 3] = points[: n - n // 2: 3][: len(points[n // 2:: 3])]  # duplicates: exact range ties
    points[::97, 0] = np.nan
    image = build_range_image(points, sensor)
    reference = numpy_range_image(points, sensor)
    assert (reference >= 0).sum() > 400
    np.testing.assert_array_equal(image.point_index.numpy(), reference)
    # the winner is the nearest point of its pixel and, among equally near ones, the first
    xyz = points[:, :3].astype(np.float64)
    valid = image.valid.numpy()
    np.testing.assert_allclose(image.range.numpy()[valid], np.linalg.norm(xyz, axis=1)[reference[valid]], rtol=1e-6)
