import numpy as np
import pytest
from scipy.spatial import cKDTree

from rap_model.geometry import make_transform, rotation_from_euler, uniform_rotation
from rap_model.metrics import (
    STRICT_THRESHOLDS,
    align_poses,
    bbox_longest_axis,
    chamfer_distance,
    evaluate_multiview,
    registered_cloud,
    relative_pose_errors,
    rotation_error_deg,
    scoring_overlap,
    translation_error,
    valid_edges,
)


def scene(seed=0, n_views=4, points=60):
    """Views (in their own frames) of a 40 x 20 x 4 scene, and their world-from-view poses."""
    rng = np.random.default_rng(seed)
    poses = np.stack([make_transform(uniform_rotation(rng), rng.uniform(-10, 10, 3)) for _ in range(n_views)])
    views = []
    for i, pose in enumerate(poses):
        world = rng.uniform([10 * i, 0, 0], [10 * i + 10, 20, 4], (points, 3))
        views.append((world - pose[:3, 3]) @ pose[:3, :3])
    return views, poses


def perturb(pose, angle_deg=0.0, shift=(0.0, 0.0, 0.0)):
    """The pose rotated about the view's own origin and shifted in the world."""
    out = pose.copy()
    out[:3, :3] = pose[:3, :3] @ rotation_from_euler(np.radians(angle_deg), 0.0, 0.0)
    out[:3, 3] += shift
    return out


def test_rotation_and_translation_errors():
    r = uniform_rotation(np.random.default_rng(1))
    assert rotation_error_deg(r, r) == pytest.approx(0.0, abs=1e-6)
    for angle in (0.01, 7.0, 90.0, 179.0):
        assert rotation_error_deg(r, r @ rotation_from_euler(0.0, np.radians(angle), 0.0)) == pytest.approx(angle, abs=1e-6)
    assert translation_error([1.0, 2.0, 2.0], [0.0, 0.0, 0.0]) == pytest.approx(3.0)
    batch = np.stack([np.eye(3), rotation_from_euler(np.radians(30), 0, 0)])
    np.testing.assert_allclose(rotation_error_deg(np.eye(3)[None].repeat(2, 0), batch), [0.0, 30.0], atol=1e-9)


def test_relative_errors_see_only_the_perturbed_view_and_ignore_the_gauge():
    views, poses = scene()
    estimate = poses.copy()
    estimate[2] = perturb(poses[2], angle_deg=4.0, shift=(0.3, -0.4, 0.0))  # |shift| = 0.5
    gauge = make_transform(uniform_rotation(np.random.default_rng(2)), [100.0, -50.0, 7.0])
    edges = valid_edges(4)
    re, te = relative_pose_errors(poses, gauge @ estimate, edges)
    touches = (edges == 2).any(axis=1)
    np.testing.assert_allclose(re[touches], 4.0, atol=1e-9)
    np.testing.assert_allclose(re[~touches], 0.0, atol=1e-6)
    np.testing.assert_allclose(te[~touches], 0.0, atol=1e-9)
    # View 2 moved by R (a view rotation about its origin) and a world shift: edges (i, 2) see the shift alone.
    np.testing.assert_allclose(te[(edges[:, 1] == 2)], 0.5, atol=1e-9)
    assert (te[(edges[:, 0] == 2)] > 0.5).all()  # edges (2, j) also see the rotation's lever arm


def test_valid_edges_follow_the_overlap_matrix():
    overlap = np.zeros((4, 4))
    overlap[0, 1] = overlap[1, 2] = 0.2
    overlap[3, 2] = 0.01  # either triangle counts
    np.testing.assert_array_equal(valid_edges(4, overlap), [[0, 1], [1, 2], [2, 3]])
    assert len(valid_edges(4)) == 6
    with pytest.raises(ValueError, match="overlap"):
        valid_edges(3, overlap)


