"""Procedural LiDAR simulator: determinism, label geometry, occlusion, sensor model, kinematics, config."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lfplatform.data.sensor import SensorSpec
from lfplatform.data.sim import (
    BoxSet,
    CylinderSet,
    SimConfig,
    Traffic,
    WorldMap,
    build_structures,
    cast_rays,
    simulate_scene,
    simulate_scenes,
)
from lfplatform.data.sim import raycast
from lfplatform.data.sim.agents import KINEMATICS, PEDESTRIAN, VEHICLE
from lfplatform.data.sim.world import ROAD_HALF_WIDTH
from lfplatform.geometry.projection import azimuth_to_column, elevation_to_row

SENSOR = SensorSpec.preset("small")
FAST = SimConfig(num_sweeps=4, warmup_s=1.0)


@pytest.fixture(scope="module")
def scene():
    return simulate_scene(FAST, SENSOR, seed=7)


def _assert_scenes_equal(a, b):
    assert len(a.sweeps) == len(b.sweeps)
    for sa, sb, la, lb in zip(a.sweeps, b.sweeps, a.labels, b.labels):
        for name in ("points", "ring", "time", "sensor_to_world"):
            np.testing.assert_array_equal(getattr(sa, name), getattr(sb, name))
        for key in sa.fields:
            np.testing.assert_array_equal(sa.fields[key], sb.fields[key])
        for name in ("boxes", "class_id", "track_id", "velocity", "num_points", "point_track"):
            np.testing.assert_array_equal(getattr(la, name), getattr(lb, name))


def test_same_seed_is_bit_identical_and_other_seed_differs(scene):
    _assert_scenes_equal(scene, simulate_scene(FAST, SENSOR, seed=7))
    other = simulate_scene(FAST, SENSOR, seed=8)
    assert other.sweeps[0].points.shape != scene.sweeps[0].points.shape or not np.array_equal(
        other.sweeps[0].points, scene.sweeps[0].points
    )
    assert scene.metadata == {"generator": FAST.to_dict(), "seed": 7}


def test_output_contract(scene):
    assert len(scene.sweeps) == len(scene.labels) == FAST.num_sweeps
    for k, (sweep, labels) in enumerate(zip(scene.sweeps, scene.labels)):
        n = len(sweep)
        assert n > 1000
        assert sweep.points.dtype == np.float32 and sweep.points.shape == (n, 4)
        assert sweep.ring.dtype == np.int16 and sweep.time.dtype == np.float32
        assert sweep.timestamp == pytest.approx(k * SENSOR.sweep_duration)
        assert 0.0 <= sweep.time.min() and sweep.time.max() < SENSOR.sweep_duration
        assert np.all(np.diff(sweep.time) >= 0)  # capture order
        assert set(sweep.fields) == {"height_above_ground", "on_road"}
        assert set(np.unique(sweep.fields["on_road"])) <= {0.0, 1.0}
        assert 0.0 <= sweep.points[:, 3].min() and sweep.points[:, 3].max() <= 1.0
        assert labels.point_track.shape == (n,)
        assert labels.boxes.shape == (len(labels), 7) and labels.velocity.shape == (len(labels), 2)
        counts = np.array([(labels.point_track == t).sum() for t in labels.track_id])
        np.testing.assert_array_equal(labels.num_points, counts)
        assert set(np.unique(labels.point_track[labels.point_track >= 0])) <= set(labels.track_id.tolist())
        # every object within range is listed, occluded ones too
        assert (labels.num_points == 0).any()
        assert np.all(np.linalg.norm(labels.boxes[:, :3], axis=1) <= SENSOR.max_range + 1e-3)


def test_points_lie_in_their_box_at_capture_time(scene):
    tolerance = 0.12 + 4 * FAST.range_noise_std
    checked = 0
    for sweep, labels in zip(scene.sweeps, scene.labels):
        has = labels.point_track >= 0
        index = {int(t): i for i, t in enumerate(labels.track_id)}
        box_row = np.array([index[int(t)] for t in labels.point_track[has]])
        boxes, vel = labels.boxes[box_row].astype(np.float64), labels.velocity[box_row].astype(np.float64)
        t = sweep.time[has].astype(np.float64)
        p = sweep.points[has, :3].astype(np.float64)
        centre_xy = boxes[:, :2] + vel * t[:, None]
        rel = p[:, :2] - centre_xy
        c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
        local = np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], p[:, 2] - boxes[:, 2]])
        excess = np.abs(local) - 0.5 * boxes[:, 3:6]
        assert excess.max() < tolerance
        checked += has.sum()
    assert checked > 100


def test_ranges_rings_and_columns_follow_the_sensor(scene):
    elev = SENSOR.elevations()
    for sweep in scene.sweeps:
        r = np.linalg.norm(sweep.points[:, :3], axis=1)
        assert r.min() >= SENSOR.min_range - 1e-4 and r.max() <= SENSOR.max_range + 1e-4
        assert sweep.ring.min() >= 0 and sweep.ring.max() < SENSOR.height
    # with a parked ego every point lies exactly on its beam and column
    parked = simulate_scene(SimConfig(num_sweeps=1, warmup_s=0.5, ego_speed_min=0.0, ego_speed_max=0.0), SENSOR, 3)
    sweep = parked.sweeps[0]
    xyz = torch.from_numpy(sweep.points[:, :3]).double()
    phi = torch.asin(xyz[:, 2] / xyz.norm(dim=1))
    rows = elevation_to_row(phi, elev.double()).numpy()
    np.testing.assert_array_equal(rows, SENSOR.height - 1 - sweep.ring)
    cols = azimuth_to_column(torch.atan2(xyz[:, 1], xyz[:, 0]), SENSOR.width).numpy()
    expected = np.rint(sweep.time / SENSOR.sweep_duration * SENSOR.width).astype(np.int64)
    assert np.mean(cols == expected) > 0.999  # float32 rounding at column borders only


def test_ego_moves_and_ground_fields_are_consistent(scene):
    poses = np.stack([s.sensor_to_world for s in scene.sweeps])
    travelled = np.linalg.norm(poses[-1, :2, 3] - poses[0, :2, 3])
    assert travelled > 0.3
    for pose in poses:
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-9)
    sweep, labels = scene.sweeps[0], scene.labels[0]
    ground = (labels.point_track < 0) & (sweep.fields["height_above_ground"] < 0.2)
    # ground returns sit at height 0 up to range noise (the rest are feet of walls, poles, buildings)
    assert np.mean(np.abs(sweep.fields["height_above_ground"][ground]) < 4 * FAST.range_noise_std) > 0.9
    assert 0.2 < sweep.fields["on_road"].mean() < 0.95
    # parked cars are labelled vehicles standing still
    assert ((labels.class_id == VEHICLE) & (np.abs(labels.velocity).sum(1) == 0)).any()


def test_all_classes_appear():
    seen = set()
    for scene in simulate_scenes(SimConfig(num_sweeps=1, warmup_s=0.5), SENSOR, [0, 1, 2], workers=1):
        labels = scene.labels[0]
        seen |= set(labels.class_id[labels.num_points > 0].tolist())
    assert seen == {1, 2, 3}


def test_parallel_generation_matches_inline_in_seed_order():
    config = SimConfig(num_sweeps=1, warmup_s=0.2)
    parallel = list(simulate_scenes(config, SENSOR, [5, 4], workers=2))
    assert [s.metadata["seed"] for s in parallel] == [5, 4]
    _assert_scenes_equal(parallel[1], simulate_scene(config, SENSOR, 4))


def _ring_of_rays(width: int = 360):
    azimuth = np.linspace(-np.pi, np.pi, width, endpoint=False)
    directions = np.stack([np.cos(azimuth), np.sin(azimuth), np.zeros(width)], -1)[None]  # (1, W, 3)
    return np.zeros((width, 3)) + [0.0, 0.0, 1.0], directions


def _box_set(centers, sizes, track):
    centers = np.asarray(centers, float)
    return BoxSet(
        centers=centers[None],
        yaws=np.zeros((1, len(centers))),
        half_sizes=0.5 * np.asarray(sizes, float),
        albedo=np.full(len(centers), 0.5),
        track_id=np.asarray(track, np.int64),
    )


def test_object_behind_a_building_gets_no_points():
    origins, directions = _ring_of_rays()
    car = ([30.0, 0.0, 0.8], [4.5, 1.9, 1.6], 1)
    building = ([15.0, 0.0, 5.0], [6.0, 12.0, 10.0], -1)
    open_view = cast_rays(origins, directions, None, 0.0, [_box_set([car[0]], [car[1]], [1])], None, 100.0)
    assert (open_view.track_id == 1).sum() > 0
    # the car's front face at x = 27.75 is the first hit straight ahead
    assert open_view.distance[0, 180] == pytest.approx(30.0 - 2.25)
    hidden = cast_rays(
        origins, directions, None, 0.0, [_box_set([car[0], building[0]], [car[1], building[1]], [1, -1])], None, 100.0
    )
    assert (hidden.track_id == 1).sum() == 0
    assert hidden.distance[0, 180] == pytest.approx(12.0)


def test_primitive_intersections_against_reference_values():
    origin = np.array([[0.0, 0.0, 0.0]])
    # a box rotated by 45 deg: its corner points at the ray, so the hit is at 10 - half diagonal
    d = np.array([[1.0, 0.0, 0.0]])
    centre, yaw, half = np.array([[10.0, 0.0, 0.0]]), np.array([np.pi / 4]), np.array([[1.0, 1.0, 1.0]])
    t, n = raycast.ray_box_intersection(origin, d, centre, yaw, half)
    assert t[0] == pytest.approx(10.0 - np.sqrt(2.0))
    t, n = raycast.ray_cylinder_intersection(
        origin, d, np.array([[5.0, 0.0]]), np.array([0.5]), np.array([-1.0]), np.array([1.0])
    )
    assert t[0] == pytest.approx(4.5) and n[0] == pytest.approx([-1.0, 0.0, 0.0])
    down = np.array([[np.cos(0.3), 0.0, -np.sin(0.3)]])
    t = raycast.ray_plane_intersection(origin + [0, 0, 2.0], down, np.array([0.0, 0.0, 1.0]), 0.0)
    assert t[0] == pytest.approx(2.0 / np.sin(0.3))
    # nearest of overlapping primitives wins; a pole in front of a wall
    poles = CylinderSet(np.array([[8.0, 0.0]]), np.array([0.2]), np.array([-1.0]), np.array([3.0]), np.array([0.6]))
    origins, directions = _ring_of_rays()
    wall = _box_set([[20.0, 0.0, 0.0]], [[1.0, 30.0, 5.0]], [-1])
    hits = cast_rays(origins - [0, 0, 1.0], directions, None, 0.0, [wall], poles, 100.0)
    assert hits.kind[0, 180] == raycast.KIND_CYLINDER and hits.distance[0, 180] == pytest.approx(7.8)
    assert hits.kind[0, 190] == raycast.KIND_BOX


def test_world_map_queries():
    world = WorldMap(50.0, 3, np.array([0.01, -0.02]))
    assert world.on_road(np.array([[0.0, 25.0], [25.0, 50.0], [ROAD_HALF_WIDTH - 0.1, 10.0]])).all()
    assert not world.on_road(np.array([[25.0, 25.0], [ROAD_HALF_WIDTH + 0.5, 25.0]])).any()
    assert world.ground_height(np.array([100.0, 50.0])) == pytest.approx(0.0)
    assert world.ground_height(np.array([10.0, 0.0])) == pytest.approx(0.1)
    assert world.road_marking(np.array([[0.0, 25.0], [3.5, 25.0]])).all()
    assert not world.road_marking(np.array([[1.5, 25.0], [0.0, 0.0]])).any()


def test_traffic_kinematics_are_bounded_and_stay_on_their_paths():
    rng = np.random.default_rng(0)
    world = WorldMap(50.0, 3, np.zeros(2))
    world.structures = build_structures(world, rng, 30, 5, 10)
    traffic = Traffic(world, rng, 20, 6, 20, 20, duration_s=8.0, ego_speed_range=(3.0, 13.0))
    dt = 0.025
    speeds, yaws, positions = [], [], []
    for _ in range(int(8.0 / dt)):
        traffic.step(dt)
        speeds.append(traffic.speed.copy()), yaws.append(traffic.yaw.copy()), positions.append(traffic.position.copy())
    speeds, yaws, positions = np.array(speeds), np.array(yaws), np.array(positions)
    accel = np.diff(speeds, axis=0) / dt
    yaw_rate = np.abs(np.diff(yaws, axis=0)) / dt
    assert np.all(accel <= traffic.max_accel + 1e-6) and np.all(accel >= -traffic.max_decel - 1e-6)
    assert np.all(yaw_rate <= traffic.max_yaw_rate + 1e-6)
    road_users = traffic.class_id != PEDESTRIAN
    assert world.on_road(positions[:, road_users]).all()
    walking = world.on_road(positions[:, traffic.class_id == PEDESTRIAN]).mean()
    assert walking < 0.4  # mostly on sidewalks, on the road only while crossing
    assert speeds[:, 0].mean() > 1.0  # the ego drives
    assert np.all(speeds[:, traffic.class_id == VEHICLE] <= KINEMATICS[VEHICLE].cruise_max + 1e-6)


def test_sim_config_from_dict():
    config = SimConfig.from_dict({"num_sweeps": 5, "num_vehicles": 3})
    assert config.num_sweeps == 5 and config.num_vehicles == 3
    assert SimConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match=r"unknown SimConfig keys \['num_trucks'\]; valid keys: num_sweeps, "):
        SimConfig.from_dict({"num_trucks": 4})
    with pytest.raises(ValueError, match="num_vehicles must be a non-negative integer"):
        SimConfig(num_vehicles=-1)
    with pytest.raises(ValueError, match="block_size"):
        SimConfig(block_size=10.0)
