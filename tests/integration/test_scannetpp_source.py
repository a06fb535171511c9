"""ScanNet++ iPhone captures (`--source scannetpp`, curate.sources.scannetpp): the real Redwood depth frames of
../shared/data/rgbd-redwood written in the toolkit's layout, with their intrinsics given at the RGB video's
1920 px width (the reader scales them to the depth width, as the toolkit's arkit_pcl.py does)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from curate.cli import main as curate_main
from curate.config import RecordingConfig
from curate.sources import list_sequences, open_source
from curate.sources.depth import Intrinsics, back_project, read_depth

from conftest import shared_dir

REDWOOD = Path(os.environ.get("RAP_TEST_DATA", shared_dir() / "data")) / "rgbd-redwood"
REDWOOD_K = Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
# A few frames close together: their views overlap by more than RAP's 0.8 edge cap, and the preset's beta (0.1)
# would aim for one sample. The test is about the source, so FPFH (no torch) describes the views.
SOURCE_TESTS = ["--set", "search.eps_overlap_max=1.0", "--set", "search.beta=0.5", "--descriptor", "fpfh"]


def redwood_poses() -> np.ndarray:
    rows = [line.split() for line in (REDWOOD / "trajectory.log").read_text().splitlines() if line.strip()]
    return np.array([[[float(v) for v in rows[5 * k + 1 + r]] for r in range(4)] for k in range(len(rows) // 5)])


def write_scene(scene: Path) -> np.ndarray:
    if not REDWOOD.is_dir():
        pytest.skip(f"real test data not found at {REDWOOD} (set RAP_TEST_DATA)")
    (scene / "iphone" / "depth").mkdir(parents=True)
    truth = redwood_poses()
    frames = {}
    scale = 1920 / 640  # the json's intrinsics are the RGB video's
    for i in range(5):
        shutil.copy(REDWOOD / "depth" / f"{i:05d}.png", scene / "iphone" / "depth" / f"frame_{10 * i:06d}.png")
        k = [[REDWOOD_K.fx * scale * (1 + 0.001 * i), 0, REDWOOD_K.cx * scale], [0, REDWOOD_K.fy * scale, REDWOOD_K.cy * scale],
             [0, 0, 1]]
        frames[f"frame_{10 * i:06d}"] = {"timestamp": 100.0 + i / 6, "intrinsic": k, "aligned_pose": truth[i].tolist(),
                                         "pose": truth[i].tolist(), "imu": {}}
    (scene / "iphone" / "pose_intrinsic_imu.json").write_text(json.dumps(frames))
    return truth


def test_scannetpp_iphone_frames_with_their_own_intrinsics(tmp_path):
    truth = write_scene(tmp_path / "0a5c013435")
    assert list_sequences("scannetpp", tmp_path) == ["0a5c013435"]
    source = open_source("scannetpp", tmp_path, "0a5c013435", source="scannetpp", recording=RecordingConfig(up="z"))
    assert len(source) == 5 and source.frame_name(3) == "iphone/depth/frame_000030.png"
    np.testing.assert_allclose(source.poses, truth, atol=1e-12)  # up z: the aligned world as it is
    np.testing.assert_allclose(source.times, 100.0 + np.arange(5) / 6)
    for i in (0, 4):  # each frame back-projected with its own, scaled intrinsics
        k = Intrinsics(REDWOOD_K.fx * (1 + 0.001 * i), REDWOOD_K.fy, REDWOOD_K.cx, REDWOOD_K.cy, 640, 480)
        expected = back_project(read_depth(REDWOOD / "depth" / f"{i:05d}.png"), k, 1000.0)
        np.testing.assert_allclose(source.read(i).points, expected, rtol=1e-5, atol=1e-6)
    out = tmp_path / "out"
    assert curate_main(["--dataset", "scannetpp", "--root", str(tmp_path), "--sequences", "0a5c013435", "--out", str(out),
                        "--set", "keyframes.min_distance=0.01", "--set", "features.voxel_size=0.05", "--workers", "1",
                        "--no-progress", *SOURCE_TESTS]) == 0
    from curate.archive import SampleReader, read_manifest

    table = read_manifest(out)[0]
    with SampleReader(out) as reader:
        samples = [reader.open(key) for key in table["key"]]
    assert samples
    for sample in samples:
        refs = [view["reference_frame"] for view in sample.meta["views"]]
        for i in range(1, len(refs)):
            np.testing.assert_allclose(np.linalg.inv(sample.poses[0]) @ sample.poses[i],
                                       np.linalg.inv(truth[refs[0]]) @ truth[refs[i]], atol=1e-6)
        assert sample.meta["source"]["layout"] == "scannetpp-iphone"


def test_bad_scannetpp_input(tmp_path, capsys):
    scene = tmp_path / "scene"
    write_scene(scene)
    path = scene / "iphone" / "pose_intrinsic_imu.json"
    frames = json.loads(path.read_text())
    del frames["frame_000020"]
    path.write_text(json.dumps(frames))
    assert curate_main(["--dataset", "scannetpp", "--root", str(scene), "--out", str(tmp_path / "o1"), "--workers", "1",
                        "--no-progress"]) == 2
    message = capsys.readouterr().err.strip().splitlines()[-1]
    assert str(path) in message and "frame_000020" in message
    write_scene(tmp_path / "scene2")
    path = tmp_path / "scene2" / "iphone" / "pose_intrinsic_imu.json"
    frames = json.loads(path.read_text())
    frames["frame_000010"]["aligned_pose"][0][3] = float("nan")
    path.write_text(json.dumps(frames))
    assert curate_main(["--dataset", "scannetpp", "--root", str(tmp_path / "scene2"), "--out", str(tmp_path / "o2"),
                        "--workers", "1", "--no-progress"]) == 2
    message = capsys.readouterr().err.strip().splitlines()[-1]
    assert "frame_000010" in message and "not finite" in message


def test_the_rgb_frames_width_scales_the_intrinsics(tmp_path):
    import open3d as o3d

    scene = tmp_path / "scene"
    write_scene(scene)  # intrinsics at 1920 px
    (scene / "iphone" / "rgb").mkdir()
    o3d.io.write_image(str(scene / "iphone" / "rgb" / "frame_000000.jpg"),
                       o3d.geometry.Image(np.zeros((720, 960, 3), np.uint8)))  # a 960 px RGB video: scale 640 / 960
    source = open_source("scannetpp", tmp_path, "scene", source="scannetpp")
    assert source.frame_intrinsics[0].fx == pytest.approx(REDWOOD_K.fx * 2)
    assert source.describe()["intrinsics_per_frame"]["scale"] == pytest.approx(640 / 960)
