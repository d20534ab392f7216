"""MCAP logs: the on-disk format of a Scene, and a reader for LiDAR MCAP logs from elsewhere.

Modules: :mod:`~lfplatform.data.mcap.format` (topics, frames, metadata names, annotation schema, the error),
:mod:`~lfplatform.data.mcap.writer` (:func:`write_scene`), :mod:`~lfplatform.data.mcap.reader` (:func:`read_scene`),
:mod:`~lfplatform.data.mcap.clouds` (point-cloud and transform decoders), :mod:`~lfplatform.data.mcap.foxglove`
(stamps and orientations shared with the prediction logs); quaternions are :mod:`lfplatform.geometry.rotations`.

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

from lfplatform.data.mcap.format import (
    ANNOTATION_JSON_SCHEMA,
    ANNOTATION_SCHEMA_NAME,
    FORMAT_VERSION,
    GENERATOR_METADATA,
    LIDAR_FRAME,
    SCENE_METADATA,
    SENSOR_METADATA,
    WORLD_FRAME,
    McapFormatError,
    McapTopics,
)
from lfplatform.data.mcap.reader import read_scene
from lfplatform.data.mcap.writer import write_scene

__all__ = [
    "ANNOTATION_JSON_SCHEMA",
    "ANNOTATION_SCHEMA_NAME",
    "FORMAT_VERSION",
    "GENERATOR_METADATA",
    "LIDAR_FRAME",
    "SCENE_METADATA",
    "SENSOR_METADATA",
    "WORLD_FRAME",
    "McapFormatError",
    "McapTopics",
    "read_scene",
    "write_scene",
]
