"""`curate` on robot recordings: ROS1 bags, ROS2 bags (sqlite3, mcap) and bare MCAP from the synthetic
generator; poses from /tf, an odometry topic, a file and kiss-icp; deskewing; the bad inputs."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from curate.archive import SampleReader, read_manifest
from curate.cli import main
from curate.config import DeskewConfig, RecordingConfig
from curate.errors import CurationError
from curate.sources.bags.files import find_recordings
from curate.sources.bags.index import RecordingIndex, ensure_index
from curate.sources.bags.source import RecordingSource
from curate.sources.poses_io import write_kitti_poses
from curate.stages.deskew import deskew_frame
from curate.synth.bags import BagContent, truncate_file, write_synthetic_bag
from curate.synth.layouts import write_synthetic
from curate.synth.lidar import LidarModel

LIDAR = LidarModel(beams=32, columns=600)
FRAMES = 10
SMALL = ["--set", "search.n_max=3", "--set", "search.beta=0.5", "--no-progress", "--workers", "1", "--descriptor", "fpfh"]
ODOMETRY = {"max_range": 100.0, "min_range": 0.0, "threads": 1}


def recording_path(tmp, container: str, name: str = "00"):
    return tmp / (f"{name}.bag" if container == "rosbag1" else f"{name}.mcap" if container == "mcap" else name)


# Each container with another driver's cloud layout: relative float seconds (Velodyne, split into
# 3 bags), uint32 ns from the sweep start in an organized cloud with NaN returns (Ouster), absolute
# float64 seconds (Hesai), absolute float64 nanoseconds (Livox).
CONTENTS = {
    "rosbag1": (BagContent(layout="velodyne"), 4),
    "ros2-sqlite3": (BagContent(layout="ouster", stamp_at="start", organized=True), None),
    "ros2-mcap": (BagContent(layout="hesai"), None),
    "mcap": (BagContent(layout="livox"), None),
}


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """One distorted recording per container (/tf, /odom, extra topics)."""
    root = tmp_path_factory.mktemp("recordings")
    out = {}
    for container, (content, split_every) in CONTENTS.items():
        folder = root / container
        folder.mkdir()
        info = write_synthetic_bag(recording_path(folder, container), container, frames=FRAMES, lidar=LIDAR,
                                   content=content, split_every=split_every)
        out[container] = (folder, info)
    return out


def layout_of(container: str) -> str:
    return "mcap" if container == "mcap" else "rosbag"


def index_for(tmp_path, folder, container, poses_file=None, **recording) -> RecordingIndex:
    files = next(iter(find_recordings(layout_of(container), folder).values()))
    return ensure_index(tmp_path / "index.npz", files, RecordingConfig(**recording), poses_file=poses_file,
                        odometry=ODOMETRY, progress=False)


def rotation_error_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    relative = np.swapaxes(a[:, :3, :3], 1, 2) @ b[:, :3, :3]
    return np.degrees(Rotation.from_matrix(relative).magnitude())


@pytest.mark.parametrize("container", ["rosbag1", "ros2-sqlite3", "ros2-mcap", "mcap"])
def test_tf_poses_match_the_truth_and_deskewing_works(recordings, container, tmp_path):
    folder, info = recordings[container]
    index = index_for(tmp_path, folder, container)
    if container == "rosbag1":
        assert len(index.files.paths) == 3  # the split parts, merged in time order
    assert len(index.stamps) == FRAMES and index.info["dropped"] == {"duplicate_stamp": 0, "outside_trajectory": 0}
    np.testing.assert_array_equal(index.stamps, info["stamps_ns"])
    assert index.trajectory.origin["chain"] == ["lidar", "base_link", "map"]
    # tf at 50 Hz, off the scan stamps: SLERP + linear interpolation of a smooth drive.
    assert np.abs(index.poses[:, :3, 3] - info["lidar_poses"][:, :3, 3]).max() < 2e-3
    assert rotation_error_deg(index.poses, info["lidar_poses"]).max() < 0.05

    source = RecordingSource(tmp_path / "index.npz", dataset="synthetic", layout=layout_of(container),
                             recording=RecordingConfig())
    truth = np.load(info["truth_points"])
    for k in (0, FRAMES - 1):
        frame = source.read(k)
        assert frame.point_time is not None and frame.point_time.shape == (len(frame.points),)
        assert frame.point_time.max() - frame.point_time.min() == pytest.approx(LIDAR.period, abs=1e-4)
        expected = truth[f"truth_{k:06d}"]
        raw_error = np.linalg.norm(frame.points - expected, axis=1)
        deskewed = deskew_frame(frame, *source.trajectory, DeskewConfig(min_range=-1.0, max_range=np.inf))
        error = np.linalg.norm(deskewed.points - expected, axis=1)
        assert np.median(error) < 0.01 and np.median(raw_error) > 10 * np.median(error)


def test_poses_from_the_odometry_topic_and_pose_stamped(recordings, tmp_path):
    folder, info = recordings["ros2-sqlite3"]
    index = index_for(tmp_path, folder, "ros2-sqlite3", poses="topic", pose_topic="/odom")
    origin = index.trajectory.origin
    assert origin["from"] == "topic" and origin["pose_frame"] == "base_link" and "extrinsic" in origin
    assert np.abs(index.poses[:, :3, 3] - info["lidar_poses"][:, :3, 3]).max() < 2e-3
    assert rotation_error_deg(index.poses, info["lidar_poses"]).max() < 0.05


def test_poses_from_a_file_and_clock_mismatch(recordings, tmp_path):
    folder, info = recordings["rosbag1"]
    kitti = tmp_path / "lidar_poses.txt"
    write_kitti_poses(kitti, info["lidar_poses"])  # one pose per scan, no times
    index = index_for(tmp_path, folder, "rosbag1", poses="file", poses_file=str(kitti))
    np.testing.assert_allclose(index.poses, info["lidar_poses"], atol=1e-9)
    assert index.trajectory.origin["format"] == "kitti"
    short = tmp_path / "short.txt"
    write_kitti_poses(short, info["lidar_poses"][:3])
    with pytest.raises(CurationError, match=r"3 poses \(kitti, one per scan\) for 10 scan messages"):
        index_for(tmp_path / "b", folder, "rosbag1", poses="file", poses_file=str(short))


def test_kiss_icp_odometry_recovers_the_relative_motion(recordings, tmp_path):
    folder, info = recordings["ros2-mcap"]
    index = index_for(tmp_path, folder, "ros2-mcap", poses="kiss-icp")
    assert index.trajectory.origin["from"] == "kiss-icp" and index.trajectory.origin["deskew"] is True
    truth = info["lidar_poses"]
    # kiss-icp starts at the identity: compare the motion relative to the first frame.
    estimated = np.linalg.inv(index.poses[0]) @ index.poses
    expected = np.linalg.inv(truth[0]) @ truth
    travelled = np.linalg.norm(expected[-1, :3, 3])
    assert travelled > 3.0
    assert np.linalg.norm(estimated[:, :3, 3] - expected[:, :3, 3], axis=1).max() < 0.05 * travelled
    assert rotation_error_deg(estimated, expected).max() < 1.0


def kitti_samples(out):
    samples, _, _ = read_manifest(out)
    with SampleReader(out) as reader:
        return {key: reader.open(key) for key in samples["key"]}


@pytest.fixture(scope="module")
def kitti_curated(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    write_synthetic(root / "recording", frames=FRAMES, sequences=("00",), lidar=LIDAR)
    assert main(["--dataset", "synthetic", "--root", str(root / "recording"), "--out", str(root / "curated"), *SMALL]) == 0
    return root / "curated"


@pytest.mark.parametrize("container", ["rosbag1", "ros2-sqlite3", "ros2-mcap", "mcap"])
def test_bag_samples_equal_the_kitti_layout(kitti_curated, tmp_path, container):
    """An undistorted recording without point time, with the truth poses as a file: the samples of the
    recording are those of the same recording in KITTI layout."""
    bag = recording_path(tmp_path / "bags", container)
    info = write_synthetic_bag(bag, container, frames=FRAMES, lidar=LIDAR, distorted=False,
                               content=BagContent(layout="xyz", extra_topics=False))
    poses = tmp_path / "lidar_poses.txt"
    write_kitti_poses(poses, info["lidar_poses"])
    assert main(["--dataset", "synthetic", "--source", layout_of(container), "--root", str(bag),
                 "--out", str(tmp_path / "b"), "--poses", str(poses), *SMALL]) == 0
    a, b = kitti_samples(kitti_curated), kitti_samples(tmp_path / "b")
    assert list(a) == list(b) and len(a) >= 2
    for key in a:
        # The same frames; only the KITTI layout has a file per frame to name (views' frame_names).
        assert [(v["frames"], v["reference_frame"]) for v in a[key].meta["views"]] == \
               [(v["frames"], v["reference_frame"]) for v in b[key].meta["views"]]
        # Views are described rotated by their poses (descriptor.frame=gravity), and the poses file's text
        # rounds them (< 1e-6): keypoints and features agree to that, not bit for bit.
        np.testing.assert_allclose(a[key].keypoints, b[key].keypoints, atol=1e-5)
        np.testing.assert_allclose(a[key].features, b[key].features, atol=1e-4)
        np.testing.assert_allclose(a[key].poses, b[key].poses, atol=1e-6)
    assert b[next(iter(b))].meta["source"]["poses"]["from"] == "file"


def test_curate_bag_workers_resume_and_no_extra_deserialization(recordings, tmp_path, monkeypatch):
    from curate.sources.bags import container

    folder, _ = recordings["ros2-sqlite3"]
    calls = []
    original = container.BagReader.deserialize
    monkeypatch.setattr(container.BagReader, "deserialize",
                        lambda self, data, msgtype: calls.append(msgtype) or original(self, data, msgtype))
    # Keyframes 3 m apart: most frames are not keyframes.
    args = ["--dataset", "synthetic", "--source", "rosbag", "--root", str(folder), *SMALL,
            "--set", "keyframes.min_distance=3.0"]
    assert main([*args, "--out", str(tmp_path / "one")]) == 0
    index_file = tmp_path / "one" / "state" / "synthetic-00.recording.npz"
    assert len(RecordingIndex.load(index_file).stamps) == FRAMES
    done = (tmp_path / "one" / "state" / "synthetic-00-scan.done.json").read_text()
    keyframes = __import__("json").loads(done)["keyframes"]
    assert 2 <= keyframes < FRAMES // 2
    # Frame 0 once while indexing, then each keyframe once: the other frames are never deserialized.
    assert calls.count("sensor_msgs/msg/PointCloud2") == 1 + keyframes
    samples, _, _ = read_manifest(tmp_path / "one")
    with SampleReader(tmp_path / "one") as reader:
        meta = reader.open(samples["key"].iloc[0]).meta
    assert meta["source"]["poses"]["from"] == "tf" and meta["source"]["container"] == "rosbag2"
    assert meta["source"]["topic"] == "/points" and meta["source"]["lidar_frame"] == "lidar"

    # Two worker processes open the saved index: the same samples.
    assert main([*args, "--workers", "2", "--out", str(tmp_path / "two")]) == 0
    a, b = kitti_samples(tmp_path / "one"), kitti_samples(tmp_path / "two")
    assert list(a) == list(b)
    for key in a:
        np.testing.assert_array_equal(a[key].keypoints, b[key].keypoints)

    # A re-run reuses the saved index (not rebuilt) and the finished sequence.
    stamp = index_file.stat().st_mtime_ns
    calls.clear()
    assert main([*args, "--out", str(tmp_path / "one")]) == 0
    assert index_file.stat().st_mtime_ns == stamp
    assert calls.count("sensor_msgs/msg/PointCloud2") == 0


def test_truncated_mcap_is_salvaged(recordings, tmp_path, capsys):
    _, info = recordings["mcap"]
    path = tmp_path / "00.mcap"
    path.write_bytes(info["files"][0].read_bytes())
    truncate_file(path, 0.6)
    assert main(["--dataset", "synthetic", "--source", "mcap", "--root", str(path), "--out", str(tmp_path / "out"),
                 *SMALL]) == 0
    err = capsys.readouterr().err
    assert "truncated MCAP" in err and "salvaged the intact prefix" in err
    index = RecordingIndex.load(tmp_path / "out" / "state" / "synthetic-00.recording.npz")
    assert 2 <= len(index.stamps) < FRAMES
    np.testing.assert_array_equal(index.stamps, info["stamps_ns"][: len(index.stamps)])


def run_error(args, capsys) -> str:
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0, err
    return err


def test_bad_recordings_give_one_line_errors(recordings, tmp_path, capsys):
    folder, _ = recordings["rosbag1"]
    base = ["--dataset", "synthetic", "--source", "rosbag", "--root", str(folder), *SMALL]
    err = run_error([*base, "--out", str(tmp_path / "a"), "--topic", "/nope"], capsys)
    assert "no topic '/nope'; PointCloud2 topics: /points (10 messages)" in err
    err = run_error([*base, "--out", str(tmp_path / "b"), "--base-frame", "odom"], capsys)
    assert "tf: no frame 'odom'" in err
    err = run_error([*base, "--out", str(tmp_path / "c"), "--lidar-frame", "camera"], capsys)
    assert "no frame 'camera'" in err
    err = run_error([*base, "--out", str(tmp_path / "d"), "--pose-source", "topic", "--pose-topic", "/imu"], capsys)
    assert "pose topic '/imu' is sensor_msgs/msg/Imu" in err
    assert not (tmp_path / "a" / "manifest.parquet").exists()


def write_bag(path, messages):
    """A ROS2 sqlite3 bag of (topic, msgtype, message) written with rosbags."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    with Writer(path, version=8, storage_plugin=StoragePlugin.SQLITE3) as writer:
        connections = {}
        for i, (topic, msgtype, message) in enumerate(messages):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=typestore)
            writer.write(connections[topic], 1_700_000_000_000_000_000 + i * 100_000_000,
                         typestore.serialize_cdr(message, msgtype))


