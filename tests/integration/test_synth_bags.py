"""The synthetic recording as ROS1 / ROS2 / MCAP: read back by rosbags and mcap, the same points as the
folder and KITTI layouts, /tf and odometry consistent with the truth, split and truncated files."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from curate.cli import main as curate_main
from curate.errors import CurationError
from curate.sources.bags.pointcloud2 import DRIVER_LAYOUTS, decode_pointcloud2
from curate.sources.cloud_io import read_cloud, read_kitti_bin
from curate.sources.poses_io import quaternion_to_matrix
from curate.synth.bags import CONTAINERS, EPOCH_NS, EXTRINSIC, BagContent, truncate_file, write_synthetic_bag
from curate.synth.layouts import write_synthetic
from curate.synth.lidar import LidarModel, synthetic_sequence

SMALL = LidarModel(beams=16, columns=360)
FRAMES = 4
SEED = 5


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The folder (distorted) and KITTI (undistorted) layouts of the same synthetic sequence."""
    root = tmp_path_factory.mktemp("reference")
    write_synthetic(root / "folder", frames=FRAMES, seed=SEED, sequences=("00",), distorted=True, lidar=SMALL)
    write_synthetic(root / "kitti", frames=FRAMES, seed=SEED, sequences=("00",), distorted=False, lidar=SMALL)
    return root


def recording_name(container: str) -> str:
    return {"rosbag1": "rec.bag", "mcap": "rec.mcap"}.get(container, "rec")


@pytest.fixture(scope="module", params=CONTAINERS)
def recording(request, tmp_path_factory):
    container = request.param
    out = tmp_path_factory.mktemp(container) / recording_name(container)
    content = BagContent(pose_stamped_topic="/lidar_pose")
    return write_synthetic_bag(out, container, frames=FRAMES, seed=SEED, content=content, lidar=SMALL)


def stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def stamp_s(header) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def read_topic(info: dict, topic: str) -> list:
    with AnyReader(info["files"]) as reader:
        connections = [c for c in reader.connections if c.topic == topic]
        return [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections=connections)]


def raw_payloads(info: dict) -> dict[str, list[bytes]]:
    with AnyReader(info["files"]) as reader:
        payloads: dict[str, list[bytes]] = {}
        for connection, _, raw in reader.messages():
            payloads.setdefault(connection.topic, []).append(bytes(raw))
        return payloads


def decode(msg, **kwargs):
    return decode_pointcloud2(msg, stamp=stamp_s(msg.header), sweep_period=SMALL.period, **kwargs)


def rows(*arrays: np.ndarray) -> np.ndarray:
    """Rows of side-by-side arrays in a canonical (lexicographic) order, to compare point sets."""
    table = np.column_stack(arrays)
    return table[np.lexsort(table.T[::-1])]


def test_every_container_reads_back_with_its_topics_and_counts(recording):
    with AnyReader(recording["files"]) as reader:
        topics = {topic: (info.msgtype, info.msgcount) for topic, info in reader.topics.items()}
        times = [timestamp for _, timestamp, _ in reader.messages()]
    assert topics == {topic: (msgtype, recording["counts"][topic]) for topic, msgtype in recording["topics"].items()}
    assert set(topics) == {"/points", "/tf", "/tf_static", "/odom", "/lidar_pose", "/imu", "/status"}
    assert recording["counts"]["/points"] == FRAMES and recording["counts"]["/tf_static"] == 1
    # 50 Hz over [first sweep start - 0.1 s, last stamp + 0.1 s] = 0.6 s, both ends included.
    assert 31 <= recording["counts"]["/tf"] <= 32
    assert recording["counts"]["/tf"] == recording["counts"]["/odom"] == recording["counts"]["/imu"]
    assert times == sorted(times) and EPOCH_NS - 200_000_000 < times[0] < EPOCH_NS  # /tf_static, before t = 0


