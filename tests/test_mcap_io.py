"""MCAP on-disk format: round trips, file layout, foreign ROS 2 logs, bad input, atomic writes."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.reader import make_reader
from mcap.writer import IndexType, Writer
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.writer import Writer as ProtobufWriter
from mcap_ros2.writer import Writer as Ros2Writer

from lfplatform.data.mcap import McapFormatError, McapTopics, read_scene, write_scene
from lfplatform.data.mcap import writer as mcap_writer
from lfplatform.geometry.rotations import quaternion_to_rotation, rotation_to_quaternion
from lfplatform.data.class_colors import CLASS_RGB
from lfplatform.data.sensor import SensorSpec
from lfplatform.data.structures import CLASS_NAMES, BoxLabels, Scene, Sweep

T0 = 1_700_000_000.0


def _pose(yaw: float, translation) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = translation
    return m


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _scene(rng: np.random.Generator, *, sweeps: int = 3, points: int = 500, labelled: bool = True,
           ring: bool = True, sizes: list[int] | None = None) -> Scene:
    sizes = sizes or [points + i for i in range(sweeps)]
    sweep_list, labels = [], []
    for i, n in enumerate(sizes):
        pose = np.eye(4)
        pose[:3, :3] = _random_rotation(rng)
        pose[:3, 3] = rng.normal(scale=100.0, size=3)
        sweep_list.append(
            Sweep(
                points=rng.normal(scale=20.0, size=(n, 4)).astype(np.float32),
                ring=rng.integers(0, 32, n).astype(np.int16) if ring else None,
                time=rng.uniform(0.0, 0.1, n).astype(np.float32),
                timestamp=T0 + 0.1 * i,
                sensor_to_world=pose,
                fields={
                    "height_above_ground": rng.normal(size=n).astype(np.float32),
                    "on_road": rng.integers(0, 2, n).astype(np.float32),
                },
            )
        )
        m = 4 + i
        labels.append(
            BoxLabels(
                boxes=rng.normal(size=(m, 7)).astype(np.float32),
                class_id=rng.integers(1, 4, m).astype(np.int64),
                track_id=(rng.permutation(50)[:m] + 1000).astype(np.int64),
                velocity=rng.normal(size=(m, 2)).astype(np.float32),
                num_points=rng.integers(0, 200, m).astype(np.int64),
                point_track=rng.integers(-1, 1050, n).astype(np.int64),
            )
        )
    return Scene(
        name="scene-0007",
        sensor=SensorSpec.preset("small"),
        sweeps=sweep_list,
        labels=labels if labelled else None,
        metadata={"generator": "sim", "seed": 7, "config": {"actors": [1, 2.5, "car"]}},
    )


def _assert_one_line(error: pytest.ExceptionInfo, *fragments: str) -> None:
    message = str(error.value)
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message, message


# ----------------------------------------------------------------------------------------------- round trip


def test_labelled_round_trip_is_exact(tmp_path):
    scene = _scene(np.random.default_rng(0))
    path = write_scene(scene, tmp_path / "a.mcap")
    assert path == tmp_path / "a.mcap"
    back = read_scene(path, require_labels=True)

    assert back.name == scene.name
    assert back.sensor == scene.sensor
    assert back.metadata == scene.metadata
    assert len(back) == len(scene)
    for original, read in zip(scene.sweeps, back.sweeps):
        assert read.points.dtype == np.float32 and np.array_equal(read.points, original.points)
        assert read.ring.dtype == np.int16 and np.array_equal(read.ring, original.ring)
        assert read.time.dtype == np.float32 and np.array_equal(read.time, original.time)
        assert read.sensor_to_world.dtype == np.float64
        np.testing.assert_allclose(read.sensor_to_world, original.sensor_to_world, rtol=0, atol=1e-12)
        assert abs(read.timestamp - original.timestamp) < 1e-6  # nanosecond stamps
        assert read.fields.keys() == original.fields.keys()
        for name, values in original.fields.items():
            assert read.fields[name].dtype == np.float32 and np.array_equal(read.fields[name], values)
    for original, read in zip(scene.labels, back.labels):
        assert np.array_equal(read.boxes, original.boxes) and read.boxes.dtype == np.float32
        assert np.array_equal(read.class_id, original.class_id) and read.class_id.dtype == np.int64
        assert np.array_equal(read.track_id, original.track_id) and read.track_id.dtype == np.int64
        assert np.array_equal(read.velocity, original.velocity) and read.velocity.dtype == np.float32
        assert np.array_equal(read.num_points, original.num_points)
        assert np.array_equal(read.point_track, original.point_track) and read.point_track.dtype == np.int64


def test_unlabelled_scene_without_ring(tmp_path):
    scene = _scene(np.random.default_rng(1), labelled=False, ring=False)
    path = write_scene(scene, tmp_path / "u.mcap", compression="lz4")
    back = read_scene(path)
    assert back.labels is None
    assert all(sweep.ring is None for sweep in back.sweeps)
    assert np.array_equal(back.sweeps[1].points, scene.sweeps[1].points)
    with pytest.raises(McapFormatError) as error:
        read_scene(path, require_labels=True)
    _assert_one_line(error, "u.mcap", "/annotations", "require_labels=False")


def test_custom_topics_round_trip_and_explicit_topics_are_strict(tmp_path):
    scene = _scene(np.random.default_rng(2), sweeps=2)
    topics = McapTopics(lidar="/sensors/top", poses="/pose", annotations="/gt", markers="/viz")
    path = write_scene(scene, tmp_path / "c.mcap", topics=topics)
    back = read_scene(path, topics=topics, require_labels=True)
    assert np.array_equal(back.labels[0].boxes, scene.labels[0].boxes)
    # Default names absent: the only point-cloud / transform topics are found, but the labels need their name.
    assert read_scene(path).labels is None
    assert np.array_equal(read_scene(path, topics=McapTopics()).sweeps[1].points, scene.sweeps[1].points)
    with pytest.raises(McapFormatError) as error:
        read_scene(path, topics=McapTopics(lidar="/velodyne"))
    _assert_one_line(error, "/velodyne", "/sensors/top (foxglove.PointCloud)", "McapTopics(lidar=...)")


def test_quaternion_conversion_matches_closed_form_and_round_trips():
    yaws = np.array([0.0, 0.4, -2.0, np.pi, np.pi - 1e-9])
    rotations = np.stack([_pose(y, [0, 0, 0])[:3, :3] for y in yaws])
    quaternions = rotation_to_quaternion(rotations)
    expected = np.stack([np.zeros_like(yaws), np.zeros_like(yaws), np.sin(yaws / 2), np.cos(yaws / 2)], 1)
    expected *= np.where(expected[:, 3:] < 0, -1.0, 1.0)
    np.testing.assert_allclose(np.abs(quaternions), np.abs(expected), atol=1e-12)
    rng = np.random.default_rng(3)
    # 180-degree turns about x, y, z exercise every branch of Shepperd's method.
    many = np.concatenate([np.stack([_random_rotation(rng) for _ in range(50)]), np.stack([np.diag(d) for d in
                           ([1, -1, -1], [-1, 1, -1], [-1, -1, 1])]).astype(float)])
    np.testing.assert_allclose(quaternion_to_rotation(rotation_to_quaternion(many)), many, atol=1e-14)


# ------------------------------------------------------------------------------------------- file layout


def test_file_is_chunked_compressed_and_self_describing(tmp_path):
    scene = _scene(np.random.default_rng(4), sweeps=4, points=3000)
    path = write_scene(scene, tmp_path / "z.mcap", chunk_size=64 * 1024)
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert len(summary.chunk_indexes) >= 2
        assert {chunk.compression for chunk in summary.chunk_indexes} == {"zstd"}
        compressed = sum(chunk.compressed_size for chunk in summary.chunk_indexes)
        assert compressed < sum(chunk.uncompressed_size for chunk in summary.chunk_indexes)
        channels = {ch.topic: (summary.schemas[ch.schema_id], ch.message_encoding) for ch in summary.channels.values()}
        assert channels["/lidar"][0].name == "foxglove.PointCloud" and channels["/lidar"][1] == "protobuf"
        assert channels["/tf"][0].name == "foxglove.FrameTransform"
        assert channels["/markers"][0].name == "foxglove.SceneUpdate"
        annotation_schema, annotation_encoding = channels["/annotations"]
        assert (annotation_schema.encoding, annotation_encoding) == ("jsonschema", "json")
        assert json.loads(annotation_schema.data)["title"] == "lfplatform.BoxAnnotations"

        metadata = {record.name: record.metadata for record in reader.iter_metadata()}
        assert json.loads(metadata["lfplatform.sensor"]["width"]) == 512
        assert json.loads(metadata["lfplatform.generator"]["seed"]) == 7
        assert json.loads(metadata["lfplatform.scene"]["name"]) == "scene-0007"

        stamps = [int(round(s.timestamp * 1e9)) for s in scene.sweeps]
        clouds = list(reader.iter_decoded_messages(topics=["/lidar"]))
        assert [item.message.log_time for item in clouds] == stamps
        assert [item.message.publish_time for item in clouds] == stamps
        cloud = clouds[1].decoded_message
        assert cloud.frame_id == "lidar"
        fields = {f.name: (f.offset, f.type) for f in cloud.fields}
        assert fields["ring"][1] == PackedElementField.UINT16 and fields["track"][1] == PackedElementField.INT32
        assert cloud.point_stride % 4 == 0
        # Independent decoding of point 5 with struct at the advertised offsets.
        base = 5 * cloud.point_stride
        x = struct.unpack_from("<f", cloud.data, base + fields["x"][0])[0]
        ring = struct.unpack_from("<H", cloud.data, base + fields["ring"][0])[0]
        track = struct.unpack_from("<i", cloud.data, base + fields["track"][0])[0]
        assert x == scene.sweeps[1].points[5, 0]
        assert ring == scene.sweeps[1].ring[5] and track == scene.labels[1].point_track[5]

        transform = next(iter(reader.iter_decoded_messages(topics=["/tf"]))).decoded_message
        assert (transform.parent_frame_id, transform.child_frame_id) == ("world", "lidar")
        assert transform.translation.x == scene.sweeps[0].sensor_to_world[0, 3]
        markers = next(iter(reader.iter_decoded_messages(topics=["/markers"]))).decoded_message
        assert len(markers.entities[0].cubes) == len(scene.labels[0])
        for cube, class_id in zip(markers.entities[0].cubes, scene.labels[0].class_id):  # the figures' colours
            rgb = CLASS_RGB[CLASS_NAMES[class_id]]
            assert (cube.color.r, cube.color.g, cube.color.b, cube.color.a) == pytest.approx((*rgb, 0.5))
        annotation = json.loads(next(iter(reader.iter_messages(topics=["/annotations"])))[2].data)
        assert annotation["track_id"] == scene.labels[0].track_id.tolist()


# --------------------------------------------------------------------------------------- foreign ROS 2 logs

POINTCLOUD2_MSGDEF = """std_msgs/Header header
uint32 height
uint32 width
sensor_msgs/PointField[] fields
bool is_bigendian
uint32 point_step
uint32 row_step
uint8[] data
bool is_dense
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: sensor_msgs/PointField
uint8 INT8=1
uint8 UINT8=2
uint8 INT16=3
uint8 UINT16=4
uint8 INT32=5
uint8 UINT32=6
uint8 FLOAT32=7
uint8 FLOAT64=8
string name
uint32 offset
uint8 datatype
uint32 count
"""

TFMESSAGE_MSGDEF = """geometry_msgs/TransformStamped[] transforms
================================================================================
MSG: geometry_msgs/TransformStamped
std_msgs/Header header
string child_frame_id
geometry_msgs/Transform transform
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: geometry_msgs/Transform
geometry_msgs/Vector3 translation
geometry_msgs/Quaternion rotation
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
"""

# Deliberately awkward: listed out of offset order, float64 x, padding gaps, ns integer time, count-3 field.
_ROS_FIELDS = [  # name, offset, datatype, count
    ("intensity", 0, 7, 1),
    ("x", 8, 8, 1),
    ("ring", 4, 4, 1),
    ("z", 24, 7, 1),
    ("y", 16, 8, 1),
    ("t", 28, 6, 1),
    ("normal", 36, 7, 3),
]
_ROS_POINT_STEP = 52  # bytes 6..7, 32..35 and 48..51 are padding


def _ros_cloud_bytes(xyz, intensity, ring, t_ns, normals, *, big_endian: bool, width: int, row_pad: int):
    order = ">" if big_endian else "<"
    dtype = np.dtype({
        "names": ["intensity", "x", "ring", "z", "y", "t", "normal"],
        "formats": [order + "f4", order + "f8", order + "u2", order + "f4", order + "f8", order + "u4",
                    (np.dtype(order + "f4"), (3,))],
        "offsets": [0, 8, 4, 24, 16, 28, 36],
        "itemsize": _ROS_POINT_STEP,
    })
    table = np.zeros(len(xyz), dtype)
    table["x"], table["y"], table["z"] = xyz.T
    table["intensity"], table["ring"], table["t"], table["normal"] = intensity, ring, t_ns, normals
    rows = table.tobytes()
    row_bytes = width * _ROS_POINT_STEP
    rows = np.frombuffer(rows, np.uint8).reshape(-1, row_bytes)
    padded = np.concatenate([rows, np.full((rows.shape[0], row_pad), 0xAB, np.uint8)], axis=1)
    return padded.tobytes()


def _ros_time(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _write_ros_log(path, clouds, transforms, *, fields=_ROS_FIELDS, lidar_topic="/points", is_dense=True,
                   big_endian=False, height=2, row_pad=12):
    """clouds: (stamp_ns, data bytes, width); transforms: (stamp_ns, parent, child, translation, quaternion)."""
    with open(path, "wb") as stream:
        writer = Ros2Writer(stream)
        cloud_schema = writer.register_msgdef("sensor_msgs/msg/PointCloud2", POINTCLOUD2_MSGDEF)
        tf_schema = writer.register_msgdef("tf2_msgs/msg/TFMessage", TFMESSAGE_MSGDEF)
        for stamp, parent, child, translation, quaternion in transforms:
            message = {"transforms": [{
                "header": {"stamp": _ros_time(stamp), "frame_id": parent},
                "child_frame_id": child,
                "transform": {"translation": dict(zip("xyz", translation)), "rotation": dict(zip("xyzw", quaternion))},
            }]}
            writer.write_message("/tf", tf_schema, message, log_time=stamp)
        for stamp, data, width in clouds:
            message = {
                "header": {"stamp": _ros_time(stamp), "frame_id": "velodyne"},
                "height": height, "width": width,
                "fields": [{"name": n, "offset": o, "datatype": d, "count": c} for n, o, d, c in fields],
                "is_bigendian": big_endian, "point_step": _ROS_POINT_STEP,
                "row_step": width * _ROS_POINT_STEP + row_pad, "data": data, "is_dense": is_dense,
            }
            writer.write_message(lidar_topic, cloud_schema, message, log_time=stamp + 1000)
        writer.finish()


def _ros_points(rng, n):
    xyz = rng.normal(scale=30.0, size=(n, 3))  # float64 on the wire
    return xyz, rng.uniform(0, 255, n).astype(np.float32), rng.integers(0, 64, n), \
        rng.integers(0, 100_000_000, n), rng.normal(size=(n, 3)).astype(np.float32)


@pytest.mark.parametrize("big_endian", [False, True])
def test_ros2_pointcloud2_with_awkward_layout(tmp_path, big_endian):
    rng = np.random.default_rng(5)
    width, height = 40, 2
    n = width * height
    stamps = [int(2e9) + k * 200_000_000 for k in range(2)]
    clouds, expected = [], []
    for stamp in stamps:
        xyz, intensity, ring, t_ns, normals = _ros_points(rng, n)
        clouds.append((stamp, _ros_cloud_bytes(xyz, intensity, ring, t_ns, normals, big_endian=big_endian,
                                               width=width, row_pad=12), width))
        expected.append((xyz, intensity, ring, t_ns, normals))
    # Poses 50 ms before and after each sweep, yaw about z: the sweep pose is the midway interpolation.
    transforms = []
    for k, stamp in enumerate(stamps):
        for dt, yaw, tx in ((-50_000_000, 0.2 * k, 10.0 * k), (50_000_000, 0.2 * k + 0.1, 10.0 * k + 1.0)):
            quaternion = (0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2))
            transforms.append((stamp + dt, "map", "velodyne", (tx, -2.0, 0.5), quaternion))
    path = tmp_path / "ros.mcap"
    _write_ros_log(path, clouds, transforms, big_endian=big_endian, height=height)

    sensor = SensorSpec.preset("hdl32e")
    scene = read_scene(path, sensor=sensor)
    assert scene.sensor == sensor and scene.labels is None and scene.name == "ros"
    assert [round(s.timestamp * 1e9) for s in scene.sweeps] == stamps  # header stamp, not log time
    for k, (sweep, (xyz, intensity, ring, t_ns, normals)) in enumerate(zip(scene.sweeps, expected)):
        assert np.array_equal(sweep.points[:, :3], xyz.astype(np.float32))
        assert np.array_equal(sweep.points[:, 3], intensity)
        assert np.array_equal(sweep.ring, ring.astype(np.int16))
        np.testing.assert_allclose(sweep.time, t_ns * 1e-9, rtol=1e-6)
        assert sorted(sweep.fields) == ["normal_0", "normal_1", "normal_2"]
        assert np.array_equal(sweep.fields["normal_1"], normals[:, 1])
        np.testing.assert_allclose(sweep.sensor_to_world, _pose(0.2 * k + 0.05, [10.0 * k + 0.5, -2.0, 0.5]),
                                   atol=1e-12)
    assert "missing_fields" not in scene.metadata


def test_ros2_non_dense_cloud_drops_nan_points_and_counts_them(tmp_path):
    rng = np.random.default_rng(6)
    width = 30
    xyz, intensity, ring, t_ns, normals = _ros_points(rng, 2 * width)
    xyz[[3, 17, 40]] = np.nan
    data = _ros_cloud_bytes(xyz, intensity, ring, t_ns, normals, big_endian=False, width=width, row_pad=0)
    transforms = [(int(s), "map", "velodyne", (0, 0, 0), (0, 0, 0, 1)) for s in (1e9, 3e9)]
    path = tmp_path / "sparse.mcap"
    _write_ros_log(path, [(int(2e9), data, width)], transforms, is_dense=False, row_pad=0)
    scene = read_scene(path, sensor=SensorSpec.preset("small"))
    keep = np.isfinite(xyz).all(1)
    assert len(scene.sweeps[0]) == 2 * width - 3
    assert np.array_equal(scene.sweeps[0].points[:, 0], xyz[keep, 0].astype(np.float32))
    assert np.array_equal(scene.sweeps[0].ring, ring[keep])
    assert scene.metadata["dropped_invalid_points"] == 3


def test_ros2_sweep_outside_pose_span_is_skipped_and_recorded(tmp_path):
    rng = np.random.default_rng(7)
    width = 10
    clouds = [(int(s), _ros_cloud_bytes(*_ros_points(rng, 2 * width), big_endian=False, width=width, row_pad=0), width)
              for s in (1e9, 2e9, 3e9)]
    transforms = [(int(1.5e9), "map", "velodyne", (0, 0, 0), (0, 0, 0, 1)),
                  (int(3e9), "map", "velodyne", (1, 0, 0), (0, 0, 0, 1))]
    path = tmp_path / "early.mcap"
    _write_ros_log(path, clouds, transforms, row_pad=0)
    scene = read_scene(path, sensor=SensorSpec.preset("small"))
    assert [s.timestamp for s in scene.sweeps] == [2.0, 3.0]
    np.testing.assert_allclose(scene.sweeps[0].sensor_to_world[0, 3], 1 / 3, atol=1e-12)
    assert scene.sweeps[1].sensor_to_world[0, 3] == 1.0
    [skip] = scene.metadata["skipped_sweeps"]
    assert skip["timestamp"] == 1.0 and skip["reason"].startswith("no pose")


def test_ros2_unknown_datatype_and_missing_sensor(tmp_path):
    rng = np.random.default_rng(8)
    width = 10
    data = _ros_cloud_bytes(*_ros_points(rng, 2 * width), big_endian=False, width=width, row_pad=0)
    transforms = [(int(1e9), "map", "velodyne", (0, 0, 0), (0, 0, 0, 1))]
    path = tmp_path / "bad_type.mcap"
    _write_ros_log(path, [(int(1e9), data, width)], transforms, row_pad=0,
                   fields=[(n, o, 9 if n == "ring" else d, c) for n, o, d, c in _ROS_FIELDS])
    with pytest.raises(McapFormatError) as error:
        read_scene(path, sensor=SensorSpec.preset("small"))
    _assert_one_line(error, "bad_type.mcap", "/points", "'ring'", "unknown datatype 9")
    with pytest.raises(McapFormatError) as error:
        read_scene(path)
    _assert_one_line(error, "bad_type.mcap", "lfplatform.sensor", "sensor=SensorSpec.preset")


def test_ros2_transform_for_other_frame_is_reported(tmp_path):
    rng = np.random.default_rng(9)
    width = 10
    data = _ros_cloud_bytes(*_ros_points(rng, 2 * width), big_endian=False, width=width, row_pad=0)
    path = tmp_path / "frames.mcap"
    transforms = [(int(1e9), "map", "base_link", (0, 0, 0), (0, 0, 0, 1))]
    _write_ros_log(path, [(int(1e9), data, width)], transforms, row_pad=0)
    with pytest.raises(McapFormatError) as error:
        read_scene(path, sensor=SensorSpec.preset("small"))
    _assert_one_line(error, "/tf", "'velodyne'", "base_link")


# -------------------------------------------------------------------------------------------- bad input


def _write_foxglove_log(path, clouds, *, poses=True):
    """clouds: (stamp_ns for the header, log_time_ns, xyz float32 (N, 3), field types)."""
    with open(path, "wb") as stream:
        writer = ProtobufWriter(stream)
        for stamp, log_time, xyz, x_type in clouds:
            message = PointCloud(
                timestamp=Timestamp(seconds=stamp // 10**9, nanos=stamp % 10**9),
                frame_id="lidar",
                point_stride=12,
                fields=[PackedElementField(name="x", offset=0, type=x_type),
                        PackedElementField(name="y", offset=4, type=7),
                        PackedElementField(name="z", offset=8, type=7)],
                data=np.ascontiguousarray(xyz, dtype="<f4").tobytes(),
            )
            writer.write_message("/lidar", message, log_time=log_time, publish_time=log_time)
            if poses:
                transform = FrameTransform(timestamp=message.timestamp, parent_frame_id="world", child_frame_id="lidar",
                                           translation=Vector3(), rotation=Quaternion(w=1.0))
                writer.write_message("/tf", transform, log_time=log_time, publish_time=log_time)
        writer.finish()


def _xyz(n=20, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 3)).astype(np.float32)


def test_foxglove_log_without_intensity_reads_with_zeros(tmp_path):
    path = tmp_path / "plain.mcap"
    _write_foxglove_log(path, [(10**9, 10**9, _xyz(), 7), (2 * 10**9, 2 * 10**9, _xyz(seed=1), 7)])
    scene = read_scene(path, sensor=SensorSpec.preset("small"))
    assert np.array_equal(scene.sweeps[1].points[:, :3], _xyz(seed=1))
    assert not scene.sweeps[1].points[:, 3].any() and scene.sweeps[1].ring is None
    assert scene.metadata["missing_fields"] == ["intensity", "t"]


def test_nan_points_in_dense_cloud_raise(tmp_path):
    xyz = _xyz()
    xyz[4, 1] = np.inf
    xyz[9, 0] = np.nan
    path = tmp_path / "nan.mcap"
    _write_foxglove_log(path, [(10**9, 10**9, _xyz(), 7), (2 * 10**9, 2 * 10**9, xyz, 7)])
    with pytest.raises(McapFormatError) as error:
        read_scene(path, sensor=SensorSpec.preset("small"))
    _assert_one_line(error, "nan.mcap", "/lidar", "2 NaN/inf points", "2.000000000 s")


def test_out_of_order_timestamps_raise(tmp_path):
    path = tmp_path / "order.mcap"
    # Log times increase, header stamps go back in time.
    _write_foxglove_log(path, [(3 * 10**9, 10**9, _xyz(), 7), (2 * 10**9, 2 * 10**9, _xyz(), 7)])
    with pytest.raises(McapFormatError) as error:
        read_scene(path, sensor=SensorSpec.preset("small"))
    _assert_one_line(error, "order.mcap", "/lidar", "out of order")


def test_unknown_foxglove_field_type_raises(tmp_path):
    path = tmp_path / "unknown.mcap"
    _write_foxglove_log(path, [(10**9, 10**9, _xyz(), 0)])
    with pytest.raises(McapFormatError) as error:
        read_scene(path, sensor=SensorSpec.preset("small"))
    _assert_one_line(error, "/lidar", "'x'", "unknown numeric type 0")


def test_missing_pose_topic_lists_topics(tmp_path):
    path = tmp_path / "nopose.mcap"
    _write_foxglove_log(path, [(10**9, 10**9, _xyz(), 7)], poses=False)
    with pytest.raises(McapFormatError) as error:
        read_scene(path, sensor=SensorSpec.preset("small"))
    _assert_one_line(error, "nopose.mcap", "/tf", "no pose topic", "/lidar (foxglove.PointCloud)",
                     "McapTopics(poses=...)")


def test_empty_sweep_is_skipped_and_recorded(tmp_path):
    scene = _scene(np.random.default_rng(10), sizes=[300, 0, 310])
    back = read_scene(write_scene(scene, tmp_path / "e.mcap"), require_labels=True)
    assert len(back) == 2 and len(back.labels) == 2
    assert np.array_equal(back.sweeps[1].points, scene.sweeps[2].points)
    assert np.array_equal(back.labels[1].track_id, scene.labels[2].track_id)
    [skip] = back.metadata["skipped_sweeps"]
    assert abs(skip["timestamp"] - scene.sweeps[1].timestamp) < 1e-6 and "empty" in skip["reason"]

    only_empty = _scene(np.random.default_rng(11), sizes=[0, 0])
    with pytest.raises(McapFormatError) as error:
        read_scene(write_scene(only_empty, tmp_path / "empty.mcap"))
    _assert_one_line(error, "no usable sweep", "empty")


def test_truncated_and_corrupted_files_raise(tmp_path):
    path = write_scene(_scene(np.random.default_rng(12), points=2000), tmp_path / "good.mcap")
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 10, 5, 0):
        truncated = tmp_path / f"cut{cut}.mcap"
        truncated.write_bytes(data[:cut])
        with pytest.raises(McapFormatError) as error:
            read_scene(truncated)
        _assert_one_line(error, truncated.name, "truncated or corrupt")

    corrupted = bytearray(data)
    middle = len(data) // 3
    corrupted[middle:middle + 16] = bytes(b ^ 0xFF for b in corrupted[middle:middle + 16])
    flipped = tmp_path / "flipped.mcap"
    flipped.write_bytes(bytes(corrupted))
    with pytest.raises(McapFormatError) as error:
        read_scene(flipped)
    _assert_one_line(error, "flipped.mcap", "truncated or corrupt")

    text = tmp_path / "notes.mcap"
    text.write_text("not an mcap file at all, just some text that is long enough\n" * 3)
    with pytest.raises(McapFormatError) as error:
        read_scene(text)
    _assert_one_line(error, "notes.mcap", "truncated or corrupt")
    with pytest.raises(McapFormatError) as error:
        read_scene(tmp_path / "absent.mcap")
    _assert_one_line(error, "absent.mcap", "no such file")


def _rewrite(source, target, *, keep=lambda channel, message: True, **writer_options):
    """Copy an MCAP file record by record through mcap's Writer, keeping the messages ``keep`` accepts."""
    with open(source, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        messages = list(reader.iter_messages())
        metadata = list(reader.iter_metadata())
    with open(target, "wb") as stream:
        writer = Writer(stream, **writer_options)
        writer.start()
        ids = {}
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            schema_id = writer.register_schema(schema.name, schema.encoding, schema.data)
            ids[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, schema_id)
        for _, channel, message in messages:
            if keep(channel, message):
                writer.add_message(ids[channel.id], message.log_time, message.data, message.publish_time)
        for record in metadata:
            writer.add_metadata(record.name, record.metadata)
        writer.finish()
    return target


def test_labelled_log_with_missing_annotation_raises(tmp_path):
    scene = _scene(np.random.default_rng(13), sweeps=2)
    path = write_scene(scene, tmp_path / "l.mcap")
    last = int(round(scene.sweeps[-1].timestamp * 1e9))
    partial = _rewrite(path, tmp_path / "partial.mcap",
                       keep=lambda channel, message: channel.topic != "/annotations" or message.log_time != last)
    with pytest.raises(McapFormatError) as error:
        read_scene(partial)
    _assert_one_line(error, "/annotations", "no annotation for the sweep")


def test_log_without_summary_indexes_is_scanned_linearly(tmp_path):
    scene = _scene(np.random.default_rng(17), sweeps=3)
    path = write_scene(scene, tmp_path / "indexed.mcap")
    bare = _rewrite(path, tmp_path / "bare.mcap", index_types=IndexType.NONE, repeat_channels=False,
                    repeat_schemas=False, use_statistics=False, use_summary_offsets=False)
    with open(bare, "rb") as stream:
        assert make_reader(stream).get_summary() is None
    back = read_scene(bare, require_labels=True)
    assert back.sensor == scene.sensor and back.metadata == scene.metadata
    for original, read in zip(scene.sweeps, back.sweeps):
        assert np.array_equal(read.points, original.points)
    assert np.array_equal(back.labels[2].point_track, scene.labels[2].point_track)


def test_tampered_metadata_and_summary_raise(tmp_path):
    path = write_scene(_scene(np.random.default_rng(18)), tmp_path / "t.mcap")
    data = path.read_bytes()
    renamed = tmp_path / "renamed.mcap"
    renamed.write_bytes(data.replace(b"scene-0007", b"scene-0008"))  # only in the metadata records
    with pytest.raises(McapFormatError) as error:
        read_scene(renamed)
    _assert_one_line(error, "renamed.mcap", "checksum")

    summary_topic = data.rindex(b"/lidar")  # the channel record repeated in the summary section
    retitled = tmp_path / "retitled.mcap"
    retitled.write_bytes(data[:summary_topic] + b"/lidaR" + data[summary_topic + 6:])
    with pytest.raises(McapFormatError) as error:
        read_scene(retitled)
    _assert_one_line(error, "retitled.mcap", "summary CRC mismatch")


# --------------------------------------------------------------------------------------------- writer


def test_interrupted_write_leaves_no_file(tmp_path, monkeypatch):
    scene = _scene(np.random.default_rng(14))

    def explode(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(mcap_writer, "_marker_message", explode)
    target = tmp_path / "out.mcap"
    with pytest.raises(OSError, match="disk full"):
        write_scene(scene, target)
    assert list(tmp_path.iterdir()) == []

    monkeypatch.undo()
    write_scene(scene, target)
    before = target.read_bytes()
    monkeypatch.setattr(mcap_writer, "_marker_message", explode)
    with pytest.raises(OSError):
        write_scene(_scene(np.random.default_rng(15)), target)
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["out.mcap"]


def test_writer_rejects_bad_scenes(tmp_path):
    rng = np.random.default_rng(16)
    cases = []
    skewed = _scene(rng, sweeps=2)
    skewed.sweeps[1].sensor_to_world = skewed.sweeps[1].sensor_to_world @ np.diag([1.0, 1.1, 1.0, 1.0])
    cases.append((skewed, "not a rigid"))
    nan = _scene(rng, sweeps=2)
    nan.sweeps[0].points[3, 2] = np.nan
    cases.append((nan, "NaN/inf"))
    reserved = _scene(rng, sweeps=2)
    reserved.sweeps[0].fields["track"] = np.zeros(len(reserved.sweeps[0]), np.float32)
    cases.append((reserved, "reserved"))
    backwards = _scene(rng, sweeps=2)
    backwards.sweeps[1].timestamp = backwards.sweeps[0].timestamp
    cases.append((backwards, "strictly increase"))
    short_labels = _scene(rng, sweeps=2)
    short_labels.labels = short_labels.labels[:1]
    cases.append((short_labels, "1 label sets for 2 sweeps"))
    bad_track = _scene(rng, sweeps=2)
    bad_track.labels[0].point_track = bad_track.labels[0].point_track[:-1]
    cases.append((bad_track, "point_track must have shape"))
    for scene, fragment in cases:
        with pytest.raises(ValueError, match=fragment):
            write_scene(scene, tmp_path / "bad.mcap")
    with pytest.raises(ValueError, match="unknown compression"):
        write_scene(_scene(rng), tmp_path / "bad.mcap", compression="gzip")
    with pytest.raises(ValueError, match="does not exist"):
        write_scene(_scene(rng), tmp_path / "missing_dir" / "bad.mcap")
    assert list(tmp_path.iterdir()) == []