def test_recording_without_clouds_or_xyz(tmp_path, capsys):
    from rosbags.typesys import Stores, get_typestore

    T = get_typestore(Stores.ROS2_HUMBLE).types
    header = T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](1_700_000_000, 0), "lidar")
    write_bag(tmp_path / "bags" / "strings", [("/status", "std_msgs/msg/String", T["std_msgs/msg/String"]("ok"))])
    err = run_error(["--dataset", "synthetic", "--source", "rosbag", "--root", str(tmp_path / "bags"),
                     "--out", str(tmp_path / "a"), *SMALL], capsys)
    assert "no sensor_msgs/PointCloud2 topic (topics: /status (std_msgs/msg/String))" in err

    fields = [T["sensor_msgs/msg/PointField"](name, 4 * i, 7, 1) for i, name in enumerate("abc")]
    cloud = T["sensor_msgs/msg/PointCloud2"](header, 1, 2, fields, False, 12, 24, np.zeros(24, np.uint8), True)
    write_bag(tmp_path / "abc" / "noxyz", [("/points", "sensor_msgs/msg/PointCloud2", cloud)])
    err = run_error(["--dataset", "synthetic", "--source", "rosbag", "--root", str(tmp_path / "abc"),
                     "--out", str(tmp_path / "b"), "--pose-source", "kiss-icp", *SMALL], capsys)
    assert "/points: the clouds have no x, y, z field (fields: a, b, c)" in err