def test_clouds_hold_the_folder_layout_points_and_times(recording, reference):
    clouds = read_topic(recording, "/points")
    np.testing.assert_array_equal([stamp_ns(c.header) for c in clouds], recording["stamps_ns"])
    truth = np.load(recording["truth_points"])
    for k, msg in enumerate(clouds):
        assert msg.header.frame_id == "lidar" and msg.height == 1 and msg.point_step == DRIVER_LAYOUTS["velodyne"].point_step
        ply = read_cloud(reference / "folder" / "sequences" / "00" / "scans" / f"{k:06d}.ply")
        decoded = decode(msg)
        np.testing.assert_array_equal(decoded.points, ply.points)
        assert decoded.time_field == "time" and decoded.time_unit == "s" and decoded.nonfinite == 0
        # Stamped at the sweep end like the synthetic frame time: the offsets are the PLY's t in [-T, 0].
        np.testing.assert_allclose(decoded.point_time - stamp_s(msg.header), ply.point_time, atol=1e-6)
        np.testing.assert_array_equal(truth[f"truth_{k:06d}"],
                                      np.load(reference / "folder" / "sequences" / "00" / "truth" / f"{k:06d}.npy"))
    trajectory, _ = synthetic_sequence(SEED, "00", SMALL)
    synthetic_time = (recording["stamps_ns"] - EPOCH_NS) * 1e-9
    np.testing.assert_allclose(synthetic_time, (np.arange(FRAMES) + 1) * SMALL.period, atol=1e-12)
    np.testing.assert_allclose(recording["lidar_poses"], trajectory.poses(synthetic_time), atol=1e-12)
    np.testing.assert_allclose(truth["lidar_poses"], recording["lidar_poses"])
    np.testing.assert_array_equal(truth["stamps_ns"], recording["stamps_ns"])
    assert recording["points_per_scan"] == [len(truth[f"truth_{k:06d}"]) for k in range(FRAMES)]


def pose_matrix(translation, rotation) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = quaternion_to_matrix(np.array([rotation.x, rotation.y, rotation.z, rotation.w]))
    pose[:3, 3] = [translation.x, translation.y, translation.z]
    return pose


def test_tf_odometry_and_pose_topics_give_the_true_lidar_poses(recording):
    trajectory, _ = synthetic_sequence(SEED, "00", SMALL)
    (static,) = read_topic(recording, "/tf_static")
    (link,) = static.transforms
    assert (link.header.frame_id, link.child_frame_id) == ("base_link", "lidar")
    extrinsic = pose_matrix(link.transform.translation, link.transform.rotation)
    np.testing.assert_allclose(extrinsic, EXTRINSIC, atol=1e-12)
    np.testing.assert_allclose(recording["extrinsic"], EXTRINSIC)
    assert np.abs(extrinsic - np.eye(4)).max() > 0.05
    samples = [m.transforms[0] for m in read_topic(recording, "/tf")]
    assert {(s.header.frame_id, s.child_frame_id) for s in samples} == {("map", "base_link")}
    tf_ns = np.array([stamp_ns(s.header) for s in samples])
    tf_time = (tf_ns - EPOCH_NS) * 1e-9
    base = np.stack([pose_matrix(s.transform.translation, s.transform.rotation) for s in samples])
    np.testing.assert_allclose(base @ extrinsic, trajectory.poses(tf_time), atol=1e-9)
    np.testing.assert_allclose(np.diff(tf_time), 0.02, atol=1e-9)
    # The samples cover every sweep with a margin and never land on a scan stamp.
    assert tf_time[0] <= -0.1 and tf_time[-1] >= FRAMES * SMALL.period + 0.1
    assert np.abs(tf_ns[:, None] - recording["stamps_ns"][None, :]).min() > 1_000_000
    odometry = read_topic(recording, "/odom")
    assert {(o.header.frame_id, o.child_frame_id) for o in odometry} == {("map", "base_link")}
    np.testing.assert_array_equal([stamp_ns(o.header) for o in odometry], tf_ns)
    odom_poses = np.stack([pose_matrix(o.pose.pose.position, o.pose.pose.orientation) for o in odometry])
    np.testing.assert_allclose(odom_poses, base, atol=1e-12)
    speed = np.array([o.twist.twist.linear.x for o in odometry])
    assert ((speed > 4.5) & (speed < 10.5)).all()  # forward along base_link's x, 5-10 m/s
    lidar_pose = read_topic(recording, "/lidar_pose")
    lidar = np.stack([pose_matrix(p.pose.position, p.pose.orientation) for p in lidar_pose])
    np.testing.assert_allclose(lidar, trajectory.poses(tf_time), atol=1e-9)


def test_undistorted_recording_holds_the_kitti_points_in_every_layout(reference, tmp_path):
    for name in sorted(DRIVER_LAYOUTS):
        content = BagContent(layout=name, extra_topics=False, odometry_topic=None, bigendian=name == "xyz64_be_us")
        info = write_synthetic_bag(tmp_path / f"{name}.mcap", "mcap", frames=2, seed=SEED, distorted=False,
                                   content=content, lidar=SMALL)
        for k, msg in enumerate(read_topic(info, "/points")):
            kitti = read_kitti_bin(reference / "kitti" / "sequences" / "00" / "velodyne" / f"{k:06d}.bin")
            # Every point at the frame time: a zero span does not tell the unit, so it is given.
            decoded = decode(msg, time_unit=DRIVER_LAYOUTS[name].time_unit or "auto")
            assert msg.is_bigendian == content.bigendian and msg.point_step == DRIVER_LAYOUTS[name].point_step
            np.testing.assert_array_equal(decoded.points, kitti[:, :3], err_msg=name)
            if DRIVER_LAYOUTS[name].time_field is not None:
                np.testing.assert_allclose(decoded.point_time, stamp_s(msg.header), atol=1e-6, err_msg=name)
        assert set(info["counts"]) == {"/points", "/tf", "/tf_static"}