def test_edge_and_graph_success_thresholds():
    views, poses = scene()
    extent = bbox_longest_axis(registered_cloud(views, poses))
    assert extent == pytest.approx(40.0, rel=0.05)
    exact = evaluate_multiview(views, poses, poses)
    assert exact.edge_success == 1.0 and exact.graph_success and exact.graph_success_strict
    assert exact.chamfer_distance < 1e-9 and exact.normalized_global_rmse < 1e-9

    # Shift view 3 by 2 % of the extent: edges (i, 3) succeed but fail the strict 0.5 % bound.
    shifted = poses.copy()
    shifted[3] = perturb(poses[3], shift=(0.02 * extent, 0.0, 0.0))
    result = evaluate_multiview(views, poses, shifted)
    np.testing.assert_allclose(result.normalized_translation_error[result.edges[:, 1] == 3], 0.02, atol=1e-9)
    assert result.edge_success == 1.0 and result.graph_success
    assert result.edge_success_strict == pytest.approx(3 / 6) and not result.graph_success_strict

    # 3 % fails the 2.5 % bound on the three edges of view 3: edge success 1/2, graph failure.
    shifted[3] = perturb(poses[3], shift=(0.03 * extent, 0.0, 0.0))
    result = evaluate_multiview(views, poses, shifted)
    assert result.edge_success == pytest.approx(3 / 6) and not result.graph_success

    # Only valid edges count: without overlaps to view 3 the sample succeeds.
    overlap = np.ones((4, 4))
    overlap[3, :] = overlap[:, 3] = 0
    assert evaluate_multiview(views, poses, shifted, overlap).graph_success

    # A 20 degree rotation error fails however small the translation is.
    rotated = poses.copy()
    rotated[0] = perturb(poses[0], angle_deg=20.0)
    assert evaluate_multiview(views, poses, rotated).edge_success == pytest.approx(3 / 6)
    strict = evaluate_multiview(views, poses, rotated, thresholds=STRICT_THRESHOLDS)
    assert strict.edge_success == strict.edge_success_strict


def test_chamfer_distance_matches_the_definition():
    assert chamfer_distance(np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])) == pytest.approx(0.5)
    rng = np.random.default_rng(3)
    a, b = rng.standard_normal((300, 3)), rng.standard_normal((170, 3)) + 0.5
    d_ab = cKDTree(b).query(a)[0]
    d_ba = cKDTree(a).query(b)[0]
    assert chamfer_distance(a, b) == pytest.approx(np.sqrt(0.5 * (np.mean(d_ab**2) + np.mean(d_ba**2))), rel=1e-12)
    assert chamfer_distance(a, b) == pytest.approx(chamfer_distance(b, a), rel=1e-12)
    with pytest.raises(ValueError, match="chamfer"):
        chamfer_distance(np.zeros((0, 3)), b)


def test_global_rmse_and_chamfer_are_gauge_free():
    views, poses = scene(4)
    gauge = make_transform(uniform_rotation(np.random.default_rng(5)), [3.0, 1.0, -2.0])
    result = evaluate_multiview(views, poses, gauge @ poses)
    assert result.normalized_global_rmse < 1e-9 and result.chamfer_distance < 1e-9
    np.testing.assert_allclose(align_poses(gauge @ poses, views, poses), poses, atol=1e-9)

    # One view off by a shift d: after the best global alignment the RMSE is below the raw d-weighted value.
    shifted = poses.copy()
    shifted[1] = perturb(poses[1], shift=(1.0, 0.0, 0.0))
    result = evaluate_multiview(views, poses, shifted)
    raw_rmse = np.sqrt(np.mean(np.sum((registered_cloud(views, shifted) - registered_cloud(views, poses)) ** 2, axis=1)))
    assert 0.0 < result.normalized_global_rmse * result.extent < raw_rmse
    assert result.normalized_global_rmse * result.extent == pytest.approx(np.sqrt(3) / 4, rel=0.05)  # d sqrt(1/4 * 3/4)


def test_bad_input():
    views, poses = scene()
    with pytest.raises(ValueError, match="poses"):
        evaluate_multiview(views, poses, poses[:3])
    with pytest.raises(ValueError, match="no valid"):
        evaluate_multiview(views, poses, poses, np.zeros((4, 4)))
    bad = poses.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        evaluate_multiview(views, poses, bad)
    with pytest.raises(ValueError, match="edges"):
        relative_pose_errors(poses, poses, [[0, 4]])
    with pytest.raises(ValueError, match="views"):
        registered_cloud(views[:2], poses)


def test_views_without_any_overlap_are_scored_on_every_pair():
    overlap = np.zeros((3, 3))
    assert scoring_overlap(overlap) is None and len(valid_edges(3, scoring_overlap(overlap))) == 3
    some = np.zeros((3, 3))
    some[0, 2] = 0.1
    np.testing.assert_array_equal(scoring_overlap(some), some)
    np.testing.assert_array_equal(valid_edges(3, scoring_overlap(some)), [[0, 2]])
