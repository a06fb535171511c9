"""Pieces of the robot-recording reader that need no recording: files, tf buffer, header stamps, topics."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from curate.errors import CurationError
from curate.sources.bags.container import TopicInfo, header_stamp
from curate.sources.bags.files import find_recordings
from curate.sources.bags.index import resolve_pose_source, select_cloud_topic
from curate.sources.bags.transforms import TransformBuffer

ROS2 = get_typestore(Stores.ROS2_HUMBLE)
ROS1 = get_typestore(Stores.ROS1_NOETIC)


def tf_message(edges: list[tuple[str, str, float, np.ndarray]]):
    """TFMessage of (parent, child, stamp [s], parent-from-child 4x4) edges."""
    T = ROS2.types
    transforms = []
    for parent, child, stamp, matrix in edges:
        q = Rotation.from_matrix(matrix[:3, :3]).as_quat()
        sec = int(np.floor(stamp))
        header = T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](sec, int(round((stamp - sec) * 1e9))), parent)
        transform = T["geometry_msgs/msg/Transform"](T["geometry_msgs/msg/Vector3"](*matrix[:3, 3]),
                                                     T["geometry_msgs/msg/Quaternion"](*q))
        transforms.append(T["geometry_msgs/msg/TransformStamped"](header, child, transform))
    return T["tf2_msgs/msg/TFMessage"](transforms)


def motion(t: float) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = Rotation.from_euler("z", 0.3 * t).as_matrix()
    out[:3, 3] = (2.0 * t, 0.5 * t, 0.0)
    return out


EXTRINSIC = np.array([[0, -1, 0, 0.2], [1, 0, 0, 0.0], [0, 0, 1, 1.5], [0, 0, 0, 1.0]])


def robot_buffer(times=np.arange(0.0, 2.01, 0.1)) -> TransformBuffer:
    buffer = TransformBuffer()
    buffer.add(tf_message([("base_link", "lidar", 0.0, EXTRINSIC)]), static=True)
    for t in times:
        buffer.add(tf_message([("map", "base_link", t, motion(t))]), static=False)
    return buffer


def test_tf_chain_is_composed_and_interpolated():
    buffer = robot_buffer()
    assert buffer.root("lidar") == "map"
    at = np.array([0.0, 0.55, 2.0])
    got = buffer.lookup("map", "lidar", at)
    for pose, t in zip(got, at):
        # Between samples: the rotation is slerped and the translation linear, as this motion is.
        np.testing.assert_allclose(pose, motion(t) @ EXTRINSIC, atol=1e-9)
    inverse = buffer.lookup("lidar", "map", at)
    np.testing.assert_allclose(inverse @ got, np.tile(np.eye(4), (3, 1, 1)), atol=1e-9)
    np.testing.assert_allclose(buffer.sample_times("map", "lidar"), np.arange(0.0, 2.01, 0.1))


def test_tf_refuses_extrapolation_and_broken_chains():
    buffer = robot_buffer()
    with pytest.raises(CurationError, match="known from 0.000000 to 2.000000 s"):
        buffer.lookup("map", "lidar", np.array([2.5]))
    buffer.add(tf_message([("odom", "imu", 0.0, np.eye(4))]), static=True)
    with pytest.raises(CurationError, match="no chain from 'odom' to 'lidar'.*ends at 'map'"):
        buffer.chain("odom", "lidar")
    with pytest.raises(CurationError, match="no frame 'camera'"):
        buffer.chain("map", "camera")
    with pytest.raises(CurationError, match="two parents"):
        buffer.add(tf_message([("odom", "base_link", 0.0, np.eye(4))]), static=False)


def test_header_stamp_is_peeked_from_raw_bytes():
    T = ROS2.types
    header = T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](1_700_000_123, 456_789_000), "lidar")
    cloud = T["sensor_msgs/msg/PointCloud2"](header, 1, 0, [], False, 16, 0, np.zeros(0, np.uint8), True)
    expected = 1_700_000_123 * 10**9 + 456_789_000
    assert header_stamp(ROS2.serialize_cdr(cloud, "sensor_msgs/msg/PointCloud2"), "cdr") == expected
    big = ROS2.serialize_cdr(cloud, "sensor_msgs/msg/PointCloud2", little_endian=False)
    assert header_stamp(big, "cdr") == expected
    R = ROS1.types
    header1 = R["std_msgs/msg/Header"](7, R["builtin_interfaces/msg/Time"](1_700_000_123, 456_789_000), "lidar")
    cloud1 = R["sensor_msgs/msg/PointCloud2"](header1, 1, 0, [], False, 16, 0, np.zeros(0, np.uint8), True)
    assert header_stamp(ROS1.serialize_ros1(cloud1, "sensor_msgs/msg/PointCloud2"), "ros1") == expected


def test_split_bags_are_one_recording(tmp_path):
    for name in ("drive_2", "drive_0", "drive_10", "drive_1", "other"):
        (tmp_path / f"{name}.bag").write_bytes(b"")
    ros2 = tmp_path / "run.v2"
    ros2.mkdir()
    (ros2 / "metadata.yaml").write_text("")
    (tmp_path / "notes").mkdir()
    found = find_recordings("rosbag", tmp_path)
    assert list(found) == ["drive", "other", "run-v2"]
    assert [p.name for p in found["drive"].paths] == ["drive_0.bag", "drive_1.bag", "drive_2.bag", "drive_10.bag"]
    assert found["run-v2"].container == "rosbag2"
    assert list(find_recordings("rosbag", tmp_path / "drive_1.bag")) == ["drive_1"]
    with pytest.raises(CurationError, match="no .mcap files"):
        find_recordings("mcap", tmp_path)
    with pytest.raises(CurationError, match="no ROS1 .bag files"):
        find_recordings("rosbag", tmp_path / "notes")
    with pytest.raises(CurationError, match="no such file"):
        find_recordings("rosbag", tmp_path / "missing")


def test_cloud_topic_choice_lists_candidates():
    topics = {"/a": TopicInfo("sensor_msgs/msg/PointCloud2", 10), "/b": TopicInfo("sensor_msgs/msg/PointCloud2", 3),
              "/imu": TopicInfo("sensor_msgs/msg/Imu", 100)}
    with pytest.raises(CurationError, match=r"2 PointCloud2 topics, choose one with --topic: /a \(10 messages\), /b \(3 messages\)"):
        select_cloud_topic(topics, None, "x.bag")
    assert select_cloud_topic(topics, "/b", "x.bag") == "/b"
    with pytest.raises(CurationError, match="no topic '/c'"):
        select_cloud_topic(topics, "/c", "x.bag")
    with pytest.raises(CurationError, match="'/imu' is sensor_msgs/msg/Imu"):
        select_cloud_topic(topics, "/imu", "x.bag")
    with pytest.raises(CurationError, match=r"no sensor_msgs/PointCloud2 topic \(topics: /imu"):
        select_cloud_topic({"/imu": topics["/imu"]}, None, "x.bag")


def test_pose_source_resolution():
    topics = {"/tf": TopicInfo("tf2_msgs/msg/TFMessage", 5), "/odom": TopicInfo("nav_msgs/msg/Odometry", 5)}
    assert resolve_pose_source("auto", "poses.txt", None, topics, "x") == "file"
    assert resolve_pose_source("auto", None, "/odom", topics, "x") == "topic"
    assert resolve_pose_source("auto", None, None, topics, "x") == "tf"
    with pytest.raises(CurationError, match="no /tf.*--pose-source kiss-icp"):
        resolve_pose_source("auto", None, None, {"/odom": topics["/odom"]}, "x")
    with pytest.raises(CurationError, match=r"candidates: /odom \(nav_msgs/msg/Odometry\)"):
        resolve_pose_source("topic", None, "/tf", topics, "x")
    assert resolve_pose_source("kiss-icp", None, None, {}, "x") == "kiss-icp"
