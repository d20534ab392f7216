"""The nuscenes source on a tiny nuScenes-format dataset written here (all 13 tables), loaded by the devkit.

Synthetic scene "scene-0061" (in the official mini_train split): 45 LIDAR_TOP sweeps at 20 Hz, keyframes at
sweeps 2, 12, 22, 32, 42; the ego drives straight at 10 m/s with a constant heading; a car moves at (2, 1) m/s,
a pedestrian stands still (annotated on the first three keyframes), a traffic cone (ignored class) and a
motorcycle annotated once. Expected poses, boxes and futures are computed here from that world description.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

pytest.importorskip("nuscenes.nuscenes")
from pyquaternion import Quaternion  # noqa: E402  (a nuscenes-devkit dependency)

from lfplatform import configs_dir  # noqa: E402
from lfplatform.data import Batch, LaserFlowDataModule  # noqa: E402
from lfplatform.data.range_image import build_range_image  # noqa: E402
from lfplatform.data.samples import SampleBuilder  # noqa: E402
from lfplatform.data.sensor import SensorSpec  # noqa: E402
from lfplatform.metrics.roi import RegionOfInterest  # noqa: E402
from lfplatform.registry import SOURCE  # noqa: E402
from lfplatform.sources.nuscenes import (  # noqa: E402
    LIDAR_TO_SENSOR,
    NuScenesSource,
    NuScenesSourceError,
    category_class_id,
    points_in_boxes,
)

DEMO = Path(__file__).resolve().parents[2] / "shared" / "data" / "nuscenes-demo"
if not DEMO.is_dir():
    DEMO = Path("/work/shared/data/nuscenes-demo")
VERSION = "v1.0-mini"
SENSOR = SensorSpec.preset("hdl32e")
NUM_SWEEPS, KEYFRAMES = 45, (2, 12, 22, 32, 42)
EGO_YAW, EGO_SPEED = 0.3, 10.0
LIDAR_MOUNT = np.array([0.9, 0.0, 1.8])
CAR_VELOCITY = np.array([2.0, 1.0, 0.0])
CAR_SIZE_LWH, PED_SIZE_LWH = (4.0, 2.0, 1.6), (0.8, 0.6, 1.8)
PED_CENTER = np.array([112.0, 197.0, 0.9])
# instance table order = track ids
CAR, PED, CONE, MOTO = 0, 1, 2, 3


def sweep_time(i: int) -> float:
    return 0.05 * i


def ego_to_world(t: float) -> np.ndarray:
    pose = np.eye(4)
    c, s = math.cos(EGO_YAW), math.sin(EGO_YAW)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:3, 3] = [100.0 + EGO_SPEED * t * c, 200.0 + EGO_SPEED * t * s, 0.0]
    return pose


def lidar_to_ego() -> np.ndarray:
    """The nuScenes LIDAR_TOP mount: x right, y forward (a -90 degree turn about z), raised and forward."""
    pose = np.eye(4)
    pose[:3, :3] = [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    pose[:3, 3] = LIDAR_MOUNT
    return pose


def expected_sensor_to_world(t: float) -> np.ndarray:
    """lfplatform's sensor frame has the ego's axes here: the ego pose moved by the mount translation."""
    mount = np.eye(4)
    mount[:3, 3] = LIDAR_MOUNT
    return ego_to_world(t) @ mount


def car_center(t: float) -> np.ndarray:
    return np.array([120.0, 205.0, 0.8]) + CAR_VELOCITY * t


CAR_YAW = math.atan2(1.0, 2.0)


def _quaternion(rotation: np.ndarray) -> list[float]:
    return list(Quaternion(matrix=rotation).elements)


def _yaw_quaternion(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _grid_in_box(center: np.ndarray, yaw: float, lwh: tuple[float, float, float], steps: int) -> np.ndarray:
    """(steps^3, 3) world points well inside a box."""
    u = np.linspace(-0.35, 0.35, steps)
    grid = np.stack(np.meshgrid(u, u, u, indexing="ij"), -1).reshape(-1, 3) * np.asarray(lwh)
    c, s = math.cos(yaw), math.sin(yaw)
    return grid @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T + center


def synthetic_sweep(i: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 5) float32 nuScenes-frame points of sweep i and their (N,) true track ids (-1 background)."""
    t = sweep_time(i)
    rng = np.random.default_rng(i)
    car = _grid_in_box(car_center(t), CAR_YAW, CAR_SIZE_LWH, 4)
    ped = _grid_in_box(PED_CENTER, 0.0, PED_SIZE_LWH, 3)
    angle = rng.uniform(-math.pi, math.pi, 300)
    ground_ego = np.stack([30 * np.cos(angle), 30 * np.sin(angle), np.full(300, 0.05)], axis=1)
    ground = ground_ego @ ego_to_world(t)[:3, :3].T + ego_to_world(t)[:3, 3]
    world = np.concatenate([car, ped, ground])
    world_to_lidar = np.linalg.inv(ego_to_world(t) @ lidar_to_ego())
    lidar = world @ world_to_lidar[:3, :3].T + world_to_lidar[:3, 3]
    n = len(lidar)
    ring = np.arange(n) % 32
    points = np.concatenate([lidar, rng.uniform(0, 255, (n, 1)), ring[:, None]], axis=1).astype(np.float32)
    tracks = np.concatenate([np.full(len(car), CAR), np.full(len(ped), PED), np.full(len(ground), -1)])
    return points, tracks


