"""Decoding the point-cloud and transform messages of an MCAP log: ``foxglove.PointCloud`` and ROS 2
``sensor_msgs/msg/PointCloud2`` through their own field tables into numpy structured arrays, and
``foxglove.FrameTransform(s)``, ``tf2_msgs/msg/TFMessage``, ``geometry_msgs/msg/TransformStamped`` and
``nav_msgs/msg/Odometry``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from lfplatform.data.mcap.format import DAMAGE_ERRORS, FOXGLOVE_TYPES, ROS_TYPES, McapFormatError
from lfplatform.geometry.rotations import pose_matrices


@dataclass
class Cloud:
    """One decoded point-cloud message."""

    stamp_ns: int
    log_time_ns: int
    frame_id: str
    table: np.ndarray  # (N,) structured array as laid out in the message
    dense: bool  # False: NaN points are "no return" markers to drop
    origin: np.ndarray | None  # (4, 4) cloud pose in its frame, None for identity


@dataclass
class Transform:
    stamp_ns: int
    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # x, y, z, w


class ReadContext:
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
            except DAMAGE_ERRORS as exc:
                raise self.damaged(topic, exc) from exc
            yield item

    def damaged(self, topic: str | None, exc: BaseException) -> McapFormatError:
        detail = str(exc).splitlines()[0] if str(exc) else ""
        return self.error(
            topic,
            f"truncated or corrupt MCAP ({type(exc).__name__}{': ' + detail if detail else ''}); "
            "re-copy or re-export the log",
        )


def stamp_ns(stamp: Any, fallback_ns: int) -> int:
    """Nanoseconds of a protobuf Timestamp or ROS builtin_interfaces/Time, else ``fallback_ns`` when zero."""
    if hasattr(stamp, "nanos"):
        ns = stamp.seconds * 1_000_000_000 + stamp.nanos
    else:
        ns = stamp.sec * 1_000_000_000 + stamp.nanosec
    return int(ns) if ns else int(fallback_ns)


def structured_dtype(ctx: ReadContext, topic: str, fields: list[tuple[str, int, str, int]], stride: int,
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


def decode_foxglove_cloud(ctx: ReadContext, topic: str, message: Any, log_time: int) -> Cloud:
    fields = []
    for field in message.fields:
        code = FOXGLOVE_TYPES.get(field.type)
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
    table = np.frombuffer(data, dtype=structured_dtype(ctx, topic, fields, stride, "<"), count=len(data) // stride)
    origin = None
    if message.HasField("pose"):
        position, orientation = message.pose.position, message.pose.orientation
        translation = np.array([[position.x, position.y, position.z]])
        quaternion = np.array([[orientation.x, orientation.y, orientation.z, orientation.w]])
        identity = not translation.any() and np.array_equal(quaternion, [[0.0, 0.0, 0.0, 1.0]])
        if not identity:
            if not np.linalg.norm(quaternion) > 0:
                raise ctx.error(topic, "point cloud pose has a zero quaternion; set orientation w=1 for identity")
            origin = pose_matrices(translation, quaternion)[0]
    return Cloud(stamp_ns(message.timestamp, log_time), log_time, message.frame_id, table, True, origin)


def decode_ros_cloud(ctx: ReadContext, topic: str, message: Any, log_time: int) -> Cloud:
    fields = []
    for field in message.fields:
        code = ROS_TYPES.get(field.datatype)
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
    dtype = structured_dtype(ctx, topic, fields, stride, ">" if message.is_bigendian else "<")
    table = np.frombuffer(data, dtype=dtype, count=height * width)
    stamp = stamp_ns(message.header.stamp, log_time)
    return Cloud(stamp, log_time, message.header.frame_id, table, bool(message.is_dense), None)


def decode_transforms(schema_name: str, message: Any, log_time: int) -> list[Transform]:
    """Transforms of one foxglove.FrameTransform(s), tf2_msgs/TFMessage, geometry_msgs/TransformStamped or
    nav_msgs/Odometry (its pose: header frame -> child frame)."""
    batched = schema_name in ("foxglove.FrameTransforms", "tf2_msgs/msg/TFMessage")
    items = list(message.transforms) if batched else [message]
    transforms = []
    for item in items:
        if schema_name == "nav_msgs/msg/Odometry":
            position, rotation = item.pose.pose.position, item.pose.pose.orientation
            transforms.append(Transform(
                stamp_ns(item.header.stamp, log_time), item.header.frame_id, item.child_frame_id,
                (position.x, position.y, position.z), (rotation.x, rotation.y, rotation.z, rotation.w),
            ))
            continue
        if hasattr(item, "parent_frame_id"):  # foxglove
            translation, rotation = item.translation, item.rotation
            stamp = stamp_ns(item.timestamp, log_time)
            parent = item.parent_frame_id
            quaternion = (rotation.x, rotation.y, rotation.z, rotation.w) if item.HasField("rotation") else (0, 0, 0, 1)
        else:  # geometry_msgs/TransformStamped
            translation, rotation = item.transform.translation, item.transform.rotation
            stamp = stamp_ns(item.header.stamp, log_time)
            parent = item.header.frame_id
            quaternion = (rotation.x, rotation.y, rotation.z, rotation.w)
        transforms.append(
            Transform(stamp, parent, item.child_frame_id, (translation.x, translation.y, translation.z), quaternion)
        )
    return transforms
