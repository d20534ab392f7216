"""MCAP logs: the on-disk format of a Scene, and a reader for LiDAR MCAP logs from elsewhere.

Layout of a file written by :func:`write_scene` (one file per Scene, chunked, zstd or lz4 compressed):

- ``/lidar`` ``foxglove.PointCloud`` (protobuf), one per sweep, frame ``lidar``, identity cloud pose.
  Little-endian packed fields x, y, z, intensity, t (float32, seconds after the sweep start), every
  ``Sweep.fields`` entry (float32), ``track`` (int32 ``BoxLabels.point_track``, -1 none; only in labelled
  logs) and ``ring`` (uint16, only when ``Sweep.ring`` is given); the stride is padded to 4 bytes.
- ``/tf`` ``foxglove.FrameTransform`` (protobuf) parent ``world``, child ``lidar``: ``Sweep.sensor_to_world``
  as translation + unit quaternion (orthonormal rotations come back within 1e-12).
- ``/annotations`` JSON messages with the JSON schema :data:`ANNOTATION_JSON_SCHEMA`
  (``lfplatform.BoxAnnotations``): columnar boxes, class ids and names, track ids, velocities, num_points.
- ``/markers`` ``foxglove.SceneUpdate``: one CubePrimitive per box, coloured by class, for viewing only.
- Metadata records ``lfplatform.sensor`` (``SensorSpec.to_dict()``), ``lfplatform.generator``
  (``Scene.metadata``) and ``lfplatform.scene`` (scene name, format version and a CRC32 over the three
  records, since MCAP metadata records carry none); every value JSON-encoded.

Every message of a sweep has log_time = publish_time = header stamp = the sweep timestamp in integer
nanoseconds (so timestamps round-trip to the nearest nanosecond). The file is written to a hidden temporary
file in the target directory and moved into place with ``os.replace``: an interrupted write leaves no file
at the target path (and an older file there untouched).

:func:`read_scene` reads any MCAP log whose point-cloud topic is ``foxglove.PointCloud`` (protobuf) or
ROS 2 ``sensor_msgs/msg/PointCloud2`` (cdr), decoding each message through its own field table (names,
offsets, types, counts, stride, row step, endianness) into numpy structured arrays. Field mapping: x, y, z
are required (any numeric type, cast to float32); ``intensity`` (zeros when absent, listed in
``metadata["missing_fields"]``); ``ring`` (integer types); ``t`` or ``time`` (float types are seconds,
integer types nanoseconds, after the sweep start; zeros when absent); ``track`` (labelled logs only);
every other field becomes a float32 ``Sweep.fields`` entry (``name_i`` for a field of count > 1).
Poses come from ``foxglove.FrameTransform``/``FrameTransforms``, ``tf2_msgs/msg/TFMessage``,
``geometry_msgs/msg/TransformStamped`` or ``nav_msgs/msg/Odometry`` on the pose topic, with the latched
transforms of ``/tf_static`` when present: the chain from the root of the cloud frame's transform tree down to
it, static links constant and dynamic ones looked up at each sweep stamp (exact match, else translation lerp
+ rotation slerp between the neighbouring poses; :mod:`lfplatform.data.transform_tree`). ``Scene.frame_id`` is
the cloud's frame. When the point-cloud or pose topic has its default name and is absent, the only topic with
a matching schema (other than the static one) is used instead (a name set to something else must exist).
The sensor comes from the ``lfplatform.sensor`` record, else the ``sensor`` argument. ``Scene.metadata`` is
the stored generator metadata (JSON: tuples come back as lists) plus ``skipped_sweeps``,
``dropped_invalid_points`` and ``missing_fields`` where they apply; the name is the stored one, else the
file stem.

Bad input and what the reader does (every error is a one-line :class:`McapFormatError` naming file and topic):

- raises: missing/truncated/corrupt file (bad magic or footer, chunk CRC, summary CRC, metadata checksum,
  decompression, protobuf/CDR/JSON decode);
  missing point-cloud or pose topic (lists the topics present); wrong schema or encoding on a topic; unknown
  or overflowing point field type/offset, missing x/y/z; NaN/inf coordinates or intensity in a cloud that
  declares itself dense (every foxglove.PointCloud; ROS clouds with ``is_dense``); sweep stamps not strictly
  increasing in log-time order; clouds in different frames; ambiguous or missing transforms for the cloud
  frame; a labelled log with a sweep lacking its annotation or ``track`` field; ``require_labels`` on an
  unlabelled log; no sensor (neither metadata nor argument); no usable sweep at all.
- drops the sweep and records it in ``Scene.metadata["skipped_sweeps"]`` (list of ``{"timestamp",
  "reason"}``): an empty sweep (no valid point), a sweep outside the time span of the poses.
- drops the point and counts it in ``Scene.metadata["dropped_invalid_points"]``: NaN/inf points of a ROS
  cloud with ``is_dense = false`` (the standard "no return" marker of organized clouds).
"""

from __future__ import annotations

