"""The synthetic recording: determinism, layouts read back by the sources, distortion, overlap."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from curate.errors import CurationError
from curate.sources import KittiSource, list_sequences, open_source
from curate.synth.layouts import CALIB_TR, write_synthetic
from curate.synth.lidar import LidarModel, synthetic_sequence

SMALL = LidarModel(beams=16, columns=360)


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_other_seed_other_recording(tmp_path):
    write_synthetic(tmp_path / "a", frames=3, seed=7, sequences=("00",), lidar=SMALL)
    write_synthetic(tmp_path / "b", frames=3, seed=7, sequences=("00",), lidar=SMALL)
    write_synthetic(tmp_path / "c", frames=3, seed=8, sequences=("00",), lidar=SMALL)
    a, b, c = (tree_bytes(tmp_path / n) for n in "abc")
    assert a == b
    assert a.keys() == c.keys()
    assert a["poses/00.txt"] != c["poses/00.txt"]
    assert a["sequences/00/velodyne/000000.bin"] != c["sequences/00/velodyne/000000.bin"]


def test_frames_and_sequences_do_not_depend_on_the_rest_of_the_run(tmp_path):
    write_synthetic(tmp_path / "long", frames=3, seed=1, sequences=("00", "01"), lidar=SMALL)
    write_synthetic(tmp_path / "short", frames=2, seed=1, sequences=("01",), lidar=SMALL)
    long, short = tree_bytes(tmp_path / "long"), tree_bytes(tmp_path / "short")
    for k in range(2):
        name = f"sequences/01/velodyne/{k:06d}.bin"
        assert long[name] == short[name]
    assert long["sequences/00/velodyne/000000.bin"] != long["sequences/01/velodyne/000000.bin"]


def test_kitti_layout_reads_back_the_true_lidar_poses(tmp_path):
    summary = write_synthetic(tmp_path, frames=4, seed=2, lidar=SMALL)
    assert list_sequences("synthetic", tmp_path) == ["00", "01"]
    on_disk = json.loads((tmp_path / "synthetic.json").read_text())
    assert on_disk == summary and on_disk["layout"] == "kitti" and on_disk["seed"] == 2
    assert on_disk["lidar"]["columns"] == 360 and on_disk["synth_version"] >= 1
    source = open_source("synthetic", tmp_path, "01")
    assert isinstance(source, KittiSource) and source.dataset == "synthetic" and source.deskewed
    np.testing.assert_allclose(source.tr, CALIB_TR, atol=1e-12)
    trajectory, _ = synthetic_sequence(2, "01", SMALL)
    np.testing.assert_allclose(source.times, [0.1, 0.2, 0.3, 0.4], atol=1e-12)
    np.testing.assert_allclose(source.poses, trajectory.poses(source.times), atol=1e-9)
    # A smooth drive: 5-10 m/s and a few degrees of yaw per frame at most.
    relative = np.linalg.inv(source.poses[:-1]) @ source.poses[1:]
    speed = np.linalg.norm(relative[:, :3, 3], axis=1) * 10.0
    assert ((speed > 4.5) & (speed < 10.5)).all()
    assert (relative[:, 0, 3] > 0).all()  # driving forward along the sensor's x
    yaw = np.degrees(np.abs(np.arctan2(relative[:, 1, 0], relative[:, 0, 0])))
    assert (yaw < 6.0).all() and (yaw > 0.1).all()
    frame = source.read(3)
    ranges = np.linalg.norm(frame.points, axis=1)
    assert ranges.min() >= SMALL.min_range - 0.1 and ranges.max() <= SMALL.max_range + 0.1
    assert summary["statistics"]["01"]["points_per_scan"]["max"] <= 16 * 360


def test_full_resolution_scan_has_about_120k_points(tmp_path):
    summary = write_synthetic(tmp_path, frames=1, seed=0, sequences=("00",))
    count = len(open_source("synthetic", tmp_path, "00").read(0).points)
    assert 110_000 <= count <= 125_000
    assert summary["statistics"]["00"]["points_per_scan"]["mean"] == count


def test_trajectory_turns_and_comes_back():
    trajectory, scene = synthetic_sequence(0, "00", SMALL)
    times = np.arange(1, 401) * 0.1
    poses = trajectory.poses(times)
    # Over 40 s the car completes its loop: it passes its start again, after turning a full circle.
    distance_to_start = np.linalg.norm(poses[:, :2, 3] - poses[0, :2, 3], axis=1)
    assert distance_to_start[100:].min() < 3.0 and distance_to_start.max() > 20.0
    yaw = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    assert np.abs(yaw[-1] - yaw[0]) > 2 * np.pi
    assert all(scene.counts[name] > 0 for name in ("building", "pole", "tree", "car", "clutter"))


def test_consecutive_scans_overlap_with_the_true_poses(tmp_path):
    import open3d as o3d

    write_synthetic(tmp_path, frames=2, seed=3, sequences=("00",), lidar=LidarModel(beams=32, columns=900))
    source = open_source("synthetic", tmp_path, "00")
    first, second = source.read(0), source.read(1)
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(first.points.astype(np.float64)))
    target.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(10))
    normals = np.asarray(target.normals)
    search = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(first.points))
    search.knn_index()
    # Point-to-plane distances of the structure above the ground (walls, poles, trees, cars): ring
    # patterns on the flat ground would also match without any motion.
    structure = second.points[second.points[:, 2] > -1.0]

    def residual(relative):
        moved = (structure @ relative[:3, :3].T + relative[:3, 3]).astype(np.float32)
        nearest = search.knn_search(o3d.core.Tensor(moved), 1)[0].numpy()[:, 0]
        offsets = moved - first.points[nearest]
        return float(np.median(np.abs(np.sum(offsets * normals[nearest], axis=1))))

    true_relative = np.linalg.inv(first.pose) @ second.pose
    shifted = true_relative.copy()
    shifted[1, 3] += 0.3  # 30 cm sideways
    good = residual(true_relative)
    assert good < 0.03  # range noise is 2 cm
    assert residual(shifted) > 5 * good
    assert residual(np.eye(4)) > 5 * good  # the car moved between the scans


def test_distorted_variant_against_truth_and_kiss_icp_deskew(tmp_path):
    from kiss_icp.preprocess import Preprocessor

    lidar = LidarModel(beams=16, columns=600)
    summary = write_synthetic(tmp_path, frames=3, seed=4, sequences=("00",), distorted=True, lidar=lidar)
    assert summary["layout"] == "folder"
    source = open_source("synthetic", tmp_path, "00")
    assert source.dataset == "synthetic" and not source.deskewed
    assert source.describe()["poses_format"] == "tum" and source.describe()["scan_format"] == "ply"
    trajectory, _ = synthetic_sequence(4, "00", lidar)
    np.testing.assert_allclose(source.poses, trajectory.poses(source.times), atol=1e-8)
    k = 2
    frame = source.read(k)
    truth = np.load(tmp_path / "sequences/00/truth" / f"{k:06d}.npy")
    assert truth.shape == frame.points.shape
    # Per-point time spans the sweep [t_k - T, t_k], in column order.
    assert frame.point_time.min() == pytest.approx(frame.time - 0.1, abs=1e-6)
    assert frame.point_time.max() == pytest.approx(frame.time, abs=1e-9)
    assert (np.diff(frame.point_time) >= 0).all()
    # The first column fires at the previous frame time (from the previous frame's pose), the last at the
    # frame time (from the frame's pose): truth = inv(P_k) P_{k-1} p and truth = p there.
    first = frame.point_time < frame.time - 0.1 + 1e-6
    last = frame.point_time > frame.time - 1e-6
    assert first.any() and last.any()
    back = np.linalg.inv(source.poses[k]) @ source.poses[k - 1]
    np.testing.assert_allclose(frame.points[first] @ back[:3, :3].T + back[:3, 3], truth[first], atol=1e-4)
    np.testing.assert_allclose(frame.points[last], truth[last], atol=1e-4)
    # The distortion is the motion during the sweep: about 0.5-1 m for the earliest points.
    raw_error = np.linalg.norm(frame.points - truth, axis=1)
    assert np.median(raw_error[first]) > 0.4 and np.median(raw_error[last]) < 1e-4
    # kiss-icp's deskew with the true relative motion lands in the frame at t_k.
    preprocessor = Preprocessor(max_range=1e4, min_range=0.0, deskew=True, max_num_threads=1)
    delta = np.linalg.inv(source.poses[k - 1]) @ source.poses[k]
    deskewed = preprocessor.preprocess(frame.points.astype(np.float64), frame.point_time, delta)
    error = np.linalg.norm(deskewed - truth, axis=1)
    assert np.median(error) < 0.005 and error.max() < 0.03
    assert np.median(error) < 0.05 * np.median(raw_error)


def test_refuses_to_overwrite_and_bad_arguments(tmp_path):
    write_synthetic(tmp_path, frames=1, sequences=("00",), lidar=SMALL)
    with pytest.raises(CurationError, match="already holds a recording"):
        write_synthetic(tmp_path, frames=1, sequences=("00",), lidar=SMALL)
    with pytest.raises(CurationError, match="frames must be at least 1"):
        write_synthetic(tmp_path / "x", frames=0)
    with pytest.raises(CurationError, match="distinct"):
        write_synthetic(tmp_path / "y", frames=1, sequences=("00", "00"))
