"""Multi-sweep samples and targets on hand-built scenes with known world geometry, and augmentation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lfplatform.data.augment import AugmentConfig, AugmentConfigError, Similarity
from lfplatform.data.batch import Batch
from lfplatform.data.samples import SampleBuilder, SampleError
from lfplatform.data.sensor import SensorSpec
from lfplatform.data.structures import BoxLabels, Scene, Sweep

SENSOR = SensorSpec("test", tuple(np.linspace(6.0, -14.0, 21)), 720, rotation_hz=10.0, max_range=80.0, min_range=0.5)
NUM_SWEEPS_IN_SCENE = 12
EGO_SPEED = (5.0, 0.5)  # m/s in the world
EGO_YAW_RATE = 0.4  # rad/s
STATIC_TRACK, MOVING_TRACK, HIDDEN_TRACK = 10, 20, 30
MOVING_MISSING_AT = 9  # sweep without a label of the moving object


def ego_pose(time: float) -> np.ndarray:
    yaw = EGO_YAW_RATE * time
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    pose[:3, 3] = [EGO_SPEED[0] * time, EGO_SPEED[1] * time, 1.8]
    return pose


def world_objects(time: float) -> dict[int, tuple[np.ndarray, float, tuple[float, float, float], int]]:
    """track -> (world centre (3,), world yaw, (l, w, h), class)."""
    return {
        STATIC_TRACK: (np.array([22.0, 6.0, 0.8]), 0.3, (4.5, 2.0, 1.6), 1),
        MOVING_TRACK: (np.array([12.0 + 1.5 * time, -5.0 + 0.5 * time, 0.9]), math.atan2(0.5, 1.5), (0.8, 0.6, 1.8), 2),
        HIDDEN_TRACK: (np.array([-30.0, 40.0, 0.8]), 1.0, (4.0, 2.0, 1.5), 1),
    }


def _box_points(center: np.ndarray, yaw: float, dims: tuple[float, float, float], steps: int) -> np.ndarray:
    """A fixed grid of steps * steps * 3 points inside a box, moved to the world: (P, 3)."""
    u = np.linspace(-0.4, 0.4, steps)
    grid = np.stack(np.meshgrid(u, u, np.linspace(-0.35, 0.35, 3), indexing="ij"), -1).reshape(-1, 3) * dims
    c, s = math.cos(yaw), math.sin(yaw)
    return grid @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T + center


def make_scene(name: str = "handmade", with_map: bool = True, num_sweeps: int = NUM_SWEEPS_IN_SCENE) -> Scene:
    rng = np.random.default_rng(0)
    background_world = np.concatenate(
        [rng.uniform(-50, 50, (200, 2)), np.full((200, 1), 0.05)], axis=1
    )  # ground points, fixed in the world
    sweeps, labels = [], []
    for i in range(num_sweeps):
        time = 0.1 * i
        pose = ego_pose(time)
        world_to_sensor = np.linalg.inv(pose)
        objects = world_objects(time)
        parts, tracks = [], []
        boxes, classes, track_ids, counts = [], [], [], []
        for track, (center, yaw, dims, class_id) in objects.items():
            if track == MOVING_TRACK and i == MOVING_MISSING_AT:
                continue
            steps = {STATIC_TRACK: 5, MOVING_TRACK: 4, HIDDEN_TRACK: 0}[track]
            points = _box_points(center, yaw, dims, steps)
            parts.append(points)
            tracks.append(np.full(len(points), track))
            local_center = world_to_sensor[:3, :3] @ center + world_to_sensor[:3, 3]
            ego_yaw = EGO_YAW_RATE * time
            boxes.append([*local_center, *dims, yaw - ego_yaw])
            classes.append(class_id)
            track_ids.append(track)
            counts.append(len(points))
        parts.append(background_world)
        tracks.append(np.full(len(background_world), -1))
        world = np.concatenate(parts)
        local = world @ world_to_sensor[:3, :3].T + world_to_sensor[:3, 3]
        n = len(local)
        points = np.concatenate([local, rng.uniform(0, 1, (n, 1))], axis=1).astype(np.float32)
        fields = {}
        if with_map:
            fields = {"height_above_ground": (world[:, 2]).astype(np.float32), "on_road": (world[:, 1] < 0).astype(np.float32)}
        sweeps.append(
            Sweep(points, None, np.zeros(n, np.float32), 100.0 + time, pose, fields)
        )
        labels.append(
            BoxLabels(
                boxes=np.asarray(boxes, np.float32),
                class_id=np.asarray(classes, np.int64),
                track_id=np.asarray(track_ids, np.int64),
                velocity=np.zeros((len(boxes), 2), np.float32),
                num_points=np.asarray(counts, np.int64),
                point_track=np.concatenate(tracks).astype(np.int64),
            )
        )
    return Scene(name, SENSOR, sweeps, labels)


def expected_box(track: int, current: int, step_time: float) -> np.ndarray:
    """(5,) x, y, l, w, yaw of a track at absolute time ``step_time`` in sweep ``current``'s frame."""
    center, yaw, dims, _ = world_objects(step_time)[track]
    world_to_current = np.linalg.inv(ego_pose(0.1 * current))
    local = world_to_current[:3, :3] @ center + world_to_current[:3, 3]
    local_yaw = yaw - EGO_YAW_RATE * 0.1 * current
    return np.array([local[0], local[1], dims[0], dims[1], math.atan2(math.sin(local_yaw), math.cos(local_yaw))])