def _annotation(token, sample, instance, center, yaw, lwh, prev, nxt, num_points) -> dict:
    return {
        "token": token, "sample_token": sample, "instance_token": instance, "visibility_token": "4",
        "attribute_tokens": [], "translation": [float(v) for v in center], "size": [lwh[1], lwh[0], lwh[2]],
        "rotation": _yaw_quaternion(yaw), "prev": prev, "next": nxt, "num_lidar_pts": num_points,
        "num_radar_pts": 0,
    }


def write_dataset(root: Path, demo_keyframe: bool = False) -> Path:
    """Write the tiny dataset under root (tables in root/v1.0-mini); returns root."""
    tables: dict[str, list[dict]] = {name: [] for name in (
        "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
        "sample_annotation", "sample_data", "scene", "sensor", "visibility")}
    tables["log"] = [{"token": "log0", "logfile": "n000-test", "vehicle": "n000", "date_captured": "2018-07-24",
                      "location": "singapore-onenorth"}]
    (root / "maps").mkdir(parents=True, exist_ok=True)
    (root / "maps" / "map0.png").write_bytes(b"")
    tables["map"] = [{"token": "map0", "log_tokens": ["log0"], "category": "semantic_prior",
                      "filename": "maps/map0.png"}]
    tables["sensor"] = [{"token": "lidar", "channel": "LIDAR_TOP", "modality": "lidar"}]
    tables["calibrated_sensor"] = [{"token": "cs0", "sensor_token": "lidar", "translation": list(LIDAR_MOUNT),
                                    "rotation": _quaternion(lidar_to_ego()[:3, :3]), "camera_intrinsic": []}]
    attributes = {CAR: "vehicle.moving", PED: "pedestrian.standing", MOTO: "cycle.without_rider"}
    tables["attribute"] = [{"token": f"attr{i}", "name": name, "description": ""} for i, name in attributes.items()]
    tables["visibility"] = [{"token": "4", "level": "v80-100", "description": "visibility of whole object"}]
    names = ["vehicle.car", "human.pedestrian.adult", "movable_object.trafficcone", "vehicle.motorcycle"]
    tables["category"] = [{"token": f"cat{k}", "name": name, "description": ""} for k, name in enumerate(names)]
    sample_tokens = [f"sample{k}" for k in range(len(KEYFRAMES))]
    for k, i in enumerate(KEYFRAMES):
        tables["sample"].append({
            "token": sample_tokens[k], "timestamp": round(1e6 * (1000.0 + sweep_time(i))), "scene_token": "scene0",
            "prev": sample_tokens[k - 1] if k else "", "next": sample_tokens[k + 1] if k + 1 < len(KEYFRAMES) else ""})
    for i in range(NUM_SWEEPS):
        t = sweep_time(i)
        key = i in KEYFRAMES
        owner = sample_tokens[min(int(np.searchsorted(KEYFRAMES, i)), len(KEYFRAMES) - 1)]
        folder = "samples" if key else "sweeps"
        filename = f"{folder}/LIDAR_TOP/n000-test__LIDAR_TOP__{i:04d}.pcd.bin"
        (root / filename).parent.mkdir(parents=True, exist_ok=True)
        if demo_keyframe and i == KEYFRAMES[0] and DEMO.is_dir():
            shutil.copyfile(next(DEMO.glob("*.pcd.bin")), root / filename)
        else:
            synthetic_sweep(i)[0].tofile(root / filename)
        stamp = round(1e6 * (1000.0 + t))
        pose = ego_to_world(t)
        tables["ego_pose"].append({"token": f"ego{i}", "timestamp": stamp, "translation": list(pose[:3, 3]),
                                   "rotation": _quaternion(pose[:3, :3])})
        tables["sample_data"].append({
            "token": f"sd{i}", "sample_token": owner, "ego_pose_token": f"ego{i}", "calibrated_sensor_token": "cs0",
            "timestamp": stamp, "fileformat": "pcd", "is_key_frame": key, "height": 0, "width": 0,
            "filename": filename, "prev": f"sd{i - 1}" if i else "",
            "next": f"sd{i + 1}" if i + 1 < NUM_SWEEPS else ""})
    tracks = {  # instance -> (category, keyframe numbers, center at time t, yaw, size)
        CAR: ("cat0", range(5), car_center, CAR_YAW, CAR_SIZE_LWH),
        PED: ("cat1", range(3), lambda t: PED_CENTER, 0.0, PED_SIZE_LWH),
        CONE: ("cat2", range(5), lambda t: np.array([95.0, 210.0, 0.4]), 0.0, (0.4, 0.4, 0.8)),
        MOTO: ("cat3", [1], lambda t: np.array([90.0, 190.0, 0.7]), 1.0, (2.0, 0.8, 1.4)),
    }
    for instance, (category, frames, center, yaw, lwh) in tracks.items():
        tokens = [f"ann{instance}_{k}" for k in frames]
        for n, k in enumerate(frames):
            tables["sample_annotation"].append(_annotation(
                tokens[n], sample_tokens[k], f"inst{instance}", center(sweep_time(KEYFRAMES[k])), yaw, lwh,
                tokens[n - 1] if n else "", tokens[n + 1] if n + 1 < len(tokens) else "", 10))
            tables["sample_annotation"][-1]["attribute_tokens"] = [f"attr{instance}"] if instance in attributes else []
        tables["instance"].append({"token": f"inst{instance}", "category_token": category,
                                   "nbr_annotations": len(tokens),
                                   "first_annotation_token": tokens[0], "last_annotation_token": tokens[-1]})
    tables["scene"] = [{"token": "scene0", "log_token": "log0", "nbr_samples": len(KEYFRAMES), "name": "scene-0061",
                        "description": "tiny", "first_sample_token": sample_tokens[0],
                        "last_sample_token": sample_tokens[-1]}]
    (root / VERSION).mkdir(parents=True, exist_ok=True)
    for name, records in tables.items():
        (root / VERSION / f"{name}.json").write_text(json.dumps(records))
    return root


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("nuscenes"))


