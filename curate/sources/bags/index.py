"""The index of one recording: where each scan message is, its stamp and pose, and the trajectory.

Built once per recording in one streaming pass over the cloud topic and the pose topics (/tf,
/tf_static, or the pose topic): cloud messages are not deserialized (their header stamp is peeked
from the raw bytes), except the first, which checks the field layout before the long work starts.
Memory is bounded by the number of messages, not by their size. kiss-icp odometry, where asked for,
is the one extra pass that decodes every scan. The index is saved to a file (`save`, atomic) that
worker processes load instead of reading the recording again; `ensure_index` rebuilds it only when
the recording's files, the recording config or the poses file changed.
"""

from __future__ import annotations

import hashlib
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from rap_model.atomic_io import atomic_write

from ...errors import CurationError
from ..trajectory import Trajectory
from .container import header_stamp, ns_to_seconds, open_container
from .files import RecordingFiles
from .poses import POSE_MSGTYPES, PoseSamples, file_trajectory, tf_trajectory, topic_trajectory
from .transforms import TransformBuffer

INDEX_VERSION = 1
CLOUD_MSGTYPE = "sensor_msgs/msg/PointCloud2"
TF_MSGTYPE = "tf2_msgs/msg/TFMessage"
TF_TOPICS = ("/tf_static", "/tf")
DEFAULT_SWEEP_PERIOD = 0.1  # s, for a one-scan recording


@dataclass
class RecordingIndex:
    files: RecordingFiles
    topic: str
    msgtype: str
    locators: np.ndarray  # (M, 3) int64, the container's message locators of the kept frames
    stamps: np.ndarray  # (M,) int64 header stamps [ns], increasing
    poses: np.ndarray  # (M, 4, 4) world-from-LiDAR at the stamps
    trajectory: Trajectory  # the samples the poses were interpolated from (used for deskewing)
    sweep_period: float  # s, median stamp interval
    info: dict  # lidar frame, pose origin, message counts, dropped frames, warnings, container catalog

    @property
    def times(self) -> np.ndarray:
        return ns_to_seconds(self.stamps)

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        info = dict(self.info, files=asdict(self.files) | {"paths": [str(p) for p in self.files.paths]},
                    topic=self.topic, msgtype=self.msgtype, sweep_period=self.sweep_period,
                    trajectory_origin=self.trajectory.origin)
        with atomic_write(path) as f:
            np.savez(f, locators=self.locators, stamps=self.stamps, poses=self.poses,
                     trajectory_times=self.trajectory.times, trajectory_poses=self.trajectory.poses,
                     info=np.array(json.dumps(info)))

    @classmethod
    def load(cls, path: Path) -> RecordingIndex:
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
            info = json.loads(str(arrays["info"]))
        except (OSError, ValueError, KeyError) as e:
            raise CurationError(f"{path}: not a readable recording index ({e}); delete it to rebuild") from None
        files = info.pop("files")
        files = RecordingFiles(files["name"], files["container"], tuple(Path(p) for p in files["paths"]))
        trajectory = Trajectory(arrays["trajectory_times"], arrays["trajectory_poses"], info.pop("trajectory_origin"))
        return cls(files, info.pop("topic"), info.pop("msgtype"), arrays["locators"], arrays["stamps"],
                   arrays["poses"], trajectory, float(info.pop("sweep_period")), info)