def builder(**kwargs) -> SampleBuilder:
    options = dict(num_sweeps=3, future_steps=3, future_interval=0.2, map_channels=True, min_points=1)
    options.update(kwargs)
    return SampleBuilder(SENSOR, **options)


def test_sample_indices_and_shapes():
    scene = make_scene()
    b = builder()
    assert b.sample_indices(scene) == list(range(2, NUM_SWEEPS_IN_SCENE))
    sample = b.build(scene, 5)
    assert sample["images"].shape == (3, 5, 21, 720)
    assert sample["xyz"].shape == (3, 21, 720, 3)
    assert sample["valid"].shape == (3, 21, 720)
    assert sample["sweep_to_current"].shape == (3, 4, 4)
    assert sample["boxes"].shape == (2, 4, 5)  # the hidden object has no points: not a target
    assert sample["box_valid"].shape == (2, 4)
    assert sample["frame_id"] == "handmade:5"
    assert b.in_channels == 5 and b.time_steps == 4
    with pytest.raises(SampleError, match=r"index in \[2, 11\]"):
        b.build(scene, 1)


def test_sweep_to_current_and_images_per_sweep():
    scene = make_scene()
    sample = builder().build(scene, 6)
    for s in range(3):
        expected = np.linalg.inv(ego_pose(0.6)) @ ego_pose(0.1 * (6 - s))
        assert np.allclose(sample["sweep_to_current"][s].numpy(), expected, atol=1e-5)
        # each sweep's image holds that sweep's own points
        valid = sample["valid"][s]
        index = sample["point_index"][s][valid]
        own = torch.from_numpy(scene.sweeps[6 - s].points[:, :3])
        assert torch.equal(sample["xyz"][s][valid], own[index])
        assert torch.equal(sample["images"][s, 2].bool(), valid)
        assert torch.allclose(sample["images"][s, 3][valid], torch.from_numpy(scene.sweeps[6 - s].fields["height_above_ground"])[index])
    # ego-motion Delta_s: the older sweep's origin in the current frame
    delta = sample["sweep_to_current"][2, :3, 3].numpy()
    origin_world = ego_pose(0.4)[:3, 3]
    assert np.allclose(delta, (np.linalg.inv(ego_pose(0.6)) @ np.append(origin_world, 1.0))[:3], atol=1e-5)


def test_future_boxes_validity_and_matching():
    scene = make_scene()
    sample = builder().build(scene, 5)
    track_order = sample["track_id"].tolist()
    assert track_order == [STATIC_TRACK, MOVING_TRACK]
    assert sample["box_class"].tolist() == [1, 2]
    valid = sample["box_valid"].numpy()
    # steps at 0.5, 0.7, 0.9, 1.1 s: sweeps 5, 7, 9, 11; the moving object is unlabelled in sweep 9
    assert valid.tolist() == [[True, True, True, True], [True, True, False, True]]
    for k, track in enumerate(track_order):
        for t in range(4):
            if valid[k, t]:
                assert np.allclose(sample["boxes"][k, t].numpy(), expected_box(track, 5, 0.5 + 0.2 * t), atol=1e-4)
    assert (sample["boxes"][1, 2] == 0).all()
    # the static object stays put in the current frame, the moving one advances 1.58 m per 1 s
    assert np.allclose(sample["boxes"][0, :, :2], sample["boxes"][0, :1, :2], atol=1e-4)

    late = builder().build(scene, 8)  # steps at 0.8 .. 1.4 s: sweeps 8, 10, then past the end of the scene
    assert late["box_valid"].numpy().tolist() == [[True, True, False, False]] * 2



