"""Scene-level data as every source (simulator, MCAP, nuScenes) delivers it.

Frames and conventions used throughout lfplatform:

- The *sensor frame* of a sweep is the LiDAR's frame at the start of that sweep: x forward, y left,
  z up (metres).
- ``sensor_to_world`` is the 4x4 SE(3) matrix taking sensor-frame points to the world frame. The paper's
  pose P_s (world -> sensor) is its inverse, so the paper's P_0 P_s^-1 is
  ``inv(sensor_to_world[0]) @ sensor_to_world[s]``.
- Yaw is counter-clockwise about +z from +x, in radians; box length l is along the heading.
- Class ids are global: 0 background, 1 vehicle, 2 pedestrian, 3 bicycle (``CLASS_NAMES``). A head
  that predicts fewer classes maps the others to background.
- A ring index counts beams from the lowest (ring 0 = lowest elevation), as nuScenes does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

CLASS_NAMES: tuple[str, ...] = ("background", "vehicle", "pedestrian", "bicycle")
CLASS_IDS: dict[str, int] = {name: i for i, name in enumerate(CLASS_NAMES)}


@dataclass
class Sweep:
    """One LiDAR revolution.

    Attributes:
        points: (N, 4) float32 x, y, z, intensity in this sweep's sensor frame.
        ring: (N,) int16 beam index (0 = lowest beam) or None when the sensor gives none.
        time: (N,) float32 capture time of each point in seconds after ``timestamp``.
        timestamp: start of the sweep, seconds.
        sensor_to_world: (4, 4) float64 pose of the sensor at the start of the sweep.
        fields: extra per-point (N,) float32 attributes by name; sources with a map provide
            ``height_above_ground`` (m) and ``on_road`` (0/1), which become the map input channels.
    """

    points: np.ndarray
    ring: np.ndarray | None
    time: np.ndarray
    timestamp: float
    sensor_to_world: np.ndarray
    fields: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass
class BoxLabels:
    """Ground-truth objects of one sweep, in that sweep's sensor frame.

    Every tracked object near the sensor is listed, also those that are occluded in this sweep, so that
    future trajectories can be looked up by track id; ``num_points`` says how many points hit each.

    Attributes:
        boxes: (M, 7) float32 center x, y, z, length, width, height, yaw.
        class_id: (M,) int64 global class id (1 vehicle, 2 pedestrian, 3 bicycle).
        track_id: (M,) int64 identity of the object, stable over the scene.
        velocity: (M, 2) float32 velocity x, y in m/s in the sensor frame.
        num_points: (M,) int64 points of the sweep on the object.
        point_track: (N,) int64 track id of each point of the sweep, -1 for none.
    """

    boxes: np.ndarray
    class_id: np.ndarray
    track_id: np.ndarray
    velocity: np.ndarray
    num_points: np.ndarray
    point_track: np.ndarray

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


@dataclass
class Scene:
    """A log: consecutive sweeps of one sensor, with labels where available.

    Attributes:
        name: unique name of the scene (file stem, scene token, ...).
        sensor: the SensorSpec of the LiDAR.
        sweeps: sweeps in time order.
        labels: one entry per sweep, or None for an unlabelled log. An entry is the sweep's BoxLabels, or None
            for an unlabelled sweep of a partially labelled log (nuScenes labels its 2 Hz keyframes only);
            samples then sit on labelled sweeps and futures come from labelled sweeps.
        metadata: free-form provenance (generator config, source file, ...).
        frame_id: the coordinate frame of the sweeps' points in the log they come from (a ROS 2 cloud's
            header frame, e.g. ``velodyne``); predictions are drawn in it.
    """

    name: str
    sensor: Any  # lfplatform.data.sensor.SensorSpec (kept untyped here to avoid an import cycle)
    sweeps: list[Sweep]
    labels: list[BoxLabels | None] | None = None
    metadata: dict[str, Any] = field(default_factory=dict)
    frame_id: str = "lidar"

    def __len__(self) -> int:
        return len(self.sweeps)
