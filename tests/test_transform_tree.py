"""ROS 2 bags as recorded: sensor poses composed from /tf and /tf_static chains (static latched, dynamic
interpolated) or nav_msgs/Odometry, and predictions drawn in the input cloud's frame at its stamps."""

from __future__ import annotations

import numpy as np
import pytest
from mcap_ros2.writer import Writer as Ros2Writer

from conftest import TINY_RUN
from lfplatform.data.mcap import McapFormatError, McapTopics, read_scene
from lfplatform.data.sensor import SensorSpec
from lfplatform.evaluation.prediction_log import read_prediction_log
from test_console import _run
from test_mcap_io import POINTCLOUD2_MSGDEF, TFMESSAGE_MSGDEF, _assert_one_line, _pose, _ros_cloud_bytes, _ros_time

ODOMETRY_MSGDEF = """std_msgs/Header header
string child_frame_id
geometry_msgs/PoseWithCovariance pose
geometry_msgs/TwistWithCovariance twist
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: geometry_msgs/PoseWithCovariance
geometry_msgs/Pose pose
float64[36] covariance
================================================================================
MSG: geometry_msgs/Pose
geometry_msgs/Point position
geometry_msgs/Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
================================================================================
MSG: geometry_msgs/TwistWithCovariance
geometry_msgs/Twist twist
float64[36] covariance
================================================================================
MSG: geometry_msgs/Twist
geometry_msgs/Vector3 linear
geometry_msgs/Vector3 angular
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"""

SENSOR = SensorSpec.preset("small")
MOUNT = (1.2, 0.0, 1.8)  # base_link -> velodyne, rotated 90 degrees about z
MOUNT_YAW = np.pi / 2
STAMPS = [int(10e9) + k * 100_000_000 for k in range(6)]


def _quaternion(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2)))


def _base_pose(stamp_ns: int) -> tuple[float, tuple[float, float, float]]:
    """odom -> base_link: 8 m/s along x while turning at 0.5 rad/s."""
    t = (stamp_ns - STAMPS[0]) / 1e9
    return 0.5 * t, (8.0 * t, 0.3, 0.0)


def _cloud(rng, width=64):
    n = 2 * width
    direction = rng.normal(size=(n, 3))
    direction[:, 2] = 0.1 * direction[:, 2]
    xyz = 5.0 + 20.0 * rng.random((n, 1)) * direction / np.linalg.norm(direction, axis=1, keepdims=True)
    ring = rng.integers(0, SENSOR.height, n)
    return _ros_cloud_bytes(xyz, rng.uniform(0, 255, n).astype(np.float32), ring, np.zeros(n, np.int64),
                            np.zeros((n, 3), np.float32), big_endian=False, width=width, row_pad=0), width


def _write_bag(path, *, odometry=False, static=True, extra_tf=(), cloud_frame="velodyne"):
    rng = np.random.default_rng(0)
    with open(path, "wb") as stream:
        writer = Ros2Writer(stream)
        cloud_schema = writer.register_msgdef("sensor_msgs/msg/PointCloud2", POINTCLOUD2_MSGDEF)
        tf_schema = writer.register_msgdef("tf2_msgs/msg/TFMessage", TFMESSAGE_MSGDEF)
        odom_schema = writer.register_msgdef("nav_msgs/msg/Odometry", ODOMETRY_MSGDEF)

        def tf(parent, child, stamp, translation, yaw):
            return {"header": {"stamp": _ros_time(stamp), "frame_id": parent}, "child_frame_id": child,
                    "transform": {"translation": dict(zip("xyz", translation)),
                                  "rotation": dict(zip("xyzw", _quaternion(yaw)))}}

        if static:  # latched: one message, stamped before every sweep
            writer.write_message("/tf_static", tf_schema,
                                 {"transforms": [tf("base_link", "velodyne", int(1e9), MOUNT, MOUNT_YAW)]},
                                 log_time=int(1e9))
        # dynamic poses 50 ms before and after each sweep
        for stamp in sorted({s + d for s in STAMPS for d in (-50_000_000, 50_000_000)}):
            yaw, translation = _base_pose(stamp)
            if odometry:
                message = {"header": {"stamp": _ros_time(stamp), "frame_id": "odom"}, "child_frame_id": "base_link",
                           "pose": {"pose": {"position": dict(zip("xyz", translation)),
                                             "orientation": dict(zip("xyzw", _quaternion(yaw)))},
                                    "covariance": [0.0] * 36},
                           "twist": {"twist": {"linear": {"x": 8.0, "y": 0.0, "z": 0.0},
                                               "angular": {"x": 0.0, "y": 0.0, "z": 0.5}},
                                     "covariance": [0.0] * 36}}
                writer.write_message("/odom", odom_schema, message, log_time=stamp)
            else:
                writer.write_message("/tf", tf_schema, {"transforms": [tf("odom", "base_link", stamp, translation, yaw)]},
                                     log_time=stamp)
        for parent, child, translation in extra_tf:
            writer.write_message("/tf", tf_schema, {"transforms": [tf(parent, child, STAMPS[0], translation, 0.0)]},
                                 log_time=STAMPS[0])
        for stamp in STAMPS:
            data, width = _cloud(rng)
            message = {
                "header": {"stamp": _ros_time(stamp), "frame_id": cloud_frame}, "height": 2, "width": width,
                "fields": [{"name": n, "offset": o, "datatype": d, "count": c} for n, o, d, c in
                           [("intensity", 0, 7, 1), ("x", 8, 8, 1), ("ring", 4, 4, 1), ("z", 24, 7, 1),
                            ("y", 16, 8, 1), ("t", 28, 6, 1)]],
                "is_bigendian": False, "point_step": 52, "row_step": width * 52, "data": data, "is_dense": True,
            }
            writer.write_message("/points", cloud_schema, message, log_time=stamp + 1000)
        writer.finish()