def test_partially_labelled_scene_samples_and_futures_on_labelled_sweeps():
    scene = make_scene()
    labelled = {1, 5, 11}  # keyframes among unlabelled sweeps, not exactly periodic
    scene.labels = [labels if i in labelled else None for i, labels in enumerate(scene.labels)]
    b = builder(num_sweeps=2, future_steps=2, future_interval=0.5)
    assert b.sample_indices(scene) == [1, 5, 11]
    assert builder(num_sweeps=3).sample_indices(scene) == [5, 11]
    assert b.indices_for(12, [i in labelled for i in range(12)]) == [1, 5, 11]
    with pytest.raises(SampleError, match="one flag per sweep"):
        b.indices_for(12, [True] * 3)

    # steps at 0.6 and 1.1 s: the nearest labelled sweeps are 5 (0.1 s off, within a quarter interval) and 11,
    # although the unlabelled sweep 6 is nearer to 0.6 s
    sample = b.build(scene, 1)
    assert sample["track_id"].tolist() == [STATIC_TRACK, MOVING_TRACK]
    assert sample["box_valid"].numpy().all()
    for k, track in enumerate(sample["track_id"].tolist()):
        for t, sweep_index in enumerate([1, 5, 11]):
            assert np.allclose(sample["boxes"][k, t].numpy(), expected_box(track, 1, 0.1 * sweep_index), atol=1e-4)
    # from sweep 5 the second step (1.5 s) lies past the last labelled sweep
    assert b.build(scene, 5)["box_valid"].numpy().tolist() == [[True, True, False]] * 2

    with pytest.raises(SampleError, match="sweep 6 is unlabelled"):
        b.build(scene, 6)
    inference = builder(num_sweeps=2, future_steps=2, future_interval=0.5, labels_required=False)
    assert inference.sample_indices(scene) == list(range(1, NUM_SWEEPS_IN_SCENE))
    unlabelled = inference.build(scene, 6)
    assert unlabelled["track_id"].numel() == 0 and (unlabelled["obj_index"] == -1).all()


def test_per_pixel_targets():
    scene = make_scene()
    sample = builder().build(scene, 5)
    valid = sample["valid"][0]
    point_track = torch.from_numpy(scene.labels[5].point_track)
    pixel_track = torch.where(valid, point_track[sample["point_index"][0].clamp_min(0)], torch.tensor(-1))
    assert torch.equal(sample["obj_index"] == 0, pixel_track == STATIC_TRACK)
    assert torch.equal(sample["obj_index"] == 1, pixel_track == MOVING_TRACK)
    assert (sample["obj_index"][pixel_track == -1] == -1).all()
    assert torch.equal(sample["cls"], torch.where(pixel_track == STATIC_TRACK, 1, torch.where(pixel_track == MOVING_TRACK, 2, 0)))
    assert (sample["cls"] == 1).sum() > 10 and (sample["cls"] == 2).sum() > 10

    # an object below min_points is neither a box nor a class on its pixels
    strict = builder(min_points=60).build(scene, 5)  # 75 static points, 48 moving ones
    assert strict["track_id"].tolist() == [STATIC_TRACK]
    assert torch.equal(strict["cls"] == 1, pixel_track == STATIC_TRACK)
    assert torch.equal(strict["obj_index"] == 0, pixel_track == STATIC_TRACK)
    assert ((strict["cls"] == 0) == (strict["obj_index"] == -1)).all()


def test_collate_pads_objects_and_map_channel_errors():
    scene = make_scene()
    b = builder()
    first = b.build(scene, 5)
    second = b.build(make_scene(num_sweeps=4), 3)
    second_empty = builder(min_points=1000).build(scene, 6)
    batch = b.collate([first, second_empty, second])
    assert isinstance(batch, Batch)
    assert batch.images.shape == (3, 3, 5, 21, 720)
    assert batch.boxes.shape == (3, 2, 4, 5)
    assert batch.box_class[1].tolist() == [0, 0]
    assert not batch.box_valid[1].any()
    assert batch.channel_names == ("range", "intensity", "valid", "height_above_ground", "on_road")
    assert batch.frame_id == ["handmade:5", "handmade:6", "handmade:3"]
    assert torch.equal(batch.boxes[0], first["boxes"])

    with pytest.raises(SampleError, match="map_channels: false"):
        b.build(make_scene(with_map=False), 5)
    no_map = builder(map_channels=False).build(make_scene(with_map=False), 5)
    assert no_map["images"].shape[1] == 3
    unlabelled = make_scene()
    unlabelled.labels = None
    with pytest.raises(SampleError, match="no labels"):
        b.build(unlabelled, 5)
    inference = builder(labels_required=False).build(unlabelled, 5)
    assert inference["boxes"].shape == (0, 4, 5) and (inference["obj_index"] == -1).all()


def test_sweep_image_cache_returns_identical_images():
    scene = make_scene()
    cached = builder(cache_sweeps=8)
    first = cached.build(scene, 5)
    again = cached.build(scene, 6)
    assert len(cached._image_cache) == 4
    assert torch.equal(first["images"][0], again["images"][1])
    assert torch.equal(builder().build(scene, 6)["images"], again["images"])


AUGMENTATION = Similarity(scale=1.04, yaw=0.9, translation=(0.7, -1.2, 0.15))