@pytest.fixture(scope="module")
def scene(dataset):
    return NuScenesSource(SENSOR, dataset, version=VERSION).load("scene-0061")


def test_registered_and_category_mapping():
    assert SOURCE.get("nuscenes") is NuScenesSource
    paper = {"vehicle.car": 1, "vehicle.bus.bendy": 1, "vehicle.emergency.police": 1, "vehicle.trailer": 1,
             "vehicle.construction": 1, "human.pedestrian.stroller": 2, "human.pedestrian.adult": 2,
             "vehicle.bicycle": 3, "vehicle.motorcycle": 3, "movable_object.barrier": 0, "animal": 0, "vehicle.ego": 0}
    assert {name: category_class_id(name, "paper") for name in paper} == paper
    # the devkit's detection classes: emergency vehicles, strollers (and wheelchairs, personal mobility) ignored
    devkit = {**paper, "vehicle.emergency.police": 0, "human.pedestrian.stroller": 0,
              "human.pedestrian.wheelchair": 0, "human.pedestrian.personal_mobility": 0}
    assert {name: category_class_id(name) for name in devkit} == devkit
    with pytest.raises(NuScenesSourceError, match="category_mapping"):
        NuScenesSource(SENSOR, "/", category_mapping="mmdet")


def test_splits_sweep_chain_and_poses(dataset, scene):
    source = NuScenesSource(SENSOR, dataset, version=VERSION)
    assert source.scenes("train") == ["scene-0061"]
    with pytest.raises(NuScenesSourceError, match="none of the mini_val scenes"):
        source.scenes("val")
    assert source.num_sweeps(Path("scene-0061")) == NUM_SWEEPS
    assert np.flatnonzero(source.labelled_sweeps("scene0")).tolist() == list(KEYFRAMES)
    assert len(scene) == NUM_SWEEPS and scene.name == "scene-0061"
    assert scene.metadata["sample_data_tokens"] == [f"sd{i}" for i in range(NUM_SWEEPS)]
    assert [i for i, labels in enumerate(scene.labels) if labels is not None] == list(KEYFRAMES)
    for i in (0, 7, 22):
        sweep = scene.sweeps[i]
        assert sweep.timestamp == pytest.approx(1000.0 + sweep_time(i), abs=1e-6)
        np.testing.assert_allclose(sweep.sensor_to_world, expected_sensor_to_world(sweep_time(i)), atol=1e-9)
        raw, _ = synthetic_sweep(i)
        # x forward, y left: the nuScenes point (x right, y forward) turns by -90 degrees
        np.testing.assert_allclose(sweep.points[:, :3], np.stack([raw[:, 1], -raw[:, 0], raw[:, 2]], 1), atol=1e-5)
        np.testing.assert_allclose(sweep.points[:, 3], raw[:, 3] / 255.0, rtol=1e-6)
        assert np.array_equal(sweep.ring, raw[:, 4].astype(np.int16)) and np.all(sweep.time == 0)
        # the world position of every point is the same through both poses
        world_ours = sweep.points[:, :3] @ sweep.sensor_to_world[:3, :3].T + sweep.sensor_to_world[:3, 3]
        nus = ego_to_world(sweep_time(i)) @ lidar_to_ego()
        np.testing.assert_allclose(world_ours, raw[:, :3] @ nus[:3, :3].T + nus[:3, 3], atol=1e-4)


