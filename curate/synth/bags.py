"""The synthetic recording as a robot would log it: ROS1 bag, ROS2 bag (sqlite3 or mcap storage), bare MCAP.
(A little over 350 lines: 40 of them are this docstring, the contract the bag tests check.)

One synthetic sequence (curate.synth.lidar: the same scene, trajectory and per-frame noise as write_synthetic
with the same seed) becomes one recording with these topics:
- content.cloud_topic, sensor_msgs/PointCloud2 in content.lidar_frame, one per sweep, in the chosen
  pointcloud2 layout (per-point time in the layout's field and unit). Frame k's points are exactly the
  folder layout's PLY points (distorted=True, each column cast from its own pose) or the KITTI layout's
  .bin points (distorted=False, all columns from the frame pose), in the same order; an organized
  cloud (height = beams) holds the same points in row-major (beam, column) order with NaN for the
  missing returns.
- /tf_static, tf2_msgs/TFMessage, once at the start (latched in ROS1): base_frame -> lidar_frame, the
  fixed, non-identity EXTRINSIC (base-from-LiDAR).
- /tf, tf2_msgs/TFMessage: world_frame -> base_frame at tf_rate_hz, world-from-base = L(t) @ inv(EXTRINSIC)
  with L(t) the true world-from-LiDAR pose; samples cover [first sweep start - TF_MARGIN, last sweep
  end + TF_MARGIN] and are shifted by TF_PHASE of a period, so none lands on a scan stamp.
- content.odometry_topic, nav_msgs/Odometry (header.frame_id = world_frame, child_frame_id = base_frame)
  at the same samples, twist in the child frame; content.pose_stamped_topic, geometry_msgs/PoseStamped
  of the LiDAR in world_frame at the same samples.
- with content.extra_topics: /imu (sensor_msgs/Imu of base_frame at the tf samples: orientation,
  angular velocity, gravity as acceleration) and /status (std_msgs/String once per sweep), which a
  reader of clouds and poses must skip.

Times: synthetic time t (curate.synth.lidar: frame k at t_k = (k + 1) / rate_hz, the END of its sweep
[t_k - T, t_k]) is logged as EPOCH_NS + t in ns. The cloud's header stamp is t_k (stamp_at "end") or
t_k - T ("start"); per-point times are the columns' firing times (t_k for every point without
distortion), written by encode_pointcloud2 in the layout's unit relative to the stamp (or absolute).
A layout whose relative times are unsigned (Ouster's uint32 ns `t`, counting from the sweep start)
cannot hold the negative offsets of a distorted sweep stamped at its end: use stamp_at "start" (what
the Ouster driver does). Log time = header stamp + a fixed latency.

Containers (CONTAINERS): "rosbag1" (rosbags' rosbag1 Writer, noetic typestore, ROS1 serialization,
uncompressed 1 MiB chunks; split_every=N writes NAME_0.bag, NAME_1.bag, ... of N scans each, a part
starting at its first scan, /tf_static only in the first part, as `rosbag record --split` does),
"ros2-sqlite3" / "ros2-mcap" (rosbags' rosbag2 Writer, version 9 metadata, humble typestore, CDR),
"mcap" (a bare file from mcap's Writer: profile ros2, ros2msg schemas, cdr messages, zstd chunks of
bag_writers.MCAP_CHUNK_BYTES so that a truncated file keeps an intact prefix of chunks).

Truth (next to the recording, OUT + TRUTH_SUFFIX, an .npz written frame by frame): `truth_NNNNNN` =
frame k's points, same rows as the message's finite points, undistorted into the LiDAR frame at the
header stamp (pose lidar_poses[k]); plus stamps_ns, frame_times (header stamps, s since 1970),
lidar_poses (world-from-LiDAR at the stamps) and extrinsic.
"""

from __future__ import annotations

import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rap_model.seeding import rng

from ..errors import CurationError
from ..sources.bags.container import ns_to_seconds
from .bag_writers import McapSink, Messages, Rosbag1Sink, Rosbag2Sink
from .lidar import LidarModel, frame_times, render_scan, synthetic_sequence

CONTAINERS = ("rosbag1", "ros2-sqlite3", "ros2-mcap", "mcap")
STAMP_AT = ("end", "start")
TRUTH_SUFFIX = ".truth.npz"

