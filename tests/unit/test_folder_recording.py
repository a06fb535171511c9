"""A user's own folder of scans: `curate --dataset folder --root SCANS --poses FILE` (curate.sources.folder)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from curate.errors import CurationError
from curate.sources import list_sequences, open_source
from curate.sources.cloud_io import write_ply
from curate.sources.folder import cloud_files, name_timestamp
from curate.sources.poses_io import read_poses, write_tum_poses


def write_scans(folder: Path, names: list[str], point_time=None) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    for name in names:
        xyz = rng.uniform(-10, 10, (40, 3)).astype(np.float32)
        fields = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}
        if point_time is not None:
            fields["t"] = point_time
        write_ply(folder / name, fields)


def moving_poses(times: np.ndarray) -> np.ndarray:
    """Constant velocity and yaw rate: SLERP + linear interpolation of its samples is exact."""
    poses = np.tile(np.eye(4), (len(times), 1, 1))
    yaw = 0.3 * times
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    poses[:, :3, 3] = np.stack([2.0 * times, -1.0 * times, 0.1 * times], axis=1)
    return poses


def kitti_rows(poses: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.12e}" for v in p[:3].ravel()) + "\n" for p in poses)


def test_one_folder_is_one_sequence_named_after_it(tmp_path):
    write_scans(tmp_path / "lab_run", [f"{i}.ply" for i in range(3)])
    assert list_sequences("folder", tmp_path / "lab_run") == ["lab_run"]
    assert list_sequences("folder", tmp_path) == ["lab_run"]  # a folder of sequence folders
    write_scans(tmp_path / "other" / "scans", ["0.ply"])
    assert list_sequences("folder", tmp_path) == ["lab_run", "other"]
    (tmp_path / "lab_run" / "poses.txt").write_text(kitti_rows(moving_poses(np.arange(3.0))))
    direct = open_source("folder", tmp_path / "lab_run", "lab_run")
    nested = open_source("folder", tmp_path, "lab_run")
    assert direct.scan_files == nested.scan_files and len(direct) == 3


@pytest.mark.parametrize("shape", [(4, 4), (3, 4), (16,), (12,)])
def test_npy_poses(tmp_path, shape):
    poses = moving_poses(np.arange(5.0))
    path = tmp_path / "poses.npy"
    np.save(path, poses[:, : shape[0]] if len(shape) == 2 else poses[:, : shape[0] // 4].reshape(5, -1))
    pose_file = read_poses(path)
    assert pose_file.format == "npy" and pose_file.times is None
    np.testing.assert_allclose(pose_file.poses, poses, atol=1e-12)


def test_bad_npy_poses(tmp_path):
    path = tmp_path / "poses.npy"
    np.save(path, np.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"poses.npy: array of shape \(5, 3\)"):
        read_poses(path)
    np.save(path, np.array([{"pose": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="not a readable .npy array"):  # never unpickled
        read_poses(path)
    bad = moving_poses(np.arange(3.0))
    bad[1, :3, :3] *= 2
    np.save(path, bad)
    with pytest.raises(ValueError, match="pose 1 has no rotation matrix"):
        read_poses(path)


@pytest.mark.parametrize("name, seconds", [
    ("1317384506.123456.pcd", 1317384506.123456),
    ("1566535764867414542.bin", 1566535764.867414542),  # MulRAN: ns
    ("1566535764867414.ply", 1566535764.867414),  # us
    ("1566535764867.pcd", 1566535764.867),  # ms
    ("1566535764.pcd", 1566535764.0),
    ("0.5.ply", 0.5),
    ("000123.bin", None),  # a frame number
    ("scan_17.pcd", None),
])
def test_file_name_timestamps(name, seconds):
    stamp = name_timestamp(Path(name))
    assert stamp == (pytest.approx(seconds, abs=1e-6) if seconds is not None else None)


def test_timestamp_names_sort_by_time(tmp_path):
    write_scans(tmp_path, ["100.5.ply", "100.10.ply", "99.9.ply"])  # natural order would put .10 after .5
    assert [p.name for p in cloud_files(tmp_path)] == ["99.9.ply", "100.10.ply", "100.5.ply"]


def test_tum_trajectory_matched_to_scans_by_their_names(tmp_path, capsys):
    scan_times = 1.6e9 + 0.1 * np.arange(8)
    write_scans(tmp_path / "run", [f"{int(round(t * 1e9))}.ply" for t in scan_times])
    tum_times = 1.6e9 + 0.02 + 0.05 * np.arange(13)  # 20 Hz, another phase, ends before the last scans
    write_tum_poses(tmp_path / "tum.txt", tum_times, moving_poses(tum_times - 1.6e9))
    source = open_source("folder", tmp_path / "run", "run", poses=tmp_path / "tum.txt")
    kept = scan_times[(scan_times >= tum_times[0]) & (scan_times <= tum_times[-1])]
    assert len(source) == len(kept) == 6  # 0.1 .. 0.6 s; 0.0 and 0.7 s lie outside
    np.testing.assert_allclose(source.times, kept)
    np.testing.assert_allclose(source.poses, moving_poses(kept - 1.6e9), atol=1e-6)
    info = source.describe()
    assert info["times_source"] == "file names" and info["dropped"] == {"outside_trajectory": 2}
    assert "2 of 8 scans dropped" in capsys.readouterr().err
    np.testing.assert_allclose(source.trajectory[0], tum_times)  # the denser samples, for deskewing


def test_tum_on_another_clock_is_a_clear_error(tmp_path):
    write_scans(tmp_path / "run", [f"{1.6e9 + 0.1 * i:.1f}.ply" for i in range(3)])
    write_tum_poses(tmp_path / "tum.txt", 0.1 * np.arange(3), moving_poses(0.1 * np.arange(3)))
    with pytest.raises(CurationError, match="no scan lies within the trajectory.*another clock"):
        open_source("folder", tmp_path / "run", "run", poses=tmp_path / "tum.txt")


def test_tum_without_scan_times_gives_them_only_line_for_scan(tmp_path):
    write_scans(tmp_path / "run", [f"{i}.ply" for i in range(4)])
    times = 5.0 + 0.1 * np.arange(4)
    write_tum_poses(tmp_path / "tum.txt", times, moving_poses(times))
    source = open_source("folder", tmp_path / "run", "run", poses=tmp_path / "tum.txt")
    np.testing.assert_allclose(source.times, times)
    write_tum_poses(tmp_path / "tum.txt", times[:3], moving_poses(times[:3]))
    with pytest.raises(CurationError, match=r"tum.txt: 3 poses \(tum, one per scan, as the scans' times are "
                                            r"unknown: give --times FILE.*\) for 4 scans"):
        open_source("folder", tmp_path / "run", "run", poses=tmp_path / "tum.txt")


def test_per_point_time_without_frame_times(tmp_path):
    write_scans(tmp_path / "run", [f"{i}.ply" for i in range(3)], point_time=np.linspace(0, 0.1, 40))
    (tmp_path / "run" / "poses.txt").write_text(kitti_rows(moving_poses(np.arange(3.0))))
    with pytest.raises(CurationError, match=r"1.ply: the scans carry per-point time \(field 't'\) but have no "
                                            r"frame times to deskew with: give --times FILE.*deskew.mode=off"):
        open_source("folder", tmp_path / "run", "run").read(1)
    frame = open_source("folder", tmp_path / "run", "run", point_time=False).read(1)
    assert frame.point_time is None and len(frame.points) == 40


def test_deskew_off_as_the_error_says():
    """`--set deskew.mode=off` (the hint above) is the string "off", not YAML 1.1's boolean False."""
    from curate.config import build_config, parse_assignments

    config = build_config("folder", "scan", ("--set", parse_assignments(["deskew.mode=off"])))
    assert config.deskew.mode == "off"