def test_ring_rows_of_the_range_image(scene):
    sweep = scene.sweeps[5]
    image = build_range_image(sweep.points, SENSOR, ring=sweep.ring)
    rows, _ = np.nonzero(image.valid.numpy())
    kept = image.point_index.numpy()[image.valid.numpy()]
    assert len(kept) > 100
    assert np.array_equal(rows, 31 - sweep.ring[kept])


def test_keyframe_labels_in_the_sensor_frame(scene):
    k = 1
    labels = scene.labels[KEYFRAMES[k]]
    t = sweep_time(KEYFRAMES[k])
    assert labels.track_id.tolist() == [CAR, PED, MOTO]  # the cone is not an lfplatform class
    assert labels.class_id.tolist() == [1, 2, 3]
    world_to_sensor = np.linalg.inv(expected_sensor_to_world(t))
    car = world_to_sensor[:3, :3] @ car_center(t) + world_to_sensor[:3, 3]
    np.testing.assert_allclose(labels.boxes[0], [*car, *CAR_SIZE_LWH, CAR_YAW - EGO_YAW], atol=1e-4)
    c, s = math.cos(EGO_YAW), math.sin(EGO_YAW)
    np.testing.assert_allclose(labels.velocity[0], [2 * c + 1 * s, -2 * s + 1 * c], atol=1e-5)
    np.testing.assert_allclose(labels.velocity[1:], 0.0, atol=1e-6)  # static, and annotated once (no estimate)
    assert labels.num_points.tolist() == [10, 10, 10]
    _, true_tracks = synthetic_sweep(KEYFRAMES[k])
    assert np.array_equal(labels.point_track, true_tracks)


