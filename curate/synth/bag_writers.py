"""The containers write_synthetic_bag writes: rosbags message objects of one ROS version and their
serialization (Messages), and one sink per container that writes the serialized messages at their log
times (Rosbag1Sink, Rosbag2Sink, McapSink).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..sources.poses_io import matrix_to_quaternion

GRAVITY = 9.80665
MCAP_CHUNK_BYTES = 256 * 1024  # small chunks: a truncated bare MCAP keeps an intact prefix of them

ROS1_TFMESSAGE = "geometry_msgs/TransformStamped[] transforms\n"  # tf2_msgs/TFMessage, absent from rosbags' noetic store


# ---------------------------------------------------------------------------------------------- messages


class Messages:
    """rosbags message objects of one ROS version, and their serialization for the container."""

    def __init__(self, ros1: bool):
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        self.ros1 = ros1
        self.store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        if ros1:
            self.store.register(get_types_from_msg(ROS1_TFMESSAGE, "tf2_msgs/msg/TFMessage"))
        self.types = self.store.types

    def serialize(self, message) -> bytes:
        serialize = self.store.serialize_ros1 if self.ros1 else self.store.serialize_cdr
        return bytes(serialize(message, message.__msgtype__))

    def header(self, stamp_ns: int, frame_id: str, seq: int):
        stamp = self.types["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
        if self.ros1:
            return self.types["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame_id)
        return self.types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def vector(self, v: np.ndarray):
        return self.types["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quaternion(self, rotation: np.ndarray):
        x, y, z, w = matrix_to_quaternion(rotation)
        return self.types["geometry_msgs/msg/Quaternion"](x=float(x), y=float(y), z=float(z), w=float(w))

    def pose(self, pose: np.ndarray):
        t = pose[:3, 3]
        position = self.types["geometry_msgs/msg/Point"](x=float(t[0]), y=float(t[1]), z=float(t[2]))
        return self.types["geometry_msgs/msg/Pose"](position=position, orientation=self.quaternion(pose[:3, :3]))

    def tf(self, stamp_ns: int, parent: str, child: str, pose: np.ndarray, seq: int):
        transform = self.types["geometry_msgs/msg/Transform"](translation=self.vector(pose[:3, 3]),
                                                              rotation=self.quaternion(pose[:3, :3]))
        stamped = self.types["geometry_msgs/msg/TransformStamped"](header=self.header(stamp_ns, parent, seq),
                                                                   child_frame_id=child, transform=transform)
        return self.types["tf2_msgs/msg/TFMessage"](transforms=[stamped])

    def odometry(self, stamp_ns: int, parent: str, child: str, pose: np.ndarray, linear: np.ndarray,
                 angular: np.ndarray, seq: int):
        twist = self.types["geometry_msgs/msg/Twist"](linear=self.vector(linear), angular=self.vector(angular))
        return self.types["nav_msgs/msg/Odometry"](
            header=self.header(stamp_ns, parent, seq), child_frame_id=child,
            pose=self.types["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(pose), covariance=np.zeros(36)),
            twist=self.types["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
        )

    def pose_stamped(self, stamp_ns: int, frame: str, pose: np.ndarray, seq: int):
        return self.types["geometry_msgs/msg/PoseStamped"](header=self.header(stamp_ns, frame, seq), pose=self.pose(pose))

    def imu(self, stamp_ns: int, frame: str, pose: np.ndarray, angular: np.ndarray, seq: int):
        return self.types["sensor_msgs/msg/Imu"](
            header=self.header(stamp_ns, frame, seq), orientation=self.quaternion(pose[:3, :3]),
            orientation_covariance=np.zeros(9), angular_velocity=self.vector(angular),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=self.vector(pose[:3, :3].T @ [0.0, 0.0, GRAVITY]),
            linear_acceleration_covariance=np.zeros(9),
        )

    def string(self, text: str):
        return self.types["std_msgs/msg/String"](data=text)

    def cloud(self, stamp_ns: int, frame: str, encoded, seq: int):
        fields = [self.types["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
                  for f in encoded.fields]
        return self.types["sensor_msgs/msg/PointCloud2"](
            header=self.header(stamp_ns, frame, seq), height=encoded.height, width=encoded.width, fields=fields,
            is_bigendian=encoded.is_bigendian, point_step=encoded.point_step, row_step=encoded.row_step,
            data=np.ascontiguousarray(encoded.data, dtype=np.uint8).reshape(-1), is_dense=encoded.is_dense,
        )


# ------------------------------------------------------------------------------------------------- sinks


class Rosbag1Sink:
    """ROS1 bag file(s); `split()` starts the next part, like `rosbag record --split`."""

    def __init__(self, paths: list[Path], messages: Messages, topics: dict[str, str]):
        self.paths, self.messages, self.topics = paths, messages, topics
        self.part = -1
        self.writer = None
        self.split()

    def split(self) -> None:
        from rosbags.rosbag1 import Writer

        self.close()
        self.part += 1
        self.writer = Writer(self.paths[self.part])
        self.writer.open()
        self.connections = {}  # added as their first message comes, like the recorder does

    def write(self, topic: str, log_ns: int, data: bytes) -> None:
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(
                topic, self.topics[topic], typestore=self.messages.store, latching=1 if topic == "/tf_static" else None)
        self.writer.write(self.connections[topic], log_ns, data)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


class Rosbag2Sink:
    def __init__(self, path: Path, storage: str, messages: Messages, topics: dict[str, str]):
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
        self.writer = Writer(path, version=Writer.VERSION_LATEST, storage_plugin=plugin)
        self.writer.open()
        self.connections = {topic: self.writer.add_connection(topic, msgtype, typestore=messages.store)
                            for topic, msgtype in topics.items()}

    def write(self, topic: str, log_ns: int, data: bytes) -> None:
        self.writer.write(self.connections[topic], log_ns, data)

    def close(self) -> None:
        self.writer.close()


class McapSink:
    """A bare MCAP of the ros2 profile: ros2msg schemas (rosbags' msgdef text), cdr messages, zstd chunks."""

    def __init__(self, path: Path, messages: Messages, topics: dict[str, str]):
        from mcap.writer import CompressionType, Writer

        self.file = path.open("xb")
        self.writer = Writer(self.file, chunk_size=MCAP_CHUNK_BYTES, compression=CompressionType.ZSTD)
        # The file header's writer name: the module's old path, kept so that the recordings stay byte-identical.
        self.writer.start(profile="ros2", library="curate.synth_bags")
        schemas = {}
        self.channels, self.sequence = {}, {}
        for topic, msgtype in topics.items():
            if msgtype not in schemas:
                msgdef, _ = messages.store.generate_msgdef(msgtype, ros_version=2)
                schemas[msgtype] = self.writer.register_schema(msgtype, "ros2msg", msgdef.encode())
            self.channels[topic] = self.writer.register_channel(topic, "cdr", schemas[msgtype])
            self.sequence[topic] = 0

    def write(self, topic: str, log_ns: int, data: bytes) -> None:
        self.writer.add_message(self.channels[topic], log_time=log_ns, data=data, publish_time=log_ns,
                                sequence=self.sequence[topic])
        self.sequence[topic] += 1

    def close(self) -> None:
        self.writer.finish()
        self.file.close()