def test_organized_cloud_at_the_sweep_start(reference, tmp_path):
    content = BagContent(layout="ouster", organized=True, stamp_at="start")
    info = write_synthetic_bag(tmp_path / "rec", "ros2-sqlite3", frames=2, seed=SEED, content=content, lidar=SMALL)
    trajectory, _ = synthetic_sequence(SEED, "00", SMALL)
    np.testing.assert_allclose((info["stamps_ns"] - EPOCH_NS) * 1e-9, [0.0, 0.1], atol=1e-12)
    truth = np.load(info["truth_points"])
    folder = reference / "folder" / "sequences" / "00"
    for k, msg in enumerate(read_topic(info, "/points")):
        assert (msg.height, msg.width) == (SMALL.beams, SMALL.columns)
        decoded = decode(msg)
        ply = read_cloud(folder / "scans" / f"{k:06d}.ply")
        assert decoded.nonfinite == SMALL.beams * SMALL.columns - len(ply.points)
        # Row-major (beam, column) order: the same points, times and truths as the PLY's, reordered.
        relative_time = decoded.point_time - stamp_s(msg.header)
        assert relative_time.min() >= -1e-6 and relative_time.max() <= SMALL.period + 1e-6
        folder_truth = np.load(folder / "truth" / f"{k:06d}.npy")
        # Truth at the stamp (sweep start) from the truth at the frame time (sweep end).
        end_from_start = np.linalg.inv(info["lidar_poses"][k]) @ trajectory.poses(np.array([(k + 1) * 0.1]))[0]
        expected_truth = folder_truth @ end_from_start[:3, :3].T + end_from_start[:3, 3]
        np.testing.assert_allclose(
            rows(decoded.points, relative_time, truth[f"truth_{k:06d}"]),
            rows(ply.points, ply.point_time + SMALL.period, expected_truth), atol=2e-5)


def test_split_rosbag1_parts_hold_all_messages(tmp_path):
    info = write_synthetic_bag(tmp_path / "drive.bag", "rosbag1", frames=5, seed=SEED, split_every=2, lidar=SMALL)
    assert info["files"] == [tmp_path / f"drive_{i}.bag" for i in range(3)]
    per_part = []
    for part in info["files"]:
        with AnyReader([part]) as reader:
            per_part.append({topic: topic_info.msgcount for topic, topic_info in reader.topics.items()})
    assert [p["/points"] for p in per_part] == [2, 2, 1]
    assert "/tf_static" in per_part[0] and all("/tf_static" not in p for p in per_part[1:])
    union = {topic: sum(p.get(topic, 0) for p in per_part) for topic in info["counts"]}
    assert union == info["counts"]
    with AnyReader(info["files"]) as reader:
        assert {t: i.msgcount for t, i in reader.topics.items()} == info["counts"]
        stamps = [timestamp for c, timestamp, _ in reader.messages() if c.topic == "/points"]
    assert stamps == sorted(stamps) and len(stamps) == 5


def test_truncated_mcap_keeps_an_intact_prefix_of_chunks(tmp_path):
    from mcap.exceptions import EndOfFile
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    info = write_synthetic_bag(tmp_path / "rec.mcap", "mcap", frames=6, seed=SEED, lidar=SMALL)
    path = info["files"][0]
    original = path.read_bytes()
    truncate_file(path, 0.6)
    cut = path.read_bytes()
    assert cut == original[: int(len(original) * 0.6)]
    salvaged = 0
    with path.open("rb") as f:
        try:
            for record in StreamReader(f).records:
                salvaged += isinstance(record, Message)
        except EndOfFile:  # in the record that was cut
            pass
    total = sum(info["counts"].values())
    assert 0 < salvaged < total
    with pytest.raises(CurationError, match="fraction"):
        truncate_file(path, 1.5)