def test_points_in_boxes_reference():
    xyz = np.array([[0.0, 0.0, 0.0], [1.9, 0.0, 0.0], [0.0, 1.9, 0.0], [2.1, 0.0, 0.0], [0.0, 0.0, 1.0], [10, 10, 0]])
    boxes = np.array([[0.0, 0.0, 0.0, 4.0, 1.0, 1.5, math.pi / 2], [10.0, 10.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    # the first box is turned to lie along y: (0, 1.9) is inside, (1.9, 0) is not; z half-height is 0.75
    assert points_in_boxes(xyz, boxes, np.array([7, 9])).tolist() == [7, -1, 7, -1, -1, 9]


def test_future_trajectories_follow_the_keyframes(scene):
    builder = SampleBuilder(SENSOR, num_sweeps=5, future_steps=6, future_interval=0.5, map_channels=False)
    assert builder.sample_indices(scene) == [12, 22, 32, 42]
    sample = builder.build(scene, 12)
    assert sample["track_id"].tolist() == [CAR, PED, MOTO]
    valid = sample["box_valid"].numpy()
    assert valid[0].tolist() == [True, True, True, True, False, False, False]  # keyframes 12, 22, 32, 42
    assert valid[1].tolist() == [True, True, False, False, False, False, False]  # pedestrian until keyframe 22
    assert valid[2].tolist() == [True] + [False] * 6
    world_to_current = np.linalg.inv(expected_sensor_to_world(sweep_time(12)))
    for step in range(4):
        center = world_to_current[:3, :3] @ car_center(sweep_time(12) + 0.5 * step) + world_to_current[:3, 3]
        np.testing.assert_allclose(sample["boxes"][0, step].numpy(), [*center[:2], 4.0, 2.0, CAR_YAW - EGO_YAW],
                                   atol=1e-4)
    assert sample["sweep_to_current"].shape == (5, 4, 4)
    np.testing.assert_allclose(sample["sweep_to_current"][4, 0, 3].item(), -EGO_SPEED * 0.2, atol=1e-4)


def test_errors(dataset, tmp_path):
    with pytest.raises(NuScenesSourceError, match="is not a folder"):
        NuScenesSource(SENSOR, tmp_path / "nowhere", version=VERSION)
    with pytest.raises(NuScenesSourceError, match=r"no v1.0-trainval/ table folder \(found: v1.0-mini\)"):
        NuScenesSource(SENSOR, dataset, version="v1.0-trainval")
    with pytest.raises(NuScenesSourceError, match="32 rings"):
        NuScenesSource(SensorSpec.preset("hdl64e"), dataset, version=VERSION)
    with pytest.raises(NuScenesSourceError, match="unknown nuScenes version"):
        NuScenesSource(SENSOR, dataset, version="v2")
    with pytest.raises(NuScenesSourceError, match="neither a scene name nor a scene token"):
        NuScenesSource(SENSOR, dataset, version=VERSION).load("scene-9999")
    broken = write_dataset(tmp_path / "broken")
    (broken / "sweeps" / "LIDAR_TOP" / "n000-test__LIDAR_TOP__0003.pcd.bin").unlink()
    with pytest.raises(NuScenesSourceError, match=r"1 of 45 LIDAR_TOP files are missing .*0003\.pcd\.bin"):
        NuScenesSource(SENSOR, broken, version=VERSION).load("scene-0061")
    (broken / "sweeps" / "LIDAR_TOP" / "n000-test__LIDAR_TOP__0004.pcd.bin").write_bytes(b"\0" * 12)
    source = NuScenesSource(SENSOR, broken, version=VERSION)
    with pytest.raises(NuScenesSourceError, match="not a multiple of 5"):
        source._sweep({"timestamp": 0, "ego_pose_token": "ego4", "calibrated_sensor_token": "cs0"},
                      broken / "sweeps" / "LIDAR_TOP" / "n000-test__LIDAR_TOP__0004.pcd.bin")


def _compose(overrides: list[str]):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=configs_dir(), version_base="1.3"):
        return compose(config_name="lfplatform", overrides=overrides)


def test_data_config_builds_a_datamodule_that_yields_batches(dataset):
    cfg = _compose(["data=nuscenes",
                    f"data.root={dataset}", f"data.version={VERSION}", "data.num_workers=0",
                    "data.batch_size=2"])
    assert RegionOfInterest.from_config(cfg.evaluation.roi) == RegionOfInterest.rectangle(100.0, 100.0)
    assert cfg.evaluation.forecast_recall.vehicle == 0.6 and cfg.evaluation.forecast_iou == 0.5
    assert cfg.data.sensor == "hdl32e" and cfg.data.augment.enabled
    dm = LaserFlowDataModule.from_config(OmegaConf.to_container(cfg.data, resolve=True))
    loader = dm.train_dataloader()
    assert dm.datasets["train"].sweep_ids.tolist() == [12, 22, 32, 42]  # keyframes with 4 earlier sweeps
    batch = next(iter(loader))
    assert isinstance(batch, Batch)
    assert tuple(batch.images.shape) == (2, 5, 3, 32, 1024)
    assert tuple(batch.boxes.shape[2:]) == (7, 5)
    assert all(frame.startswith("scene-0061:") for frame in batch.frame_id)


@pytest.mark.skipif(not DEMO.is_dir(), reason="the nuscenes-demo sweep is not available")
def test_real_sweep_rings_and_boxes(tmp_path):
    root = write_dataset(tmp_path / "demo", demo_keyframe=True)
    sweep = NuScenesSource(SENSOR, root, version=VERSION).load("scene-0061", require_labels=False).sweeps[KEYFRAMES[0]]
    assert len(sweep) == 34688 and sweep.ring.min() == 0 and sweep.ring.max() == 31
    image = build_range_image(sweep.points, SENSOR, ring=sweep.ring)
    rows, _ = np.nonzero(image.valid.numpy())
    assert np.array_equal(rows, 31 - sweep.ring[image.point_index.numpy()[image.valid.numpy()]])
    assert image.valid.float().mean() > 0.6  # 32 rings x ~1,084 points fill most of the 32 x 1024 grid
    # the demo's boxes (nuScenes lidar frame) turned into our frame hold their num_lidar_pts points
    annotations = json.loads((DEMO / "annotations.json").read_text())["boxes"]
    lidar = np.array([[*b["center_xyz"], *b["size_lwh"], b["yaw"]] for b in annotations])
    ours = np.concatenate([lidar[:, :3] @ LIDAR_TO_SENSOR[:3, :3].T, lidar[:, 3:6], lidar[:, 6:] - math.pi / 2], 1)
    tracks = points_in_boxes(sweep.points[:, :3], ours, np.arange(len(ours)))
    counted = np.bincount(tracks[tracks >= 0], minlength=len(ours))
    expected = np.array([b["num_lidar_pts"] for b in annotations])
    busy = expected >= 20
    assert busy.sum() >= 5
    np.testing.assert_allclose(counted[busy], expected[busy], rtol=0.15, atol=3)