def test_scans_outside_the_trajectory_are_dropped_and_counted(recordings, tmp_path, capsys):
    from curate.sources.poses_io import write_tum_poses

    folder, info = recordings["ros2-mcap"]
    covered = slice(2, 8)
    tum = tmp_path / "part.tum"
    write_tum_poses(tum, info["frame_times"][covered], info["lidar_poses"][covered])
    assert main(["--dataset", "synthetic", "--source", "rosbag", "--root", str(folder), "--out", str(tmp_path / "out"),
                 "--poses", str(tum), *SMALL]) == 0
    captured = capsys.readouterr()
    assert "4 of 10 scans dropped (outside trajectory)" in captured.err
    assert "synthetic/00/scan: scan messages left out of the recording's frames" in captured.out
    assert "outside trajectory: 4" in captured.out
    index = RecordingIndex.load(tmp_path / "out" / "state" / "synthetic-00.recording.npz")
    np.testing.assert_array_equal(index.stamps, info["stamps_ns"][covered])
    np.testing.assert_allclose(index.poses, info["lidar_poses"][covered], atol=1e-6)


def test_a_trajectory_on_another_clock_is_refused(recordings, tmp_path, capsys):
    from curate.sources.poses_io import write_tum_poses

    folder, info = recordings["ros2-mcap"]
    tum = tmp_path / "relative.tum"
    write_tum_poses(tum, info["frame_times"] - info["frame_times"][0], info["lidar_poses"])  # seconds from the start
    err = run_error(["--dataset", "synthetic", "--source", "rosbag", "--root", str(folder), "--out", str(tmp_path / "o"),
                     "--poses", str(tum), *SMALL], capsys)
    assert "no scan lies within the trajectory (file: 0.000 .. 0.900 s" in err and "another clock?" in err
