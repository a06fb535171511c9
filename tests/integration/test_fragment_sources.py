"""Fused fragments (`--source fragments`, curate.sources.fragments and pose_graph) on the real 3DMatch pair of
../shared/data/3dmatch-pair (README there: gt maps fragment 6 into fragment 0's frame, gt.log block `0 6 60`),
written as a 3DMatch scene (gt.log or info files) and as an NSS pose graph."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from curate.cli import main as curate_main
from curate.errors import CurationError
from curate.sources import list_sequences, open_source
from curate.sources.cloud_io import write_ply
from curate.sources.pose_graph import Pair, resolve_poses

from conftest import shared_dir

PAIR = Path(os.environ.get("RAP_TEST_DATA", shared_dir() / "data")) / "3dmatch-pair"


@pytest.fixture(scope="module")
def pair():
    if not PAIR.is_dir():
        pytest.skip(f"real test data not found at {PAIR} (set RAP_TEST_DATA)")
    return np.load(PAIR / "ref.npy"), np.load(PAIR / "src.npy"), np.load(PAIR / "gt.npy")


def write_cloud(path: Path, points: np.ndarray) -> None:
    write_ply(path, {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2]})


def matrix_text(matrix: np.ndarray) -> str:
    return "\n".join("\t".join(f"{v:.17g}" for v in row) for row in matrix) + "\n"


def write_scene(scene: Path, pair, log_blocks=((0, 6),)) -> None:
    """cloud_bin_0 = ref, cloud_bin_6 = src and a gt.log of the given blocks (0 6: the ground truth)."""
    ref, src, gt = pair
    scene.mkdir(parents=True)
    write_cloud(scene / "cloud_bin_0.ply", ref)
    write_cloud(scene / "cloud_bin_6.ply", src)
    blocks = {(0, 6): gt, (6, 0): np.linalg.inv(gt)}
    (scene / "gt.log").write_text("".join(f"{i}\t{j}\t60\n" + matrix_text(blocks[i, j]) for i, j in log_blocks))


def curate(*args: str) -> int:
    return curate_main([*args, "--workers", "1", "--no-progress"])


def read_samples(out: Path) -> list:
    from curate.archive import SampleReader, read_manifest

    table = read_manifest(out)[0]
    with SampleReader(out) as reader:
        return [reader.open(key) for key in table["key"]]


def check_pair_sample(samples, pair, voxel: float = 0.02) -> None:
    """The one two-view sample: its relative pose is the ground truth (1e-6), its keypoints lie on the fragments."""
    ref, src, gt = pair
    assert len(samples) == 1
    sample = samples[0]
    names = [view["frame_names"] for view in sample.meta["views"]]
    assert sorted(names) == [["cloud_bin_0.ply"], ["cloud_bin_6.ply"]]
    order = [0, 1] if names[0] == ["cloud_bin_0.ply"] else [1, 0]
    relative = np.linalg.inv(sample.poses[order[0]]) @ sample.poses[order[1]]
    np.testing.assert_allclose(relative, gt, atol=1e-6)
    offsets = np.concatenate([[0], np.cumsum(sample.view_sizes)])
    for view, cloud in zip(order, (ref, src)):
        keypoints = sample.keypoints[offsets[view]:offsets[view + 1]].astype(np.float64)
        distance, _ = cKDTree(cloud).query(keypoints)
        assert distance.max() <= voxel * np.sqrt(3) + 1e-6 and np.median(distance) < voxel / 2
    # gravity: one world rotation, recorded; z stays the rotated -y mean (auto) or the fitted floor's normal
    assert "rotation" in sample.meta["source"]["gravity"]


def test_curate_the_real_3dmatch_pair_from_gt_log(tmp_path, pair):
    scene = tmp_path / "7-scenes-redkitchen"
    write_scene(scene, pair)
    assert list_sequences("fragments", scene) == ["7-scenes-redkitchen"]
    out = tmp_path / "out"
    assert curate("--dataset", "3dmatch", "--source", "fragments", "--root", str(scene), "--out", str(out)) == 0
    samples = read_samples(out)
    check_pair_sample(samples, pair)
    meta = samples[0].meta["source"]
    assert meta["layout"] == "fragments-3dmatch" and meta["poses_format"] == "3dmatch-gt.log" and meta["pairs"] == 1
    assert meta["fragment_ids"] == [0, 6]


def test_gt_log_block_in_the_other_direction_gives_the_same_poses(tmp_path, pair):
    write_scene(tmp_path / "scene", pair, log_blocks=((6, 0),))
    source = open_source("3dmatch", tmp_path / "scene", "scene", source="fragments")
    np.testing.assert_allclose(np.linalg.inv(source.poses[0]) @ source.poses[1], pair[2], atol=1e-9)


def test_info_files_give_each_fragment_its_camera_pose(tmp_path, pair):
    scene = tmp_path / "scene"
    write_scene(scene, pair)
    (scene / "gt.log").unlink()
    world_from_0 = np.eye(4)
    world_from_0[:3, :3] = Rotation.from_euler("xyz", [100, 20, -40], degrees=True).as_matrix()
    world_from_0[:3, 3] = [1.0, -2.0, 0.5]
    for n, pose in ((0, world_from_0), (6, world_from_0 @ pair[2])):
        (scene / f"cloud_bin_{n}.info.txt").write_text(f"7-scenes-redkitchen\t seq-01\t {50 * n}\t {50 * n + 49}\t\n"
                                                       + matrix_text(pose))
    out = tmp_path / "out"
    assert curate("--dataset", "3dmatch", "--source", "fragments", "--root", str(tmp_path), "--out", str(out),
                  "--up", "auto") == 0
    samples = read_samples(out)
    check_pair_sample(samples, pair)
    gravity = samples[0].meta["source"]["gravity"]
    # auto: the mean of the two cameras' -y axes in the world becomes +z
    up = -(world_from_0[:3, 1] + (world_from_0 @ pair[2])[:3, 1])
    np.testing.assert_allclose(np.array(gravity["rotation"])[:3, :3] @ (up / np.linalg.norm(up)), [0, 0, 1], atol=1e-9)


def write_nss(root: Path, pair, edge_error: float = 0.0) -> np.ndarray:
    """The pair as an NSS scene graph (toolkit format: nodes with global tsfm, edges inv(source) @ target)."""
    ref, src, gt = pair
    (root / "pointclouds").mkdir(parents=True)
    write_cloud(root / "pointclouds" / "Bldg0_Stage1_Spot0.ply", ref)
    write_cloud(root / "pointclouds" / "Bldg0_Stage2_Spot6.ply", src)
    world_from_ref = np.eye(4)
    world_from_ref[:3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    world_from_ref[:3, 3] = [5.0, 1.0, 0.0]
    poses = [world_from_ref, world_from_ref @ gt]
    edge = np.linalg.inv(poses[0]) @ poses[1]
    edge[0, 3] += edge_error
    graph = [{"name": "Bldg0_Scene1",
              "nodes": [{"id": k, "name": name, "tsfm": poses[k].tolist(), "building": "0", "stage": str(k + 1),
                         "spot": spot, "points": len(cloud)}
                        for k, (name, spot, cloud) in enumerate([("Bldg0_Stage1_Spot0.ply", "0", ref),
                                                                 ("Bldg0_Stage2_Spot6.ply", "6", src)])],
              "edges": [{"source": 0, "target": 1, "tsfm": edge.tolist(), "overlap": 0.35, "temporal_change": 0.0,
                         "same_stage": False}]}]
    (root / "train.json").write_text(json.dumps(graph))
    return np.array(poses)


def test_curate_an_nss_pose_graph(tmp_path, pair):
    root = tmp_path / "nss"
    poses = write_nss(root, pair)
    assert list_sequences("fragments", root) == ["Bldg0_Scene1"]
    out = tmp_path / "out"
    assert curate("--dataset", "nss", "--root", str(root), "--out", str(out)) == 0  # the preset names the source
    samples = read_samples(out)
    assert len(samples) == 1
    sample = samples[0]
    names = [view["frame_names"][0] for view in sample.meta["views"]]
    order = [names.index("Bldg0_Stage1_Spot0.ply"), names.index("Bldg0_Stage2_Spot6.ply")]
    np.testing.assert_allclose(np.linalg.inv(sample.poses[order[0]]) @ sample.poses[order[1]], pair[2], atol=1e-6)
    meta = sample.meta["source"]
    assert meta["layout"] == "fragments-nss" and meta["poses_format"] == "nss-pose-graph" and meta["edges"] == 1
    assert meta["gravity"]["up_rule"] == "z"  # the preset: NSS's global frame is z-up, so poses are the graph's
    np.testing.assert_allclose(sample.poses[order[0]], poses[0], atol=1e-9)


def test_pose_graph_resolution_drops_unconnected_fragments_and_checks_cycles():
    rng = np.random.default_rng(3)
    truth = {}
    for n in (2, 5, 7, 9):
        truth[n] = np.eye(4)
        truth[n][:3, :3] = Rotation.random(random_state=rng).as_matrix()
        truth[n][:3, 3] = rng.normal(size=3)
    rel = lambda i, j: np.linalg.inv(truth[i]) @ truth[j]  # noqa: E731
    pairs = [Pair(2, 5, rel(2, 5), "gt.log:1"), Pair(7, 5, rel(7, 5), "gt.log:6"), Pair(2, 7, rel(2, 7), "gt.log:11")]
    poses, unreached = resolve_poses([2, 5, 7, 9], pairs, 1e-9)
    assert unreached == [9] and sorted(poses) == [2, 5, 7]
    np.testing.assert_allclose(poses[2], np.eye(4))
    for i, j in ((2, 5), (5, 7), (2, 7)):
        np.testing.assert_allclose(np.linalg.inv(poses[i]) @ poses[j], rel(i, j), atol=1e-9)
    bad = rel(2, 7).copy()
    bad[1, 3] += 1e-3
    # the tree takes 2-5 and 2-7 (breadth-first from 2), so the cycle's remaining pair 7-5 is the one that fails
    with pytest.raises(CurationError, match=r"gt.log:6: pair 7 5 disagrees with the poses the other pairs give by"):
        resolve_poses([2, 5, 7, 9], pairs[:2] + [Pair(2, 7, bad, "gt.log:11")], 1e-4)
    with pytest.raises(CurationError, match="gt.log:1: pair 2 4 names fragment 4, which has no cloud"):
        resolve_poses([2, 5], [Pair(2, 4, np.eye(4), "gt.log:1")], 1e-4)


# ------------------------------------------------------------------------------------------ bad input


def run_error(capsys, tmp_path: Path, *args: str) -> str:
    out = tmp_path / f"out-{len(list(tmp_path.glob('out-*')))}"
    assert curate(*args, "--out", str(out)) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if not line.startswith("curate: warning:")]
    assert len(errors) == 1 and errors[0].startswith("curate: error: "), errors
    assert not (out / "manifest.parquet").exists()
    return errors[0]


def test_bad_fragment_input(tmp_path, capsys, pair):
    scene = tmp_path / "scene"
    write_scene(scene, pair)
    base = ("--dataset", "3dmatch", "--source", "fragments", "--root", str(scene))
    # a third fragment whose two pairs contradict the 0-6 pair
    write_cloud(scene / "cloud_bin_3.ply", pair[0][:500])
    shift = np.eye(4)
    shift[0, 3] = 0.05
    text = (scene / "gt.log").read_text()
    (scene / "gt.log").write_text(text + "0\t3\t60\n" + matrix_text(np.eye(4)) + "3\t6\t60\n" + matrix_text(shift @ pair[2]))
    message = run_error(capsys, tmp_path, *base)
    assert f"{scene / 'gt.log'}:" in message and "disagrees with the poses the other pairs give by 0.05" in message
    (scene / "gt.log").write_text(text + "0\t4\t60\n" + matrix_text(np.eye(4)))
    assert "pair 0 4 names fragment 4, which has no cloud" in run_error(capsys, tmp_path, *base)
    lines = text.splitlines()
    lines[2] = "\t".join(["nan", *lines[2].split()[1:]])
    (scene / "gt.log").write_text("\n".join(lines) + "\n")
    assert f"{scene / 'gt.log'}:1" in (message := run_error(capsys, tmp_path, *base)) and "not finite" in message
    (scene / "gt.log").unlink()
    (scene / "cloud_bin_0.info.txt").write_text("scene\t seq-01\t 0\t 49\t\n" + matrix_text(np.eye(4)))
    message = run_error(capsys, tmp_path, *base)
    assert str(scene / "cloud_bin_3.info.txt") in message and "not found" in message
    (scene / "cloud_bin_3.ply").unlink()
    (scene / "cloud_bin_6.info.txt").write_text("scene\t seq-01\t 300\t 349\t\n" + matrix_text(np.eye(4))[:-30])
    message = run_error(capsys, tmp_path, *base)
    assert str(scene / "cloud_bin_6.info.txt") in message


def test_bad_nss_input(tmp_path, capsys, pair):
    root = tmp_path / "nss"
    write_nss(root, pair, edge_error=0.01)
    base = ("--dataset", "nss", "--source", "fragments", "--root", str(root))
    message = run_error(capsys, tmp_path, *base)
    assert str(root / "train.json") in message and "edge 0 -> 1 disagrees with its nodes' poses by 0.01" in message
    write_nss(tmp_path / "nss2", pair)
    (tmp_path / "nss2" / "pointclouds" / "Bldg0_Stage2_Spot6.ply").unlink()
    message = run_error(capsys, tmp_path, "--dataset", "nss", "--source", "fragments", "--root", str(tmp_path / "nss2"))
    assert str(tmp_path / "nss2" / "pointclouds" / "Bldg0_Stage2_Spot6.ply") in message and "not found" in message
    (tmp_path / "empty").mkdir()
    with pytest.raises(CurationError, match="no fragments"):
        list_sequences("fragments", tmp_path / "empty")
