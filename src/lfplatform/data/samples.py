"""Multi-sweep training samples and their targets, built from a Scene, and their collation into a Batch.

A sample at current sweep ``index`` holds sweeps s = 0 (current) .. S-1 (oldest), sweep s being
``scene.sweeps[index - s]``, each in its own range image, with ``sweep_to_current[s]`` = P_0 P_s^-1 (the
translation column is the paper's ego-motion Delta_s). Targets:

- objects: the labels of the current sweep with at least ``min_points`` points, followed by track id through
  the future steps t = 1..T at ``t * future_interval`` seconds (the sweep whose timestamp is nearest, if it is
  within half a sweep duration), all in the current sensor frame;
- partially labelled scenes (``scene.labels[i] is None`` for unlabelled sweeps, e.g. nuScenes keyframes at
  2 Hz among 20 Hz sweeps): samples sit on labelled sweeps only, and each future step takes the nearest
  *labelled* sweep if it is within :data:`PARTIAL_LABEL_TOLERANCE` of the step's future interval (and never
  less than half a sweep duration) of the step's time;
- per pixel of the current sweep: the global class id and the object index of the point it holds.

Pixels on an object that is not among the sample's objects (fewer than ``min_points`` points, or a track id
without a label) are background: class 0 and object index -1, so classification and regression targets agree.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any, Sequence

import numpy as np
import torch

from lfplatform.data.augment import Similarity
from lfplatform.data.batch import Batch
from lfplatform.data.range_image import BASE_CHANNELS, MAP_CHANNELS, build_range_image
from lfplatform.data.sensor import SensorSpec
from lfplatform.data.structures import BoxLabels, Scene
from lfplatform.errors import UserError
from lfplatform.geometry.se3 import relative_pose


# Future lookups in partially labelled scenes accept a labelled sweep this fraction of ``future_interval`` away
# from the step's time: keyframes are not exactly periodic (nuScenes: 0.5 s +- a sweep), and a quarter interval
# still never confuses two neighbouring steps.
PARTIAL_LABEL_TOLERANCE = 0.25


class SampleError(UserError, ValueError):
    """A scene cannot give the requested sample (index, labels or per-point fields are wrong)."""


def labelled_mask(scene: Scene) -> np.ndarray | None:
    """(N,) bool: which sweeps carry labels; None for an unlabelled scene (``scene.labels is None``)."""
    if scene.labels is None:
        return None
    return np.array([labels is not None for labels in scene.labels], dtype=bool)


class SampleBuilder:
    """Turns (scene, current sweep index) into one sample dict; :meth:`collate` makes a Batch of them.

    Args:
        sensor: the LiDAR defining the range-image grid.
        num_sweeps: S, sweeps per sample including the current one.
        future_steps: T, future label steps.
        future_interval: seconds between future steps.
        map_channels: add the ``height_above_ground`` and ``on_road`` input channels (the scene's sweeps must
            carry these per-point fields).
        min_points: objects with fewer points in the current sweep are not targets.
        labels_required: refuse unlabelled scenes and sweeps; with False they give samples without objects
            (inference), and every sweep of a partially labelled scene is a sample.
        cache_sweeps: how many per-sweep range images to keep (LRU, un-augmented samples only); 0 disables.
    """

    def __init__(
        self,
        sensor: SensorSpec,
        num_sweeps: int = 5,
        future_steps: int = 6,
        future_interval: float = 0.5,
        map_channels: bool = True,
        min_points: int = 1,
        *,
        labels_required: bool = True,
        cache_sweeps: int = 0,
    ) -> None:
        if num_sweeps < 1 or future_steps < 0 or future_interval <= 0 or min_points < 0 or cache_sweeps < 0:
            raise SampleError(
                "need num_sweeps >= 1, future_steps >= 0, future_interval > 0, min_points >= 0, cache_sweeps >= 0"
            )
        self.sensor = sensor
        self.num_sweeps = int(num_sweeps)
        self.future_steps = int(future_steps)
        self.future_interval = float(future_interval)
        self.map_channels = bool(map_channels)
        self.min_points = int(min_points)
        self.labels_required = bool(labels_required)
        self.cache_sweeps = int(cache_sweeps)
        self._image_cache: OrderedDict[tuple[Any, ...], tuple[torch.Tensor, ...]] = OrderedDict()

    @property
    def channel_names(self) -> tuple[str, ...]:
        return BASE_CHANNELS + (MAP_CHANNELS if self.map_channels else ())

    @property
    def in_channels(self) -> int:
        return len(self.channel_names)

    @property
    def time_steps(self) -> int:
        """T + 1: the current step and the future ones."""
        return self.future_steps + 1

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_image_cache"] = OrderedDict()  # every worker process starts with its own empty cache
        return state

    def sample_indices(self, scene: Scene) -> list[int]:
        """Current-sweep indices with ``num_sweeps - 1`` previous sweeps (futures may be missing); with
        ``labels_required`` only labelled sweeps of a partially labelled scene."""
        return self.indices_for(len(scene.sweeps), labelled_mask(scene))

    def indices_for(self, num_sweeps_in_scene: int, labelled: Sequence[bool] | np.ndarray | None) -> list[int]:
        """:meth:`sample_indices` from a scene's length and its (N,) labelled-sweep mask (None: unlabelled
        scene), for sources that know both without decoding the sweeps."""
        indices = np.arange(self.num_sweeps - 1, num_sweeps_in_scene)
        if labelled is not None and self.labels_required:
            mask = np.asarray(labelled, dtype=bool)
            if mask.shape != (num_sweeps_in_scene,):
                raise SampleError(
                    f"labelled-sweep mask has shape {mask.shape} for a scene of {num_sweeps_in_scene} sweeps; "
                    "give one flag per sweep"
                )
            indices = indices[mask[indices]]
        return indices.tolist()

    # ----------------------------------------------------------------------------------------------- images
    def sweep_image(
        self, scene: Scene, sweep_index: int, augmentation: Similarity | None = None
    ) -> tuple[torch.Tensor, ...]:
        """(channels (C, H, W), xyz (H, W, 3), valid (H, W), point_index (H, W)) of one sweep."""
        sweep = scene.sweeps[sweep_index]
        key = (scene.name, sweep_index, float(sweep.timestamp), len(sweep))
        if augmentation is None and key in self._image_cache:
            self._image_cache.move_to_end(key)
            return self._image_cache[key]
        if augmentation is not None:
            sweep = augmentation.apply_sweep(sweep)
        extra = None
        if self.map_channels:
            missing = [name for name in MAP_CHANNELS if name not in sweep.fields]
            if missing:
                raise SampleError(
                    f"scene '{scene.name}' sweep {sweep_index} lacks the map fields {missing}; "
                    "set map_channels: false for sources without a map"
                )
            extra = {name: sweep.fields[name] for name in MAP_CHANNELS}
        image = build_range_image(sweep.points, self.sensor, ring=sweep.ring)
        result = (image.channels(extra), image.xyz, image.valid, image.point_index)
        if augmentation is None and self.cache_sweeps > 0:
            self._image_cache[key] = result
            if len(self._image_cache) > self.cache_sweeps:
                self._image_cache.popitem(last=False)
        return result

    # ----------------------------------------------------------------------------------------------- targets
    def _future_sweeps(self, scene: Scene, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Labelled sweep index (T+1,) nearest to each step's time and whether it is within the tolerance
        (half a sweep duration; in partially labelled scenes a quarter of ``future_interval``, at least that)."""
        timestamps = np.array([sweep.timestamp for sweep in scene.sweeps], dtype=np.float64)
        candidates = np.nonzero(labelled_mask(scene))[0]
        tolerance = 0.5 * self.sensor.sweep_duration
        if len(candidates) < len(scene.sweeps):
            tolerance = max(tolerance, PARTIAL_LABEL_TOLERANCE * self.future_interval)
        targets = timestamps[index] + self.future_interval * np.arange(self.time_steps)
        nearest = candidates[np.abs(timestamps[candidates][None, :] - targets[:, None]).argmin(axis=1)]
        found = np.abs(timestamps[nearest] - targets) <= tolerance + 1e-9
        nearest[0], found[0] = index, True
        return nearest, found

    @staticmethod
    def _match_tracks(track_ids: np.ndarray, wanted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Row of each wanted track id in ``track_ids`` and whether it exists: (K,) int64, (K,) bool."""
        if len(track_ids) == 0:
            return np.zeros(len(wanted), dtype=np.int64), np.zeros(len(wanted), dtype=bool)
        order = np.argsort(track_ids, kind="stable")
        sorted_ids = track_ids[order]
        position = np.clip(np.searchsorted(sorted_ids, wanted), 0, len(sorted_ids) - 1)
        return order[position], sorted_ids[position] == wanted

    @staticmethod
    def _boxes_to_frame(boxes: np.ndarray, transform: np.ndarray) -> np.ndarray:
        """(M, 7) boxes of one frame -> (M, 5) x, y, l, w, yaw in another, via a rigid (4, 4) transform."""
        rotation, translation = transform[:3, :3], transform[:3, 3]
        centers = boxes[:, :3].astype(np.float64) @ rotation.T + translation
        heading = np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6]), np.zeros(len(boxes))], axis=1) @ rotation.T
        yaw = np.arctan2(heading[:, 1], heading[:, 0])
        return np.concatenate([centers[:, :2], boxes[:, 3:5], yaw[:, None]], axis=1)

    def _check_labels(self, scene: Scene, sweep_index: int) -> BoxLabels:
        labels = scene.labels[sweep_index]
        if labels is None:
            raise SampleError(
                f"scene '{scene.name}' sweep {sweep_index} is unlabelled; training and evaluation samples sit on "
                "labelled sweeps (use SampleBuilder.sample_indices)"
            )
        n = len(scene.sweeps[sweep_index])
        if labels.point_track.shape[0] != n:
            raise SampleError(
                f"scene '{scene.name}' sweep {sweep_index}: point_track has {labels.point_track.shape[0]} entries "
                f"for {n} points; labels must come from the same sweep"
            )
        return labels

    # ----------------------------------------------------------------------------------------------- public
    def build(self, scene: Scene, index: int, augmentation: Similarity | None = None) -> dict[str, Any]:
        """One sample. Shapes (S sweeps, C channels, K objects, T+1 steps):

        images (S, C, H, W) float32, xyz (S, H, W, 3) float32, valid (S, H, W) bool, point_index (S, H, W)
        int64, sweep_to_current (S, 4, 4) float32, cls (H, W) int64, obj_index (H, W) int64,
        boxes (K, T+1, 5) float32 x, y, l, w, yaw, box_valid (K, T+1) bool, box_class (K,) int64,
        box_points (K,) int64 points on the object in the current sweep, track_id (K,) int64, frame_id str.

        Args:
            augmentation: a similarity applied to every sweep, pose and label of the sample
                (see :mod:`lfplatform.data.augment`); None for none.
        """
        if not self.num_sweeps - 1 <= index < len(scene.sweeps):
            raise SampleError(
                f"scene '{scene.name}' has {len(scene.sweeps)} sweeps; a sample of {self.num_sweeps} sweeps needs "
                f"index in [{self.num_sweeps - 1}, {len(scene.sweeps) - 1}], got {index}"
            )
        if scene.labels is None and self.labels_required:
            raise SampleError(f"scene '{scene.name}' has no labels; training and evaluation samples need them")
        if scene.labels is not None and len(scene.labels) != len(scene.sweeps):
            raise SampleError(f"scene '{scene.name}' has {len(scene.labels)} label sets for {len(scene.sweeps)} sweeps")

        current_pose = scene.sweeps[index].sensor_to_world

        def to_current(sweep_index: int) -> np.ndarray:
            pose = relative_pose(current_pose, scene.sweeps[sweep_index].sensor_to_world)
            return augmentation.conjugate(pose) if augmentation is not None else pose

        sweep_indices = [index - s for s in range(self.num_sweeps)]
        per_sweep = [self.sweep_image(scene, i, augmentation) for i in sweep_indices]
        images, xyz, valid, point_index = (torch.stack(parts) for parts in zip(*per_sweep))
        sweep_to_current = torch.from_numpy(np.stack([to_current(i) for i in sweep_indices])).to(torch.float32)

        height, width = self.sensor.height, self.sensor.width
        if scene.labels is None or (scene.labels[index] is None and not self.labels_required):
            track_id = np.zeros(0, dtype=np.int64)
            box_class = np.zeros(0, dtype=np.int64)
            box_points = np.zeros(0, dtype=np.int64)
            boxes = np.zeros((0, self.time_steps, 5), dtype=np.float32)
            box_valid = np.zeros((0, self.time_steps), dtype=bool)
            cls = torch.zeros(height, width, dtype=torch.int64)
            obj_index = torch.full((height, width), -1, dtype=torch.int64)
        else:
            current = self._check_labels(scene, index)
            selected = current.num_points >= self.min_points
            track_id = current.track_id[selected].astype(np.int64)
            box_class = current.class_id[selected].astype(np.int64)
            box_points = current.num_points[selected].astype(np.int64)
            if len(np.unique(track_id)) != len(track_id):
                raise SampleError(f"scene '{scene.name}' sweep {index}: track ids must be unique within a sweep")
            boxes = np.zeros((len(track_id), self.time_steps, 5), dtype=np.float32)
            box_valid = np.zeros((len(track_id), self.time_steps), dtype=bool)
            step_sweeps, step_found = self._future_sweeps(scene, index)
            for step in np.nonzero(step_found)[0]:
                labels = scene.labels[step_sweeps[step]]
                if augmentation is not None:
                    labels = augmentation.apply_labels(labels)
                rows, present = self._match_tracks(labels.track_id.astype(np.int64), track_id)
                moved = self._boxes_to_frame(labels.boxes[rows[present]], to_current(int(step_sweeps[step])))
                boxes[present, step] = moved
                box_valid[present, step] = True

            # per-pixel targets of the current sweep through the kept point of each pixel
            pixel_track = torch.cat([torch.from_numpy(current.point_track.astype(np.int64)), torch.tensor([-1])])
            n = len(scene.sweeps[index])
            pixel_track = pixel_track[torch.where(valid[0], point_index[0], n)].numpy()
            rows, present = self._match_tracks(track_id, pixel_track.reshape(-1))
            present &= pixel_track.reshape(-1) >= 0
            obj_index = torch.from_numpy(np.where(present, rows, -1).reshape(height, width))
            cls = torch.from_numpy(np.where(present, box_class[rows] if len(box_class) else 0, 0).reshape(height, width))

        return {
            "images": images,
            "xyz": xyz,
            "valid": valid,
            "point_index": point_index,
            "sweep_to_current": sweep_to_current,
            "cls": cls.to(torch.int64),
            "obj_index": obj_index.to(torch.int64),
            "boxes": torch.from_numpy(boxes),
            "box_valid": torch.from_numpy(box_valid),
            "box_class": torch.from_numpy(box_class),
            "box_points": torch.from_numpy(box_points),
            "track_id": torch.from_numpy(track_id),
            "frame_id": f"{scene.name}:{index}",
        }

    def collate(self, samples: Sequence[dict[str, Any]]) -> Batch:
        """Stack samples into a Batch, padding objects to the largest K (padding: box_class 0, invalid)."""
        if not samples:
            raise SampleError("cannot collate an empty list of samples")
        return Batch.from_samples(samples, self.channel_names, self.time_steps)

