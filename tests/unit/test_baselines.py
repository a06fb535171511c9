"""The reference registrations of train.baselines: FPFH + RANSAC + ICP on a real 3DMatch pair (scored
by 3DMatch's criterion), its reproducibility and config keys, the spanning-tree composition, the
identity; and the 3DMatch protocol (train.correspondences) on that pair."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from curate.archive import Sample
from rap_model.geometry import make_transform
from train.baselines import FpfhRansacConfig, _compose_spanning_tree, fpfh_ransac_poses, identity_poses
from train.correspondences import correspondence_rmse, pair_geometry, transform_points, view_points
from train.errors import TrainConfigError
from train.evaluate import EvalSample, evaluate_method, load_eval_config
from train.protocols import score_sample

PAIR = "3dmatch-pair"


@pytest.fixture(scope="module")
def kitchen_pair(shared_root) -> Sample:
    folder = Path(os.environ.get("RAP_TEST_DATA", shared_root / "data")) / PAIR
    if not folder.is_dir():
        pytest.skip(f"no {folder}")
    ref, src, gt = (np.load(folder / f"{name}.npy") for name in ("ref", "src", "gt"))
    rng = np.random.default_rng(0)
    views = [cloud[rng.choice(len(cloud), 4000, replace=False)] for cloud in (ref, src)]
    # The dense views as curation stores them (output.store_dense): voxelized at 3DMatch's v_d = 2 cm.
    dense = [voxelized(cloud, 0.02) for cloud in (ref, src)]
    poses = np.stack([np.eye(4), gt])  # gt maps the source (view 1) into the reference's frame (view 0)
    keypoints = np.concatenate(views).astype(np.float32)
    return Sample(key="redkitchen_0_6", meta={"overlap": [[1.0, 0.35], [0.35, 1.0]]}, poses=poses,
                  view_sizes=np.array([len(v) for v in views], np.int32), keypoints=keypoints,
                  features=np.zeros((len(keypoints), 33), np.float32),
                  dense=np.concatenate(dense).astype(np.float32), dense_sizes=np.array([len(d) for d in dense], np.int32))


def voxelized(points: np.ndarray, voxel: float) -> np.ndarray:
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    return np.asarray(cloud.voxel_down_sample(voxel).points)


def about_overlap(sample: Sample, degrees: float) -> np.ndarray:
    """The true poses with the source turned by `degrees` about the vertical (y) axis through the centroid
    of its true correspondences (in the target's frame)."""
    target, source = view_points(sample)
    geometry = pair_geometry(source, target, sample.poses[1], 0.05, 0.03)
    centre = transform_points(geometry.correspondences, sample.poses[1]).mean(axis=0)
    a = np.radians(degrees)
    turn = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    poses = sample.poses.copy()
    poses[1] = make_transform(turn, centre - turn @ centre) @ poses[1]
    return poses


def test_fpfh_ransac_registers_a_3dmatch_pair_reproducibly(kitchen_pair):
    config = FpfhRansacConfig(voxel_size=0.05)
    poses = fpfh_ransac_poses(kitchen_pair, config, seed=0)
    score = score_sample(kitchen_pair, "3dmatch", poses)
    assert score.benchmark == "3DMatch" and score.pairwise_success, (score.rmse, score.re_deg, score.te)
    assert score.re_deg[0] < 5.0
    np.testing.assert_array_equal(poses[0], np.eye(4))
    again = fpfh_ransac_poses(kitchen_pair, config, seed=0)
    np.testing.assert_allclose(again, poses, atol=1e-9)
    # The identity leaves the source where it is: 3DMatch's criterion fails it.
    assert score_sample(kitchen_pair, "3dmatch", identity_poses(kitchen_pair)).pairwise_success is False


def test_spanning_tree_follows_the_most_reliable_pairs():
    rng = np.random.default_rng(1)
    truth = np.stack([np.eye(4)] + [make_transform(np.linalg.qr(rng.normal(size=(3, 3)))[0] * np.sign(
        np.linalg.det(np.linalg.qr(rng.normal(size=(3, 3)))[0])), rng.normal(size=3)) for _ in range(3)])
    truth[:, :3, :3] = [np.linalg.qr(m)[0] * np.sign(np.linalg.det(np.linalg.qr(m)[0])) for m in truth[:, :3, :3]]
    exact = {(i, j): np.linalg.inv(truth[i]) @ truth[j] for i in range(4) for j in range(i + 1, 4)}
    transforms = dict(exact)
    transforms[(0, 3)] = np.eye(4)  # a wrong pair, with the lowest fitness: the tree must avoid it
    fitness = np.full((4, 4), 0.9)
    fitness[0, 3] = fitness[3, 0] = 0.1
    np.testing.assert_allclose(_compose_spanning_tree(4, transforms, fitness), truth, atol=1e-9)


def test_the_3dmatch_protocol_on_the_real_pair(kitchen_pair):
    score = score_sample(kitchen_pair, "3dmatch", kitchen_pair.poses)
    # Predator's overlap ratio of this pair (configs/benchmarks/3DMatch/7-scenes-redkitchen/gt_overlap.log,
    # "0,6,0.3483"; GeoTransformer's metadata: 0.350), measured on the 2 cm dense views: a 3DMatch pair.
    assert score.pair_overlap == pytest.approx(0.3483, abs=0.02) and score.benchmark == "3DMatch"
    assert score.rmse == 0.0 and score.pairwise_success
    # 15 degrees about the overlap's centroid: the RMSE over the true correspondences stays within 0.2 m,
    # while over all of the source's points (this project's earlier definition) it would not.
    turned = about_overlap(kitchen_pair, 15.0)
    score = score_sample(kitchen_pair, "3dmatch", turned)
    source = view_points(kitchen_pair)[1]
    everywhere = correspondence_rmse(source, kitchen_pair.poses[1], turned[1])
    assert score.rmse < 0.2 < everywhere and score.pairwise_success, (score.rmse, everywhere)
    assert score.re_deg[0] == pytest.approx(15.0, abs=1e-3)
    assert score_sample(kitchen_pair, "3dmatch", about_overlap(kitchen_pair, 20.0)).pairwise_success is False


def test_baseline_settings_are_config_keys(kitchen_pair, tmp_path):
    config = load_eval_config(None, ["baseline.voxel_size=0.05", "baseline.max_iteration=50000"])
    assert config.baseline == FpfhRansacConfig(voxel_size=0.05, max_iteration=50_000)
    yaml_file = tmp_path / "eval.yaml"
    yaml_file.write_text("baseline:\n  voxel_size: 0.05\n  confidence: 0.99\nprotocol:\n  overlap_radius: 0.025\n")
    from_file = load_eval_config(yaml_file, ["baseline.confidence=0.995"])
    assert from_file.baseline.confidence == 0.995 and from_file.protocol.overlap_radius == 0.025
    # The keys reach the registration: a single RANSAC iteration and ICP step do not register the pair.
    samples = [EvalSample(tmp_path, "3dmatch", kitchen_pair)]
    good = evaluate_method("fpfh-ransac", samples, baseline=config.baseline)
    starved = load_eval_config(None, ["baseline.voxel_size=0.05", "baseline.max_iteration=1",
                                      "baseline.icp_max_iteration=1"])
    bad = evaluate_method("fpfh-ransac", samples, baseline=starved.baseline)
    assert good.scores[0].pairwise_success and not bad.scores[0].pairwise_success


@pytest.mark.parametrize("override, message", [
    ("baseline.voxel_size=0", "config key baseline.voxel_size: must be positive or null"),
    ("baseline.confidence=1.0", "config key baseline.confidence: must be in (0, 1)"),
    ("baseline.ransac_n=2", "config key baseline.ransac_n: must be at least 3"),
    ("baseline.max_iteration=many", "config key baseline.max_iteration: expected an integer"),
    ("baseline.voxel=0.05", "config key baseline.voxel: unknown"),
    ("protocol.correspondence_radius=-1", "config key protocol.correspondence_radius: must be positive"),
])
def test_bad_eval_config_is_refused_naming_the_key(override, message):
    with pytest.raises(TrainConfigError) as raised:
        load_eval_config(None, [override])
    assert str(raised.value).startswith(message)
