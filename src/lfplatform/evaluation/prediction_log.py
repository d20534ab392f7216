"""Detections and forecasts as an MCAP log that Foxglove plays next to the input point clouds.

Layout of a file written by :func:`write_prediction_log` (chunked, zstd compressed), one message per frame and
topic, each with log_time = publish_time = the input frame's point-cloud timestamp (integer nanoseconds), so
opening it together with the input log (``lfplatform.data.mcap``: ``/lidar``, frame ``lidar``) shows input
and predictions at the same instants:

- ``/predictions/markers`` ``foxglove.SceneUpdate`` (protobuf) with three entities in the given coordinate
  frame, each replacing the previous frame's entity of the same id (lifetime 0):
  ``predictions/boxes``: a CubePrimitive per object at t = 0 (``box_height`` tall, centred at ``box_z``),
  coloured by class, and a TextPrimitive "label score" above it;
  ``predictions/forecasts``: a LINE_STRIP LinePrimitive per object through its forecast centres t = 0..T;
  ``predictions/uncertainty``: per object and step a flat elliptic CylinderPrimitive with diameters
  (2 b^x_t, 2 b^y_t), the one-scale extent of the along/cross-track Laplace, turned by the heading phi_t;
  it fades with the horizon while it grows with the predicted scale.
- ``/predictions/objects`` JSON (schema :data:`PREDICTION_JSON_SCHEMA`, ``lfplatform.PredictedObjects``):
  ``timestamp_ns``, ``frame_id`` (coordinate frame), ``sample_id`` (the detection frame's "frame_id", e.g.
  "scene:sweep"), ``time_step`` (seconds between forecast steps) and ``objects``, a list of
  {box [x, y, l, w, yaw], score, label (class name), label_index, trajectory [[x, y] per step], yaw [per step],
  scale [[b_along, b_cross] per step]} in descending score order as given.
- Metadata record ``lfplatform.predictions``: class_names, time_step, frame_id (JSON-encoded values).

The file is written to a hidden temporary file next to ``path`` and moved into place with ``os.replace``; a
write that raises leaves no file at ``path`` (and an older one there untouched).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import torch
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.CylinderPrimitive_pb2 import CylinderPrimitive
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema as register_protobuf_schema

from lfplatform.atomic_files import atomic_open
from lfplatform.data.mcap.foxglove import timestamp, yaw_quaternion
from lfplatform.evaluation import class_colors

PREDICTION_SCHEMA_NAME = "lfplatform.PredictedObjects"
PREDICTION_METADATA = "lfplatform.predictions"

PREDICTION_JSON_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": PREDICTION_SCHEMA_NAME,
    "description": "Detected objects of one LiDAR frame with their forecasts, in the frame's sensor frame.",
    "type": "object",
    "properties": {
        "timestamp_ns": {"type": "integer", "description": "input point-cloud timestamp, nanoseconds"},
        "frame_id": {"type": "string", "description": "coordinate frame of every position"},
        "sample_id": {"type": ["string", "null"], "description": "the input frame's id, e.g. scene:sweep"},
        "time_step": {"type": "number", "description": "seconds between forecast steps"},
        "objects": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "box": {
                        "type": "array", "items": {"type": "number"}, "minItems": 5, "maxItems": 5,
                        "description": "centre x, y, length, width (m), yaw (rad) at t = 0",
                    },
                    "score": {"type": "number"},
                    "label": {"type": "string", "description": "class name"},
                    "label_index": {"type": "integer", "description": "index into the class names"},
                    "trajectory": {
                        "type": "array", "description": "centre x, y at t = 0..T (step t is t * time_step s ahead)",
                        "items": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2},
                    },
                    "yaw": {"type": "array", "items": {"type": "number"}, "description": "heading at t = 0..T"},
                    "scale": {
                        "type": "array", "description": "Laplace scales along- and cross-track (m) at t = 0..T",
                        "items": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2},
                    },
                },
                "required": ["box", "score", "label", "label_index", "trajectory", "yaw", "scale"],
            },
        },
    },
    "required": ["timestamp_ns", "frame_id", "time_step", "objects"],
}

_FRAME_KEYS: dict[str, tuple[Any, ...]] = {
    "boxes": (5,),
    "scores": (),
    "labels": (),
    "trajectory": (None, 2),
    "yaw": (None,),
    "scale": (None, 2),
}
_UNCERTAINTY_THICKNESS = 0.02  # metres: the ellipses are flat discs
_FORECAST_LINE_WIDTH = 0.12


class PredictionLogError(ValueError):
    """Predictions that cannot be written, or a file that is not a readable prediction log."""


@dataclass(frozen=True)
class PredictionTopics:
    """Topic names of the two streams of a prediction log."""

    markers: str = "/predictions/markers"
    objects: str = "/predictions/objects"


def _frame_arrays(frame: Mapping[str, Any], where: str, num_classes: int) -> dict[str, np.ndarray]:
    """The frame's object arrays as float64/int64 numpy, shapes checked against each other."""
    missing = [key for key in _FRAME_KEYS if key not in frame]
    if missing:
        raise PredictionLogError(
            f"{where} lacks {', '.join(missing)}; pass detect_objects frames (boxes, scores, labels, trajectory, yaw, scale)"
        )
    arrays = {}
    for key in _FRAME_KEYS:
        value = frame[key]
        if isinstance(value, torch.Tensor):
            value = value.detach().cpu().numpy()
        arrays[key] = np.asarray(value, dtype=np.int64 if key == "labels" else np.float64)
    count = arrays["boxes"].shape[0] if arrays["boxes"].ndim else -1
    steps = arrays["trajectory"].shape[1] if arrays["trajectory"].ndim == 3 else -1
    for key, trailing in _FRAME_KEYS.items():
        want = (count, *(steps if size is None else size for size in trailing))
        if arrays[key].shape != want:
            raise PredictionLogError(
                f"{where}: {key} must be {want} (N objects, T+1 steps) to match boxes and trajectory, got {arrays[key].shape}"
            )
    for key in _FRAME_KEYS:
        if not np.isfinite(arrays[key]).all():
            raise PredictionLogError(f"{where}: {key} holds NaN/inf; drop or fix those objects before writing")
    if count and (arrays["labels"].min() < 0 or arrays["labels"].max() >= num_classes):
        raise PredictionLogError(f"{where}: labels must be indices into class_names [0, {num_classes}), got {arrays['labels'].tolist()}")
    if not (arrays["scale"] > 0).all():
        raise PredictionLogError(f"{where}: scale must hold positive Laplace scales (metres)")
    return arrays