def _expected_pose(stamp_ns: int) -> np.ndarray:
    before, after = _base_pose(stamp_ns - 50_000_000), _base_pose(stamp_ns + 50_000_000)
    yaw = 0.5 * (before[0] + after[0])
    translation = 0.5 * (np.array(before[1]) + np.array(after[1]))
    return _pose(yaw, translation) @ _pose(MOUNT_YAW, MOUNT)


@pytest.mark.parametrize("odometry", [False, True], ids=["tf", "odometry"])
def test_poses_compose_the_dynamic_chain_with_the_latched_static_mount(tmp_path, odometry):
    path = tmp_path / "bag.mcap"
    _write_bag(path, odometry=odometry)
    scene = read_scene(path, sensor=SENSOR)  # default topics: /tf, or the only dynamic pose topic (/odom)
    assert scene.frame_id == "velodyne"
    assert [round(s.timestamp * 1e9) for s in scene.sweeps] == STAMPS
    for sweep, stamp in zip(scene.sweeps, STAMPS):
        np.testing.assert_allclose(sweep.sensor_to_world, _expected_pose(stamp), atol=1e-9)
    if odometry:
        explicit = read_scene(path, sensor=SENSOR, topics=McapTopics(lidar="/points", poses="/odom"))
        np.testing.assert_allclose(explicit.sweeps[2].sensor_to_world, scene.sweeps[2].sensor_to_world, atol=0)


def test_a_chain_without_its_static_link_is_reported_with_the_frames_present(tmp_path):
    path = tmp_path / "no_static.mcap"
    _write_bag(path, static=False)
    with pytest.raises(McapFormatError) as error:
        read_scene(path, sensor=SENSOR)
    _assert_one_line(error, "/tf", "'velodyne'", "/tf_static", "child frames present: base_link")


def test_ambiguous_and_cyclic_trees_are_refused(tmp_path):
    cyclic = tmp_path / "cyclic.mcap"
    _write_bag(cyclic, extra_tf=[("base_link", "odom", (0.0, 0.0, 0.0))])
    with pytest.raises(McapFormatError) as error:
        read_scene(cyclic, sensor=SENSOR)
    _assert_one_line(error, "cycle", "'base_link'")
    both = tmp_path / "both.mcap"
    _write_bag(both, extra_tf=[("base_link", "velodyne", MOUNT)])
    with pytest.raises(McapFormatError) as error:
        read_scene(both, sensor=SENSOR)
    _assert_one_line(error, "'velodyne'", "both static and dynamic")


@pytest.mark.slow
def test_predict_on_a_bag_draws_in_the_cloud_frame_at_its_stamps(tmp_path, dataset_cache):
    """`lfplatform predict input=bag.mcap`: the markers and objects carry the bag's frame (velodyne) and stamps."""
    bag = tmp_path / "bag.mcap"
    _write_bag(bag)
    overrides = [item for item in TINY_RUN if not item.startswith(("trainer.max_steps", "trainer.val_check"))]
    _run(["fit", *overrides, "data.map_channels=false", "trainer.max_steps=1", "trainer.val_check_interval=1",
          "trainer.limit_val_batches=1", "run_name=bag"], tmp_path, dataset_cache)
    output = tmp_path / "predictions.mcap"
    _run(["predict", f"ckpt_path={tmp_path / 'outputs/bag/checkpoints/last.ckpt'}", f"input={bag}",
          f"output={output}"], tmp_path, dataset_cache)
    messages = read_prediction_log(output)
    num_sweeps = 5  # data=sim_small: the first frame with a full history is the fifth sweep
    assert [m["timestamp_ns"] for m in messages] == STAMPS[num_sweeps - 1:]
    assert {m["frame_id"] for m in messages} == {"velodyne"}

