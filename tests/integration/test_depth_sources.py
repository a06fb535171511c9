"""Depth cameras and objects (curate.sources.depth, tum, redwood, 3dmatch-rgbd, scannet, modelnet) on real data:
the slambook2 and Redwood RGB-D frames and the four ModelNet40 meshes of ../shared/data (README there)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from curate.cli import main as curate_main
from curate.config import RecordingConfig
from curate.errors import CurationError, FrameError
from curate.sources import list_sequences, open_source
from curate.sources.depth import (BackProjector, Intrinsics, back_project, gravity_align, read_depth, rotation_onto_z,
                                  write_pgm16, write_png16)
from curate.sources.poses_io import quaternion_to_matrix
from curate.sources.tum import tum_intrinsics

from conftest import shared_dir

DATA = Path(os.environ.get("RAP_TEST_DATA", shared_dir() / "data"))
SLAMBOOK = DATA / "rgbd-slambook2"
REDWOOD = DATA / "rgbd-redwood"
MODELNET = DATA / "modelnet40"
SLAMBOOK_K = Intrinsics(518.0, 519.0, 325.5, 253.5, 640, 480)
SLAMBOOK_K_ARGS = ["--intrinsics", "518", "519", "325.5", "253.5"]


def need(path: Path) -> Path:
    if not path.is_dir():
        pytest.skip(f"real test data not found at {path} (set RAP_TEST_DATA)")
    return path


def slambook_poses() -> np.ndarray:
    """pose.txt: tx ty tz qx qy qz qw per frame, camera-to-world (the data README)."""
    values = np.loadtxt(need(SLAMBOOK) / "pose.txt")
    poses = np.tile(np.eye(4), (len(values), 1, 1))
    poses[:, :3, :3] = quaternion_to_matrix(values[:, 3:7])
    poses[:, :3, 3] = values[:, :3]
    return poses


def redwood_poses() -> np.ndarray:
    rows = [line.split() for line in (need(REDWOOD) / "trajectory.log").read_text().splitlines() if line.strip()]
    return np.array([[[float(v) for v in rows[5 * k + 1 + r]] for r in range(4)] for k in range(len(rows) // 5)])


def relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.inv(a) @ b


# The test recordings are five frames close together: their views overlap by more than RAP's 0.8 edge cap, and
# the generic rgbd preset's beta (0.1) would aim for one sample. These tests are about the sources.
SOURCE_TESTS = ["--set", "search.eps_overlap_max=1.0", "--set", "search.beta=0.5"]


def curate(*args: str) -> int:
    return curate_main([*args, "--workers", "1", "--no-progress", "--descriptor", "fpfh", *SOURCE_TESTS])


def read_samples(out: Path) -> list:
    from curate.archive import SampleReader, read_manifest

    table = read_manifest(out)[0]
    with SampleReader(out) as reader:
        return [reader.open(key) for key in table["key"]]


def cloud_of(source, frame: int) -> np.ndarray:
    return source.read(frame).points


def check_samples(samples, source, truth: np.ndarray, voxel: float) -> None:
    """Relative poses equal the ground truth (1e-6) and keypoints lie on the back-projected clouds."""
    for sample in samples:
        views = sample.meta["views"]
        refs = [v["reference_frame"] for v in views]
        for i in range(1, len(views)):
            np.testing.assert_allclose(relative(sample.poses[0], sample.poses[i]), relative(truth[refs[0]], truth[refs[i]]),
                                       atol=1e-6)
        offsets = np.concatenate([[0], np.cumsum(sample.view_sizes)])
        for i, view in enumerate(views):
            keypoints = sample.keypoints[offsets[i]:offsets[i + 1]].astype(np.float64)
            # the view's cloud in its reference camera's frame: its frames' back-projections moved there
            reference = source.poses[view["reference_frame"]]
            parts = [cloud_of(source, f).astype(np.float64) @ relative(reference, source.poses[f])[:3, :3].T
                     + relative(reference, source.poses[f])[:3, 3] for f in view["frames"]]
            distance, _ = cKDTree(np.concatenate(parts)).query(keypoints)
            # keypoints are voxel centroids of those points: within a voxel diagonal, most much closer
            assert distance.max() <= voxel * np.sqrt(3) + 1e-6, (sample.key, i, distance.max())
            assert np.median(distance) < voxel / 2, (sample.key, i, np.median(distance))
            names = view["frame_names"]
            assert len(names) == len(view["frames"])
            assert names == [source.frame_name(f) for f in view["frames"]]


# ------------------------------------------------------------------------------------------ back-projection


def test_back_projection_of_the_real_slambook_frame():
    depth = read_depth(need(SLAMBOOK) / "depth" / "1.pgm")
    assert depth.dtype == np.uint16 and depth.shape == (480, 640)
    points = back_project(depth, SLAMBOOK_K, 1000.0)
    assert len(points) == 209236 == int((depth > 0).sum())  # the data README's count
    assert points[:, 2].min() == pytest.approx(0.946, abs=1e-3) and points[:, 2].max() == pytest.approx(9.823, abs=1e-3)
    # joinMap.cpp's formula, pixel by pixel, on a few pixels
    v, u = np.argwhere(depth > 0)[[0, 5000, 100000, -1]].T
    z = depth[v, u] / 1000.0
    expected = np.stack([(u - 325.5) * z / 518.0, (v - 253.5) * z / 519.0, z], 1)
    index = np.flatnonzero(depth.reshape(-1) > 0)
    rows = np.searchsorted(index, v * 640 + u)
    np.testing.assert_allclose(points[rows], expected, rtol=1e-6)
    near = BackProjector(SLAMBOOK_K, 1000.0, max_depth=3.0)(depth)
    assert len(near) == int(((depth > 0) & (depth <= 3000)).sum()) and near[:, 2].max() <= 3.0


def test_invalid_depth_values_are_dropped():
    depth = np.zeros((480, 640), np.uint16)
    depth[10, 20], depth[11, 21], depth[12, 22] = 1000, 65535, 2000
    points = back_project(depth, SLAMBOOK_K, 1000.0)
    np.testing.assert_allclose(points[:, 2], [1.0, 2.0])


def test_pgm_and_png_round_trip(tmp_path):
    depth = read_depth(need(SLAMBOOK) / "depth" / "2.pgm")
    write_pgm16(tmp_path / "a.pgm", depth)
    write_png16(tmp_path / "a.png", depth)
    np.testing.assert_array_equal(read_depth(tmp_path / "a.pgm"), depth)
    np.testing.assert_array_equal(read_depth(tmp_path / "a.png"), depth)
    assert (tmp_path / "a.pgm").read_bytes()[-2 * 640 * 480:] == (SLAMBOOK / "depth" / "2.pgm").read_bytes()[-2 * 640 * 480:]


@pytest.mark.parametrize("content, message", [
    (None, "depth image not found"),
    (b"P5\n640 480\n255\n" + bytes(640 * 480), "maxval 255 is not a 16-bit depth image"),
    (b"P5\n640 480\n65535\n" + bytes(100), "has 100 bytes of pixels"),
    (b"P2\n2 2\n65535\n1 2 3 4\n", "not a binary PGM"),
])
def test_bad_pgm_is_one_line_error_naming_the_file(tmp_path, content, message):
    path = tmp_path / "d.pgm"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(CurationError) as error:
        read_depth(path)
    assert str(error.value).startswith(str(path)) and message in str(error.value) and "\n" not in str(error.value)


def test_8_bit_png_is_refused(tmp_path):
    import open3d as o3d

    o3d.io.write_image(str(tmp_path / "d.png"), o3d.geometry.Image(np.zeros((4, 4), np.uint8)))
    with pytest.raises(CurationError, match="not a 16-bit single-channel depth PNG"):
        read_depth(tmp_path / "d.png")


def test_depth_of_another_size_than_the_intrinsics():
    depth = read_depth(need(REDWOOD) / "depth" / "00000.png")
    with pytest.raises(ValueError, match="depth image of 640x480 px, the intrinsics are for 320x240"):
        BackProjector(Intrinsics(525, 525, 159.5, 119.5, 320, 240), 1000.0)(depth)


# ------------------------------------------------------------------------------------------ gravity


@pytest.mark.parametrize("up", [(1, 0, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1), (0.3, -0.8, 0.2)])
def test_rotation_onto_z(up):
    up = np.array(up, float) / np.linalg.norm(up)
    r = rotation_onto_z(up)
    np.testing.assert_allclose(r @ up, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_gravity_keeps_relative_poses_and_records_the_rotation():
    poses = slambook_poses()
    aligned, record = gravity_align("auto", poses)
    for a in range(5):
        np.testing.assert_allclose(relative(aligned[0], aligned[a]), relative(poses[0], poses[a]), atol=1e-12)
    up = -poses[:, :3, 1].mean(0)
    np.testing.assert_allclose(np.array(record["rotation"])[:3, :3] @ (up / np.linalg.norm(up)), [0, 0, 1], atol=1e-8)
    # the cameras' -y axes now point up on average
    assert (-aligned[:, 2, 1]).mean() > 0.99
    aligned_y, record_y = gravity_align("y", poses)
    np.testing.assert_allclose(aligned_y[:, :3, :3] @ [0, 0, 1.0] @ np.zeros(3), 0)
    np.testing.assert_allclose(np.array(record_y["rotation"])[:3, :3] @ [0, 1.0, 0], [0, 0, 1], atol=1e-12)


def floor_angle_deg(source) -> float:
    """Angle between +z and the normal of the lowest large near-horizontal plane of the gravity-aligned scene."""
    world = np.concatenate([(lambda f: f.points.astype(np.float64) @ f.pose[:3, :3].T + f.pose[:3, 3])(source.read(i))
                            for i in range(len(source))])
    rng = np.random.default_rng(0)
    world = world[rng.choice(len(world), 60000, replace=False)]
    best = None
    for _ in range(2000):
        a, b, c = world[rng.choice(len(world), 3, replace=False)]
        normal = np.cross(b - a, c - a)
        if np.linalg.norm(normal) < 1e-9:
            continue
        normal /= np.linalg.norm(normal)
        if abs(normal[2]) < np.cos(np.radians(30)):  # only near-horizontal planes are floor candidates
            continue
        inliers = np.abs((world - a) @ normal) < 0.02
        if inliers.mean() > 0.05:
            height = world[inliers, 2].mean()
            if best is None or height < best[0] - 0.1 or (abs(height - best[0]) <= 0.1 and inliers.sum() > best[2]):
                best = (height, normal, inliers.sum())
    assert best is not None, "no floor-like plane"
    return float(np.degrees(np.arccos(abs(best[1][2]))))


@pytest.mark.parametrize("up", ["auto", "floor"])
def test_gravity_puts_the_redwood_floor_up(up):
    source = open_source("rgbd", need(REDWOOD), "rgbd-redwood", source="redwood",
                         recording=RecordingConfig(up=up, max_depth=6.0))
    assert floor_angle_deg(source) < 5.0


def test_floor_rule_levels_a_camera_looking_down(tmp_path):
    write_tum(tmp_path / "slambook2")
    angles = {}
    for up in ("auto", "floor"):
        source = open_source("rgbd", tmp_path / "slambook2", "slambook2", source="tum",
                             recording=RecordingConfig(intrinsics=[518.0, 519.0, 325.5, 253.5], up=up, max_depth=6.0))
        angles[up] = floor_angle_deg(source)
    assert angles["floor"] < 5.0
    assert angles["auto"] > 10.0  # the camera looks down by ~17 degrees: the mean -y axis is not up
    assert source.gravity["floor"]["found"] and source.gravity["up_rule"] == "floor"
    truth = slambook_poses()
    for a in range(5):
        np.testing.assert_allclose(relative(source.poses[0], source.poses[a]), relative(truth[0], truth[a]), atol=1e-6)


# ------------------------------------------------------------------------------------------ TUM


def write_tum(seq: Path, extra_frame: bool = True) -> np.ndarray:
    """The slambook2 frames as a TUM RGB-D sequence (depth * 5 = value / 5000 m); returns the depth stamps."""
    (seq / "depth").mkdir(parents=True)
    poses = np.loadtxt(need(SLAMBOOK) / "pose.txt")
    stamps, lines, truth = [], [], []
    for i in range(1, 6):
        depth = read_depth(SLAMBOOK / "depth" / f"{i}.pgm").astype(np.int64) * 5
        stamp = 1305031102.0 + 0.5 * i
        write_png16(seq / "depth" / f"{stamp:.6f}.png", np.clip(depth, 0, 65535).astype(np.uint16))
        lines.append(f"{stamp:.6f} depth/{stamp:.6f}.png")
        truth.append(f"{stamp:.4f} " + " ".join(f"{v:.7f}" for v in poses[i - 1]))
        stamps.append(stamp)
    if extra_frame:  # a depth frame after the ground truth ends: dropped, not extrapolated
        shutil.copy(seq / "depth" / f"{stamps[-1]:.6f}.png", seq / "depth" / "late.png")
        lines.append(f"{stamps[-1] + 0.5:.6f} depth/late.png")
    (seq / "depth.txt").write_text("# depth maps\n# file: 'slambook2'\n# timestamp filename\n" + "\n".join(lines) + "\n")
    (seq / "groundtruth.txt").write_text("# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n"
                                         + "\n".join(truth) + "\n")
    return np.array(stamps)


def test_tum_intrinsics_by_sequence_name():
    assert tum_intrinsics("rgbd_dataset_freiburg1_xyz") == Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480)
    assert tum_intrinsics("rgbd_dataset_freiburg2_desk").fx == 520.9
    assert tum_intrinsics("fr3_office").cx == 320.1
    assert tum_intrinsics("slambook2") is None


def test_tum_source_poses_frames_and_drops(tmp_path):
    write_tum(tmp_path / "slambook2")
    recording = RecordingConfig(intrinsics=[518.0, 519.0, 325.5, 253.5])
    source = open_source("rgbd", tmp_path / "slambook2", "slambook2", source="tum", recording=recording)
    assert len(source) == 5 and source.describe()["dropped"] == {"outside_trajectory": 1}
    truth = slambook_poses()
    for a in range(5):
        np.testing.assert_allclose(relative(source.poses[0], source.poses[a]), relative(truth[0], truth[a]), atol=1e-6)
    reference = back_project(read_depth(SLAMBOOK / "depth" / "3.pgm"), SLAMBOOK_K, 1000.0)
    np.testing.assert_allclose(source.read(2).points, reference, atol=1e-6)
    assert source.describe()["intrinsics"]["fx"] == 518.0 and source.describe()["depth_scale"] == 5000.0


def test_tum_poses_are_interpolated_at_the_depth_stamps(tmp_path):
    stamps = write_tum(tmp_path / "slambook2", extra_frame=False)
    # ground truth at other times: the first and last stamps and the midpoint between frames 2 and 3
    lines = (tmp_path / "slambook2" / "depth.txt").read_text().splitlines()
    middle = (stamps[1] + stamps[2]) / 2
    lines.insert(5, f"{middle:.6f} depth/{stamps[1]:.6f}.png")
    (tmp_path / "slambook2" / "depth.txt").write_text("\n".join(lines) + "\n")
    recording = RecordingConfig(intrinsics=[518.0, 519.0, 325.5, 253.5], up="z")
    source = open_source("rgbd", tmp_path / "slambook2", "slambook2", source="tum", recording=recording)
    truth = slambook_poses()
    assert len(source) == 6
    np.testing.assert_allclose(source.poses[2][:3, 3], (truth[1][:3, 3] + truth[2][:3, 3]) / 2, atol=1e-6)
    np.testing.assert_allclose(source.poses[3], truth[2], atol=1e-6)  # up "z": no rotation


def test_curate_tum_sequence(tmp_path):
    write_tum(tmp_path / "slambook2")
    out = tmp_path / "out"
    assert curate("--dataset", "rgbd", "--source", "tum", "--root", str(tmp_path / "slambook2"), "--out", str(out),
                  "--kind", "both", *SLAMBOOK_K_ARGS) == 0
    samples = read_samples(out)
    kinds = [s.meta["kind"] for s in samples]
    assert kinds.count("scan") >= 2 and kinds.count("submap") >= 1
    recording = RecordingConfig(intrinsics=[518.0, 519.0, 325.5, 253.5], max_depth=6.0, up="floor")
    source = open_source("rgbd", tmp_path / "slambook2", "slambook2", source="tum", recording=recording)
    check_samples(samples, source, slambook_poses(), voxel=0.02)
    meta = samples[0].meta["source"]
    assert meta["layout"] == "tum" and meta["gravity"]["up_rule"] == "floor" and meta["max_depth"] == 6.0
    assert meta["dropped"] == {"outside_trajectory": 1}
    np.testing.assert_allclose(samples[0].poses[0], source.poses[samples[0].meta["views"][0]["reference_frame"]])


# ------------------------------------------------------------------------------------------ Redwood


def test_redwood_source_reads_the_real_folder():
    assert list_sequences("redwood", need(REDWOOD)) == ["rgbd-redwood"]
    source = open_source("rgbd", REDWOOD, "rgbd-redwood", source="redwood")
    assert len(source) == 5 and source.intrinsics == Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
    assert len(source.read(0).points) == 267129  # the data README's count
    truth = redwood_poses()
    for a in range(5):
        np.testing.assert_allclose(relative(source.poses[0], source.poses[a]), relative(truth[0], truth[a]), atol=1e-9)
    # trajectory.log is camera-to-world: frames 0 and 4 agree in the world (the data README: 0.889 within 1 cm)
    world = [(lambda f: f.points @ f.pose[:3, :3].T + f.pose[:3, 3])(source.read(i)) for i in (0, 4)]
    distance, _ = cKDTree(world[1]).query(world[0][::20])
    assert (distance < 0.01).mean() > 0.85


def test_curate_redwood_folder(tmp_path):
    out = tmp_path / "out"
    assert curate("--dataset", "rgbd", "--source", "redwood", "--root", str(need(REDWOOD)), "--out", str(out),
                  "--set", "keyframes.min_distance=0.01", "--kind", "both") == 0
    samples = read_samples(out)
    assert samples
    source = open_source("rgbd", REDWOOD, "rgbd-redwood", source="redwood", recording=RecordingConfig(max_depth=6.0))
    check_samples(samples, source, redwood_poses(), voxel=0.02)
    assert samples[0].meta["views"][0]["frame_names"][0].startswith("depth/0000")


# ------------------------------------------------------------------------------------------ 3DMatch / 7-Scenes


def write_3dmatch_scene(scene: Path) -> None:
    """The Redwood frames in the 3DMatch RGB-D layout (two sequences)."""
    truth = redwood_poses()
    scene.mkdir(parents=True)
    (scene / "camera-intrinsics.txt").write_text("525.0 0 319.5\n0 525.0 239.5\n0 0 1\n")
    for seq, frames in (("seq-01", range(0, 5)), ("seq-02", range(1, 4))):
        (scene / seq).mkdir()
        for k, i in enumerate(frames):
            shutil.copy(need(REDWOOD) / "depth" / f"{i:05d}.png", scene / seq / f"frame-{k:06d}.depth.png")
            np.savetxt(scene / seq / f"frame-{k:06d}.pose.txt", truth[i], fmt="%.17g")


def test_curate_3dmatch_scene(tmp_path):
    scene = tmp_path / "living-room"
    write_3dmatch_scene(scene)
    assert list_sequences("3dmatch-rgbd", scene) == ["living-room-seq-01", "living-room-seq-02"]
    out = tmp_path / "out"
    assert curate("--dataset", "3dmatch", "--source", "3dmatch-rgbd", "--root", str(scene), "--out", str(out),
                  "--set", "keyframes.min_distance=0.01", "--sequences", "living-room-seq-01") == 0
    samples = read_samples(out)
    assert samples and all(s.meta["source"]["layout"] == "3dmatch-rgbd" for s in samples)
    source = open_source("3dmatch", scene, "living-room-seq-01", source="3dmatch-rgbd",
                         recording=RecordingConfig(max_depth=6.0))
    check_samples(samples, source, redwood_poses(), voxel=0.02)
    assert samples[0].meta["views"][0]["frame_names"][0].startswith("seq-01/frame-")


# ------------------------------------------------------------------------------------------ ScanNet


def write_scannet_scene(scene: Path, bad_frame: int | None = 2) -> None:
    truth = redwood_poses()
    for sub in ("depth", "pose", "intrinsic"):
        (scene / sub).mkdir(parents=True)
    k = np.array([[525.0, 0, 319.5, 0], [0, 525.0, 239.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.savetxt(scene / "intrinsic" / "intrinsic_depth.txt", k)
    for i in range(5):
        shutil.copy(need(REDWOOD) / "depth" / f"{i:05d}.png", scene / "depth" / f"{i}.png")
        pose = np.full((4, 4), -np.inf) if i == bad_frame else truth[i]
        np.savetxt(scene / "pose" / f"{i}.txt", pose)


def test_scannet_skips_non_finite_poses(tmp_path):
    write_scannet_scene(tmp_path / "scene0000_00")
    source = open_source("scannet", tmp_path / "scene0000_00", "scene0000_00", source="scannet",
                         recording=RecordingConfig(up="y"))
    assert len(source) == 4 and source.describe()["dropped"] == {"non_finite_pose": 1}
    assert [source.frame_name(i) for i in range(4)] == ["depth/0.png", "depth/1.png", "depth/3.png", "depth/4.png"]
    truth = redwood_poses()[[0, 1, 3, 4]]
    for a in range(4):
        np.testing.assert_allclose(relative(source.poses[0], source.poses[a]), relative(truth[0], truth[a]), atol=1e-9)
    out = tmp_path / "out"
    assert curate("--dataset", "rgbd", "--source", "scannet", "--root", str(tmp_path / "scene0000_00"),
                  "--out", str(out), "--set", "keyframes.min_distance=0.01") == 0
    check_samples(read_samples(out), open_source("rgbd", tmp_path / "scene0000_00", "scene0000_00", source="scannet",
                                                 recording=RecordingConfig(max_depth=6.0)), truth, voxel=0.02)


# ------------------------------------------------------------------------------------------ ModelNet40


def test_curate_modelnet_flat_folder(tmp_path):
    out = tmp_path / "out"
    assert curate("--dataset", "modelnet40", "--root", str(need(MODELNET)), "--out", str(out)) == 0
    samples = read_samples(out)
    assert sorted(s.meta["sequence"] for s in samples) == ["bed_0001", "chair_0890", "flower_pot_0002", "stool_0002"]
    for sample in samples:
        assert sample.n_views == 2 and sample.meta["split"] == "train"
        assert [v["frame_names"] for v in sample.meta["views"]] == [[f"{sample.meta['sequence']}.off#view0"],
                                                                   [f"{sample.meta['sequence']}.off#view1"]]
        source = open_source("modelnet40", MODELNET, sample.meta["sequence"], source="modelnet")
        np.testing.assert_allclose(sample.poses, source.poses, atol=1e-12)
        # both views are crops of one surface sample: in the world (the normalised object) their shared
        # points coincide exactly; each keeps 70 %, so they share 40-70 % of the object
        world = [(lambda f: f.points.astype(np.float64) @ f.pose[:3, :3].T)(source.read(i)) for i in (0, 1)]
        distance, _ = cKDTree(world[1]).query(world[0])
        shared = (distance < 1e-5).mean() * 0.7
        assert 0.4 - 1e-9 <= shared <= 0.7 + 1e-9, shared
        assert np.linalg.norm(np.concatenate(world), axis=1).max() <= 1.0 + 1e-5
        offsets = np.concatenate([[0], np.cumsum(sample.view_sizes)])
        for i in (0, 1):
            distance, _ = cKDTree(source.read(i).points).query(sample.keypoints[offsets[i]:offsets[i + 1]])
            assert distance.max() <= 0.01 * np.sqrt(3)


def test_modelnet_is_seeded_and_keeps_the_test_split_out(tmp_path):
    for split, name in (("train", "bed_0001"), ("test", "chair_0890")):
        cls = name.rsplit("_", 1)[0]
        (tmp_path / "ModelNet40" / cls / split).mkdir(parents=True)
        shutil.copy(need(MODELNET) / f"{name}.off", tmp_path / "ModelNet40" / cls / split / f"{name}.off")
    root = tmp_path / "ModelNet40"
    assert list_sequences("modelnet", root) == ["bed_0001", "chair_0890"]
    a = open_source("modelnet40", root, "bed_0001", source="modelnet", seed=1)
    b = open_source("modelnet40", root, "bed_0001", source="modelnet", seed=1)
    c = open_source("modelnet40", root, "bed_0001", source="modelnet", seed=2)
    np.testing.assert_array_equal(a.read(0).points, b.read(0).points)
    assert not np.array_equal(a.read(0).points, c.read(0).points)
    assert len(a.read(0).points) == 7000  # 70 % of the 10,000 surface points
    out = tmp_path / "out"
    assert curate("--dataset", "modelnet40", "--root", str(root), "--out", str(out)) == 0
    splits = {s.meta["sequence"]: s.meta["split"] for s in read_samples(out)}
    assert splits == {"bed_0001": "train", "chair_0890": "val"}


# ------------------------------------------------------------------------------------------ bad input


def run_error(capsys, tmp_path: Path, *args: str) -> str:
    """The one error line of a curate run that must fail with exit status 2 (warnings may precede it)."""
    out = tmp_path / f"out-{len(list(tmp_path.glob('out-*')))}"
    assert curate(*args, "--out", str(out)) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if not line.startswith("curate: warning:")]
    assert len(errors) == 1 and errors[0].startswith("curate: error: "), errors
    return errors[0]


def test_bad_tum_input(tmp_path, capsys):
    seq = tmp_path / "slambook2"
    write_tum(seq)
    base = ("--dataset", "rgbd", "--source", "tum", "--root", str(seq))
    assert "no camera intrinsics" in run_error(capsys, tmp_path, *base)
    lines = (seq / "groundtruth.txt").read_text().splitlines()
    (seq / "groundtruth.txt").write_text("\n".join(lines[:3]) + "\n")  # fewer rows: frames dropped, not invented
    source = open_source("rgbd", seq, "slambook2", source="tum", recording=RecordingConfig(intrinsics=[518, 519, 325.5, 253.5]))
    assert len(source) == 1 and source.describe()["dropped"]["outside_trajectory"] == 5
    (seq / "groundtruth.txt").write_text("\n".join(lines[:4] + [lines[4].replace(lines[4].split()[3], "nan")]) + "\n")
    message = run_error(capsys, tmp_path, *base, *SLAMBOOK_K_ARGS)
    assert str(seq / "groundtruth.txt") in message and "non-finite" in message
    (seq / "groundtruth.txt").unlink()
    assert "ground-truth poses not found" in run_error(capsys, tmp_path, *base, *SLAMBOOK_K_ARGS)


def test_bad_redwood_input(tmp_path, capsys):
    folder = tmp_path / "room"
    shutil.copytree(need(REDWOOD), folder)
    base = ("--dataset", "rgbd", "--source", "redwood", "--root", str(folder))
    write_png16(folder / "depth" / "00002.png", np.ones((240, 320), np.uint16))  # another size
    message = run_error(capsys, tmp_path, *base, "--set", "keyframes.min_distance=0.01")
    assert "frame 2" in message and str(folder / "depth" / "00002.png") in message and "320x240" in message
    shutil.copy(REDWOOD / "depth" / "00002.png", folder / "depth" / "00002.png")
    log = (folder / "trajectory.log").read_text().splitlines()
    (folder / "trajectory.log").write_text("\n".join(log[:20]) + "\n")
    assert "4 poses for 5 depth frames" in run_error(capsys, tmp_path, *base)
    log[7] = log[7].replace(log[7].split()[1], "nan")
    (folder / "trajectory.log").write_text("\n".join(log) + "\n")
    message = run_error(capsys, tmp_path, *base)
    assert f"{folder / 'trajectory.log'}:6" in message and "frame 1 is not finite" in message
    (folder / "trajectory.log").write_text("\n".join(redwood_log_lines()) + "\n")
    (folder / "camera_primesense.json").unlink()
    assert "no camera intrinsics" in run_error(capsys, tmp_path, *base)


def redwood_log_lines() -> list[str]:
    return (REDWOOD / "trajectory.log").read_text().splitlines()


def test_bad_3dmatch_input(tmp_path, capsys):
    scene = tmp_path / "scene"
    write_3dmatch_scene(scene)
    base = ("--dataset", "3dmatch", "--source", "3dmatch-rgbd", "--root", str(scene))
    (scene / "seq-02" / "frame-000001.pose.txt").unlink()
    message = run_error(capsys, tmp_path, *base)
    assert str(scene / "seq-02" / "frame-000001.pose.txt") in message and "pose of frame 1 not found" in message
    np.savetxt(scene / "seq-02" / "frame-000001.pose.txt", np.eye(4)[:3])
    assert "has shape (3, 4), expected 4x4" in run_error(capsys, tmp_path, *base)
    shutil.rmtree(scene / "seq-02")
    (scene / "camera-intrinsics.txt").unlink()
    message = run_error(capsys, tmp_path, *base)
    assert str(scene / "camera-intrinsics.txt") in message and "no camera intrinsics" in message


def test_bad_modelnet_input(tmp_path, capsys):
    (tmp_path / "chair_0001.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")
    message = run_error(capsys, tmp_path, "--dataset", "modelnet40", "--root", str(tmp_path))
    assert str(tmp_path / "chair_0001.off") in message and "outside 0..2" in message
    (tmp_path / "empty").mkdir()
    with pytest.raises(CurationError, match="no .off meshes"):
        list_sequences("modelnet", tmp_path / "empty")


def test_frame_errors_name_sequence_frame_and_file(tmp_path):
    folder = tmp_path / "room"
    shutil.copytree(need(REDWOOD), folder)
    (folder / "depth" / "00003.png").write_bytes(b"not a png")
    source = open_source("rgbd", folder, "room", source="redwood")
    with pytest.raises(FrameError) as error:
        source.read(3)
    assert error.value.frame == 3 and str(folder / "depth" / "00003.png") in str(error.value)
    assert json.dumps(source.describe())  # describe() is plain JSON for meta.json


def test_scan_file_sources_name_their_frames(kitti_dataset):
    source = open_source("kitti", kitti_dataset, "00")
    assert [source.frame_name(i) for i in (0, 5)] == ["000000.bin", "000005.bin"]
