"""Where a recording's LiDAR trajectory comes from, as time-stamped world-from-LiDAR samples.

- "tf": /tf and /tf_static along base_frame ... lidar_frame, sampled wherever a dynamic edge of the
  chain has a sample (so deskewing sees the full tf rate);
- "topic": a nav_msgs/Odometry or geometry_msgs/PoseStamped topic; poses of another frame than the
  LiDAR's (Odometry's child_frame_id, or `pose_frame`) are moved onto it by the static tf chain;
- "file": a trajectory file (curate.sources.poses_io): TUM gives its own times, one-pose-per-line
  formats (KITTI, 4x4) give one pose per scan message, in order;
- "kiss-icp": LiDAR odometry over the recording (curate.sources.bags.odometry).
A trajectory only answers for times within its samples (`covers`); frames outside are dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...errors import CurationError
from ...stages.deskew import increasing_samples, interpolate_pose
from ..poses_io import read_poses
from .container import ns_to_seconds
from .transforms import TransformBuffer, pose_matrix

POSE_MSGTYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped")
COVER_TOLERANCE = 1e-6  # s


@dataclass
class Trajectory:
    times: np.ndarray  # (N,) float64 [s]; sorted, of equal times the last kept, when made
    poses: np.ndarray  # (N, 4, 4) world-from-LiDAR
    origin: dict  # where it came from, for the sample metadata

    def __post_init__(self):
        self.times, self.poses = increasing_samples(self.times, self.poses)

    def covers(self, times: np.ndarray) -> np.ndarray:
        # A sample written at a scan's stamp (a text file, another clock conversion) may differ from it
        # in the last bits: such a scan is covered, not dropped.
        return (times >= self.times[0] - COVER_TOLERANCE) & (times <= self.times[-1] + COVER_TOLERANCE)

    def at(self, times: np.ndarray) -> np.ndarray:
        return interpolate_pose(self.times, self.poses, np.asarray(times, dtype=np.float64))


def tf_trajectory(buffer: TransformBuffer, base_frame: str | None, lidar_frame: str) -> Trajectory:
    if lidar_frame not in buffer.frames:
        raise CurationError(f"tf: no frame {lidar_frame!r} in /tf or /tf_static "
                            f"(frames: {', '.join(sorted(buffer.frames)) or 'none'}); pass --lidar-frame")
    base = base_frame or buffer.root(lidar_frame)
    up, down = buffer.chain(base, lidar_frame)
    times = buffer.sample_times(base, lidar_frame)
    if len(times) == 0:
        lo, hi = buffer.coverage(base, lidar_frame)
        reason = "only static transforms" if np.isinf(lo) else f"dynamic edges never overlap in time ({lo:.3f} > {hi:.3f})"
        raise CurationError(f"tf: the chain {base!r} <- {lidar_frame!r} has {reason}: no trajectory")
    origin = {"from": "tf", "base_frame": base, "lidar_frame": lidar_frame,
              "chain": up + list(reversed(down[:-1])), "samples": int(len(times))}
    return Trajectory(times, buffer.lookup(base, lidar_frame, times), origin)


@dataclass
class PoseSamples:
    """A pose topic's messages, in arrival order."""

    topic: str
    msgtype: str
    stamps: list  # ns
    poses: list
    parent: str = ""
    child: str = ""

    def add(self, message) -> None:
        stamp = message.header.stamp
        self.stamps.append(stamp.sec * 1_000_000_000 + stamp.nanosec)
        pose = message.pose.pose if self.msgtype == "nav_msgs/msg/Odometry" else message.pose
        self.poses.append(pose_matrix(pose))
        self.parent = message.header.frame_id.lstrip("/")
        if self.msgtype == "nav_msgs/msg/Odometry":
            self.child = message.child_frame_id.lstrip("/")


def topic_trajectory(samples: PoseSamples, buffer: TransformBuffer, lidar_frame: str, pose_frame: str | None) -> Trajectory:
    if not samples.stamps:
        raise CurationError(f"{samples.topic}: no pose messages")
    posed = pose_frame or samples.child or lidar_frame
    poses = np.stack(samples.poses)
    origin = {"from": "topic", "topic": samples.topic, "msgtype": samples.msgtype, "world_frame": samples.parent,
              "pose_frame": posed, "lidar_frame": lidar_frame}
    if posed != lidar_frame:
        joined = {posed, lidar_frame} <= buffer.frames and np.isinf(buffer.coverage(posed, lidar_frame)[0])
        if not joined:
            raise CurationError(
                f"{samples.topic}: poses are of frame {posed!r}, the clouds of {lidar_frame!r}, and no static tf "
                f"chain joins them; pass --pose-frame {lidar_frame} if the poses are the LiDAR's"
            )
        extrinsic = buffer.lookup(posed, lidar_frame, np.zeros(1))[0]
        poses = poses @ extrinsic
        origin["extrinsic"] = extrinsic.round(9).tolist()
    trajectory = Trajectory(ns_to_seconds(samples.stamps), poses, origin)
    origin["samples"] = int(len(trajectory.times))
    return trajectory


def file_trajectory(path, scan_times: np.ndarray) -> Trajectory:
    """A trajectory file's LiDAR poses; `scan_times` are the scan messages' stamps, for formats without times."""
    try:
        pose_file = read_poses(path)
    except ValueError as e:
        raise CurationError(str(e)) from None
    origin = {"from": "file", "path": str(pose_file.path.resolve()), "format": pose_file.format}
    if pose_file.times is not None:
        return Trajectory(pose_file.times, pose_file.poses, origin)
    if len(pose_file.poses) != len(scan_times):
        raise CurationError(f"{path}: {len(pose_file.poses)} poses ({pose_file.format}, one per scan) for "
                            f"{len(scan_times)} scan messages")
    return Trajectory(scan_times, pose_file.poses, origin)