def _objects_payload(
    arrays: dict[str, np.ndarray], class_names: Sequence[str], stamp_ns: int, frame_id: str, sample_id: str | None,
    time_step: float,
) -> bytes:
    labels = arrays["labels"].tolist()
    objects = [
        {
            "box": box,
            "score": score,
            "label": class_names[label],
            "label_index": label,
            "trajectory": trajectory,
            "yaw": yaw,
            "scale": scale,
        }
        for box, score, label, trajectory, yaw, scale in zip(
            arrays["boxes"].tolist(), arrays["scores"].tolist(), labels, arrays["trajectory"].tolist(),
            arrays["yaw"].tolist(), arrays["scale"].tolist(),
        )
    ]
    message = {
        "timestamp_ns": stamp_ns,
        "frame_id": frame_id,
        "sample_id": sample_id,
        "time_step": time_step,
        "objects": objects,
    }
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode()


def _marker_message(
    arrays: dict[str, np.ndarray], class_names: Sequence[str], stamp_ns: int, frame_id: str, box_z: float,
    box_height: float,
) -> SceneUpdate:
    rgb = class_colors(class_names)[arrays["labels"]]  # (N, 3)
    boxes, trajectory, yaw, scale = arrays["boxes"], arrays["trajectory"], arrays["yaw"], arrays["scale"]
    steps = trajectory.shape[1]
    names = [class_names[label] for label in arrays["labels"].tolist()]
    cubes = [
        CubePrimitive(
            pose=Pose(position=Vector3(x=x, y=y, z=box_z), orientation=yaw_quaternion(heading)),
            size=Vector3(x=length, y=width, z=box_height),
            color=Color(r=r, g=g, b=b, a=0.45),
        )
        for (x, y, length, width, heading), (r, g, b) in zip(boxes.tolist(), rgb.tolist())
    ]
    texts = [
        TextPrimitive(
            pose=Pose(position=Vector3(x=x, y=y, z=box_z + 0.5 * box_height + 0.4), orientation=yaw_quaternion(0.0)),
            billboard=True, font_size=14.0, scale_invariant=True, color=Color(r=r, g=g, b=b, a=1.0),
            text=f"{name} {score:.2f}",
        )
        for (x, y, *_), (r, g, b), name, score in zip(boxes.tolist(), rgb.tolist(), names, arrays["scores"].tolist())
    ]
    lines = [
        LinePrimitive(
            type=LinePrimitive.Type.LINE_STRIP,
            pose=Pose(position=Vector3(x=0.0, y=0.0, z=box_z), orientation=yaw_quaternion(0.0)),
            thickness=_FORECAST_LINE_WIDTH,
            scale_invariant=False,
            points=[Point3(x=px, y=py, z=0.0) for px, py in track],
            color=Color(r=r, g=g, b=b, a=1.0),
        )
        for track, (r, g, b) in zip(trajectory.tolist(), rgb.tolist())
    ]
    fade = np.linspace(0.45, 0.15, steps)  # (T+1,) opacity per step
    step_rgb = np.repeat(rgb[:, None], steps, axis=1)  # (N, T+1, 3)
    cylinders = [
        CylinderPrimitive(
            pose=Pose(position=Vector3(x=x, y=y, z=box_z), orientation=yaw_quaternion(heading)),
            size=Vector3(x=2.0 * along, y=2.0 * cross, z=_UNCERTAINTY_THICKNESS),
            bottom_scale=1.0,
            top_scale=1.0,
            color=Color(r=r, g=g, b=b, a=alpha),
        )
        for (x, y), heading, (along, cross), (r, g, b), alpha in zip(
            trajectory.reshape(-1, 2).tolist(), yaw.reshape(-1).tolist(), scale.reshape(-1, 2).tolist(),
            step_rgb.reshape(-1, 3).tolist(), np.broadcast_to(fade, yaw.shape).reshape(-1).tolist(),
        )
    ]
    stamp = timestamp(stamp_ns)
    return SceneUpdate(
        entities=[
            SceneEntity(timestamp=stamp, frame_id=frame_id, id="predictions/boxes", cubes=cubes, texts=texts),
            SceneEntity(timestamp=stamp, frame_id=frame_id, id="predictions/forecasts", lines=lines),
            SceneEntity(timestamp=stamp, frame_id=frame_id, id="predictions/uncertainty", cylinders=cylinders),
        ]
    )


