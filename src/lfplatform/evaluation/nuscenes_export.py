"""Detections as a nuScenes detection submission (``results_nusc.json``, the devkit's result format).

A submission holds, per keyframe ``sample_token``, boxes in the nuScenes global frame: ``translation`` (x, y, z
centre), ``size`` (w, l, h), ``rotation`` (w, x, y, z quaternion of the heading about z), ``velocity`` (vx, vy),
``detection_name``, ``detection_score`` and ``attribute_name``. lfplatform's boxes are bird's-eye-view (x, y,
l, w, yaw in the sensor frame), so the export adds what the head does not predict:

- height and centre z: from the current sweep's points inside the box footprint (lowest to highest; the
  footprint holds the ground under the object), or a per-class default height standing on the frame's ground
  (its 5th-percentile point height) when fewer than 3 points fall inside or they span less than 0.3 m;
- velocity: the predicted trajectory's first step, (centre at t_1 - centre at t_0) / future_interval, turned
  into the global frame;
- attribute: moving or not from that speed (0.2 m/s, mmdet3d's rule): ``vehicle.moving``/``vehicle.parked``,
  ``pedestrian.moving``/``pedestrian.standing``, ``cycle.with_rider``/``cycle.without_rider``.

The head's classes are named with the devkit's detection names (:data:`DETECTION_NAMES`): its ``vehicle``
class (cars, trucks, buses, trailers, construction vehicles) is written as ``car``, ``bicycle`` (bicycles and
motorcycles) as ``bicycle``; :mod:`lfplatform.evaluation.nuscenes_eval` relabels the ground truth the same way.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lfplatform.atomic_files import write_text_atomic

# lfplatform class -> the devkit detection name its boxes are submitted as.
DETECTION_NAMES: dict[str, str] = {"vehicle": "car", "pedestrian": "pedestrian", "bicycle": "bicycle"}
# Height (m) of a box whose points do not give one (about the devkit classes' mean heights).
DEFAULT_HEIGHTS: dict[str, float] = {"vehicle": 1.7, "pedestrian": 1.75, "bicycle": 1.3}
MOVING_SPEED = 0.2  # m/s
ATTRIBUTES: dict[str, tuple[str, str]] = {  # class -> (moving, still)
    "vehicle": ("vehicle.moving", "vehicle.parked"),
    "pedestrian": ("pedestrian.moving", "pedestrian.standing"),
    "bicycle": ("cycle.with_rider", "cycle.without_rider"),
}
MIN_BOX_POINTS, MIN_POINT_HEIGHT = 3, 0.3
# The devkit refuses more boxes per sample (DetectionConfig.max_boxes_per_sample).
MAX_BOXES_PER_SAMPLE = 500
_BOX_CHUNK = 16


def boxes_with_heights(boxes: torch.Tensor, class_names: list[str], xyz: torch.Tensor, valid: torch.Tensor) -> np.ndarray:
    """Bird's-eye-view boxes made 3D from the points inside their footprints (see the module docstring).

    Args:
        boxes: (N, 5) x, y, l, w, yaw in the sensor frame.
        class_names: N lfplatform class names.
        xyz: (H, W, 3) the current sweep's sensor-frame points; valid: (H, W) bool.

    Returns:
        (N, 7) float64 x, y, z, l, w, h, yaw (z: the box centre).
    """
    boxes = boxes.detach().double().cpu()
    points = xyz.detach().double().cpu()[valid.cpu()]  # (P, 3)
    ground = float(torch.quantile(points[:, 2], 0.05)) if len(points) else 0.0
    top = torch.full((len(boxes),), -torch.inf, dtype=torch.float64)
    bottom = torch.full((len(boxes),), torch.inf, dtype=torch.float64)
    count = torch.zeros(len(boxes), dtype=torch.int64)
    for start in range(0, len(boxes) if len(points) else 0, _BOX_CHUNK):  # bounds the (boxes, points) temporaries
        chunk, rows = boxes[start:start + _BOX_CHUNK], slice(start, start + _BOX_CHUNK)
        offset = points[None, :, :2] - chunk[:, None, :2]  # (B, P, 2)
        cos, sin = torch.cos(chunk[:, 4:5]), torch.sin(chunk[:, 4:5])
        along = offset[..., 0] * cos + offset[..., 1] * sin
        across = -offset[..., 0] * sin + offset[..., 1] * cos
        inside = (along.abs() <= 0.5 * chunk[:, 2:3]) & (across.abs() <= 0.5 * chunk[:, 3:4])  # (B, P)
        z = points[None, :, 2].expand_as(inside)
        top[rows] = torch.where(inside, z, -torch.inf).amax(dim=1)
        bottom[rows] = torch.where(inside, z, torch.inf).amin(dim=1)
        count[rows] = inside.sum(dim=1)
    measured = (count >= MIN_BOX_POINTS) & (top - bottom >= MIN_POINT_HEIGHT)
    default = torch.tensor([DEFAULT_HEIGHTS[name] for name in class_names], dtype=torch.float64)
    height = torch.where(measured, top - bottom, default)
    center_z = torch.where(measured, 0.5 * (top + bottom), ground + 0.5 * default)
    return torch.cat([boxes[:, :2], center_z[:, None], boxes[:, 2:4], height[:, None], boxes[:, 4:5]], dim=1).numpy()


def submission_boxes(
    sample_token: str,
    boxes: np.ndarray,
    velocity: np.ndarray,
    scores: np.ndarray,
    class_names: list[str],
    sensor_to_world: np.ndarray,
) -> list[dict[str, Any]]:
    """One sample's boxes in the devkit's result format, in the global frame.

    Args:
        boxes: (N, 7) x, y, z, l, w, h, yaw in the lfplatform sensor frame of the keyframe sweep.
        velocity: (N, 2) vx, vy (m/s) in that frame.
        scores: (N,) detection scores.
        class_names: N lfplatform class names (keys of :data:`DETECTION_NAMES`).
        sensor_to_world: (4, 4) the sweep's sensor -> nuScenes global transform.
    """
    rotation = np.asarray(sensor_to_world, dtype=np.float64)[:3, :3]
    centers = np.asarray(boxes[:, :3], dtype=np.float64) @ rotation.T + sensor_to_world[:3, 3]
    headings = np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6]), np.zeros(len(boxes))], axis=1) @ rotation.T
    yaw = np.arctan2(headings[:, 1], headings[:, 0])
    world_velocity = np.concatenate([velocity, np.zeros((len(velocity), 1))], axis=1) @ rotation.T
    speed = np.linalg.norm(world_velocity[:, :2], axis=1)
    return [
        {
            "sample_token": sample_token,
            "translation": centers[i].tolist(),
            "size": [float(boxes[i, 4]), float(boxes[i, 3]), float(boxes[i, 5])],
            "rotation": [float(np.cos(0.5 * yaw[i])), 0.0, 0.0, float(np.sin(0.5 * yaw[i]))],
            "velocity": world_velocity[i, :2].tolist(),
            "detection_name": DETECTION_NAMES[name],
            "detection_score": float(scores[i]),
            "attribute_name": ATTRIBUTES[name][0 if speed[i] > MOVING_SPEED else 1],
        }
        for i, name in enumerate(class_names)
    ]


def detection_submission(
    detection: dict[str, torch.Tensor],
    head_classes: list[str],
    xyz: torch.Tensor,
    valid: torch.Tensor,
    future_interval: float,
    sample_token: str,
    sensor_to_world: np.ndarray,
) -> list[dict[str, Any]]:
    """A frame's detections (lfplatform.decode.postprocess.detect_objects: boxes (N, 5), scores (N,), labels
    (N,) head class indices, trajectory (N, T+1, 2)) as result boxes; at most :data:`MAX_BOXES_PER_SAMPLE`,
    highest scores first."""
    order = torch.argsort(detection["scores"].detach().cpu(), descending=True)[:MAX_BOXES_PER_SAMPLE]
    labels = detection["labels"].detach().cpu()[order]
    names = [head_classes[int(label)] for label in labels]
    trajectory = detection["trajectory"].detach().double().cpu()[order]
    velocity = ((trajectory[:, 1] - trajectory[:, 0]) / future_interval).numpy() if trajectory.shape[1] > 1 \
        else np.zeros((len(order), 2))
    boxes = boxes_with_heights(detection["boxes"][order.to(detection["boxes"].device)], names, xyz, valid)
    scores = detection["scores"].detach().double().cpu()[order].numpy()
    return submission_boxes(sample_token, boxes, velocity, scores, names, sensor_to_world)


def write_submission(path: Path, results: dict[str, list[dict[str, Any]]]) -> None:
    """``results_nusc.json``: the devkit's ``meta`` (lidar only) and ``results`` per sample token."""
    meta = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}
    write_text_atomic(Path(path), json.dumps({"meta": meta, "results": results}))