def _inside_bev(points: np.ndarray, box: np.ndarray, margin: float = 1e-3) -> np.ndarray:
    c, s = math.cos(box[4]), math.sin(box[4])
    offset = points[:, :2] - box[:2]
    along = offset @ np.array([c, s])
    across = offset @ np.array([-s, c])
    return (np.abs(along) <= box[2] / 2 + margin) & (np.abs(across) <= box[3] / 2 + margin)


def test_augmentation_keeps_points_in_boxes_and_warps_consistently():
    scene = make_scene()
    b = builder()
    plain = b.build(scene, 6)
    augmented = b.build(scene, 6, augmentation=AUGMENTATION)
    matrix = AUGMENTATION.matrix()

    # boxes are the plain boxes moved by A: centres, sizes scaled, yaw rotated
    assert torch.equal(plain["box_valid"], augmented["box_valid"])
    labelled = plain["box_valid"].numpy().reshape(-1)
    plain_boxes = plain["boxes"].numpy().reshape(-1, 5)[labelled]
    aug_boxes = augmented["boxes"].numpy().reshape(-1, 5)[labelled]
    assert np.allclose(aug_boxes[:, :2], plain_boxes[:, :2] @ matrix[:2, :2].T + matrix[:2, 3], atol=1e-4)
    assert np.allclose(aug_boxes[:, 2:4], plain_boxes[:, 2:4] * 1.04, atol=1e-5)
    turn = np.remainder(aug_boxes[:, 4] - plain_boxes[:, 4] + math.pi, 2 * math.pi) - math.pi
    assert np.allclose(turn, 0.9, atol=1e-5)

    # every object pixel of the current sweep lies in its augmented box
    valid = augmented["valid"][0]
    xyz = augmented["xyz"][0][valid].numpy()
    obj = augmented["obj_index"][valid].numpy()
    for k in range(augmented["boxes"].shape[0]):
        assert obj.tolist().count(k) > 10
        assert _inside_bev(xyz[obj == k], augmented["boxes"][k, 0].numpy()).all()

    # augmented relative poses stay rigid
    for pose in augmented["sweep_to_current"].double().numpy():
        assert np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-5)
        assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0, abs=1e-5)

    # warping a previous sweep's pixels with the augmented pose lands them at A * (world point in the
    # current frame): where the augmented current-frame geometry has them
    world_to_current = np.linalg.inv(ego_pose(0.6))
    for s in (1, 2):
        valid_s = augmented["valid"][s]
        index = augmented["point_index"][s][valid_s].numpy()
        xyz_s = augmented["xyz"][s][valid_s].double().numpy()
        pose = augmented["sweep_to_current"][s].double().numpy()
        warped = xyz_s @ pose[:3, :3].T + pose[:3, 3]
        sweep = scene.sweeps[6 - s]
        world = sweep.points[index, :3].astype(np.float64) @ sweep.sensor_to_world[:3, :3].T + sweep.sensor_to_world[:3, 3]
        in_current = world @ world_to_current[:3, :3].T + world_to_current[:3, 3]
        assert np.allclose(warped, in_current @ matrix[:3, :3].T + matrix[:3, 3], atol=2e-3)
        # static-object points of an older sweep fall inside the static box of the current frame
        on_static = scene.labels[6 - s].point_track[index] == STATIC_TRACK
        assert on_static.sum() > 10
        assert _inside_bev(warped[on_static], augmented["boxes"][0, 0].numpy()).all()

    # the metric map field follows the dilation
    heights = augmented["images"][0, 3][valid].numpy()
    plain_heights = scene.sweeps[6].fields["height_above_ground"][augmented["point_index"][0][valid].numpy()]
    assert np.allclose(heights, plain_heights * 1.04, atol=1e-5)


def test_augment_config_sampling_and_errors():
    config = AugmentConfig.from_dict({"enabled": True, "translation_std": [1.0, 1.0, 0.2], "rotation_deg": 30.0, "scale_range": [0.9, 1.1]})
    rng = np.random.default_rng(0)
    draws = [config.sample(rng) for _ in range(200)]
    assert all(abs(d.yaw) <= math.radians(30.0) and 0.9 <= d.scale <= 1.1 for d in draws)
    assert np.std([d.translation[2] for d in draws]) == pytest.approx(0.2, rel=0.25)
    assert AugmentConfig().sample(rng) == Similarity()
    similarity = draws[0]
    assert np.allclose(similarity.matrix() @ similarity.inverse_matrix(), np.eye(4), atol=1e-12)
    with pytest.raises(AugmentConfigError, match="unknown augment settings"):
        AugmentConfig.from_dict({"flip": True})
    with pytest.raises(AugmentConfigError, match="scale_range"):
        AugmentConfig.from_dict({"scale_range": [1.1, 0.9]})