def _frame_stamp(
    index: int, sample_id: str | None, frame_timestamps: Mapping[str, float] | None, time_step: float
) -> int:
    if frame_timestamps is None:
        seconds = index * time_step
    else:
        if sample_id not in frame_timestamps:
            raise PredictionLogError(
                f"frame {index} has frame_id {sample_id!r}, which frame_timestamps lacks; give every frame's timestamp"
            )
        seconds = float(frame_timestamps[sample_id])
    if not (math.isfinite(seconds) and seconds >= 0.0):
        raise PredictionLogError(f"frame {sample_id!r}: timestamp {seconds} s must be finite and >= 0 (MCAP times are unsigned)")
    return int(round(seconds * 1e9))


def _write_log(
    stream: Any, frames: Iterable[Mapping[str, Any]], class_names: Sequence[str], time_step: float,
    frame_timestamps: Mapping[str, float] | None, frame_id: str, box_z: float, box_height: float,
    topics: PredictionTopics, chunk_size: int,
) -> int:
    writer = Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_crcs=True)
    writer.start(profile="", library="lfplatform prediction_log")
    marker_channel = writer.register_channel(topics.markers, "protobuf", register_protobuf_schema(writer, SceneUpdate))
    object_schema = writer.register_schema(
        PREDICTION_SCHEMA_NAME, "jsonschema", json.dumps(PREDICTION_JSON_SCHEMA).encode()
    )
    object_channel = writer.register_channel(topics.objects, "json", object_schema)
    count = 0
    for index, frame in enumerate(frames):
        sample_id = frame.get("frame_id")
        where = f"frame {index} ({sample_id})" if sample_id is not None else f"frame {index}"
        arrays = _frame_arrays(frame, where, len(class_names))
        stamp_ns = _frame_stamp(index, sample_id, frame_timestamps, time_step)
        markers = _marker_message(arrays, class_names, stamp_ns, frame_id, box_z, box_height)
        payload = _objects_payload(arrays, class_names, stamp_ns, frame_id, sample_id, time_step)
        writer.add_message(marker_channel, stamp_ns, markers.SerializeToString(), stamp_ns, sequence=index)
        writer.add_message(object_channel, stamp_ns, payload, stamp_ns, sequence=index)
        count += 1
    writer.add_metadata(
        PREDICTION_METADATA,
        {
            "class_names": json.dumps(list(class_names)),
            "time_step": json.dumps(time_step),
            "frame_id": json.dumps(frame_id),
        },
    )
    writer.finish()
    return count