def test_same_seed_same_messages_other_seed_other_clouds(tmp_path):
    a = write_synthetic_bag(tmp_path / "a.bag", "rosbag1", frames=2, seed=SEED, lidar=SMALL)
    b = write_synthetic_bag(tmp_path / "b.bag", "rosbag1", frames=2, seed=SEED, lidar=SMALL)
    c = write_synthetic_bag(tmp_path / "c.bag", "rosbag1", frames=2, seed=SEED + 1, lidar=SMALL)
    pa, pb, pc = raw_payloads(a), raw_payloads(b), raw_payloads(c)
    assert pa == pb
    assert pa["/tf_static"] == pc["/tf_static"] and pa["/points"][0] != pc["/points"][0]
    m1 = write_synthetic_bag(tmp_path / "a.mcap", "mcap", frames=2, seed=SEED, lidar=SMALL)
    m2 = write_synthetic_bag(tmp_path / "b.mcap", "mcap", frames=2, seed=SEED, lidar=SMALL)
    assert m1["files"][0].read_bytes() == m2["files"][0].read_bytes()
    assert raw_payloads(m1)["/points"] != pa["/points"]  # cdr, not ros1 serialization


@pytest.mark.parametrize(
    ("name", "container", "kwargs", "message"),
    [
        ("rec.bag", "rosbag3", {}, "unknown container 'rosbag3'"),
        ("rec.mcap", "mcap", {"content": BagContent(layout="velodyne2")}, "unknown PointCloud2 layout 'velodyne2'"),
        ("rec.mcap", "mcap", {"content": BagContent(stamp_at="middle")}, "stamp_at"),
        ("rec.mcap", "mcap", {"content": BagContent(odometry_topic="/points")}, "collide"),
        ("rec", "ros2-mcap", {"split_every": 2}, "split_every"),
        ("rec", "ros2-mcap", {"content": BagContent(layout="ouster")}, "use stamp_at 'start'"),
        ("rec.db3", "rosbag1", {}, "must end in .bag"),
        ("rec", "mcap", {}, "must end in .mcap"),
        ("rec.mcap", "mcap", {"frames": 0}, "frames must be at least 1"),
    ],
)
def test_bad_arguments_give_one_line_errors(tmp_path, name, container, kwargs, message):
    kwargs = {"frames": 1, "lidar": SMALL, **kwargs}
    with pytest.raises(CurationError, match=message) as error:
        write_synthetic_bag(tmp_path / name, container, **kwargs)
    assert "\n" not in str(error.value)
    assert not any(tmp_path.iterdir())  # nothing written


def test_existing_output_is_not_overwritten(tmp_path):
    (tmp_path / "rec").mkdir()
    with pytest.raises(CurationError, match="already exists"):
        write_synthetic_bag(tmp_path / "rec", "ros2-sqlite3", frames=1, lidar=SMALL)
    (tmp_path / "drive_1.bag").write_bytes(b"")
    with pytest.raises(CurationError, match="drive_1.bag"):
        write_synthetic_bag(tmp_path / "drive.bag", "rosbag1", frames=3, split_every=1, lidar=SMALL)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["drive_1.bag", "rec"]


def test_cli_writes_a_container_and_rejects_bag_flags_without_one(tmp_path, capsys):
    out = tmp_path / "cli.mcap"
    assert curate_main(["synth", "--container", "mcap", "--out", str(out), "--frames", "1", "--layout", "hesai",
                        "--stamp-at", "start", "--distorted"]) == 0
    assert out.is_file() and (tmp_path / "cli.mcap.truth.npz").is_file()
    assert "/points 1" in capsys.readouterr().out
    with AnyReader([out]) as reader:
        (connection,) = [c for c in reader.connections if c.topic == "/points"]
        (_, _, raw), = list(reader.messages(connections=[connection]))
        msg = reader.deserialize(raw, connection.msgtype)
    assert decode(msg).time_field == "timestamp" and len(decode(msg).points) > 100_000
    assert curate_main(["synth", "--out", str(tmp_path / "x"), "--layout", "ouster"]) == 2
    assert curate_main(["synth", "--container", "mcap", "--out", str(out)]) == 2
    assert curate_main(["synth", "--container", "ros2-mcap", "--out", str(tmp_path / "y"), "--sequences", "00", "01"]) == 2
    assert "one sequence" in capsys.readouterr().err


@pytest.mark.parametrize("container", ["rosbag1", "ros2-mcap"])
def test_interrupted_write_leaves_nothing_behind(tmp_path, monkeypatch, container):
    import curate.synth.bags as bags

    render = bags.render_scan
    calls = []

    def failing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return render(*args, **kwargs)

    monkeypatch.setattr(bags, "render_scan", failing)
    out = tmp_path / ("rec.bag" if container == "rosbag1" else "rec")
    with pytest.raises(KeyboardInterrupt):
        write_synthetic_bag(out, container, frames=5, lidar=SMALL)
    assert list(tmp_path.iterdir()) == []
