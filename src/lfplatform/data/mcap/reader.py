"""Reading an MCAP log as a Scene: :func:`read_scene` (what it accepts and refuses is in
:mod:`lfplatform.data.mcap`)."""

from __future__ import annotations

import io
import json
import os
import struct
import zlib
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from lfplatform.data.mcap.clouds import (
    Cloud,
    ReadContext,
    Transform,
    decode_foxglove_cloud,
    decode_ros_cloud,
    decode_transforms,
)
from lfplatform.data.mcap.format import (
    ANNOTATION_SCHEMA_NAME,
    DAMAGE_ERRORS,
    GENERATOR_METADATA,
    POINT_CLOUD_SCHEMAS,
    POSE_SCHEMAS,
    RESERVED_FIELDS,
    SCENE_METADATA,
    SENSOR_METADATA,
    TIME_FIELDS,
    McapFormatError,
    McapTopics,
    metadata_checksum,
)
from lfplatform.data.sensor import SensorSpec
from lfplatform.data.structures import CLASS_NAMES, BoxLabels, Scene, Sweep
from lfplatform.data.transform_tree import chain_poses

_FOOTER_BYTES = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, summary_crc
_FOOTER_OPCODE = 0x02


class _Log:
    """Channels, schemas, metadata records and per-topic message passes over one open MCAP file.

    Uses the summary section's indexes when it lists the channels and chunks (every standard writer), else
    scans the file linearly, one pass per topic.
    """

    def __init__(self, ctx: ReadContext, stream: io.BufferedReader) -> None:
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
        except DAMAGE_ERRORS as exc:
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
        except DAMAGE_ERRORS as exc:
            raise self.ctx.damaged(topic, exc) from exc


def _resolve_topic(ctx: ReadContext, table: dict[str, tuple[str, str]], wanted: str, accepted: dict[str, str],
                   role: str, field_name: str, *, explicit: bool, exclude: tuple[str, ...] = ()) -> str:
    """The topic to read for ``role``: ``wanted`` or, when not explicit, the only topic of an accepted schema
    (other than ``exclude``)."""
    if wanted not in table and not explicit:
        candidates = sorted(
            topic for topic, (schema, _) in table.items() if schema in accepted and topic not in exclude
        )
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


def _read_metadata(ctx: ReadContext, records: list[Metadata]) -> dict[str, dict[str, Any]]:
    """Our metadata records, JSON-decoded and checked against the checksum of ``lfplatform.scene``."""
    raw = {
        record.name: dict(record.metadata)
        for record in records
        if record.name in (SENSOR_METADATA, GENERATOR_METADATA, SCENE_METADATA)
    }
    if "checksum" in raw.get(SCENE_METADATA, {}):
        expected = metadata_checksum(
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


def _check_summary_crc(ctx: ReadContext, stream: io.BufferedReader) -> None:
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


def _sweep_arrays(ctx: ReadContext, topic: str, cloud: Cloud, labelled: bool) -> tuple[dict[str, Any], int, list[str]]:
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
    time_name = next((name for name in TIME_FIELDS if name in names), None)
    if time_name is None:
        time = np.zeros(len(table), dtype=np.float32)[keep]
        missing.append("t")
    elif table.dtype.fields[time_name][0].kind == "f":
        time = table[time_name][keep].astype(np.float32)
    else:
        time = (table[time_name][keep].astype(np.float64) * 1e-9).astype(np.float32)
    extra: dict[str, np.ndarray] = {}
    for name in names:
        if name in RESERVED_FIELDS:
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


def _parse_annotation(ctx: ReadContext, topic: str, payload: bytes, log_time: int) -> tuple[int, dict[str, np.ndarray]]:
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
            falls back to the only topic with a point-cloud / pose schema (other than ``static_poses``) when
            that name is absent; ``static_poses`` is read when the log has it.
        sensor: the SensorSpec when the file has no ``lfplatform.sensor`` metadata (the metadata wins).
        require_labels: raise unless the log has annotations.

    Returns:
        The Scene; ``labels`` is None for an unlabelled log.
    """
    path = Path(path)
    ctx = ReadContext(path)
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

        lidar_topic = _resolve_topic(ctx, table, topics.lidar, POINT_CLOUD_SCHEMAS, "point-cloud", "lidar",
                                     explicit=topics.lidar != defaults.lidar)
        pose_topic = _resolve_topic(ctx, table, topics.poses, POSE_SCHEMAS, "pose", "poses",
                                    explicit=topics.poses != defaults.poses, exclude=(topics.static_poses,))
        static_topic = None
        if topics.static_poses in table and topics.static_poses != pose_topic:
            static_schemas = {k: v for k, v in POSE_SCHEMAS.items() if k != "nav_msgs/msg/Odometry"}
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

        decode_cloud: Callable[..., Cloud] = (
            decode_foxglove_cloud if table[lidar_topic][0] == "foxglove.PointCloud" else decode_ros_cloud
        )
        clouds = [
            decode_cloud(ctx, lidar_topic, decoded, message.log_time)
            for _, message, decoded in log.messages(lidar_topic, decode=True)
        ]
        transforms, static = (
            [
                transform
                for schema, message, decoded in log.messages(topic, decode=True)
                for transform in decode_transforms(schema.name, decoded, message.log_time)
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


def _assemble(ctx: ReadContext, path: Path, lidar_topic: str, pose_topic: str, annotation_topic: str,
              clouds: list[Cloud], transforms: list[Transform], static: list[Transform],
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