def write_prediction_log(
    path: str | os.PathLike,
    frames: Iterable[Mapping[str, Any]],
    *,
    class_names: Sequence[str],
    time_step: float,
    frame_timestamps: Mapping[str, float] | None = None,
    frame_id: str = "lidar",
    box_z: float = 0.0,
    box_height: float = 1.5,
    topics: PredictionTopics | None = None,
    chunk_size: int = 1024 * 1024,
) -> int:
    """Write detections with forecasts as a Foxglove-ready MCAP log at ``path``, atomically (see module doc).

    Args:
        path: target file; parent folders are created.
        frames: per-frame dicts as from ``detect_objects`` / ``LaserFlowModule.predict_step``: boxes (N, 5)
            x, y, l, w, yaw; scores (N,); labels (N,) indices into ``class_names``; trajectory (N, T+1, 2);
            yaw (N, T+1); scale (N, T+1, 2) positive along/cross-track Laplace scales; "frame_id" the input
            frame's id (may be None without ``frame_timestamps``). Consumed once, frame by frame.
        class_names: the head's class names, background first.
        time_step: seconds between forecast steps (> 0).
        frame_timestamps: input point-cloud timestamp (seconds) per frame id, the log time of that frame's
            messages; None logs frame k at k * time_step seconds.
        frame_id: coordinate frame of the markers (the input log's point-cloud frame).
        box_z: height of the box centres, forecast lines and uncertainty discs in that frame (metres).
        box_height: height of the drawn boxes (metres; the predictions are BEV only).
        topics: topic names (default :class:`PredictionTopics`).
        chunk_size: target uncompressed chunk size in bytes.

    Returns:
        The number of frames written.
    """
    if not class_names:
        raise PredictionLogError("class_names is empty; pass the head's classes, background first")
    if not (isinstance(time_step, (int, float)) and math.isfinite(time_step) and time_step > 0):
        raise PredictionLogError(f"time_step must be positive seconds between forecast steps, got {time_step}")
    if not (math.isfinite(box_height) and box_height > 0 and math.isfinite(box_z)):
        raise PredictionLogError(f"box_height must be > 0 and box_z finite (metres), got {box_height}, {box_z}")
    if chunk_size < 1024:
        raise PredictionLogError(f"chunk_size must be at least 1024 bytes (about 1 MiB is sensible), got {chunk_size}")
    topics = topics or PredictionTopics()
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(target, binary=True) as stream:
        count = _write_log(
            stream, frames, tuple(class_names), float(time_step), frame_timestamps, frame_id, float(box_z),
            float(box_height), topics, chunk_size,
        )
    return count


def read_prediction_log(path: str | os.PathLike, topic: str = PredictionTopics.objects) -> list[dict[str, Any]]:
    """The JSON object messages of a prediction log, in log-time order (see the module doc for their fields).

    Uses only the plain ``mcap`` reader and ``json``; raises :class:`PredictionLogError` for a missing,
    damaged or foreign file (naming it and the problem).
    """
    source = Path(path)
    if not source.is_file():
        raise PredictionLogError(f"no prediction log at {source}; write one with write_prediction_log")
    try:
        with source.open("rb") as stream:
            reader = make_reader(stream)
            summary = reader.get_summary()
            channels = summary.channels if summary is not None else {}
            if topic not in {channel.topic for channel in channels.values()}:
                present = sorted({channel.topic for channel in channels.values()})
                raise PredictionLogError(f"{source} has no topic {topic} (topics: {', '.join(present) or 'none'})")
            return [json.loads(message.data) for _, _, message in reader.iter_messages(topics=[topic], log_time_order=True)]
    except PredictionLogError:
        raise
    except (McapError, json.JSONDecodeError, UnicodeDecodeError, EOFError, OSError, ValueError) as err:
        raise PredictionLogError(f"{source} is not a readable prediction log ({type(err).__name__}: {err})") from None
