"""Recording sources: KITTI layout (real data + every bad input), generic folders, pose/time files."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from curate.errors import CurationError, FrameError
from curate.frames import FrameSource
from curate.sources import FolderSource, KittiSource, list_sequences, open_source
from curate.sources.cloud_io import read_cloud, write_kitti_bin, write_ply
from curate.sources.point_time import absolute_point_times
from curate.sources.poses_io import matrix_to_quaternion, quaternion_to_matrix, read_poses, write_tum_poses


def random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = quaternion_to_matrix(q)
    poses[:, :3, 3] = rng.uniform(-50, 50, (n, 3))
    return poses


def kitti_text(poses: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.12e}" for v in p[:3].ravel()) + "\n" for p in poses)


TR = np.array([[0.0, -1.0, 0.0, 0.1], [0.0, 0.0, -1.0, -0.2], [1.0, 0.0, 0.0, -0.3], [0, 0, 0, 1.0]])


@pytest.fixture
def kitti_root(tmp_path) -> Path:
    """A 3-scan KITTI-layout sequence "00" (and a sequence "11" without ground truth)."""
    rng = np.random.default_rng(0)
    root = tmp_path / "dataset"
    for sequence in ("00", "11"):
        seq = root / "sequences" / sequence
        (seq / "velodyne").mkdir(parents=True)
        for k in range(3):
            n = 100 + k
            write_kitti_bin(seq / "velodyne" / f"{k:06d}.bin", rng.uniform(-20, 20, (n, 3)), rng.uniform(size=n))
        tr = " ".join(f"{v:.12e}" for v in TR[:3].ravel())
        (seq / "calib.txt").write_text(f"P0: {' '.join(['1.0'] * 12)}\nTr: {tr}\n")
        (seq / "times.txt").write_text("0.0\n0.1\n0.2\n")
    (root / "poses").mkdir()
    (root / "poses" / "00.txt").write_text(kitti_text(random_poses(rng, 3)))
    return root


# ------------------------------------------------------------------------------------------ real KITTI


def test_real_kitti_poses_follow_kiss_icp_convention(kitti_dataset):
    from kiss_icp.datasets.kitti import KITTIOdometryDataset

    root = kitti_dataset
    source = open_source("kitti", root, "00")
    assert isinstance(source, FrameSource) and source.deskewed and len(source) == 6
    assert list_sequences("kitti", root) == ["00"]
    # Independently: Tr from calib.txt, camera poses from poses/00.txt, LiDAR = inv(Tr) P Tr.
    tr_line = next(l for l in (root / "sequences/00/calib.txt").read_text().splitlines() if l.startswith("Tr:"))
    tr = np.vstack([np.array(tr_line.split()[1:], dtype=float).reshape(3, 4), [0, 0, 0, 1]])
    cam = np.loadtxt(root / "poses/00.txt").reshape(-1, 3, 4)
    cam = np.concatenate([cam, np.tile([[[0, 0, 0, 1.0]]], (len(cam), 1, 1))], axis=1)
    np.testing.assert_allclose(source.poses, np.linalg.inv(tr) @ cam @ tr, atol=1e-12)
    # kiss-icp's loader parses calib.txt as float32, hence the looser tolerance.
    np.testing.assert_allclose(source.poses, KITTIOdometryDataset(str(root), "00").gt_poses, atol=1e-6)
    np.testing.assert_allclose(source.times, np.loadtxt(root / "sequences/00/times.txt"))
    assert source.describe()["poses_format"] == "kitti"


def test_real_kitti_scans_and_lidar_frame_motion(kitti_dataset):
    root = kitti_dataset
    source = open_source("kitti", root, "00")
    first, last = source.read(0), source.read(5)
    raw = np.fromfile(root / "sequences/00/velodyne/000005.bin", dtype=np.float32).reshape(-1, 4)
    np.testing.assert_array_equal(last.points, raw[:, :3])
    assert last.points.dtype == np.float32 and last.point_time is None and last.index == 5
    assert 123_924 <= len(first.points) <= 124_668
    # In the LiDAR frame (x forward, z up) the car drives ~4 m forward and turns about z only;
    # the camera-0 poses of the file have it moving along camera z.
    relative = np.linalg.inv(source.poses[0]) @ source.poses[5]
    assert 3.5 < relative[0, 3] < 5.0 and np.abs(relative[1:3, 3]).max() < 0.3
    assert relative[2, 2] > 0.9999  # rotation axis ~ LiDAR z
    assert relative[0, 1] != 0.0 and abs(relative[0, 1]) < 0.05


# ----------------------------------------------------------------------------------------- KITTI layout


def test_kitti_layout_reads_and_converts_poses(kitti_root):
    source = KittiSource(kitti_root, "00")
    cam = read_poses(kitti_root / "poses/00.txt").poses
    np.testing.assert_allclose(source.poses, np.linalg.inv(TR) @ cam @ TR, atol=1e-9)
    frame = source.read(2)
    assert frame.points.shape == (102, 3) and frame.time == pytest.approx(0.2)
    np.testing.assert_allclose(frame.pose, source.poses[2])
    with pytest.raises(ValueError):
        source.poses[0, 0, 0] = 5.0  # the source's arrays are read-only
    with pytest.raises(IndexError):
        source.read(3)
    assert list_sequences("kitti", kitti_root) == ["00", "11"]


def test_kitti_poses_and_times_need_no_scan(kitti_root):
    for path in (kitti_root / "sequences/00/velodyne").iterdir():
        path.write_bytes(b"xyz")  # unreadable scans: opening must not touch them
    source = KittiSource(kitti_root, "00")
    assert source.poses.shape == (3, 4, 4) and len(source.times) == 3
    with pytest.raises(FrameError):
        source.read(0)


@pytest.mark.parametrize(
    "content, match",
    [
        (np.zeros(7, dtype=np.float32).tobytes(), "not a multiple of 16"),
        (b"", "empty scan"),
        (np.array([[np.nan, 0, 0, 0]] * 5, dtype=np.float32).tobytes(), "5 of 5 points are NaN or infinite"),
        (np.array([[1, 2, 3, 0], [np.inf, 0, 0, 0], [4, 5, 6, 0]], dtype=np.float32).tobytes(), "1 of 3 points"),
    ],
    ids=["truncated", "empty", "all-nan", "some-inf"],
)
def test_kitti_bad_scans_raise_frame_error(kitti_root, content, match):
    (kitti_root / "sequences/00/velodyne/000001.bin").write_bytes(content)
    source = KittiSource(kitti_root, "00")
    source.read(0)
    with pytest.raises(FrameError, match=match) as info:
        source.read(1)
    assert info.value.sequence == "00" and info.value.frame == 1
    assert "000001.bin" in str(info.value) and "\n" not in str(info.value)


def test_kitti_short_poses_file(kitti_root):
    path = kitti_root / "poses/00.txt"
    path.write_text("".join(path.read_text().splitlines(keepends=True)[:2]))
    with pytest.raises(CurationError, match=r"00\.txt: 2 pose lines for 3 scans"):
        KittiSource(kitti_root, "00")


@pytest.mark.parametrize(
    "times, match",
    [
        ("0.0\n0.1\n", "2 times for 3 scans"),
        ("0\n0.1\n0.2\n0.3\n", "4 times for 3 scans"),
        ("0\n0.2\n0.1\n", "does not increase"),
        ("0\n0.1\nabc\n", "not a line of numbers"),
    ],
)
def test_kitti_bad_times(kitti_root, times, match):
    (kitti_root / "sequences/00/times.txt").write_text(times)
    with pytest.raises(CurationError, match=match):
        KittiSource(kitti_root, "00")


@pytest.mark.parametrize(
    "calib, match",
    [
        ("P0: 1 2 3\n", "no 'Tr:' line"),
        ("Tr: 1 0 0 0 0 1 0 0 0 0 1\n", "Tr has 11 values, expected 12"),
        ("Tr: 1 0 0 0 0 1 0 0 0 0 one 0\n", "non-numeric"),
        ("Tr: 2 0 0 0 0 1 0 0 0 0 1 0\n", "not a rigid transform"),
    ],
)
def test_kitti_malformed_calib(kitti_root, calib, match):
    (kitti_root / "sequences/00/calib.txt").write_text(calib)
    with pytest.raises(CurationError, match=match) as info:
        KittiSource(kitti_root, "00")
    assert "calib.txt" in str(info.value)


def test_kitti_unknown_sequence_lists_available(kitti_root):
    with pytest.raises(CurationError, match=r"no sequence '05' \(available: 00, 11\)"):
        open_source("kitti", kitti_root, "05")
    with pytest.raises(CurationError, match="not found"):
        open_source("kitti", kitti_root / "nowhere", "00")


def test_kitti_sequence_without_ground_truth_needs_poses(kitti_root, tmp_path):
    with pytest.raises(CurationError, match=r"poses/11\.txt: poses file not found.*poses=FILE"):
        KittiSource(kitti_root, "11")
    odometry = tmp_path / "odometry.txt"
    odometry.write_text(kitti_text(random_poses(np.random.default_rng(1), 3)))
    source = open_source("kitti", kitti_root, "11", poses=odometry)
    assert source.describe()["poses_file"] == str(odometry.resolve())
    tum = tmp_path / "tum.txt"
    write_tum_poses(tum, np.arange(3.0), random_poses(np.random.default_rng(1), 3))
    with pytest.raises(CurationError, match="tum poses; KITTI needs 3x4 rows"):
        KittiSource(kitti_root, "11", poses=tum)


def test_kitti_scan_numbering_gap(kitti_root):
    velodyne = kitti_root / "sequences/00/velodyne"
    (velodyne / "000002.bin").rename(velodyne / "000003.bin")
    with pytest.raises(CurationError, match="000003.bin: scan at position 2"):
        KittiSource(kitti_root, "00")


# ----------------------------------------------------------------------------------------- pose files


def pose_file_text(fmt: str, times: np.ndarray, poses: np.ndarray, path: Path) -> None:
    if fmt == "kitti":
        path.write_text(kitti_text(poses))
    elif fmt == "tum":
        write_tum_poses(path, times, poses)
    elif fmt == "matrix16":
        path.write_text("".join(" ".join(f"{v:.15g}" for v in p.ravel()) + "\n" for p in poses))
    else:
        path.write_text("\n".join("\n".join(" ".join(f"{v:.15g}" for v in row) for row in p) for p in poses) + "\n")


@pytest.mark.parametrize("fmt", ["kitti", "tum", "matrix16", "matrix4x4"])
def test_pose_formats_are_detected(tmp_path, fmt):
    poses = random_poses(np.random.default_rng(2), 4)
    path = tmp_path / "poses.txt"
    pose_file_text(fmt, np.arange(4) * 0.1 + 5.0, poses, path)
    result = read_poses(path)
    assert result.format == fmt
    np.testing.assert_allclose(result.poses, poses, atol=1e-9)
    assert (result.times is not None) == (fmt == "tum")


def test_quaternions_round_trip_including_half_turns():
    rng = np.random.default_rng(3)
    rotations = quaternion_to_matrix(rng.normal(size=(200, 4)))
    half_turns = quaternion_to_matrix(np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [1, 1, 0, 1e-9]]))
    rotations = np.concatenate([rotations, half_turns])
    q = matrix_to_quaternion(rotations)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(quaternion_to_matrix(q), rotations, atol=1e-12)


@pytest.mark.parametrize(
    "text, match",
    [
        ("1 2 3\n", "3 values per line"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0\n", ":2: 4 values, the file's first pose line has 12"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 x 0\n", ":2: not a line of numbers"),
        ("1 0 0 0 0 2 0 0 0 0 1 0\n", ":1: pose 0 has no rotation matrix"),
        ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 1 1\n", "does not end in the row 0 0 0 1"),
        ("1 0 0\n", "3 values"),
        ("# only a comment\n", "no poses"),
        ("0.0 0 0 0 0 0 0 0\n", "zero quaternion"),
        ("0.0 0 0 0 0 0 0 1\n0.0 0 0 0 0 0 0 1\n", "does not increase"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n1 0 0 0\n", "not a whole number of 4x4"),
    ],
)
def test_bad_pose_files(tmp_path, text, match):
    path = tmp_path / "poses.txt"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        read_poses(path)


# ----------------------------------------------------------------------------------------- cloud files


def test_cloud_formats_round_trip(tmp_path):
    import open3d as o3d

    rng = np.random.default_rng(4)
    xyz = rng.uniform(-10, 10, (50, 3)).astype(np.float32)
    offsets = np.linspace(0.0, 0.1, 50)
    write_kitti_bin(tmp_path / "a.bin", xyz, np.ones(50))
    np.save(tmp_path / "b.npy", xyz)
    np.save(tmp_path / "c.npy", np.column_stack([xyz, np.ones(50, np.float32)]))
    structured = np.zeros(50, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("time", "f8")])
    for i, a in enumerate("xyz"):
        structured[a] = xyz[:, i]
    structured["time"] = offsets
    np.save(tmp_path / "d.npy", structured)
    write_ply(tmp_path / "e.ply", {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "timestamp": offsets})
    cloud = o3d.t.geometry.PointCloud()
    cloud.point.positions = o3d.core.Tensor(xyz)
    cloud.point.t = o3d.core.Tensor(np.round(offsets * 1e9).astype(np.uint32)[:, None])  # Ouster: uint32 ns
    o3d.t.io.write_point_cloud(str(tmp_path / "f.pcd"), cloud)
    cloud.point.t = o3d.core.Tensor(offsets[:, None])
    o3d.t.io.write_point_cloud(str(tmp_path / "g.ply"), cloud)
    o3d.t.io.write_point_cloud(str(tmp_path / "h.pcd"), cloud, write_ascii=True)

    expected_field = {"d.npy": "time", "e.ply": "timestamp", "f.pcd": "t", "g.ply": "t", "h.pcd": "t"}
    for name in ["a.bin", "b.npy", "c.npy", "d.npy", "e.ply", "f.pcd", "g.ply", "h.pcd"]:
        result = read_cloud(tmp_path / name)
        atol = 1e-5 if name == "h.pcd" else 0.0  # ASCII PCD keeps ~7 significant digits
        np.testing.assert_allclose(result.points, xyz, atol=atol, err_msg=name)
        assert result.points.dtype == np.float32
        assert result.time_field == expected_field.get(name)
        if name == "f.pcd":  # raw, as stored: the unit is point_time.absolute_point_times' business
            assert result.point_time.dtype == np.uint32
            np.testing.assert_array_equal(result.point_time, np.round(offsets * 1e9))
        elif name in expected_field:
            np.testing.assert_allclose(result.point_time, offsets, atol=1e-9 if name != "h.pcd" else 1e-6, err_msg=name)


EMPTY_PLY = "ply\nformat ascii 1.0\nelement vertex 0\n" + "".join(f"property float {a}\n" for a in "xyz")
EMPTY_PLY += "end_header\n"
XYZ2 = {a: np.zeros(2, np.float32) for a in "xyz"}


@pytest.mark.parametrize(
    "name, writer, match",
    [
        ("x.npy", lambda p: np.save(p, np.zeros((5, 2))), "expected a float"),
        ("x.npy", lambda p: np.save(p, np.zeros(3, dtype=[("x", "f4"), ("y", "f4")])), "without field"),
        ("x.npy", lambda p: p.write_bytes(b"junk"), "not a readable"),
        ("x.pcd", lambda p: p.write_text("junk"), "no points read"),
        ("x.ply", lambda p: p.write_text(EMPTY_PLY), "no points"),
        ("x.xyz", lambda p: p.write_text("1 2 3"), "unknown cloud format"),
        ("x.ply", lambda p: write_ply(p, {**XYZ2, "t": np.array([0.0, np.nan])}), "non-finite per-point times"),
    ],
)
def test_bad_cloud_files(tmp_path, name, writer, match):
    path = tmp_path / name
    writer(path)
    with pytest.raises(ValueError, match=match):
        read_cloud(path)
    with pytest.raises(ValueError, match="no such file"):
        read_cloud(tmp_path / "missing.ply")


# --------------------------------------------------------------------------------------- folder source


def make_folder(root: Path, fmt: str, poses_format: str, times: np.ndarray, point_time=None) -> np.ndarray:
    """A sequence "run1" of len(times) scans in `fmt`, with poses in `poses_format`; returns the poses."""
    rng = np.random.default_rng(5)
    seq = root / "run1"
    scans = seq / "scans"
    scans.mkdir(parents=True)
    for k in range(len(times)):
        xyz = rng.uniform(-10, 10, (30, 3)).astype(np.float32)
        path = scans / f"{k}.{fmt}"  # unpadded names: natural order must hold (10 after 9)
        if fmt == "bin":
            write_kitti_bin(path, xyz, np.zeros(30))
        elif fmt == "npy":
            np.save(path, xyz)
        else:
            fields = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}
            if point_time is not None:
                fields["t"] = point_time(k)
            if fmt == "ply":
                write_ply(path, fields)
            else:
                import open3d as o3d

                cloud = o3d.t.geometry.PointCloud()
                cloud.point.positions = o3d.core.Tensor(xyz)
                if point_time is not None:
                    cloud.point.t = o3d.core.Tensor(np.asarray(point_time(k))[:, None])
                o3d.t.io.write_point_cloud(str(path), cloud)
    poses = random_poses(rng, len(times))
    pose_file_text(poses_format, times, poses, seq / "poses.txt")
    if poses_format != "tum":
        (seq / "times.txt").write_text("".join(f"{t:.9f}\n" for t in times))
    return poses


@pytest.mark.parametrize("fmt", ["bin", "pcd", "ply", "npy"])
@pytest.mark.parametrize("poses_format", ["kitti", "tum", "matrix16", "matrix4x4"])
def test_folder_source_formats(tmp_path, fmt, poses_format):
    times = 100.0 + 0.1 * np.arange(11)
    poses = make_folder(tmp_path, fmt, poses_format, times)
    source = open_source("folder", tmp_path, "run1")
    assert isinstance(source, FrameSource) and len(source) == 11 and not source.deskewed
    assert [p.name for p in source.scan_files][9:] == [f"9.{fmt}", f"10.{fmt}"]
    np.testing.assert_allclose(source.poses, poses, atol=1e-9)
    np.testing.assert_allclose(source.times, times)
    info = source.describe()
    assert info["poses_format"] == poses_format and info["scan_format"] == fmt
    assert info["times_source"].startswith("TUM") == (poses_format == "tum")
    frame = source.read(10)
    assert frame.points.shape == (30, 3) and frame.point_time is None and frame.time == pytest.approx(101.0)
    assert list_sequences("folder", tmp_path) == ["run1"]


@pytest.mark.parametrize(
    "values, frame_time, expected",
    [
        (np.array([0.0, 0.05, 0.1]), 20.0, np.array([20.0, 20.05, 20.1])),  # offsets from the frame stamp
        (np.array([-0.1, -0.05, 0.0]), 20.0, np.array([19.9, 19.95, 20.0])),  # offsets counting back
        (np.array([19.9, 19.95, 20.0]), 20.0, np.array([19.9, 19.95, 20.0])),  # absolute
        (np.array([1.6e9 - 0.1, 1.6e9]), 1.6e9, np.array([1.6e9 - 0.1, 1.6e9])),  # absolute, epoch
    ],
)
def test_point_time_rule(values, frame_time, expected):
    seconds, unit = absolute_point_times(values, frame_time, 0.1)
    np.testing.assert_allclose(seconds, expected, rtol=0, atol=1e-9)
    assert unit == "s"


def test_point_time_rule_rejects_far_times():
    with pytest.raises(ValueError, match="neither offsets"):
        absolute_point_times(np.array([5.0, 5.1]), 20.0, 0.1)
    with pytest.raises(ValueError, match="neither offsets"):
        absolute_point_times(np.array([-0.3, 0.0]), 20.0, 0.1)


@pytest.mark.parametrize("fmt", ["ply", "pcd"])
def test_folder_source_per_point_time(tmp_path, fmt):
    times = 50.0 + 0.1 * np.arange(3)
    point_time = {0: np.linspace(-0.1, 0.0, 30), 1: np.linspace(0.0, 0.1, 30), 2: np.linspace(50.1, 50.2, 30)}
    make_folder(tmp_path, fmt, "tum", times, point_time=lambda k: point_time[k])
    source = open_source("folder", tmp_path, "run1")
    assert source.sweep_period == pytest.approx(0.1)
    np.testing.assert_allclose(source.read(0).point_time, 50.0 + point_time[0], atol=1e-9)
    np.testing.assert_allclose(source.read(1).point_time, 50.1 + point_time[1], atol=1e-9)
    np.testing.assert_allclose(source.read(2).point_time, point_time[2], atol=1e-9)


def test_folder_source_detects_the_time_unit(tmp_path):
    """Integer microseconds (not the nanoseconds an integer field used to be taken for) are detected."""
    offsets_us = np.arange(30, dtype=np.int32) * 3000  # 0 .. 87 ms
    make_folder(tmp_path, "ply", "tum", 50.0 + 0.1 * np.arange(2), point_time=lambda k: offsets_us)
    source = open_source("folder", tmp_path, "run1")
    np.testing.assert_allclose(source.read(1).point_time, 50.1 + offsets_us * 1e-6, atol=1e-9)


def test_folder_source_bad_point_times(tmp_path):
    make_folder(tmp_path, "ply", "tum", 50.0 + 0.1 * np.arange(2), point_time=lambda k: np.full(30, 3.0))
    with pytest.raises(FrameError, match=r"sequence run1 frame 1: .*1\.ply: field 't': per-point times span") as info:
        open_source("folder", tmp_path, "run1").read(1)
    assert info.value.frame == 1


def test_folder_source_times_and_poses_options(tmp_path):
    times = 100.0 + 0.1 * np.arange(3)
    poses = make_folder(tmp_path, "npy", "tum", times)
    other = tmp_path / "other_times.txt"
    other.write_text("100.05\n100.1\n100.15\n")
    source = open_source("folder", tmp_path, "run1", times=other)  # TUM poses are matched to the scans' times
    np.testing.assert_allclose(source.times, [100.05, 100.1, 100.15])
    np.testing.assert_allclose(source.poses[1], poses[1], atol=1e-9)
    other.write_text("1.0\n2.0\n")
    with pytest.raises(CurationError, match="2 times for 3 scans"):
        open_source("folder", tmp_path, "run1", times=other)
    kitti_poses = tmp_path / "kitti_poses.txt"
    kitti_poses.write_text(kitti_text(random_poses(np.random.default_rng(6), 3)))
    source = open_source("folder", tmp_path, "run1", poses=kitti_poses)  # no times.txt, not TUM: no frame times
    assert source.times is None and source.describe()["times_source"] == "none" and len(source) == 3
    kitti_poses.write_text(kitti_text(random_poses(np.random.default_rng(6), 2)))
    with pytest.raises(CurationError, match=r"2 poses \(kitti, one per scan\) for 3 scans"):
        open_source("folder", tmp_path, "run1", poses=kitti_poses)
    with pytest.raises(CurationError, match="poses file not found"):
        open_source("folder", tmp_path, "run1", poses=tmp_path / "missing.txt")


def test_folder_source_layout_errors(tmp_path):
    make_folder(tmp_path, "bin", "kitti", 0.1 * np.arange(1, 4))
    with pytest.raises(CurationError, match=r"no sequence folder 'run2' \(available: run1\)"):
        open_source("folder", tmp_path, "run2")
    np.save(tmp_path / "run1" / "scans" / "extra.npy", np.zeros((3, 3)))
    with pytest.raises(CurationError, match="mixed cloud formats"):
        open_source("folder", tmp_path, "run1")
    shutil.rmtree(tmp_path / "run1" / "scans")
    (tmp_path / "run1" / "scans").mkdir()
    with pytest.raises(CurationError, match="no cloud files"):
        FolderSource(tmp_path, "run1")


def test_synthetic_without_summary_is_a_clear_error(tmp_path):
    with pytest.raises(CurationError, match="synthetic.json: cannot read"):
        open_source("synthetic", tmp_path, "00")
    (tmp_path / "synthetic.json").write_text("{}")
    with pytest.raises(CurationError, match="no 'layout'"):
        list_sequences("synthetic", tmp_path)
