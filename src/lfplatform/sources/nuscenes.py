"""The ``nuscenes`` source: nuScenes LIDAR_TOP scenes read through the nuscenes-devkit tables.

A scene holds every 20 Hz LIDAR_TOP sweep of a nuScenes scene (the ``sample_data`` ``prev``/``next`` chain);
only the 2 Hz keyframes carry labels (``Scene.labels[i] is None`` elsewhere), so training samples sit on
keyframes and their future boxes, at 0.5 s steps, come from the following keyframes (see
:mod:`lfplatform.data.samples`).

Conversions from nuScenes to lfplatform's conventions (:mod:`lfplatform.data.structures`):

- Sensor frame: the nuScenes LIDAR_TOP frame has x right, y forward, z up. lfplatform's sensor frame is the
  same frame turned by -90 degrees about z (:data:`LIDAR_TO_SENSOR`), so that x is forward and y left, and
  ``sensor_to_world = ego_pose @ calibrated_sensor @ inv(LIDAR_TO_SENSOR)`` (world = nuScenes global frame).
- Points: read straight from the ``.pcd.bin`` (N x 5 float32 x, y, z, intensity, ring; the devkit's
  LidarPointCloud drops the ring). Intensity 0..255 is scaled to 0..1 like the other sources. Rows of the
  32 x 1024 ``hdl32e`` range image are ``31 - ring`` (ring 0 = lowest beam).
- Point times: nuScenes gives none per point and motion-compensates every sweep to its timestamp (the end of
  the revolution, where the ego pose is given), so all points get time 0 and ``Sweep.timestamp`` is the
  nuScenes timestamp: points and pose then agree.
- Boxes: ``sample_annotation`` centres, sizes (nuScenes w, l, h -> l, w, h) and headings (the quaternion's
  x axis) go from the global frame to the keyframe's sensor frame; velocities are the devkit's
  ``box_velocity`` rotated into the sensor frame (0 where it cannot be estimated: an object annotated once);
  ``num_points`` is ``num_lidar_pts``; ``point_track`` comes from points-in-box on the keyframe sweep;
  ``track_id`` is the row of the object's ``instance`` in the version's instance table (stable per version).
- Classes (``category_mapping``): ``devkit`` (the default) names each category with the devkit's
  ``category_to_detection_name`` and groups those names (:data:`DETECTION_CLASSES`): cars, trucks, buses,
  construction vehicles and trailers are vehicles, pedestrians are pedestrians, bicycles *and motorcycles*
  are bicycles (small two-wheelers ridden in traffic, similar in size and shape; nuScenes has too few of
  either for a class of its own); categories the devkit does not evaluate (emergency vehicles, strollers,
  wheelchairs, personal mobility) are background, as in the devkit and mmdet3d. ``paper``
  (:data:`CATEGORY_CLASSES`) also counts emergency vehicles as vehicles and every ``human.pedestrian.*`` as a
  pedestrian. Other categories (animals, barriers, cones, debris, ...) are not objects: their points are
  background.

Splits are the devkit's official ones (``create_splits_scenes``): ``v1.0-trainval`` train/val, ``v1.0-mini``
mini_train/mini_val; ``test`` is the val split, except for ``v1.0-test`` whose only split is its (unlabelled)
test split. Scene identifiers are scene names (``scene-0061``); ``load`` also takes scene tokens.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from lfplatform.data.sensor import SensorSpec
from lfplatform.data.structures import CLASS_IDS, BoxLabels, Scene, Sweep
from lfplatform.geometry.rotations import quaternion_to_rotation
from lfplatform.geometry.se3 import compose, invert_se3, make_se3, transform_points
from lfplatform.registry import SOURCE
from lfplatform.sources.mcap import SourceConfigError, check_split

LIDAR_CHANNEL = "LIDAR_TOP"
NUM_RINGS = 32
POINT_COLUMNS = 5  # x, y, z, intensity, ring
INTENSITY_SCALE = 1.0 / 255.0
# p_sensor = LIDAR_TO_SENSOR @ p_lidar, a -90 degree turn about z: nuScenes' forward (+y) becomes +x, its
# right (+x) becomes -y (written out, so that it is exact).
LIDAR_TO_SENSOR = make_se3(np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), np.zeros(3))

# Category name -> global class name, by exact name or by prefix ending in ".".
CATEGORY_CLASSES: dict[str, str] = {
    "vehicle.car": "vehicle",
    "vehicle.truck": "vehicle",
    "vehicle.bus.": "vehicle",
    "vehicle.construction": "vehicle",
    "vehicle.emergency.": "vehicle",
    "vehicle.trailer": "vehicle",
    "human.pedestrian.": "pedestrian",
    "vehicle.bicycle": "bicycle",
    "vehicle.motorcycle": "bicycle",
}

# Devkit detection name (category_to_detection_name) -> global class name, for category_mapping=devkit.
DETECTION_CLASSES: dict[str, str] = {
    "car": "vehicle",
    "truck": "vehicle",
    "bus": "vehicle",
    "construction_vehicle": "vehicle",
    "trailer": "vehicle",
    "pedestrian": "pedestrian",
    "bicycle": "bicycle",
    "motorcycle": "bicycle",
}
CATEGORY_MAPPINGS = ("devkit", "paper")

# nuScenes split names per version: lfplatform split -> devkit split.
VERSION_SPLITS: dict[str, dict[str, str]] = {
    "v1.0-trainval": {"train": "train", "val": "val", "test": "val"},
    "v1.0-mini": {"train": "mini_train", "val": "mini_val", "test": "mini_val"},
    "v1.0-test": {"test": "test"},
}

# Boxes tested against all points at once, per chunk: bounds the (boxes, points, 3) temporaries to 16 x N.
_BOX_CHUNK = 16


class NuScenesSourceError(SourceConfigError):
    """The nuScenes root, version, split, scene or lidar files are missing or wrong."""


def _devkit() -> Any:
    """The nuscenes-devkit package (imported on first use: it is an optional dependency)."""
    try:
        import nuscenes.nuscenes
        import nuscenes.utils.splits
    except ImportError as exc:
        raise NuScenesSourceError(
            f"the nuscenes source needs nuscenes-devkit ({exc}); install it with pip install 'lfplatform[nuscenes]'"
        ) from None
    return nuscenes


def category_class_id(category: str, mapping: str = "devkit") -> int:
    """Global class id of a nuScenes category name under ``mapping`` (``devkit`` or ``paper``; 0: not an
    lfplatform object)."""
    if mapping == "devkit":
        from nuscenes.eval.detection.utils import category_to_detection_name

        return CLASS_IDS.get(DETECTION_CLASSES.get(category_to_detection_name(category), ""), 0)
    if mapping != "paper":
        raise NuScenesSourceError(f"unknown category mapping '{mapping}'; use one of {', '.join(CATEGORY_MAPPINGS)}")
    for pattern, class_name in CATEGORY_CLASSES.items():
        if category == pattern or (pattern.endswith(".") and category.startswith(pattern)):
            return CLASS_IDS[class_name]
    return 0


def read_lidar_file(path: str | Path) -> np.ndarray:
    """(N, 5) float32 x, y, z, intensity, ring of a nuScenes ``.pcd.bin`` (nuScenes LIDAR_TOP frame)."""
    path = Path(path)
    if not path.is_file():
        raise NuScenesSourceError(
            f"nuScenes lidar file {path} is missing; download and extract the LIDAR_TOP blobs (samples/ and sweeps/) "
            "of this version into the nuScenes root"
        )
    raw = np.fromfile(path, dtype="<f4")
    if raw.size % POINT_COLUMNS:
        raise NuScenesSourceError(
            f"{path}: {raw.size} floats is not a multiple of {POINT_COLUMNS} (x, y, z, intensity, ring); "
            "the file is truncated or not a nuScenes .pcd.bin"
        )
    return raw.reshape(-1, POINT_COLUMNS)


def record_pose(record: dict[str, Any]) -> np.ndarray:
    """(4, 4) float64 SE(3) of an ego_pose or calibrated_sensor record (``translation``, ``rotation``)."""
    return make_se3(quaternion_to_rotation(np.array([record["rotation"]]), scalar_first=True)[0], np.asarray(record["translation"], dtype=np.float64))


def points_in_boxes(xyz: np.ndarray, boxes: np.ndarray, track_id: np.ndarray) -> np.ndarray:
    """Track id of the first box holding each point, -1 for none.

    Args:
        xyz: (N, 3) points.
        boxes: (M, 7) x, y, z, l, w, h, yaw in the points' frame (z is the box centre).
        track_id: (M,) int64.

    Returns:
        (N,) int64.
    """
    result = np.full(len(xyz), -1, dtype=np.int64)
    points = np.asarray(xyz, dtype=np.float64)
    for start in range(0, len(boxes), _BOX_CHUNK):
        chunk = np.asarray(boxes[start:start + _BOX_CHUNK], dtype=np.float64)
        offset = points[None, :, :] - chunk[:, None, :3]  # (B, N, 3)
        cos, sin = np.cos(chunk[:, 6])[:, None], np.sin(chunk[:, 6])[:, None]
        along = offset[..., 0] * cos + offset[..., 1] * sin
        across = -offset[..., 0] * sin + offset[..., 1] * cos
        inside = (
            (np.abs(along) <= 0.5 * chunk[:, 3:4])
            & (np.abs(across) <= 0.5 * chunk[:, 4:5])
            & (np.abs(offset[..., 2]) <= 0.5 * chunk[:, 5:6])
        )  # (B, N)
        hit = inside.any(axis=0) & (result < 0)
        result[hit] = track_id[start:start + _BOX_CHUNK][inside[:, hit].argmax(axis=0)]
    return result


@SOURCE.register("nuscenes")
class NuScenesSource:
    """nuScenes scenes through the devkit (``pip install 'lfplatform[nuscenes]'``).

    Args:
        sensor: a 32-beam SensorSpec (the ``hdl32e`` preset: 32 x 1024 at 20 Hz).
        root: the nuScenes folder holding ``<version>/`` (the JSON tables), ``samples/`` and ``sweeps/``.
        version: ``v1.0-trainval``, ``v1.0-mini`` or ``v1.0-test``.
        require_labels: refuse scenes without annotations (``v1.0-test``); ``load`` may override it.
        category_mapping: ``devkit`` or ``paper``: which nuScenes categories are which lfplatform class (see
            the module docstring).

    The devkit's ``NuScenes`` tables are loaded on first use in each process (not pickled to workers).
    """

    def __init__(
        self,
        sensor: SensorSpec,
        root: str | Path,
        version: str = "v1.0-trainval",
        require_labels: bool = True,
        category_mapping: str = "devkit",
    ) -> None:
        if root is None or str(root) in ("", "???"):
            raise NuScenesSourceError(
                "nuscenes source needs data.source.root: the folder holding v1.0-*/, samples/ and sweeps/"
            )
        if sensor.height != NUM_RINGS:
            raise NuScenesSourceError(
                f"nuScenes LIDAR_TOP has {NUM_RINGS} rings but sensor '{sensor.name}' has {sensor.height} beams; "
                "use data.sensor=hdl32e"
            )
        if version not in VERSION_SPLITS:
            raise NuScenesSourceError(f"unknown nuScenes version '{version}'; use one of {', '.join(VERSION_SPLITS)}")
        if category_mapping not in CATEGORY_MAPPINGS:
            raise NuScenesSourceError(
                f"data.source.category_mapping={category_mapping} is not a mapping; use one of {', '.join(CATEGORY_MAPPINGS)}"
            )
        self.category_mapping = category_mapping
        self.sensor = sensor
        self.root = Path(root).expanduser()
        self.version = version
        self.require_labels = bool(require_labels)
        if not self.root.is_dir():
            raise NuScenesSourceError(
                f"nuScenes root {self.root} is not a folder; set data.source.root to the folder holding "
                f"{version}/, samples/ and sweeps/"
            )
        if not (self.root / version).is_dir():
            found = sorted(p.name for p in self.root.glob("v1.0-*") if p.is_dir())
            raise NuScenesSourceError(
                f"nuScenes root {self.root} has no {version}/ table folder (found: {', '.join(found) or 'none'}); "
                "extract the metadata of that version there or set data.source.version"
            )
        self._nusc: Any = None
        self._scene_tokens: dict[str, str] = {}

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_nusc"] = None  # every process loads its own tables
        state["_scene_tokens"] = {}
        return state

    # ------------------------------------------------------------------------------------------- tables
    def _load_tables(self) -> None:
        if self._nusc is None:
            NuScenes = _devkit().nuscenes.NuScenes
            self._nusc = NuScenes(version=self.version, dataroot=str(self.root), verbose=False)
            self._scene_tokens = {record["name"]: record["token"] for record in self._nusc.scene}

    @property
    def nusc(self) -> Any:
        """The devkit's ``NuScenes`` of this root and version, loaded on first use in this process."""
        self._load_tables()
        return self._nusc

    @property
    def scene_tokens(self) -> dict[str, str]:
        """Scene name -> scene token of this version."""
        self._load_tables()
        return self._scene_tokens

    @property
    def has_annotations(self) -> bool:
        return len(self.nusc.sample_annotation) > 0

    def _scene_record(self, scene_id: str | os.PathLike) -> dict[str, Any]:
        key = Path(scene_id).name if isinstance(scene_id, os.PathLike) else str(scene_id)
        nusc = self.nusc
        token = self.scene_tokens.get(key, key)
        if token not in nusc._token2ind["scene"]:
            raise NuScenesSourceError(
                f"scene '{key}' is neither a scene name nor a scene token of nuScenes {self.version} under {self.root}"
            )
        return nusc.get("scene", token)

    def _lidar_records(self, scene: dict[str, Any]) -> list[dict[str, Any]]:
        """The scene's LIDAR_TOP sample_data records in time order (keyframes and sweeps)."""
        nusc = self.nusc
        sample_tokens, token = set(), scene["first_sample_token"]
        while token:
            sample_tokens.add(token)
            token = nusc.get("sample", token)["next"]
        first = nusc.get("sample_data", nusc.get("sample", scene["first_sample_token"])["data"][LIDAR_CHANNEL])
        earlier, record = [], first
        while record["prev"]:
            record = nusc.get("sample_data", record["prev"])
            if record["sample_token"] not in sample_tokens:
                break
            earlier.append(record)
        later, record = [first], first
        while record["next"]:
            record = nusc.get("sample_data", record["next"])
            if record["sample_token"] not in sample_tokens:
                break
            later.append(record)
        return earlier[::-1] + later

    def sweep_record(self, scene_id: str | os.PathLike, index: int) -> dict[str, Any]:
        """The LIDAR_TOP sample_data record of sweep ``index`` of a scene (``Scene.sweeps[index]``)."""
        return self._lidar_records(self._scene_record(scene_id))[index]

    def _labels_wanted(self, require_labels: bool | None) -> bool:
        """Whether scenes get keyframe labels; raises when they are required but the version has none."""
        required = self.require_labels if require_labels is None else require_labels
        if self.has_annotations:
            return True
        if required:
            raise NuScenesSourceError(
                f"nuScenes {self.version} has no annotations; training and evaluation need v1.0-trainval or "
                "v1.0-mini (set data.source.require_labels=false to run predict on it)"
            )
        return False

    # ------------------------------------------------------------------------------------------- source API
    def scenes(self, split: str) -> list[str]:
        """Names of the split's scenes present in this version, in the devkit's split order."""
        check_split(split)
        devkit_split = VERSION_SPLITS[self.version].get(split)
        if devkit_split is None:
            raise NuScenesSourceError(
                f"nuScenes {self.version} has no '{split}' split; use v1.0-trainval or v1.0-mini for training"
            )
        official = _devkit().utils.splits.create_splits_scenes()[devkit_split]
        names = [name for name in official if name in self.scene_tokens]
        if not names:
            raise NuScenesSourceError(
                f"none of the {devkit_split} scenes of the official split is in nuScenes {self.version} under "
                f"{self.root}; check data.source.version"
            )
        return names

    def num_sweeps(self, scene_id: str | os.PathLike) -> int:
        """LIDAR_TOP sweeps of the scene, from the tables (no point cloud is read)."""
        return len(self._lidar_records(self._scene_record(scene_id)))

    def labelled_sweeps(self, scene_id: str | os.PathLike) -> np.ndarray | None:
        """(N,) bool: the keyframe sweeps of the scene, which carry labels; None when the version has no
        annotations (every sweep is then an unlabelled inference sample)."""
        if not self.has_annotations:
            return None
        return np.array([r["is_key_frame"] for r in self._lidar_records(self._scene_record(scene_id))], dtype=bool)

    def _blob_path(self, scene_name: str, filename: str) -> Path:
        """``root/filename`` of a table's ``sample_data.filename``; refused unless it stays under the root (a
        table naming ``../x`` or an absolute path would read a file outside the dataset)."""
        relative = Path(str(filename))
        root = self.root.resolve()
        path = (root / relative).resolve()
        if relative.is_absolute() or ".." in relative.parts or not path.is_relative_to(root):
            raise NuScenesSourceError(
                f"scene '{scene_name}': sample_data filename '{filename}' points outside the dataset root {self.root}; "
                "the tables are damaged or not from nuScenes"
            )
        return self.root / relative

    def load(self, scene_id: str | os.PathLike, require_labels: bool | None = None) -> Scene:
        """Read one scene (by name or token); ``require_labels`` overrides the source's setting."""
        with_labels = self._labels_wanted(require_labels)
        scene = self._scene_record(scene_id)
        records = self._lidar_records(scene)
        paths = [self._blob_path(scene["name"], record["filename"]) for record in records]
        missing = [path for path in paths if not path.is_file()]
        if missing:
            raise NuScenesSourceError(
                f"scene '{scene['name']}': {len(missing)} of {len(paths)} LIDAR_TOP files are missing (first: "
                f"{missing[0]}); download and extract the lidar blobs (samples/ and sweeps/) into {self.root}"
            )
        sweeps, labels = [], []
        for record, path in zip(records, paths):
            sweep = self._sweep(record, path)
            sweeps.append(sweep)
            keyframe_labels = with_labels and record["is_key_frame"]
            labels.append(self._keyframe_labels(record["sample_token"], sweep) if keyframe_labels else None)
        return Scene(
            name=scene["name"],
            sensor=self.sensor,
            sweeps=sweeps,
            labels=labels if with_labels else None,
            metadata={
                "source": "nuscenes",
                "version": self.version,
                "scene_token": scene["token"],
                "log_token": scene["log_token"],
                "sample_data_tokens": [record["token"] for record in records],
            },
        )

    # ------------------------------------------------------------------------------------------- conversion
    def sensor_to_world(self, sample_data: dict[str, Any]) -> np.ndarray:
        """(4, 4) float64 lfplatform sensor frame -> nuScenes global frame of a LIDAR_TOP sample_data record."""
        ego_to_world = record_pose(self.nusc.get("ego_pose", sample_data["ego_pose_token"]))
        lidar_to_ego = record_pose(self.nusc.get("calibrated_sensor", sample_data["calibrated_sensor_token"]))
        return compose(ego_to_world, lidar_to_ego, invert_se3(LIDAR_TO_SENSOR))

    def _sweep(self, sample_data: dict[str, Any], path: Path) -> Sweep:
        raw = read_lidar_file(path)
        ring = raw[:, 4]
        if len(raw) and (ring.min() < 0 or ring.max() > NUM_RINGS - 1 or np.any(ring != np.round(ring))):
            raise NuScenesSourceError(
                f"{path}: ring column holds values outside the integers 0..{NUM_RINGS - 1}; "
                "the file is not a nuScenes LIDAR_TOP .pcd.bin"
            )
        points = np.concatenate(
            [transform_points(raw[:, :3].astype(np.float64), LIDAR_TO_SENSOR), raw[:, 3:4] * INTENSITY_SCALE], axis=1
        ).astype(np.float32)
        return Sweep(
            points=points,
            ring=ring.astype(np.int16),
            time=np.zeros(len(raw), dtype=np.float32),
            timestamp=1e-6 * sample_data["timestamp"],
            sensor_to_world=self.sensor_to_world(sample_data),
        )

    def _keyframe_labels(self, sample_token: str, sweep: Sweep) -> BoxLabels:
        """The sample's annotations of lfplatform classes, in the keyframe sweep's sensor frame."""
        nusc = self.nusc
        annotations = [nusc.get("sample_annotation", token) for token in nusc.get("sample", sample_token)["anns"]]
        categories = [a["category_name"] for a in annotations]
        class_id = np.array([category_class_id(c, self.category_mapping) for c in categories], dtype=np.int64)
        annotations = [a for a, c in zip(annotations, class_id) if c > 0]
        class_id = class_id[class_id > 0]
        m = len(annotations)
        world_to_sensor = invert_se3(sweep.sensor_to_world)
        rotation = world_to_sensor[:3, :3]
        centers = np.array([a["translation"] for a in annotations], dtype=np.float64).reshape(m, 3)
        wlh = np.array([a["size"] for a in annotations], dtype=np.float64).reshape(m, 3)
        quaternions = np.array([a["rotation"] for a in annotations]).reshape(m, 4)  # w, x, y, z
        headings = quaternion_to_rotation(quaternions, scalar_first=True)[:, :, 0] @ rotation.T  # images of x
        yaw = np.arctan2(headings[:, 1], headings[:, 0])
        boxes = np.concatenate([transform_points(centers, world_to_sensor), wlh[:, [1, 0, 2]], yaw[:, None]], axis=1)
        world_velocity = np.array([nusc.box_velocity(a["token"]) for a in annotations], dtype=np.float64).reshape(m, 3)
        velocity = np.nan_to_num(world_velocity @ rotation.T, nan=0.0)[:, :2]
        track_id = np.array([nusc.getind("instance", a["instance_token"]) for a in annotations], dtype=np.int64)
        return BoxLabels(
            boxes=boxes.astype(np.float32),
            class_id=class_id,
            track_id=track_id,
            velocity=velocity.astype(np.float32),
            num_points=np.array([a["num_lidar_pts"] for a in annotations], dtype=np.int64),
            point_track=points_in_boxes(sweep.points[:, :3], boxes, track_id),
        )
