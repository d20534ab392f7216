"""3D view of one validation frame: its current-sweep points with the predicted and the true boxes.

W&B loggers get a ``wandb.Object3D`` point cloud (``lidar/beta``: points (P, 6) x, y, z, r, g, b and boxes by
their 8 corners, label and colour); TensorBoard loggers get a mesh without faces (``add_mesh``: a point cloud)
whose extra points trace the 12 edges of every box. Boxes are bird's-eye (x, y, length, width, yaw): each prism
spans the heights of the points inside its footprint, or ``DEFAULT_HEIGHT`` above the frame's ground (its 2nd
percentile height) when none falls inside. Points are coloured by height (viridis), predicted boxes by class,
true boxes white.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from matplotlib import colormaps

from lfplatform.data.class_colors import class_colors
from lfplatform.evaluation.figures import FigureInputError, _numpy, _objects

DEFAULT_HEIGHT = 1.7
TRUE_BOX_RGB = np.array([255, 255, 255], dtype=np.uint8)
# corner i = 4 * (length side) + 2 * (width side) + (height side), as wandb.box3d orders them
_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
_EDGES = np.array([(i, i | bit) for bit in (4, 2, 1) for i in range(8) if not i & bit])  # (12, 2)


@dataclass(frozen=True)
class FrameScene:
    """What a 3D view shows.

    Attributes:
        points: (P, 3) float32 points, P <= max_points.
        point_rgb: (P, 3) uint8 colours.
        corners: (M, 8, 3) float64 box corners, true boxes first.
        box_rgb: (M, 3) uint8 box colours.
        labels: M strings, "true <class>" or "pred <class> <score>".
    """

    points: np.ndarray
    point_rgb: np.ndarray
    corners: np.ndarray
    box_rgb: np.ndarray
    labels: list[str]


def box_prisms(boxes: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(M, 8, 3) corners of BEV boxes (M, 5) (x, y, length, width, yaw) raised to the heights of the (N, 3)
    points inside each footprint (``DEFAULT_HEIGHT`` above the ground when none is)."""
    if len(boxes) == 0:
        return np.zeros((0, 8, 3))
    cos, sin = np.cos(boxes[:, 4]), np.sin(boxes[:, 4])
    offset = points[:, None, :2] - boxes[None, :, :2]  # (N, M, 2)
    along = offset[..., 0] * cos + offset[..., 1] * sin
    across = -offset[..., 0] * sin + offset[..., 1] * cos
    inside = (np.abs(along) <= boxes[:, 2] / 2) & (np.abs(across) <= boxes[:, 3] / 2)
    ground = float(np.percentile(points[:, 2], 2.0)) if len(points) else 0.0
    heights = points[:, 2:3] if len(points) else np.zeros((0, 1))
    low = np.where(inside, heights, np.inf).min(axis=0, initial=np.inf)
    high = np.where(inside, heights, -np.inf).max(axis=0, initial=-np.inf)
    empty = ~np.isfinite(low) | (high - low < 0.1)
    low, high = np.where(empty, ground, low), np.where(empty, ground + DEFAULT_HEIGHT, high)
    half = np.stack([boxes[:, 2] / 2, boxes[:, 3] / 2, (high - low) / 2], axis=1)  # (M, 3)
    local = _CORNER_SIGNS[None] * half[:, None]  # (M, 8, 3)
    x = boxes[:, None, 0] + local[..., 0] * cos[:, None] - local[..., 1] * sin[:, None]
    y = boxes[:, None, 1] + local[..., 0] * sin[:, None] + local[..., 1] * cos[:, None]
    z = ((low + high) / 2)[:, None] + local[..., 2]
    return np.stack([x, y, z], axis=-1)


def box_edge_points(corners: np.ndarray, per_edge: int = 16) -> np.ndarray:
    """(M, 12 * per_edge, 3) points evenly along the 12 edges of each (M, 8, 3) box."""
    start, end = corners[:, _EDGES[:, 0]], corners[:, _EDGES[:, 1]]  # (M, 12, 3)
    fraction = np.linspace(0.0, 1.0, per_edge)[None, None, :, None]
    return (start[:, :, None] + fraction * (end - start)[:, :, None]).reshape(len(corners), 12 * per_edge, 3)


