"""`curate synth --indoor` (curate.synth.indoor): the procedural room in the TUM layout, curated by `--source tum`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from curate.cli import main as curate_main
from curate.errors import CurationError
from curate.sources.depth import back_project, read_depth
from curate.sources.poses_io import read_poses
from curate.synth.indoor import INTRINSICS, render_depth, write_indoor

K = ["--intrinsics", str(INTRINSICS.fx), str(INTRINSICS.fy), str(INTRINSICS.cx), str(INTRINSICS.cy)]
# A few frames close together: their views overlap by more than RAP's 0.8 edge cap, and the preset's beta (0.1)
# would aim for one sample. The test is about the source, so FPFH (no torch) describes the views.
SOURCE_TESTS = ["--set", "search.eps_overlap_max=1.0", "--set", "search.beta=0.5", "--descriptor", "fpfh"]


def read_samples(out):
    from curate.archive import SampleReader, read_manifest

    table = read_manifest(out)[0]
    with SampleReader(out) as reader:
        return [reader.open(key) for key in table["key"]]


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    out = tmp_path_factory.mktemp("indoor")
    assert curate_main(["synth", "--indoor", "--out", str(out), "--frames", "8", "--seed", "3"]) == 0
    return out


def test_the_room_is_written_in_the_tum_layout_with_true_poses(room):
    folder = room / "room"
    truth = json.loads((folder / "truth.json").read_text())
    poses = read_poses(folder / "groundtruth.txt")
    assert poses.format == "tum" and len(poses.poses) == 8 and truth["frames"] == 8
    np.testing.assert_allclose(poses.poses[0], np.eye(4), atol=1e-12)  # the world is the first camera's frame
    depth_list = (folder / "depth.txt").read_text().splitlines()[2:]
    assert [float(line.split()[0]) for line in depth_list] == pytest.approx(poses.times, abs=1e-6)
    # the written depth is the ray-cast depth of the written pose, plus noise and holes
    world_from_room = np.array(truth["world_from_room"])
    from curate.synth.indoor import _room
    from rap_model.seeding import rng

    layout = _room(rng(3, "indoor", "room", "room"))
    clean, _ = render_depth(layout, np.linalg.inv(world_from_room) @ poses.poses[4])
    raw = read_depth(folder / depth_list[4].split()[1])
    assert raw.shape == (240, 320) and raw.dtype == np.uint16
    valid = raw > 0
    assert 0.85 < valid.mean() < 0.99  # holes: dropout, grazing incidence, discs
    error = raw[valid] / 5000.0 - clean[valid]
    assert np.abs(np.median(error)) < 2e-3 and np.abs(error).max() < 0.25
    points = back_project(raw, INTRINSICS, 5000.0)
    assert len(points) == valid.sum()


def test_render_depth_of_a_known_wall():
    room = {"size": np.array([4.0, 4.0, 3.0]), "boxes": [], "cylinders": []}
    pose = np.eye(4)  # camera at the room's corner, looking along +z (up): the ceiling is 3 m away
    pose[:3, 3] = [1.0, 1.0, 0.0]
    depth, cosine = render_depth(room, pose)
    assert depth[120, 160] == pytest.approx(3.0) and cosine[120, 160] == pytest.approx(1.0, abs=1e-2)
    room["boxes"] = [(np.array([1.0, 1.0, 1.5]), np.array([0.5, 0.5, 0.5]), 0.3)]  # a box 1..2 m up
    room["cylinders"] = []
    depth, _ = render_depth(room, pose)
    assert depth[120, 160] == pytest.approx(1.0)
    room["boxes"], room["cylinders"] = [], [(np.array([1.0, 1.0]), 0.2, 2.0)]  # the camera under a cylinder's top
    depth, _ = render_depth(room, pose)
    assert depth[120, 160] == pytest.approx(2.0)


def test_curated_indoor_samples_have_the_true_poses_and_the_floor_up(room, tmp_path):
    out = tmp_path / "out"
    # 5 cm voxels instead of the preset's 2 cm: poses and gravity do not depend on them, descriptors get 6x cheaper
    assert curate_main(["--dataset", "rgbd", "--source", "tum", "--root", str(room), "--out", str(out), *K,
                        "--set", "features.voxel_size=0.05", "--workers", "1", "--no-progress", *SOURCE_TESTS]) == 0
    samples = read_samples(out)
    assert len(samples) >= 2
    truth = read_poses(room / "room" / "groundtruth.txt").poses
    world_from_room = np.array(json.loads((room / "room" / "truth.json").read_text())["world_from_room"])
    for sample in samples:
        refs = [view["reference_frame"] for view in sample.meta["views"]]
        for i in range(1, len(refs)):
            np.testing.assert_allclose(np.linalg.inv(sample.poses[0]) @ sample.poses[i],
                                       np.linalg.inv(truth[refs[0]]) @ truth[refs[i]], atol=1e-6)
        gravity = np.array(sample.meta["source"]["gravity"]["rotation"])[:3, :3]
        floor_normal = gravity @ world_from_room[:3, :3] @ [0.0, 0.0, 1.0]  # the room's +z in the curated world
        assert np.degrees(np.arccos(np.clip(floor_normal[2], -1, 1))) < 5.0
        assert sample.meta["source"]["gravity"]["up_rule"] == "floor"


def test_indoor_synth_is_deterministic_and_checks_its_options(room, tmp_path):
    assert curate_main(["synth", "--indoor", "--out", str(tmp_path), "--frames", "8", "--seed", "3"]) == 0
    for name in ("groundtruth.txt", "depth.txt", "truth.json"):
        assert (tmp_path / "room" / name).read_bytes() == (room / "room" / name).read_bytes()
    first = sorted((room / "room" / "depth").iterdir())[0].name
    assert (tmp_path / "room" / "depth" / first).read_bytes() == (room / "room" / "depth" / first).read_bytes()
    with pytest.raises(CurationError, match="need at least 2"):
        write_indoor(tmp_path / "x", frames=1)
    assert curate_main(["synth", "--indoor", "--container", "mcap", "--out", str(tmp_path / "y")]) == 2
