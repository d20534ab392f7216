"""Foxglove message helpers shared by the scene logs (:mod:`lfplatform.data.mcap`) and the prediction logs
(:mod:`lfplatform.evaluation.prediction_log`): stamps in integer nanoseconds, durations, yaw orientations."""

from __future__ import annotations

import math

from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from google.protobuf.duration_pb2 import Duration
from google.protobuf.timestamp_pb2 import Timestamp


def to_ns(seconds: float) -> int:
    """Seconds -> integer nanoseconds (rounded to the nearest)."""
    return int(round(float(seconds) * 1e9))


def timestamp(ns: int) -> Timestamp:
    """A protobuf Timestamp of ``ns`` nanoseconds (>= 0)."""
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def duration(ns: int) -> Duration:
    """A protobuf Duration of ``ns`` nanoseconds (>= 0)."""
    return Duration(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def yaw_quaternion(yaw: float) -> Quaternion:
    """The orientation of a rotation by ``yaw`` radians about +z."""
    return Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * yaw), w=math.cos(0.5 * yaw))