def frame_scene(
    points: torch.Tensor | np.ndarray,
    gt: Mapping[str, Any] | None,
    pred: Mapping[str, Any] | None,
    class_names: Sequence[str],
    *,
    max_points: int = 20000,
    min_score: float = 0.0,
) -> FrameScene:
    """The 3D view of one frame: (N, 3) sensor-frame points (evenly subsampled to ``max_points``), the true
    boxes of ``gt`` and the predicted ones of ``pred`` (``frame_targets`` / ``detect_objects`` dicts)."""
    cloud = _numpy(points, "points")
    if cloud.ndim != 2 or cloud.shape[1] != 3:
        raise FigureInputError(f"points must be (N, 3), got shape {cloud.shape}")
    if max_points < 1:
        raise FigureInputError(f"max_points must be >= 1, got {max_points}")
    if len(cloud) > max_points:
        cloud = cloud[np.linspace(0, len(cloud) - 1, max_points).astype(np.int64)]
    truth = _objects(gt, "gt", len(class_names), 0.0)
    detected = _objects(pred, "pred", len(class_names), min_score)
    if len(cloud):
        span = np.percentile(cloud[:, 2], [2.0, 98.0])
        shade = np.clip((cloud[:, 2] - span[0]) / max(span[1] - span[0], 1e-6), 0.0, 1.0)
        point_rgb = (colormaps["viridis"](shade)[:, :3] * 255).astype(np.uint8)
    else:
        point_rgb = np.zeros((0, 3), dtype=np.uint8)
    palette = (class_colors(class_names) * 255).astype(np.uint8)
    scores = detected.get("scores", np.ones(len(detected["labels"])))
    labels = [f"true {class_names[k]}" for k in truth["labels"]]
    labels += [f"pred {class_names[k]} {s:.2f}" for k, s in zip(detected["labels"], scores)]
    return FrameScene(
        points=cloud.astype(np.float32),
        point_rgb=point_rgb,
        corners=box_prisms(np.concatenate([truth["boxes"], detected["boxes"]]), cloud),
        box_rgb=np.concatenate([np.tile(TRUE_BOX_RGB, (len(truth["labels"]), 1)), palette[detected["labels"]]]),
        labels=labels,
    )


def wandb_point_cloud(scene: FrameScene) -> dict:
    """The ``wandb.Object3D`` dict (``lidar/beta``) of a scene."""
    return {
        "type": "lidar/beta",
        "points": np.concatenate([scene.points, scene.point_rgb.astype(np.float32)], axis=1),
        "boxes": np.array([{"corners": corners.tolist(), "label": label, "color": rgb.tolist()}
                           for corners, label, rgb in zip(scene.corners, scene.labels, scene.box_rgb)]),
    }


def mesh_vertices(scene: FrameScene, per_edge: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """(1, V, 3) float32 vertices and (1, V, 3) uint8 colours for ``add_mesh``: the points, then the box edges."""
    edges = box_edge_points(scene.corners, per_edge)  # (M, E, 3)
    edge_rgb = np.repeat(scene.box_rgb[:, None], edges.shape[1], axis=1)
    vertices = np.concatenate([scene.points, edges.reshape(-1, 3).astype(np.float32)])
    colors = np.concatenate([scene.point_rgb, edge_rgb.reshape(-1, 3)])
    return vertices[None], colors[None]


def send_scene(loggers: Sequence[Any], key: str, scene: FrameScene, step: int) -> int:
    """Send a scene to every logger that takes 3D data; returns how many took it. W&B-style loggers (a
    ``log_image`` method) get ``log_metrics({key: wandb.Object3D(...)}, step)``, TensorBoard-style ones
    (``experiment.add_mesh``) ``add_mesh(key, vertices, colors, global_step=step)``; others (CSV) are skipped."""
    sent = 0
    for logger in loggers:
        if callable(getattr(logger, "log_image", None)):
            import wandb

            logger.log_metrics({key: wandb.Object3D(wandb_point_cloud(scene))}, step=step)
            sent += 1
        elif callable(getattr(getattr(logger, "experiment", None), "add_mesh", None)):
            vertices, colors = mesh_vertices(scene)
            logger.experiment.add_mesh(key, vertices=torch.from_numpy(vertices), colors=torch.from_numpy(colors),
                                       global_step=step)
            sent += 1
    return sent


def log_frame_3d(module: Any, batch: Any, detections: list[dict], targets: list[dict], *, stage: str = "val",
                 max_points: int = 20000) -> None:
    """The 3D view of the batch's first frame (current sweep) as f"{stage}/frame_3d" to every logger of
    ``module.loggers`` that takes 3D data; on ranks other than 0 it does nothing."""
    if int(getattr(module, "global_rank", 0)) != 0:
        return
    loggers = list(getattr(module, "loggers", None) or [])
    if not loggers or batch.batch_size == 0:
        return
    points = batch.xyz[0, 0][batch.valid[0, 0]]
    scene = frame_scene(points, targets[0] if targets else None, detections[0] if detections else None,
                        tuple(module.classes), max_points=max_points)
    send_scene(loggers, f"{stage}/frame_3d", scene, int(getattr(module, "global_step", 0)))