def fingerprint(files: RecordingFiles, recording: dict, poses_file: str | None, odometry: dict) -> str:
    """What the index depends on: the files (path, size, mtime), the recording config, the poses file."""
    def stat(path: Path) -> list:
        members = sorted(path.iterdir()) if path.is_dir() else [path]
        return [[str(p.resolve()), p.stat().st_size, p.stat().st_mtime_ns] for p in members if p.is_file()]

    blob = json.dumps({"version": INDEX_VERSION, "files": [stat(p) for p in files.paths], "recording": recording,
                       "poses_file": stat(Path(poses_file)) if poses_file else None, "odometry": odometry},
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def select_cloud_topic(topics: dict, wanted: str | None, where: str) -> str:
    clouds = {t: info for t, info in topics.items() if info.msgtype == CLOUD_MSGTYPE}
    listing = ", ".join(f"{t} ({info.count} messages)" for t, info in sorted(clouds.items()))
    if wanted is not None:
        if wanted not in topics:
            raise CurationError(f"{where}: no topic {wanted!r}; PointCloud2 topics: {listing or 'none'}")
        if topics[wanted].msgtype != CLOUD_MSGTYPE:
            raise CurationError(f"{where}: topic {wanted!r} is {topics[wanted].msgtype}, not {CLOUD_MSGTYPE}; "
                                f"PointCloud2 topics: {listing or 'none'}")
        return wanted
    if not clouds:
        others = ", ".join(f"{t} ({i.msgtype})" for t, i in sorted(topics.items()))
        raise CurationError(f"{where}: no sensor_msgs/PointCloud2 topic (topics: {others or 'none'})")
    if len(clouds) > 1:
        raise CurationError(f"{where}: {len(clouds)} PointCloud2 topics, choose one with --topic: {listing}")
    return next(iter(clouds))


def resolve_pose_source(mode: str, poses_file: str | None, pose_topic: str | None, topics: dict, where: str) -> str:
    """auto: a given poses file, else a given pose topic, else /tf; never odometry unasked."""
    if mode == "auto":
        if poses_file:
            return "file"
        if pose_topic:
            return "topic"
        if "/tf" in topics:
            return "tf"
        raise CurationError(f"{where}: no poses: the recording has no /tf; pass --poses FILE, --pose-topic TOPIC "
                            f"or --pose-source kiss-icp (LiDAR odometry)")
    if mode == "file" and not poses_file:
        raise CurationError("--pose-source file needs --poses FILE")
    if mode == "topic":
        candidates = ", ".join(f"{t} ({i.msgtype})" for t, i in sorted(topics.items()) if i.msgtype in POSE_MSGTYPES)
        if not pose_topic:
            raise CurationError(f"--pose-source topic needs --pose-topic (candidates: {candidates or 'none'})")
        if pose_topic not in topics or topics[pose_topic].msgtype not in POSE_MSGTYPES:
            have = topics[pose_topic].msgtype if pose_topic in topics else "missing"
            raise CurationError(f"{where}: pose topic {pose_topic!r} is {have}; need nav_msgs/Odometry or "
                                f"geometry_msgs/PoseStamped (candidates: {candidates or 'none'})")
    if mode == "tf" and "/tf" not in topics:
        raise CurationError(f"{where}: --pose-source tf but the recording has no /tf topic")
    return mode


def _warn(message: str) -> None:
    tqdm.write(f"curate: warning: {message}", file=sys.stderr)


def build_index(files: RecordingFiles, recording, *, poses_file: str | None, odometry: dict, progress: bool = True) -> RecordingIndex:
    """recording: curate.config.RecordingConfig; odometry: kiss-icp's ranges and threads."""
    where = str(files.paths[0])
    reader = open_container(files)
    try:
        for message in reader.warnings:
            _warn(message)
        topic = select_cloud_topic(reader.topics, recording.topic, where)
        mode = resolve_pose_source(recording.poses, poses_file, recording.pose_topic, reader.topics, where)
        # tf gives the poses, or a pose topic's extrinsic; a file or odometry needs none of it.
        tf_topics = [t for t in TF_TOPICS if t in reader.topics and reader.topics[t].msgtype == TF_MSGTYPE
                     and mode in ("tf", "topic")]
        pose_samples = (PoseSamples(recording.pose_topic, reader.topics[recording.pose_topic].msgtype, [], [])
                        if mode == "topic" else None)
        topics = [topic] + tf_topics + ([pose_samples.topic] if pose_samples else [])
        msgtype = reader.topics[topic].msgtype

        buffer = TransformBuffer()
        locators, stamps = [], []
        lidar_frame = recording.lidar_frame
        total = sum(reader.topics[t].count for t in topics)
        bar = tqdm(total=total, desc=f"{files.name} index", unit="msg", disable=not progress, leave=False)
        for raw in reader.stream(topics):
            bar.update()
            if raw.topic == topic:
                try:
                    stamps.append(header_stamp(raw.data, reader.encoding))
                except Exception as e:  # a short or foreign message: nothing of it can be used
                    raise CurationError(f"{where}: {topic} message {len(stamps)}: no header stamp ({e})") from None
                locators.append(raw.locator)
                if len(stamps) == 1:  # the one cloud deserialized here: its frame and fields, before the long pass
                    first = reader.deserialize(raw.data, msgtype)
                    lidar_frame = lidar_frame or first.header.frame_id.lstrip("/")
                    names = [f.name for f in first.fields]
                    missing = [axis for axis in "xyz" if axis not in names]
                    if missing:
                        raise CurationError(f"{where}: {topic}: the clouds have no {', '.join(missing)} field "
                                            f"(fields: {', '.join(names) or 'none'})")
            elif raw.topic in TF_TOPICS:
                buffer.add(reader.deserialize(raw.data, TF_MSGTYPE), static=raw.topic == "/tf_static")
            else:
                pose_samples.add(reader.deserialize(raw.data, raw.msgtype))
        bar.close()
        if not stamps:
            raise CurationError(f"{where}: topic {topic} has no messages")
        message_stamps = np.asarray(stamps, dtype=np.int64)
        order = np.argsort(message_stamps, kind="stable")
        unique = np.append(True, message_stamps[order][1:] != message_stamps[order][:-1])
        order = order[unique]
        times = ns_to_seconds(message_stamps[order])
        sweep_period = float(np.median(np.diff(times))) if len(times) > 1 else DEFAULT_SWEEP_PERIOD

        if mode == "tf":
            trajectory = tf_trajectory(buffer, recording.base_frame, lidar_frame)
        elif mode == "topic":
            trajectory = topic_trajectory(pose_samples, buffer, lidar_frame, recording.pose_frame)
        elif mode == "file":
            trajectory = file_trajectory(poses_file, ns_to_seconds(message_stamps))
        else:
            trajectory = _odometry(reader, topic, msgtype, recording, sweep_period, odometry, len(message_stamps), progress)
        covered = trajectory.covers(times)
        if not covered.any():
            raise CurationError(trajectory.clock_mismatch(where, times))
        dropped = {"duplicate_stamp": int((~unique).sum()), "outside_trajectory": int((~covered).sum())}
        for reason, count in dropped.items():
            if count:
                _warn(f"{where}: {count} of {len(message_stamps)} scans dropped ({reason.replace('_', ' ')})")
        kept = order[covered]
        info = {"lidar_frame": lidar_frame, "pose_source": mode, "messages": int(len(message_stamps)),
                "dropped": dropped, "warnings": list(reader.warnings), "catalog": reader.catalog(),
                "encoding": reader.encoding, "topics": {t: [i.msgtype, i.count] for t, i in reader.topics.items()}}
        return RecordingIndex(files, topic, msgtype, np.asarray(locators, dtype=np.int64)[kept],
                              message_stamps[kept], trajectory.at(times[covered]), trajectory, sweep_period, info)
    finally:
        reader.close()


def _odometry(reader, topic: str, msgtype: str, recording, sweep_period: float, odometry: dict, total: int,
              progress: bool) -> Trajectory:
    from .odometry import kiss_icp_trajectory
    from .pointcloud2 import decode_pointcloud2

    def scans():
        for raw in reader.stream([topic]):
            message = reader.deserialize(raw.data, msgtype)
            stamp = float(ns_to_seconds(header_stamp(raw.data, reader.encoding)))
            try:
                cloud = decode_pointcloud2(message, stamp=stamp, sweep_period=sweep_period,
                                           time_unit=recording.point_time_unit, time_field=recording.point_time_field)
            except ValueError as e:
                _warn(f"{topic} at {stamp:.6f} s: left out of the odometry ({e})")
                continue
            if len(cloud.points):
                yield stamp, cloud.points, cloud.point_time

    return kiss_icp_trajectory(scans(), total, progress=progress, **odometry)


def ensure_index(path: Path, files: RecordingFiles, recording, *, poses_file: str | None, odometry: dict,
                 progress: bool = True) -> RecordingIndex:
    """The saved index at `path` if it was built from the same inputs, else a new one (saved there)."""
    key = fingerprint(files, asdict(recording), poses_file, odometry)
    if path.exists():
        index = RecordingIndex.load(path)
        if index.info.get("fingerprint") == key:
            return index
    index = build_index(files, recording, poses_file=poses_file, odometry=odometry, progress=progress)
    index.info["fingerprint"] = key
    index.save(path)
    return index
