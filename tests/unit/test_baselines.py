"""The reference registrations of train.baselines: FPFH + RANSAC + ICP on a real 3DMatch pair (scored
by 3DMatch's criterion), its reproducibility, the spanning-tree composition, the identity."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from curate.archive import Sample
from rap_model.geometry import make_transform
from train.baselines import FpfhRansacConfig, _compose_spanning_tree, fpfh_ransac_poses, identity_poses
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
    poses = np.stack([np.eye(4), gt])  # gt maps the source (view 1) into the reference's frame (view 0)
    keypoints = np.concatenate(views).astype(np.float32)
    return Sample(key="redkitchen_0_6", meta={"overlap": [[1.0, 0.35], [0.35, 1.0]]}, poses=poses,
                  view_sizes=np.array([len(v) for v in views], np.int32), keypoints=keypoints,
                  features=np.zeros((len(keypoints), 33), np.float32))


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


def test_bad_baseline_config_is_refused():
    with pytest.raises(ValueError, match="voxel_size"):
        FpfhRansacConfig(voxel_size=0.0)
    with pytest.raises(ValueError, match="confidence"):
        FpfhRansacConfig(confidence=1.0)
