"""The 3D view of a validation frame: box prisms, edge points, W&B Object3D and TensorBoard mesh."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import wandb
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.util import tensor_util
from test_figures import CLASSES, ImageRecorder, fake_module, objects, validation_inputs

from lfplatform.evaluation.figures import FigureInputError
from lfplatform.evaluation.frame_3d import (
    DEFAULT_HEIGHT, TRUE_BOX_RGB, box_edge_points, box_prisms, frame_scene, log_frame_3d, mesh_vertices, send_scene,
    wandb_point_cloud,
)


def test_box_prisms_rotate_the_footprint_and_span_the_points_inside():
    boxes = np.array([[10.0, 0.0, 4.0, 2.0, np.pi / 2], [-20.0, 5.0, 2.0, 1.0, 0.0]])
    points = np.array([[10.0, 1.5, -1.0], [10.2, -1.0, 0.5], [30.0, 0.0, 3.0], [0.0, 0.0, -1.6]])
    corners = box_prisms(boxes, points)
    assert corners.shape == (2, 8, 3)
    # yaw 90 degrees: the 4 m length runs along y, the 2 m width along x
    np.testing.assert_allclose(np.ptp(corners[0], axis=0), [2.0, 4.0, 1.5], atol=1e-9)
    np.testing.assert_allclose(corners[0].mean(axis=0), [10.0, 0.0, -0.25], atol=1e-9)
    # no point inside: DEFAULT_HEIGHT above the ground (2nd percentile of the heights)
    ground = np.percentile(points[:, 2], 2.0)
    np.testing.assert_allclose(corners[1][:, 2].min(), ground)
    np.testing.assert_allclose(corners[1][:, 2].max(), ground + DEFAULT_HEIGHT)
    assert box_prisms(np.zeros((0, 5)), points).shape == (0, 8, 3)


def test_box_edge_points_trace_the_twelve_edges():
    corners = box_prisms(np.array([[0.0, 0.0, 2.0, 2.0, 0.0]]), np.zeros((0, 3)))
    edges = box_edge_points(corners, per_edge=5)
    assert edges.shape == (1, 60, 3)
    on_faces = np.isclose(np.abs(edges[0, :, :2]), 1.0).sum(axis=1) + np.isclose(
        edges[0, :, 2], [corners[0, :, 2].min()]) + np.isclose(edges[0, :, 2], [corners[0, :, 2].max()])
    assert (on_faces >= 2).all()  # every edge point lies on two faces of the prism
    assert len(np.unique(edges[0].round(6), axis=0)) == 12 * 3 + 8  # 3 inner points per edge + 8 corners


def test_frame_scene_subsamples_colours_and_labels():
    points = torch.randn(50000, 3) * 10
    scene = frame_scene(points, objects(1, label=2), objects(3, label=1), CLASSES, max_points=1000, min_score=0.6)
    assert scene.points.shape == (1000, 3) and scene.point_rgb.shape == (1000, 3)
    assert scene.labels == ["true pedestrian", "pred vehicle 0.90", "pred vehicle 0.70"]
    assert scene.corners.shape == (3, 8, 3)
    assert (scene.box_rgb[0] == TRUE_BOX_RGB).all() and not (scene.box_rgb[1] == TRUE_BOX_RGB).all()
    assert len(np.unique(scene.point_rgb, axis=0)) > 50  # coloured by height
    with pytest.raises(FigureInputError, match=r"points must be \(N, 3\)"):
        frame_scene(torch.zeros(4, 2), None, None, CLASSES)


def test_the_3d_view_reaches_tensorboard_as_a_mesh_and_wandb_as_object3d(tmp_path):
    tensorboard = TensorBoardLogger(tmp_path / "tb", name="run")
    recorder = ImageRecorder()
    batch, _, detections, targets = validation_inputs()
    log_frame_3d(fake_module([CSVLogger(tmp_path / "csv", name="run"), tensorboard, recorder]), batch, detections,
                 targets, max_points=500)
    tensorboard.experiment.flush()

    events = EventAccumulator(tensorboard.log_dir, size_guidance={"tensors": 0})
    events.Reload()
    vertex_tags = [tag for tag in events.Tags()["tensors"] if tag.startswith("val/frame_3d") and "VERTEX" in tag]
    color_tags = [tag for tag in events.Tags()["tensors"] if tag.startswith("val/frame_3d") and "COLOR" in tag]
    assert len(vertex_tags) == 1 and len(color_tags) == 1
    (vertex_event,) = events.Tensors(vertex_tags[0])
    (color_event,) = events.Tensors(color_tags[0])
    vertices = tensor_util.make_ndarray(vertex_event.tensor_proto).reshape(-1, 3)
    colors = tensor_util.make_ndarray(color_event.tensor_proto).reshape(-1, 3)
    boxes = 1 + 2  # frame 0: one true and two predicted boxes
    assert vertex_event.step == 7 and len(vertices) == len(colors) == 500 + boxes * 12 * 16
    assert (colors[500:500 + 12 * 16] == TRUE_BOX_RGB).all()

    ((key, cloud, step),) = recorder.metrics
    assert (key, step) == ("val/frame_3d", 7) and isinstance(cloud, wandb.Object3D)
    payload = wandb_point_cloud(frame_scene(batch.xyz[0, 0][batch.valid[0, 0]], targets[0], detections[0], CLASSES,
                                            max_points=500))
    assert payload["points"].shape == (500, 6)
    assert [box["label"] for box in payload["boxes"]] == ["true pedestrian", "pred vehicle 0.90", "pred vehicle 0.50"]
    assert json.loads(json.dumps(payload["boxes"].tolist()))[0]["color"] == [255, 255, 255]
    assert np.asarray(payload["boxes"][0]["corners"]).shape == (8, 3)


def test_the_3d_view_only_on_rank_zero_and_not_to_csv(tmp_path):
    recorder = ImageRecorder()
    log_frame_3d(fake_module([recorder], rank=1), *validation_inputs()[:1], *validation_inputs()[2:])
    assert recorder.metrics == []
    scene = frame_scene(torch.zeros(0, 3), None, None, CLASSES)
    assert send_scene([CSVLogger(tmp_path, name="run")], "val/frame_3d", scene, 0) == 0
    vertices, colors = mesh_vertices(scene)
    assert vertices.shape == (1, 0, 3) and colors.shape == (1, 0, 3)