import io
import json
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np
import zstandard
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
from google.protobuf.duration_pb2 import Duration
from google.protobuf.message import DecodeError
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_protobuf.schema import register_schema as register_protobuf_schema
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from lfplatform.atomic_files import atomic_open
from lfplatform.data.sensor import SensorSpec
from lfplatform.data.structures import CLASS_NAMES, BoxLabels, Scene, Sweep
from lfplatform.data.transform_tree import chain_poses, poses_to_matrices, quaternion_to_rotation  # noqa: F401 (public here too)
from lfplatform.errors import UserError

FORMAT_VERSION = "1"
LIDAR_FRAME = "lidar"
WORLD_FRAME = "world"
SENSOR_METADATA = "lfplatform.sensor"
GENERATOR_METADATA = "lfplatform.generator"
SCENE_METADATA = "lfplatform.scene"
ANNOTATION_SCHEMA_NAME = "lfplatform.BoxAnnotations"

ANNOTATION_JSON_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": ANNOTATION_SCHEMA_NAME,
    "description": "Ground-truth 3D boxes of one LiDAR sweep, in the sweep's sensor frame; entry i of every "
    "array describes object i.",
    "type": "object",
    "properties": {
        "timestamp_ns": {"type": "integer", "description": "sweep start, nanoseconds"},
        "frame_id": {"type": "string"},
        "boxes": {
            "type": "array",
            "description": "center x, y, z, length, width, height (m), yaw (rad, CCW about +z from +x)",
            "items": {"type": "array", "items": {"type": "number"}, "minItems": 7, "maxItems": 7},
        },
        "class_id": {"type": "array", "items": {"type": "integer"}, "description": "index into class_names"},
        "class_name": {"type": "array", "items": {"type": "string"}},
        "track_id": {"type": "array", "items": {"type": "integer"}},
        "velocity": {
            "type": "array",
            "description": "velocity x, y in m/s in the sensor frame",
            "items": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2},
        },
        "num_points": {"type": "array", "items": {"type": "integer"}},
    },
    "required": ["timestamp_ns", "boxes", "class_id", "track_id", "velocity", "num_points"],
}

_CLASS_RGBA: dict[int, tuple[float, float, float, float]] = {
    1: (0.2, 0.6, 1.0, 0.5),  # vehicle
    2: (1.0, 0.3, 0.3, 0.5),  # pedestrian
    3: (0.3, 1.0, 0.3, 0.5),  # bicycle
}
_OTHER_RGBA = (0.7, 0.7, 0.7, 0.5)

_COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}

# foxglove.PackedElementField.NumericType and sensor_msgs/msg/PointField datatype -> numpy type codes.
_FOXGLOVE_TYPES = {1: "u1", 2: "i1", 3: "u2", 4: "i2", 5: "u4", 6: "i4", 7: "f4", 8: "f8"}
_ROS_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_NUMPY_TO_FOXGLOVE = {np.dtype(f"<{code}"): number for number, code in _FOXGLOVE_TYPES.items()}

_POINT_CLOUD_SCHEMAS = {"foxglove.PointCloud": "protobuf", "sensor_msgs/msg/PointCloud2": "cdr"}
_POSE_SCHEMAS = {
    "foxglove.FrameTransform": "protobuf",
    "foxglove.FrameTransforms": "protobuf",
    "tf2_msgs/msg/TFMessage": "cdr",
    "geometry_msgs/msg/TransformStamped": "cdr",
    "nav_msgs/msg/Odometry": "cdr",
}
_RESERVED_FIELDS = ("x", "y", "z", "intensity", "ring", "t", "time", "track")
_TIME_FIELDS = ("t", "time")

# What the mcap / protobuf / CDR / decompression libraries raise on a damaged file.
_DAMAGE_ERRORS = (
    McapError,
    struct.error,
    EOFError,
    zstandard.ZstdError,
    RuntimeError,  # lz4.frame
    DecodeError,
    UnicodeDecodeError,
    ValueError,  # mcap CRCValidationError, malformed JSON
    KeyError,
    IndexError,
    OverflowError,
    TypeError,  # protobuf descriptor pool on a damaged schema record
    OSError,  # seeks to offsets read from a damaged footer
)
_FOOTER_BYTES = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, summary_crc
_FOOTER_OPCODE = 0x02


class McapFormatError(UserError, ValueError):
    """A log that cannot be read as a Scene; the message is one line naming the file, topic and fix."""


@dataclass(frozen=True)
class McapTopics:
    """Topic names of the four streams of a log."""

    lidar: str = "/lidar"
    poses: str = "/tf"  # transforms, or nav_msgs/Odometry
    annotations: str = "/annotations"
    markers: str = "/markers"
    static_poses: str = "/tf_static"  # latched transforms, read when the log has the topic


# ---------------------------------------------------------------------------------------------------------
# rotations