EPOCH_NS = 1_700_000_000 * 1_000_000_000  # synthetic time 0 (Nov 2023): realistic uint32 seconds
CLOUD_LATENCY_NS = 8_000_000  # driver + transport delay of a cloud behind its header stamp
TF_LATENCY_NS = 1_000_000  # of the pose, odometry and IMU messages
STATUS_LATENCY_NS = 9_000_000  # of /status: after the cloud's, as two topics rarely share a log time
TF_MARGIN = 0.1  # s of /tf before the first sweep and after the last
TF_PHASE = 0.37  # of a tf period: the tf samples are offset from the scan stamps


def _extrinsic() -> np.ndarray:
    """base_link-from-LiDAR: mounted 1.1 m ahead of and 1.45 m above base_link, yawed 5 deg, pitched
    2 deg down and rolled 1 deg (rotation Rz Ry Rx), so that a missing or inverted extrinsic shows."""
    from scipy.spatial.transform import Rotation

    transform = np.eye(4)
    transform[:3, :3] = Rotation.from_euler("ZYX", [5.0, 2.0, -1.0], degrees=True).as_matrix()
    transform[:3, 3] = [1.1, -0.05, 1.45]
    return transform


EXTRINSIC = _extrinsic()


@dataclass(frozen=True)
class BagContent:
    cloud_topic: str = "/points"
    lidar_frame: str = "lidar"
    base_frame: str = "base_link"
    world_frame: str = "map"  # /tf chain: map -> base_link (dynamic), base_link -> lidar (static)
    layout: str = "velodyne"  # curate.sources.bags.pointcloud2.DRIVER_LAYOUTS name (float s offsets: any stamp_at)
    tf_rate_hz: float = 50.0  # /tf samples of map -> base_link, NOT aligned with the scan stamps
    odometry_topic: str | None = "/odom"  # nav_msgs/Odometry of base_link in map at the tf samples
    pose_stamped_topic: str | None = None  # geometry_msgs/PoseStamped of the LiDAR at the tf samples
    organized: bool = False  # height = beams (an Ouster-like organized cloud incl. NaN for missing returns)
    stamp_at: str = "end"  # header stamp at the sweep "end" (like the synthetic frame time) or "start"
    extra_topics: bool = True  # an /imu sensor_msgs/Imu and a /status std_msgs/String topic, to be skipped
    bigendian: bool = False  # cloud bytes big-endian (is_bigendian), e.g. for the xyz64_be_us layout

    def topics(self) -> dict[str, str]:
        """Topic -> rosbags msgtype, in connection order; CurationError when two topics share a name."""
        topics = [("/tf_static", "tf2_msgs/msg/TFMessage"), ("/tf", "tf2_msgs/msg/TFMessage"),
                  (self.cloud_topic, "sensor_msgs/msg/PointCloud2"), (self.odometry_topic, "nav_msgs/msg/Odometry"),
                  (self.pose_stamped_topic, "geometry_msgs/msg/PoseStamped")]
        if self.extra_topics:
            topics += [("/imu", "sensor_msgs/msg/Imu"), ("/status", "std_msgs/msg/String")]
        names = [topic for topic, _ in topics if topic]
        if len(set(names)) < len(names):
            raise CurationError(f"synth: topic names collide ({', '.join(names)}); give each topic its own name")
        return {topic: msgtype for topic, msgtype in topics if topic}


def truncate_file(path: str | Path, fraction: float) -> None:
    """Keep the first `fraction` (0 <= fraction < 1) of the file's bytes, like a recording cut off mid-write."""
    path = Path(path)
    if not 0.0 <= fraction < 1.0:
        raise CurationError(f"{path}: truncation fraction must be in [0, 1) (got {fraction})")
    if not path.is_file():
        raise CurationError(f"{path}: no such file to truncate")
    with path.open("r+b") as f:
        f.truncate(int(path.stat().st_size * fraction))


# ------------------------------------------------------------------------------------------------ frames


def _pixel_order(points: np.ndarray, lidar: LidarModel) -> tuple[np.ndarray, np.ndarray]:
    """(beam, column) of each point of a rendered scan, from its direction in its column's sensor frame.

    render_scan keeps only the valid returns of the (column, beam) grid; range noise is radial, so each
    point's direction is its ray's, and beams and columns (>= 0.1 deg apart) are told apart exactly."""
    direction = points.astype(np.float64)
    azimuth = np.arctan2(direction[:, 1], direction[:, 0])
    column = np.rint((np.pi - azimuth) * lidar.columns / (2 * np.pi)).astype(np.int64) % lidar.columns
    elevation = np.degrees(np.arcsin(direction[:, 2] / np.linalg.norm(direction, axis=1)))
    span = lidar.fov_up_deg - lidar.fov_down_deg
    scale = (lidar.beams - 1) / span if lidar.beams > 1 else 0.0
    beam = np.clip(np.rint((lidar.fov_up_deg - elevation) * scale), 0, lidar.beams - 1).astype(np.int64)
    if (np.diff(column * lidar.beams + beam) <= 0).any():
        raise RuntimeError("synth: rendered points are not in (column, beam) scan order")
    return beam, column


