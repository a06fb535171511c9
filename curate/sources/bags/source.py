"""A ROS1/ROS2 bag or MCAP recording as a curate.frames.FrameSource, from its saved RecordingIndex.

Frame i is the i-th kept scan message in stamp order; its time is the header stamp and its pose the
trajectory interpolated there. read(i) fetches that one message through the container's index,
deserializes and decodes it (curate.sources.bags.pointcloud2), with absolute per-point times when
the cloud has a time field, so the pipeline deskews it from its own point times and the trajectory.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ...config import POSE_SOURCES, TIME_UNITS, RecordingConfig
from ...errors import FrameError
from ...frames import Frame
from ..base import PosedFrames
from ..registry import PrepareContext, SourceOption, SourceSpec, SourceType, register
from .container import open_container
from .files import find_recordings
from .index import RecordingIndex, ensure_index


class RecordingSource(PosedFrames):
    deskewed = False  # robot recordings carry raw sweeps

    def __init__(self, index_path: str | Path, *, dataset: str, layout: str, recording: RecordingConfig | None = None):
        self.index_path = Path(index_path)
        self.index = RecordingIndex.load(self.index_path)
        self.dataset = dataset
        self.layout = layout
        self.sequence = self.index.files.name
        self.recording = recording or RecordingConfig()  # the per-point time unit and field
        self._times = self.index.times
        self._poses = self.index.poses
        self._times.setflags(write=False)
        self._poses.setflags(write=False)
        self._reader = None

    @property
    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """The tf / odometry samples at their full rate, not only the frames' poses."""
        return self.index.trajectory.times, self.index.trajectory.poses

    def read(self, index: int) -> Frame:
        from .pointcloud2 import decode_pointcloud2

        self._check_index(index)
        if self._reader is None:
            self._reader = open_container(self.index.files, self.index.info.get("catalog") or None)
        where = f"sequence {self.sequence} frame {index} ({self.index.topic} at {self._times[index]:.6f} s)"
        try:
            data = self._reader.read(self.index.topic, tuple(int(v) for v in self.index.locators[index]))
            message = self._reader.deserialize(data, self.index.msgtype)
            cloud = decode_pointcloud2(message, stamp=float(self._times[index]), sweep_period=self.index.sweep_period,
                                       time_unit=self.recording.point_time_unit,
                                       time_field=self.recording.point_time_field)
        except Exception as e:  # whatever a damaged message breaks in the reader, it is this frame's fault
            raise FrameError(f"{where}: {e}", self.sequence, index) from None
        if len(cloud.points) == 0:
            raise FrameError(f"{where}: no finite points", self.sequence, index)
        return Frame(index=index, time=float(self._times[index]), pose=self._poses[index].copy(),
                     points=cloud.points, point_time=cloud.point_time)

    def describe(self) -> dict:
        info = self.index.info
        return {
            "dataset": self.dataset,
            "sequence": self.sequence,
            "layout": self.layout,
            **self.index.files.describe(),
            "topic": self.index.topic,
            "lidar_frame": info["lidar_frame"],
            "frames": len(self),
            "messages": info["messages"],
            "dropped": info["dropped"],
            "poses": self.index.trajectory.origin,
            "sweep_period": self.index.sweep_period,
            "point_time": {"unit": self.recording.point_time_unit, "field": self.recording.point_time_field},
            "warnings": info["warnings"],
            "deskewed": self.deskewed,
        }


def prepare_recording(spec: SourceSpec, context: PrepareContext) -> SourceSpec:
    """The recording's index, built once (or reused) in OUT/state/, for every process to open."""
    config = context.config
    files = find_recordings(spec.source_type, spec.root)[spec.sequence]
    path = context.state_dir / f"{spec.dataset}-{spec.sequence}.recording.npz"
    odometry = {"max_range": config.recording.odometry_max_range, "min_range": config.deskew.min_range,
                "threads": context.threads}
    ensure_index(path, files, config.recording, poses_file=spec.poses, odometry=odometry, progress=context.progress)
    return replace(spec, index=str(path), recording=config.recording)


def open_recording(spec: SourceSpec) -> RecordingSource:
    return RecordingSource(spec.index, dataset=spec.dataset, layout=spec.source_type, recording=spec.recording)


RECORDING_OPTIONS = (
    SourceOption("--topic", "topic", "PointCloud2 topic (default: the recording's only one)"),
    SourceOption("--pose-source", "poses", "auto (default): --poses FILE, else --pose-topic, else /tf; kiss-icp: "
                 "LiDAR odometry", POSE_SOURCES),
    SourceOption("--base-frame", "base_frame", "tf: the fixed frame (default: the root of the LiDAR's tf tree)"),
    SourceOption("--lidar-frame", "lidar_frame", "the LiDAR's tf frame (default: the clouds' header.frame_id)"),
    SourceOption("--pose-topic", "pose_topic", "nav_msgs/Odometry or geometry_msgs/PoseStamped topic"),
    SourceOption("--pose-frame", "pose_frame", "the frame the pose topic's poses are of (default: Odometry's child "
                 "frame, else the LiDAR's)"),
    SourceOption("--point-time-unit", "point_time_unit", "unit of the per-point time field (default: detected)",
                 TIME_UNITS),
)

for _name, _summary in (("rosbag", "ROS1 .bag files (split parts merged) and ROS2 bag folders (sqlite3, mcap)"),
                        ("mcap", "bare .mcap files (a truncated one is salvaged)")):
    register(SourceType(name=_name, summary=_summary, sequences=lambda root, name=_name: list(find_recordings(name, root)),
                        open=open_recording, prepare=prepare_recording, options=RECORDING_OPTIONS))