def rotation_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotation matrices -> (K, 4) unit quaternions x, y, z, w with w >= 0 (Shepperd's method)."""
    m = rotation
    m00, m01, m02 = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
    m10, m11, m12 = m[:, 1, 0], m[:, 1, 1], m[:, 1, 2]
    m20, m21, m22 = m[:, 2, 0], m[:, 2, 1], m[:, 2, 2]
    # 4 w^2, 4 x^2, 4 y^2, 4 z^2; dividing by the largest keeps the result well conditioned.
    squares = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], 1)
    case = np.argmax(squares, axis=1)
    s = 2.0 * np.sqrt(np.maximum(np.take_along_axis(squares, case[:, None], 1)[:, 0], 1e-300))
    candidates = np.stack(
        [
            np.stack([(m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s], 1),
            np.stack([0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s], 1),
            np.stack([(m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s], 1),
            np.stack([(m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s], 1),
        ],
        1,
    )  # (K, 4 cases, 4)
    quaternion = candidates[np.arange(len(m)), case]
    quaternion /= np.linalg.norm(quaternion, axis=1, keepdims=True)
    return np.where(quaternion[:, 3:] < 0, -quaternion, quaternion)


# ---------------------------------------------------------------------------------------------------------
# writer


def _to_ns(seconds: float) -> int:
    return int(round(float(seconds) * 1e9))


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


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
    stamps = [_to_ns(sweep.timestamp) for sweep in scene.sweeps]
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
            if name in _RESERVED_FIELDS:
                reserved = ", ".join(_RESERVED_FIELDS)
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
        PackedElementField(name=name, offset=offset, type=_NUMPY_TO_FOXGLOVE[field_dtype])
        for name, (field_dtype, offset) in dtype.fields.items()
    ]
    return PointCloud(
        timestamp=_stamp(stamp_ns),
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
            timestamp=_stamp(stamp_ns),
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
    half_yaw = 0.5 * boxes[:, 6]
    rgba = [_CLASS_RGBA.get(c, _OTHER_RGBA) for c in np.asarray(labels.class_id).tolist()]
    cubes = [
        CubePrimitive(
            pose=Pose(
                position=Vector3(x=box[0], y=box[1], z=box[2]),
                orientation=Quaternion(x=0.0, y=0.0, z=float(np.sin(h)), w=float(np.cos(h))),
            ),
            size=Vector3(x=box[3], y=box[4], z=box[5]),
            color=Color(r=r, g=g, b=b, a=a),
        )
        for box, h, (r, g, b, a) in zip(boxes.tolist(), half_yaw, rgba)
    ]
    lifetime_ns = _to_ns(lifetime_s)
    entity = SceneEntity(
        timestamp=_stamp(stamp_ns),
        frame_id=LIDAR_FRAME,
        id="ground_truth",
        lifetime=Duration(seconds=lifetime_ns // 1_000_000_000, nanos=lifetime_ns % 1_000_000_000),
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


def _metadata_checksum(sensor_record: dict[str, str], generator_record: dict[str, str],
                       scene_record: dict[str, str]) -> int:
    """CRC32 of our metadata records (MCAP metadata records carry no CRC of their own)."""
    scene_fields = {key: value for key, value in scene_record.items() if key != "checksum"}
    canonical = json.dumps([sensor_record, generator_record, scene_fields], sort_keys=True)
    return zlib.crc32(canonical.encode())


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
    scene_record["checksum"] = json.dumps(_metadata_checksum(sensor_record, generator_record, scene_record))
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


# ---------------------------------------------------------------------------------------------------------
# reader


@dataclass
class _Cloud:
    """One decoded point-cloud message."""

    stamp_ns: int
    log_time_ns: int
    frame_id: str
    table: np.ndarray  # (N,) structured array as laid out in the message
    dense: bool  # False: NaN points are "no return" markers to drop
    origin: np.ndarray | None  # (4, 4) cloud pose in its frame, None for identity


@dataclass
class _Transform:
    stamp_ns: int
    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # x, y, z, w


class _Context:
    """File and topic for error messages."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def error(self, topic: str | None, message: str) -> McapFormatError:
        where = f"{self.path}" if topic is None else f"{self.path} topic {topic}"
        return McapFormatError(f"{where}: {message}")

    def guarded(self, topic: str | None, iterator: Iterable[Any]) -> Iterator[Any]:
        """Iterate, turning the libraries' errors on damaged data into McapFormatError."""
        iterator = iter(iterator)
        while True:
            try:
                item = next(iterator)
            except StopIteration:
                return
            except McapFormatError:
                raise
            except _DAMAGE_ERRORS as exc:
                raise self.damaged(topic, exc) from exc
            yield item

    def damaged(self, topic: str | None, exc: BaseException) -> McapFormatError:
        detail = str(exc).splitlines()[0] if str(exc) else ""
        return self.error(
            topic,
            f"truncated or corrupt MCAP ({type(exc).__name__}{': ' + detail if detail else ''}); "
            "re-copy or re-export the log",
        )


def _stamp_ns(stamp: Any, fallback_ns: int) -> int:
    """Nanoseconds of a protobuf Timestamp or ROS builtin_interfaces/Time, else ``fallback_ns`` when zero."""
    if hasattr(stamp, "nanos"):
        ns = stamp.seconds * 1_000_000_000 + stamp.nanos
    else:
        ns = stamp.sec * 1_000_000_000 + stamp.nanosec
    return int(ns) if ns else int(fallback_ns)


def _structured_dtype(ctx: _Context, topic: str, fields: list[tuple[str, int, str, int]], stride: int,
                      byte_order: str) -> np.dtype:
    """fields: (name, offset, numpy type code, count) -> structured dtype of itemsize ``stride``."""
    names, formats, offsets = [], [], []
    for name, offset, code, count in fields:
        if count == 0:
            continue
        if name in names:
            raise ctx.error(topic, f"point field '{name}' is listed twice; fix the publisher's field table")
        field_dtype = np.dtype(byte_order + code)
        if offset < 0 or offset + field_dtype.itemsize * count > stride:
            raise ctx.error(
                topic,
                f"point field '{name}' (offset {offset}, {field_dtype.itemsize * count} bytes) does not fit in the "
                f"{stride}-byte point stride; the message's field table is inconsistent",
            )
        names.append(name)
        formats.append(field_dtype if count == 1 else (field_dtype, (count,)))
        offsets.append(offset)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": stride})


def _decode_foxglove_cloud(ctx: _Context, topic: str, message: Any, log_time: int) -> _Cloud:
    fields = []
    for field in message.fields:
        code = _FOXGLOVE_TYPES.get(field.type)
        if code is None:
            raise ctx.error(
                topic,
                f"point field '{field.name}' has unknown numeric type {field.type}; "
                "valid foxglove.PackedElementField types are 1 (UINT8) .. 8 (FLOAT64)",
            )
        fields.append((field.name, field.offset, code, 1))
    stride = message.point_stride
    data = message.data
    if stride <= 0 or len(data) % stride:
        raise ctx.error(topic, f"{len(data)} data bytes are not a whole number of {stride}-byte points")
    table = np.frombuffer(data, dtype=_structured_dtype(ctx, topic, fields, stride, "<"), count=len(data) // stride)
    origin = None
    if message.HasField("pose"):
        position, orientation = message.pose.position, message.pose.orientation
        translation = np.array([[position.x, position.y, position.z]])
        quaternion = np.array([[orientation.x, orientation.y, orientation.z, orientation.w]])
        identity = not translation.any() and np.array_equal(quaternion, [[0.0, 0.0, 0.0, 1.0]])
        if not identity:
            if not np.linalg.norm(quaternion) > 0:
                raise ctx.error(topic, "point cloud pose has a zero quaternion; set orientation w=1 for identity")
            origin = poses_to_matrices(translation, quaternion)[0]
    return _Cloud(_stamp_ns(message.timestamp, log_time), log_time, message.frame_id, table, True, origin)


def _decode_ros_cloud(ctx: _Context, topic: str, message: Any, log_time: int) -> _Cloud:
    fields = []
    for field in message.fields:
        code = _ROS_TYPES.get(field.datatype)
        if code is None:
            raise ctx.error(
                topic,
                f"point field '{field.name}' has unknown datatype {field.datatype}; "
                "valid sensor_msgs/PointField datatypes are 1 (INT8) .. 8 (FLOAT64)",
            )
        fields.append((field.name, field.offset, code, field.count))
    stride, height, width, row_step = message.point_step, message.height, message.width, message.row_step
    data = bytes(message.data)
    if stride <= 0 or row_step < width * stride or len(data) < row_step * height:
        raise ctx.error(
            topic,
            f"PointCloud2 of {height}x{width} points, point_step {stride}, row_step {row_step} needs "
            f"{row_step * height} data bytes (row_step >= width * point_step), got {len(data)}",
        )
    if row_step != width * stride:
        rows = np.frombuffer(data, dtype=np.uint8, count=row_step * height).reshape(height, row_step)
        data = rows[:, : width * stride].tobytes()
    dtype = _structured_dtype(ctx, topic, fields, stride, ">" if message.is_bigendian else "<")
    table = np.frombuffer(data, dtype=dtype, count=height * width)
    stamp = _stamp_ns(message.header.stamp, log_time)
    return _Cloud(stamp, log_time, message.header.frame_id, table, bool(message.is_dense), None)


def _decode_transforms(schema_name: str, message: Any, log_time: int) -> list[_Transform]:
    """Transforms of one foxglove.FrameTransform(s), tf2_msgs/TFMessage, geometry_msgs/TransformStamped or
    nav_msgs/Odometry (its pose: header frame -> child frame)."""
    batched = schema_name in ("foxglove.FrameTransforms", "tf2_msgs/msg/TFMessage")
    items = list(message.transforms) if batched else [message]
    transforms = []
    for item in items:
        if schema_name == "nav_msgs/msg/Odometry":
            position, rotation = item.pose.pose.position, item.pose.pose.orientation
            transforms.append(_Transform(
                _stamp_ns(item.header.stamp, log_time), item.header.frame_id, item.child_frame_id,
                (position.x, position.y, position.z), (rotation.x, rotation.y, rotation.z, rotation.w),
            ))
            continue
        if hasattr(item, "parent_frame_id"):  # foxglove
            translation, rotation = item.translation, item.rotation
            stamp = _stamp_ns(item.timestamp, log_time)
            parent = item.parent_frame_id
            quaternion = (rotation.x, rotation.y, rotation.z, rotation.w) if item.HasField("rotation") else (0, 0, 0, 1)
        else:  # geometry_msgs/TransformStamped
            translation, rotation = item.transform.translation, item.transform.rotation
            stamp = _stamp_ns(item.header.stamp, log_time)
            parent = item.header.frame_id
            quaternion = (rotation.x, rotation.y, rotation.z, rotation.w)
        transforms.append(
            _Transform(stamp, parent, item.child_frame_id, (translation.x, translation.y, translation.z), quaternion)
        )
    return transforms


class _Log:
    """Channels, schemas, metadata records and per-topic message passes over one open MCAP file.

    Uses the summary section's indexes when it lists the channels and chunks (every standard writer), else
    scans the file linearly, one pass per topic.
    """

    def __init__(self, ctx: _Context, stream: io.BufferedReader) -> None:
        self.ctx = ctx
        self.stream = stream
        self.factories = [ProtobufDecoderFactory(), Ros2DecoderFactory()]
        self.decoders: dict[int, Callable[[bytes], Any]] = {}
        try:
            self.indexed = SeekingReader(stream, validate_crcs=True)
            _check_summary_crc(ctx, stream)
            summary = self.indexed.get_summary()
            self.linear = summary is None or not summary.channels or not summary.chunk_indexes
            if self.linear:
                self.channels, self.schemas, self.metadata = self._scan()
            else:
                self.channels, self.schemas = summary.channels, summary.schemas
                declared = summary.statistics.metadata_count if summary.statistics is not None else 0
                if summary.metadata_indexes or not declared:
                    self.metadata = list(self.indexed.iter_metadata())
                else:
                    self.metadata = self._scan()[2]
        except McapFormatError:
            raise
        except _DAMAGE_ERRORS as exc:
            raise ctx.damaged(None, exc) from exc

    def _scan(self) -> tuple[dict[int, Channel], dict[int, Schema], list[Metadata]]:
        self.stream.seek(0)
        channels, schemas, metadata = {}, {}, []
        for record in StreamReader(self.stream, validate_crcs=True).records:
            if isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Metadata):
                metadata.append(record)
        return channels, schemas, metadata

    def topic_table(self) -> dict[str, tuple[str, str]]:
        """topic -> (schema name, message encoding)."""
        return {
            ch.topic: (self.schemas[ch.schema_id].name if ch.schema_id in self.schemas else "", ch.message_encoding)
            for ch in self.channels.values()
        }

    def messages(self, topic: str, decode: bool) -> Iterator[tuple[Schema | None, Message, Any]]:
        """(schema, message record, decoded message or None) of ``topic``, in file or index order."""
        if self.linear:
            self.stream.seek(0)
            reader = NonSeekingReader(self.stream, validate_crcs=True)
            source = reader.iter_messages(topics=[topic], log_time_order=False)
        else:
            source = self.indexed.iter_messages(topics=[topic])
        for schema, channel, message in self.ctx.guarded(topic, source):
            yield schema, message, self._decode(topic, schema, channel, message.data) if decode else None

    def _decode(self, topic: str, schema: Schema | None, channel: Channel, data: bytes) -> Any:
        try:
            decoder = self.decoders.get(channel.id)
            if decoder is None:
                decoder = next(
                    (found for factory in self.factories
                     if (found := factory.decoder_for(channel.message_encoding, schema)) is not None),
                    None,
                )
                if decoder is None:
                    raise self.ctx.error(topic, f"no decoder for '{channel.message_encoding}' messages of this schema")
                self.decoders[channel.id] = decoder
            return decoder(data)
        except McapFormatError:
            raise
        except _DAMAGE_ERRORS as exc:
            raise self.ctx.damaged(topic, exc) from exc


def _resolve_topic(ctx: _Context, table: dict[str, tuple[str, str]], wanted: str, accepted: dict[str, str],
                   role: str, field_name: str, *, explicit: bool, exclude: tuple[str, ...] = ()) -> str:
    """The topic to read for ``role``: ``wanted`` or, when not explicit, the only topic of an accepted schema
    (other than ``exclude``)."""
    if wanted not in table and not explicit:
        candidates = sorted(topic for topic, (schema, _) in table.items() if schema in accepted and topic not in exclude)
        if len(candidates) == 1:
            wanted = candidates[0]
    if wanted not in table:
        present = ", ".join(f"{t} ({s or 'no schema'})" for t, (s, _) in sorted(table.items())) or "none"
        raise ctx.error(
            wanted,
            f"no {role} topic; topics in the file: {present}; pass topics=McapTopics({field_name}=...)",
        )
    schema, encoding = table[wanted]
    if accepted.get(schema) != encoding:
        raise ctx.error(
            wanted,
            f"{role} topic has schema '{schema}' with '{encoding}' encoding; expected one of "
            + ", ".join(f"{s} ({e})" for s, e in accepted.items()),
        )
    return wanted


def _read_metadata(ctx: _Context, records: list[Metadata]) -> dict[str, dict[str, Any]]:
    """Our metadata records, JSON-decoded and checked against the checksum of ``lfplatform.scene``."""
    raw = {
        record.name: dict(record.metadata)
        for record in records
        if record.name in (SENSOR_METADATA, GENERATOR_METADATA, SCENE_METADATA)
    }
    if "checksum" in raw.get(SCENE_METADATA, {}):
        expected = _metadata_checksum(
            raw.get(SENSOR_METADATA, {}), raw.get(GENERATOR_METADATA, {}), raw[SCENE_METADATA]
        )
        if raw[SCENE_METADATA]["checksum"] != json.dumps(expected):
            raise ctx.error(
                None, "lfplatform metadata records fail their checksum; the file is corrupt, re-copy or re-export it"
            )
    try:
        return {name: {key: json.loads(value) for key, value in record.items()} for name, record in raw.items()}
    except json.JSONDecodeError as exc:
        raise ctx.error(None, f"lfplatform metadata is not JSON-encoded ({exc}); the file is corrupt") from exc


def _check_summary_crc(ctx: _Context, stream: io.BufferedReader) -> None:
    """Verify the footer's CRC of the summary section (schemas, channels, chunk indexes), when it has one."""
    size = stream.seek(0, io.SEEK_END)
    if size < _FOOTER_BYTES + 2 * 8:
        raise ctx.error(None, f"truncated or corrupt MCAP (only {size} bytes); re-copy or re-export the log")
    stream.seek(size - 8 - _FOOTER_BYTES)
    footer = stream.read(_FOOTER_BYTES)
    opcode, _, summary_start, _, summary_crc = struct.unpack("<BQQQI", footer)
    if opcode != _FOOTER_OPCODE:
        raise ctx.error(None, "truncated or corrupt MCAP (no footer record at the end); re-copy or re-export the log")
    if summary_start == 0 or summary_crc == 0:
        return
    if summary_start > size - 8 - _FOOTER_BYTES:
        raise ctx.error(None, "truncated or corrupt MCAP (footer points past the end); re-copy or re-export the log")
    stream.seek(summary_start)
    covered = stream.read(size - 8 - 4 - summary_start)  # summary section + footer up to its CRC field
    if zlib.crc32(covered) != summary_crc:
        raise ctx.error(None, "truncated or corrupt MCAP (summary CRC mismatch); re-copy or re-export the log")


def _sweep_arrays(ctx: _Context, topic: str, cloud: _Cloud, labelled: bool) -> tuple[dict[str, Any], int, list[str]]:
    """Map a decoded cloud onto Sweep arrays. Returns (arrays, dropped invalid points, missing field names)."""
    table = cloud.table
    names = table.dtype.names or ()
    missing_xyz = [axis for axis in ("x", "y", "z") if axis not in names]
    if missing_xyz:
        raise ctx.error(topic, f"point cloud has no {'/'.join(missing_xyz)} field (fields: {', '.join(names)})")
    for name in ("x", "y", "z", "intensity", "ring", "t", "time", "track"):
        if name in names and table.dtype.fields[name][0].shape:
            count = table.dtype.fields[name][0].shape[0]
            raise ctx.error(topic, f"point field '{name}' must have count 1, got {count}")
    xyz = np.stack([table["x"], table["y"], table["z"]], axis=1).astype(np.float64)
    if cloud.origin is not None:
        xyz = xyz @ cloud.origin[:3, :3].T + cloud.origin[:3, 3]
    missing = []
    if "intensity" in names:
        intensity = table["intensity"].astype(np.float32)
    else:
        intensity = np.zeros(len(table), dtype=np.float32)
        missing.append("intensity")
    points = np.concatenate([xyz.astype(np.float32), intensity[:, None]], axis=1)
    valid = np.isfinite(points).all(axis=1)
    stamp_s = cloud.stamp_ns / 1e9
    if not cloud.dense:
        keep = valid
    elif not valid.all():
        raise ctx.error(
            topic,
            f"sweep at {stamp_s:.9f} s has {int((~valid).sum())} NaN/inf points in a cloud that declares itself dense; "
            "mark the cloud is_dense=false or remove invalid returns at the source",
        )
    else:
        keep = slice(None)
    ring = None
    if "ring" in names:
        ring_type = table.dtype.fields["ring"][0]
        if ring_type.kind not in "iu":
            raise ctx.error(topic, f"point field 'ring' has type {ring_type}; expected an integer beam index")
        ring_values = table["ring"][keep].astype(np.int64)
        if len(ring_values) and (ring_values.min() < 0 or ring_values.max() > np.iinfo(np.int16).max):
            raise ctx.error(topic, f"sweep at {stamp_s:.9f} s has ring indices outside [0, 32767]")
        ring = ring_values.astype(np.int16)
    time_name = next((name for name in _TIME_FIELDS if name in names), None)
    if time_name is None:
        time = np.zeros(len(table), dtype=np.float32)[keep]
        missing.append("t")
    elif table.dtype.fields[time_name][0].kind == "f":
        time = table[time_name][keep].astype(np.float32)
    else:
        time = (table[time_name][keep].astype(np.float64) * 1e-9).astype(np.float32)
    extra: dict[str, np.ndarray] = {}
    for name in names:
        if name in _RESERVED_FIELDS:
            continue
        values = table[name][keep]
        if values.ndim == 1:
            extra[name] = values.astype(np.float32)
        else:
            for k in range(values.shape[1]):
                extra[f"{name}_{k}"] = values[:, k].astype(np.float32)
    point_track = None
    if labelled:
        if "track" not in names:
            raise ctx.error(topic, f"labelled log but the sweep at {stamp_s:.9f} s has no 'track' point field")
        point_track = table["track"][keep].astype(np.int64)
    arrays = {
        "points": np.ascontiguousarray(points[keep]),
        "ring": ring,
        "time": time,
        "fields": extra,
        "point_track": point_track,
    }
    return arrays, int((~valid).sum()) if not cloud.dense else 0, missing


def _parse_annotation(ctx: _Context, topic: str, payload: bytes, log_time: int) -> tuple[int, dict[str, np.ndarray]]:
    try:
        message = json.loads(payload)
        m = len(message["track_id"])
        arrays = {
            "boxes": np.asarray(message["boxes"], dtype=np.float32).reshape(m, 7),
            "class_id": np.asarray(message["class_id"], dtype=np.int64).reshape(m),
            "track_id": np.asarray(message["track_id"], dtype=np.int64).reshape(m),
            "velocity": np.asarray(message["velocity"], dtype=np.float32).reshape(m, 2),
            "num_points": np.asarray(message["num_points"], dtype=np.int64).reshape(m),
        }
        stamp = int(message.get("timestamp_ns") or log_time)
        if m and (arrays["class_id"].min() < 0 or arrays["class_id"].max() >= len(CLASS_NAMES)):
            raise ValueError(f"class ids must be in [0, {len(CLASS_NAMES) - 1}]")
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as exc:
        raise ctx.error(
            topic,
            f"annotation at log time {log_time} ns does not follow {ANNOTATION_SCHEMA_NAME} "
            f"({type(exc).__name__}: {exc})",
        ) from exc
    return stamp, arrays


def read_scene(path: str | os.PathLike, *, topics: McapTopics | None = None, sensor: SensorSpec | None = None,
               require_labels: bool = False) -> Scene:
    """Read one MCAP log as a Scene (see the module docstring for formats, field mapping and errors).

    Args:
        path: an .mcap file.
        topics: topic names (None: :class:`McapTopics` defaults). A lidar/poses topic left at its default name
            falls back to the only topic with a point-cloud / transform schema when that name is absent.
        sensor: the SensorSpec when the file has no ``lfplatform.sensor`` metadata (the metadata wins).
        require_labels: raise unless the log has annotations.

    Returns:
        The Scene; ``labels`` is None for an unlabelled log.
    """
    path = Path(path)
    ctx = _Context(path)
    if not path.is_file():
        raise ctx.error(None, "no such file; check the path")
    topics = topics or McapTopics()
    defaults = McapTopics()
    with open(path, "rb") as stream:
        log = _Log(ctx, stream)
        table = log.topic_table()
        metadata = _read_metadata(ctx, log.metadata)

        if SENSOR_METADATA in metadata:
            try:
                sensor = SensorSpec.from_dict(metadata[SENSOR_METADATA])
            except (TypeError, ValueError) as exc:
                raise ctx.error(None, f"metadata '{SENSOR_METADATA}' is not a valid SensorSpec ({exc})") from exc
        elif sensor is None:
            raise ctx.error(
                None, f"no '{SENSOR_METADATA}' metadata record; pass sensor=SensorSpec.preset(...) to read_scene"
            )

        lidar_topic = _resolve_topic(ctx, table, topics.lidar, _POINT_CLOUD_SCHEMAS, "point-cloud", "lidar",
                                     explicit=topics.lidar != defaults.lidar)
        pose_topic = _resolve_topic(ctx, table, topics.poses, _POSE_SCHEMAS, "pose", "poses",
                                    explicit=topics.poses != defaults.poses, exclude=(topics.static_poses,))
        static_topic = None
        if topics.static_poses in table and topics.static_poses != pose_topic:
            static_schemas = {k: v for k, v in _POSE_SCHEMAS.items() if k != "nav_msgs/msg/Odometry"}
            static_topic = _resolve_topic(ctx, table, topics.static_poses, static_schemas, "static transform",
                                          "static_poses", explicit=True)
        labelled = topics.annotations in table
        if labelled:
            _resolve_topic(ctx, table, topics.annotations, {ANNOTATION_SCHEMA_NAME: "json"}, "annotation",
                           "annotations", explicit=True)
        elif require_labels:
            raise ctx.error(
                topics.annotations,
                "no annotation topic, so the log is unlabelled; read it with require_labels=False or pass "
                "topics=McapTopics(annotations=...)",
            )

        decode_cloud: Callable[..., _Cloud] = (
            _decode_foxglove_cloud if table[lidar_topic][0] == "foxglove.PointCloud" else _decode_ros_cloud
        )
        clouds = [
            decode_cloud(ctx, lidar_topic, decoded, message.log_time)
            for _, message, decoded in log.messages(lidar_topic, decode=True)
        ]
        transforms, static = (
            [
                transform
                for schema, message, decoded in log.messages(topic, decode=True)
                for transform in _decode_transforms(schema.name, decoded, message.log_time)
            ]
            if topic is not None else []
            for topic in (pose_topic, static_topic)
        )
        annotations: dict[int, dict[str, np.ndarray]] = {}
        if labelled:
            for _, message, _ in log.messages(topics.annotations, decode=False):
                stamp, arrays = _parse_annotation(ctx, topics.annotations, message.data, message.log_time)
                if stamp in annotations:
                    raise ctx.error(
                        topics.annotations, f"two annotations for the sweep at {stamp} ns; keep one per sweep"
                    )
                annotations[stamp] = arrays

    return _assemble(ctx, path, lidar_topic, pose_topic, topics.annotations, clouds, transforms, static, annotations,
                     labelled, sensor, metadata)


def _assemble(ctx: _Context, path: Path, lidar_topic: str, pose_topic: str, annotation_topic: str,
              clouds: list[_Cloud], transforms: list[_Transform], static: list[_Transform],
              annotations: dict[int, dict[str, np.ndarray]], labelled: bool, sensor: SensorSpec,
              metadata: dict[str, dict[str, Any]]) -> Scene:
    if not clouds:
        raise ctx.error(lidar_topic, "point-cloud topic has no messages")
    clouds = sorted(clouds, key=lambda cloud: cloud.log_time_ns)
    stamps = np.array([cloud.stamp_ns for cloud in clouds], dtype=np.int64)
    backwards = np.nonzero(np.diff(stamps) <= 0)[0]
    if len(backwards):
        i = int(backwards[0])
        raise ctx.error(
            lidar_topic,
            f"sweep timestamps out of order: message {i + 1} is stamped {stamps[i + 1]} ns, not after {stamps[i]} ns; "
            "fix the header stamps or re-record the log",
        )
    frames = sorted({cloud.frame_id for cloud in clouds})
    if len(frames) > 1:
        raise ctx.error(lidar_topic, f"point clouds in several frames ({', '.join(frames)}); split the log per sensor")
    located = chain_poses(lambda message: ctx.error(pose_topic, message), transforms, static, frames[0], stamps)
    poses, has_pose = located.poses, located.found
    pose_span = (located.span_ns[0] / 1e9, located.span_ns[1] / 1e9) if located.span_ns else None

    sweeps: list[Sweep] = []
    labels: list[BoxLabels] = []
    skipped: list[dict[str, Any]] = []
    dropped_points = 0
    missing_fields: set[str] = set()
    for cloud, pose, posed in zip(clouds, poses, has_pose):
        stamp_s = cloud.stamp_ns / 1e9
        arrays, dropped, missing = _sweep_arrays(ctx, lidar_topic, cloud, labelled)
        dropped_points += dropped
        if len(arrays["points"]) == 0:
            skipped.append({"timestamp": stamp_s, "reason": "empty sweep (no valid point)"})
            continue
        if not posed:
            reason = f"no pose: poses span {pose_span[0]:.9f}..{pose_span[1]:.9f} s"
            skipped.append({"timestamp": stamp_s, "reason": reason})
            continue
        missing_fields.update(missing)
        if labelled:
            if cloud.stamp_ns not in annotations:
                raise ctx.error(
                    annotation_topic,
                    f"no annotation for the sweep at {stamp_s:.9f} s; a labelled log needs one per sweep "
                    "(empty arrays for no objects)",
                )
            boxes = annotations[cloud.stamp_ns]
            labels.append(BoxLabels(point_track=arrays["point_track"], **boxes))
        sweeps.append(
            Sweep(points=arrays["points"], ring=arrays["ring"], time=arrays["time"], timestamp=stamp_s,
                  sensor_to_world=pose, fields=arrays["fields"])
        )
    if not sweeps:
        reasons = sorted({entry["reason"] for entry in skipped})
        raise ctx.error(lidar_topic, f"no usable sweep: all {len(skipped)} were skipped ({'; '.join(reasons)})")

    scene_metadata = dict(metadata.get(GENERATOR_METADATA, {}))
    if skipped:
        scene_metadata["skipped_sweeps"] = list(scene_metadata.get("skipped_sweeps", [])) + skipped
    if dropped_points:
        scene_metadata["dropped_invalid_points"] = dropped_points
    if missing_fields:
        scene_metadata["missing_fields"] = sorted(missing_fields)
    name = metadata.get(SCENE_METADATA, {}).get("name", path.stem)
    return Scene(name=str(name), sensor=sensor, sweeps=sweeps, labels=labels if labelled else None,
                 metadata=scene_metadata, frame_id=frames[0])
