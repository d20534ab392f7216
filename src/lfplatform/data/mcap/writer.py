"""Writing a Scene as an MCAP log (the layout is in :mod:`lfplatform.data.mcap`)."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema as register_protobuf_schema

from lfplatform.atomic_files import atomic_open
from lfplatform.data.class_colors import class_colors
from lfplatform.data.mcap.foxglove import duration, timestamp, to_ns, yaw_quaternion
from lfplatform.data.mcap.format import (
    ANNOTATION_JSON_SCHEMA,
    ANNOTATION_SCHEMA_NAME,
    FORMAT_VERSION,
    GENERATOR_METADATA,
    LIDAR_FRAME,
    NUMPY_TO_FOXGLOVE,
    RESERVED_FIELDS,
    SCENE_METADATA,
    SENSOR_METADATA,
    WORLD_FRAME,
    McapTopics,
    metadata_checksum,
)
from lfplatform.data.sensor import SensorSpec
from lfplatform.data.structures import CLASS_NAMES, BoxLabels, Scene, Sweep
from lfplatform.geometry.rotations import rotation_to_quaternion

MARKER_ALPHA = 0.5  # ground-truth boxes, coloured by class (lfplatform.data.class_colors)

_COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


def _validate_scene(scene: Scene) -> list[int]:
    """Check everything the file must hold; returns the sweep stamps in ns."""
    if not isinstance(scene.sensor, SensorSpec):
        raise ValueError(f"scene '{scene.name}': sensor must be a SensorSpec, got {type(scene.sensor).__name__}")
    if not scene.sweeps:
        raise ValueError(f"scene '{scene.name}' has no sweeps; nothing to write")
    if scene.labels is not None and len(scene.labels) != len(scene.sweeps):
        raise ValueError(
            f"scene '{scene.name}': {len(scene.labels)} label sets for {len(scene.sweeps)} sweeps; give one per sweep"
        )
    stamps = [to_ns(sweep.timestamp) for sweep in scene.sweeps]
    if stamps[0] < 0:
        raise ValueError(f"scene '{scene.name}': sweep timestamps must be >= 0 s (MCAP times are unsigned)")
    if any(b <= a for a, b in zip(stamps, stamps[1:])):
        raise ValueError(
            f"scene '{scene.name}': sweep timestamps must strictly increase (at nanosecond resolution); sort the sweeps"
        )
    for i, sweep in enumerate(scene.sweeps):
        where = f"scene '{scene.name}' sweep {i}"
        points = np.asarray(sweep.points)
        if points.ndim != 2 or points.shape[1] != 4:
            raise ValueError(f"{where}: points must be (N, 4) x, y, z, intensity, got shape {points.shape}")
        n = points.shape[0]
        if not np.isfinite(points.astype(np.float32)).all():
            raise ValueError(f"{where}: points contain NaN/inf; remove invalid returns before writing")
        if np.shape(sweep.time) != (n,):
            raise ValueError(f"{where}: time must be (N,) = ({n},), got {np.shape(sweep.time)}")
        if sweep.ring is not None:
            ring = np.asarray(sweep.ring)
            if ring.shape != (n,) or (n and (ring.min() < 0 or ring.max() > np.iinfo(np.int16).max)):
                raise ValueError(f"{where}: ring must be (N,) = ({n},) beam indices in [0, 32767]")
        for name, values in sweep.fields.items():
            if name in RESERVED_FIELDS:
                reserved = ", ".join(RESERVED_FIELDS)
                raise ValueError(f"{where}: extra field name '{name}' is reserved ({reserved}); rename it")
            if np.shape(values) != (n,):
                raise ValueError(f"{where}: field '{name}' must be (N,) = ({n},), got {np.shape(values)}")
        pose = np.asarray(sweep.sensor_to_world, dtype=np.float64)
        if pose.shape != (4, 4):
            raise ValueError(f"{where}: sensor_to_world must be 4x4, got {pose.shape}")
        rotation = pose[:3, :3]
        rigid = (
            np.isfinite(pose).all()
            and np.abs(rotation.T @ rotation - np.eye(3)).max() < 1e-6
            and np.linalg.det(rotation) > 0
            and np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=1e-12)
        )
        if not rigid:
            raise ValueError(f"{where}: sensor_to_world is not a rigid SE(3) transform; orthonormalize its rotation")
        if scene.labels is not None:
            labels = scene.labels[i]
            m = len(labels)
            shapes = {
                "boxes": (np.shape(labels.boxes), (m, 7)),
                "class_id": (np.shape(labels.class_id), (m,)),
                "track_id": (np.shape(labels.track_id), (m,)),
                "velocity": (np.shape(labels.velocity), (m, 2)),
                "num_points": (np.shape(labels.num_points), (m,)),
                "point_track": (np.shape(labels.point_track), (n,)),
            }
            for name, (got, want) in shapes.items():
                if got != want:
                    raise ValueError(f"{where}: labels.{name} must have shape {want}, got {got}")
            point_track = np.asarray(labels.point_track)
            if n and (point_track.min() < -1 or point_track.max() > np.iinfo(np.int32).max):
                raise ValueError(f"{where}: labels.point_track must be -1 or a track id that fits in int32")
    return stamps


def _point_dtype(sweep: Sweep, with_track: bool) -> np.dtype:
    """Packed little-endian record of one point; 4-byte fields first, ``ring`` last, stride padded to 4."""
    names = ["x", "y", "z", "intensity", "t", *sweep.fields]
    formats = ["<f4"] * len(names)
    if with_track:
        names.append("track")
        formats.append("<i4")
    if sweep.ring is not None:
        names.append("ring")
        formats.append("<u2")
    packed = np.dtype({"names": names, "formats": formats})
    return np.dtype(
        {
            "names": names,
            "formats": formats,
            "offsets": [packed.fields[name][1] for name in names],
            "itemsize": (packed.itemsize + 3) // 4 * 4,
        }
    )


def _point_cloud_message(sweep: Sweep, labels: BoxLabels | None, stamp_ns: int) -> PointCloud:
    dtype = _point_dtype(sweep, labels is not None)
    points = np.asarray(sweep.points, dtype=np.float32)
    table = np.zeros(len(points), dtype=dtype)
    table["x"], table["y"], table["z"], table["intensity"] = points.T
    table["t"] = np.asarray(sweep.time, dtype=np.float32)
    for name, values in sweep.fields.items():
        table[name] = np.asarray(values, dtype=np.float32)
    if labels is not None:
        table["track"] = np.asarray(labels.point_track, dtype=np.int64).astype(np.int32)
    if sweep.ring is not None:
        table["ring"] = np.asarray(sweep.ring).astype(np.uint16)
    fields = [
        PackedElementField(name=name, offset=offset, type=NUMPY_TO_FOXGLOVE[field_dtype])
        for name, (field_dtype, offset) in dtype.fields.items()
    ]
    return PointCloud(
        timestamp=timestamp(stamp_ns),
        frame_id=LIDAR_FRAME,
        pose=Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
        point_stride=dtype.itemsize,
        fields=fields,
        data=table.tobytes(),
    )


def _frame_transform_messages(sweeps: list[Sweep], stamps: list[int]) -> list[FrameTransform]:
    poses = np.stack([np.asarray(s.sensor_to_world, dtype=np.float64) for s in sweeps])  # (S, 4, 4)
    quaternions = rotation_to_quaternion(poses[:, :3, :3])
    return [
        FrameTransform(
            timestamp=timestamp(stamp_ns),
            parent_frame_id=WORLD_FRAME,
            child_frame_id=LIDAR_FRAME,
            translation=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
            rotation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
        )
        for stamp_ns, t, q in zip(stamps, poses[:, :3, 3], quaternions)
    ]


def _annotation_payload(labels: BoxLabels, stamp_ns: int) -> bytes:
    class_id = np.asarray(labels.class_id, dtype=np.int64)
    if len(class_id) and (class_id.min() < 0 or class_id.max() >= len(CLASS_NAMES)):
        raise ValueError(f"class ids must be in [0, {len(CLASS_NAMES) - 1}] ({', '.join(CLASS_NAMES)})")
    message = {
        "timestamp_ns": stamp_ns,
        "frame_id": LIDAR_FRAME,
        "boxes": np.asarray(labels.boxes, dtype=np.float32).reshape(-1, 7).tolist(),
        "class_id": class_id.tolist(),
        "class_name": [CLASS_NAMES[c] for c in class_id.tolist()],
        "track_id": np.asarray(labels.track_id, dtype=np.int64).tolist(),
        "velocity": np.asarray(labels.velocity, dtype=np.float32).reshape(-1, 2).tolist(),
        "num_points": np.asarray(labels.num_points, dtype=np.int64).tolist(),
    }
    return json.dumps(message, separators=(",", ":")).encode()


def _marker_message(labels: BoxLabels, stamp_ns: int, lifetime_s: float) -> SceneUpdate:
    boxes = np.asarray(labels.boxes, dtype=np.float64).reshape(-1, 7)
    rgb = class_colors(CLASS_NAMES)[np.asarray(labels.class_id, dtype=np.int64)]  # (M, 3)
    cubes = [
        CubePrimitive(
            pose=Pose(
                position=Vector3(x=box[0], y=box[1], z=box[2]),
                orientation=yaw_quaternion(box[6]),
            ),
            size=Vector3(x=box[3], y=box[4], z=box[5]),
            color=Color(r=r, g=g, b=b, a=MARKER_ALPHA),
        )
        for box, (r, g, b) in zip(boxes.tolist(), rgb.tolist())
    ]
    lifetime_ns = to_ns(lifetime_s)
    entity = SceneEntity(
        timestamp=timestamp(stamp_ns),
        frame_id=LIDAR_FRAME,
        id="ground_truth",
        lifetime=duration(lifetime_ns),
        cubes=cubes,
    )
    return SceneUpdate(entities=[entity])


def _json_metadata(where: str, values: dict[str, Any]) -> dict[str, str]:
    encoded = {}
    for key, value in values.items():
        try:
            encoded[str(key)] = json.dumps(value)
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"{where}['{key}'] is not JSON-serializable ({exc}); store plain numbers/strings/lists"
            ) from None
    return encoded


def _write_log(scene: Scene, stream: io.BufferedWriter, topics: McapTopics, stamps: list[int],
               compression: CompressionType, chunk_size: int) -> None:
    writer = Writer(stream, chunk_size=chunk_size, compression=compression, enable_crcs=True)
    writer.start(profile="", library=f"lfplatform mcap_io/{FORMAT_VERSION}")
    lidar_channel = writer.register_channel(
        topics.lidar, "protobuf", register_protobuf_schema(writer, PointCloud)
    )
    pose_channel = writer.register_channel(topics.poses, "protobuf", register_protobuf_schema(writer, FrameTransform))
    labelled = scene.labels is not None
    if labelled:
        annotation_schema = writer.register_schema(
            ANNOTATION_SCHEMA_NAME, "jsonschema", json.dumps(ANNOTATION_JSON_SCHEMA).encode()
        )
        annotation_channel = writer.register_channel(topics.annotations, "json", annotation_schema)
        marker_channel = writer.register_channel(
            topics.markers, "protobuf", register_protobuf_schema(writer, SceneUpdate)
        )
    transforms = _frame_transform_messages(scene.sweeps, stamps)
    for i, (sweep, stamp_ns, transform) in enumerate(zip(scene.sweeps, stamps, transforms)):
        labels = scene.labels[i] if labelled else None
        cloud = _point_cloud_message(sweep, labels, stamp_ns)
        writer.add_message(lidar_channel, stamp_ns, cloud.SerializeToString(), stamp_ns, sequence=i)
        writer.add_message(pose_channel, stamp_ns, transform.SerializeToString(), stamp_ns, sequence=i)
        if labels is not None:
            payload = _annotation_payload(labels, stamp_ns)
            writer.add_message(annotation_channel, stamp_ns, payload, stamp_ns, sequence=i)
            markers = _marker_message(labels, stamp_ns, scene.sensor.sweep_duration)
            writer.add_message(marker_channel, stamp_ns, markers.SerializeToString(), stamp_ns, sequence=i)
    sensor_record = _json_metadata("sensor", scene.sensor.to_dict())
    generator_record = _json_metadata("scene.metadata", scene.metadata)
    scene_record = {"name": json.dumps(scene.name), "format_version": json.dumps(FORMAT_VERSION)}
    scene_record["checksum"] = json.dumps(metadata_checksum(sensor_record, generator_record, scene_record))
    writer.add_metadata(SENSOR_METADATA, sensor_record)
    writer.add_metadata(GENERATOR_METADATA, generator_record)
    writer.add_metadata(SCENE_METADATA, scene_record)
    writer.finish()


def write_scene(scene: Scene, path: str | os.PathLike, *, topics: McapTopics | None = None,
                compression: str = "zstd", chunk_size: int = 2 * 1024 * 1024) -> Path:
    """Write ``scene`` as one chunked, compressed MCAP file at ``path``, atomically.

    Args:
        scene: the Scene (its sensor must be a SensorSpec; poses rigid; points finite).
        path: target file; its directory must exist. An existing file is replaced only once the new one is
            complete.
        topics: topic names (default :class:`McapTopics`).
        compression: "zstd", "lz4" or "none".
        chunk_size: target uncompressed chunk size in bytes (a sweep larger than this gets its own chunk).

    Returns:
        The path written.
    """
    topics = topics or McapTopics()
    path = Path(path)
    if compression not in _COMPRESSIONS:
        raise ValueError(f"unknown compression '{compression}'; use one of {', '.join(_COMPRESSIONS)}")
    if chunk_size < 1024:
        raise ValueError(f"chunk_size must be at least 1024 bytes (about 1-4 MiB is sensible), got {chunk_size}")
    if not path.parent.is_dir():
        raise ValueError(f"cannot write {path}: directory {path.parent} does not exist; create it first")
    stamps = _validate_scene(scene)
    with atomic_open(path, binary=True) as stream:
        _write_log(scene, stream, topics, stamps, _COMPRESSIONS[compression], chunk_size)
    return path