def _cloud_arrays(scan, lidar: LidarModel, organized: bool, column_time: np.ndarray):
    """Points, intensity and time after the stamp [s] of each point of the message, and the order of the
    scan's points in it. Organized: the (beams x columns) image in row-major order, NaN where no return."""
    beam, column = _pixel_order(scan.points, lidar)
    if not organized:
        return scan.points, scan.intensity, column_time[column], np.arange(len(scan.points))
    pixels = lidar.beams * lidar.columns
    row_major = beam * lidar.columns + column
    points = np.full((pixels, 3), np.nan, dtype=np.float32)
    points[row_major] = scan.points
    intensity = np.zeros(pixels, dtype=np.float32)
    intensity[row_major] = scan.intensity
    return points, intensity, np.tile(column_time, lidar.beams), np.argsort(row_major)


def _body_rates(trajectory, times: np.ndarray, extrinsic: np.ndarray, step: float = 1e-3):
    """Linear and angular velocity of base_link in its own frame (central differences of the truth)."""
    from scipy.spatial.transform import Rotation

    before = trajectory.poses(times - step) @ np.linalg.inv(extrinsic)
    after = trajectory.poses(times + step) @ np.linalg.inv(extrinsic)
    now = trajectory.poses(times) @ np.linalg.inv(extrinsic)
    world_velocity = (after[:, :3, 3] - before[:, :3, 3]) / (2 * step)
    linear = np.einsum("nji,nj->ni", now[:, :3, :3], world_velocity)
    turn = np.swapaxes(before[:, :3, :3], 1, 2) @ after[:, :3, :3]
    angular = Rotation.from_matrix(turn).as_rotvec() / (2 * step)
    return linear, angular


# ------------------------------------------------------------------------------------------------ writing


