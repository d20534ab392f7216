"""What an lfplatform MCAP log holds: topic names, frames, metadata record names, the annotation schema, the
point-field type codes of the two point-cloud schemas read, and the error every reader and writer raises."""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import zstandard
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError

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


# foxglove.PackedElementField.NumericType and sensor_msgs/msg/PointField datatype -> numpy type codes.
FOXGLOVE_TYPES = {1: "u1", 2: "i1", 3: "u2", 4: "i2", 5: "u4", 6: "i4", 7: "f4", 8: "f8"}
ROS_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
NUMPY_TO_FOXGLOVE = {np.dtype(f"<{code}"): number for number, code in FOXGLOVE_TYPES.items()}

POINT_CLOUD_SCHEMAS = {"foxglove.PointCloud": "protobuf", "sensor_msgs/msg/PointCloud2": "cdr"}
POSE_SCHEMAS = {
    "foxglove.FrameTransform": "protobuf",
    "foxglove.FrameTransforms": "protobuf",
    "tf2_msgs/msg/TFMessage": "cdr",
    "geometry_msgs/msg/TransformStamped": "cdr",
    "nav_msgs/msg/Odometry": "cdr",
}
RESERVED_FIELDS = ("x", "y", "z", "intensity", "ring", "t", "time", "track")
TIME_FIELDS = ("t", "time")

# What the mcap / protobuf / CDR / decompression libraries raise on a damaged file.
DAMAGE_ERRORS = (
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


class McapFormatError(UserError, ValueError):
    """A log that cannot be read as a Scene; the message is one line naming the file, topic and fix."""


@dataclass(frozen=True)
class McapTopics:
    """Topic names of the streams of a log."""

    lidar: str = "/lidar"
    poses: str = "/tf"  # transforms, or nav_msgs/Odometry
    annotations: str = "/annotations"
    markers: str = "/markers"
    static_poses: str = "/tf_static"  # latched transforms, read when the log has the topic


def metadata_checksum(sensor_record: dict[str, str], generator_record: dict[str, str],
                       scene_record: dict[str, str]) -> int:
    """CRC32 of our metadata records (MCAP metadata records carry no CRC of their own)."""
    scene_fields = {key: value for key, value in scene_record.items() if key != "checksum"}
    canonical = json.dumps([sensor_record, generator_record, scene_fields], sort_keys=True)
    return zlib.crc32(canonical.encode())