def _recording_paths(out: Path, container: str, frames: int, split_every: int | None) -> list[Path]:
    if container == "rosbag1":
        if out.suffix != ".bag":
            raise CurationError(f"{out}: a ROS1 bag's name must end in .bag")
        if split_every is None:
            return [out]
        parts = -(-frames // split_every)
        return [out.with_name(f"{out.stem}_{i}.bag") for i in range(parts)]
    if container == "mcap" and out.suffix != ".mcap":
        raise CurationError(f"{out}: a bare MCAP's name must end in .mcap")
    return [out]


def _check_arguments(container: str, frames: int, distorted: bool, content: BagContent, lidar: LidarModel,
                     split_every: int | None):
    """The cloud layout; CurationError for anything that cannot be written."""
    from ..sources.bags.pointcloud2 import DRIVER_LAYOUTS, POINTFIELD_DTYPES

    if container not in CONTAINERS:
        raise CurationError(f"synth: unknown container {container!r}; expected one of {', '.join(CONTAINERS)}")
    if content.layout not in DRIVER_LAYOUTS:
        raise CurationError(f"synth: unknown PointCloud2 layout {content.layout!r}; expected one of {', '.join(DRIVER_LAYOUTS)}")
    if content.stamp_at not in STAMP_AT:
        raise CurationError(f"synth: stamp_at must be one of {', '.join(STAMP_AT)} (got {content.stamp_at!r})")
    if frames < 1:
        raise CurationError(f"synth: frames must be at least 1 (got {frames})")
    if lidar.columns < 2 or lidar.beams < 1:
        raise CurationError("synth: the LiDAR needs at least 2 columns and 1 beam")
    if not content.tf_rate_hz > 0:
        raise CurationError(f"synth: tf_rate_hz must be positive (got {content.tf_rate_hz})")
    if split_every is not None and (container != "rosbag1" or split_every < 1):
        raise CurationError(f"synth: split_every={split_every} needs container rosbag1 and at least 1 scan per part")
    layout = DRIVER_LAYOUTS[content.layout]
    time_kinds = [np.dtype(POINTFIELD_DTYPES[f.datatype]).kind for f in layout.fields if f.name == layout.time_field]
    if distorted and content.stamp_at == "end" and layout.time_relative and time_kinds == ["u"]:
        raise CurationError(f"synth: layout {content.layout!r} stores unsigned times after the stamp "
                            f"({layout.time_field!r}), which cannot hold a sweep stamped at its end; use stamp_at 'start'")
    content.topics()
    return layout


def _tf_sample_ns(times: np.ndarray, period: float, rate_hz: float) -> np.ndarray:
    """Epoch ns of the /tf samples: every 1 / rate_hz over [first sweep start - TF_MARGIN, last sweep
    end + TF_MARGIN], offset by TF_PHASE of a tf period from the scan grid."""
    step = 1.0 / rate_hz
    first = times[0] - period - TF_MARGIN - TF_PHASE * step
    count = int(np.ceil((times[-1] + TF_MARGIN - first) / step)) + 1
    return EPOCH_NS + np.rint((first + np.arange(count) * step) * 1e9).astype(np.int64)


def _schedule(content: BagContent, tf_ns: np.ndarray, stamps_ns: np.ndarray, sweep_end_ns: np.ndarray) -> list:
    """(log time, tie-break, topic, index) of every message, in log-time order."""
    schedule = [(int(tf_ns[0]), 0, "/tf_static", 0)]
    for topic in ("/tf", content.odometry_topic, content.pose_stamped_topic, "/imu" if content.extra_topics else None):
        if topic:
            schedule += [(int(ns) + TF_LATENCY_NS, 1, topic, i) for i, ns in enumerate(tf_ns)]
    schedule += [(int(ns) + CLOUD_LATENCY_NS, 2, content.cloud_topic, k) for k, ns in enumerate(stamps_ns)]
    if content.extra_topics:
        schedule += [(int(ns) + STATUS_LATENCY_NS, 3, "/status", k) for k, ns in enumerate(sweep_end_ns)]
    return sorted(schedule)


def write_synthetic_bag(
    out: str | Path,
    container: str,
    *,
    frames: int,
    seed: int = 0,
    sequence: str = "00",
    distorted: bool = True,
    content: BagContent = BagContent(),
    lidar: LidarModel = LidarModel(),
    split_every: int | None = None,
) -> dict:
    """Write synthetic sequence `sequence` as one recording at `out` (see the module docstring).

    rosbag1: `out` is a .bag file (split_every=N: OUT-STEM_0.bag, OUT-STEM_1.bag, ..., N scans each);
    ros2-sqlite3 / ros2-mcap: `out` is a bag folder (metadata.yaml); mcap: `out` is a bare .mcap file.
    Returns container, layout, files (the paths to open: the bag parts, the ROS2 folder or the .mcap),
    truth_points (the .npz path), topics (topic -> msgtype), counts (messages per topic), stamps_ns,
    frame_times (header stamps, s), lidar_poses ((M, 4, 4) world-from-LiDAR at the stamps), extrinsic
    (base-from-LiDAR), points_per_scan (finite points of each cloud), epoch_ns, sweep_period.
    """
    from ..sources.bags.pointcloud2 import encode_pointcloud2

    out = Path(out)
    layout = _check_arguments(container, frames, distorted, content, lidar, split_every)
    paths = _recording_paths(out, container, frames, split_every)
    truth_path = out.with_name(out.name + TRUTH_SUFFIX)
    taken = [str(p) for p in [*paths, truth_path] if p.exists()]
    if taken:
        raise CurationError(f"{out}: already exists ({', '.join(taken)}); choose a new output path")
    out.parent.mkdir(parents=True, exist_ok=True)

    trajectory, scene = synthetic_sequence(seed, sequence, lidar)
    raycaster, reflectivity = scene.raycaster()
    directions = lidar.directions()
    times = frame_times(frames, lidar)
    period = lidar.period
    stamp_times = times if content.stamp_at == "end" else times - period
    stamps_ns = EPOCH_NS + np.rint(stamp_times * 1e9).astype(np.int64)
    lidar_poses = trajectory.poses(stamp_times)
    sweep_end_ns = EPOCH_NS + np.rint(times * 1e9).astype(np.int64)
    # Firing time of each column after the stamp, exact in sign (a start-stamped sweep's first column
    # is 0, not -1 ns): absolute times are stamp + this, and stay >= the stamp in float64 seconds.
    column_offsets = lidar.column_offsets() if distorted else np.zeros(lidar.columns)
    column_time = (sweep_end_ns[0] - stamps_ns[0]) * 1e-9 + column_offsets

    tf_ns = _tf_sample_ns(times, period, content.tf_rate_hz)
    tf_times = (tf_ns - EPOCH_NS) * 1e-9
    lidar_at_tf = trajectory.poses(tf_times)
    base_at_tf = lidar_at_tf @ np.linalg.inv(EXTRINSIC)
    linear, angular = _body_rates(trajectory, tf_times, EXTRINSIC)

    messages = Messages(ros1=container == "rosbag1")
    topics = content.topics()
    points_per_scan = []

    def cloud(k: int):
        scan = render_scan(raycaster, reflectivity, lidar, trajectory, float(times[k]), distorted,
                           rng(seed, sequence, 3, k), directions)
        stamp = float(ns_to_seconds(stamps_ns[k]))
        points, intensity, after_stamp, order = _cloud_arrays(scan, lidar, content.organized, column_time)
        truth = scan.truth[order]
        if content.stamp_at != "end":  # truth into the LiDAR frame at the stamp
            relative = np.linalg.inv(lidar_poses[k]) @ trajectory.poses(times[k : k + 1])[0]
            truth = (truth.astype(np.float64) @ relative[:3, :3].T + relative[:3, 3]).astype(np.float32)
        encoded = encode_pointcloud2(points, layout, stamp=stamp,
                                     point_time=stamp + after_stamp if layout.time_field else None,
                                     intensity=intensity if any(f.name == "intensity" for f in layout.fields) else None,
                                     height=lidar.beams if content.organized else 1, bigendian=content.bigendian)
        with truth_zip.open(f"truth_{k:06d}.npy", "w", force_zip64=True) as f:
            np.lib.format.write_array(f, np.ascontiguousarray(truth))
        points_per_scan.append(len(truth))
        return messages.cloud(int(stamps_ns[k]), content.lidar_frame, encoded, k)

    build = {
        "/tf_static": lambda i: messages.tf(int(tf_ns[0]), content.base_frame, content.lidar_frame, EXTRINSIC, 0),
        "/tf": lambda i: messages.tf(int(tf_ns[i]), content.world_frame, content.base_frame, base_at_tf[i], i),
        content.cloud_topic: cloud,
        "/imu": lambda i: messages.imu(int(tf_ns[i]), content.base_frame, base_at_tf[i], angular[i], i),
        "/status": lambda k: messages.string(f"synthetic sequence {sequence} frame {k}"),
    }
    if content.odometry_topic:
        build[content.odometry_topic] = lambda i: messages.odometry(
            int(tf_ns[i]), content.world_frame, content.base_frame, base_at_tf[i], linear[i], angular[i], i)
    if content.pose_stamped_topic:
        build[content.pose_stamped_topic] = lambda i: messages.pose_stamped(
            int(tf_ns[i]), content.world_frame, lidar_at_tf[i], i)

    if container == "rosbag1":
        sink = Rosbag1Sink(paths, messages, topics)
    elif container == "mcap":
        sink = McapSink(out, messages, topics)
    else:
        sink = Rosbag2Sink(out, container.removeprefix("ros2-"), messages, topics)
    counts = dict.fromkeys(topics, 0)
    try:
        with zipfile.ZipFile(truth_path, "w") as truth_zip:
            try:
                # Messages are built as they are written: one cloud in memory at a time.
                for log_ns, _, topic, index in _schedule(content, tf_ns, stamps_ns, sweep_end_ns):
                    if split_every and topic == content.cloud_topic and index and index % split_every == 0:
                        sink.split()
                    sink.write(topic, log_ns, messages.serialize(build[topic](index)))
                    counts[topic] += 1
            finally:
                sink.close()
            summary = {"stamps_ns": stamps_ns, "frame_times": ns_to_seconds(stamps_ns), "lidar_poses": lidar_poses,
                       "extrinsic": EXTRINSIC}
            for name, array in summary.items():
                with truth_zip.open(f"{name}.npy", "w") as f:
                    np.lib.format.write_array(f, np.ascontiguousarray(array))
    except BaseException:
        # An interrupted or failed write leaves nothing behind that looks like a recording.
        for path in [*paths, truth_path]:
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink(missing_ok=True)
        raise
    return {
        "container": container,
        "layout": content.layout,
        "files": paths,
        "truth_points": truth_path,
        "topics": topics,
        "counts": counts,
        **summary,
        "points_per_scan": points_per_scan,
        "epoch_ns": EPOCH_NS,
        "sweep_period": period,
    }
