"""The paper's pairwise criteria applied to constructed poses, the benchmark lookup, the per-sample
scores and the report tables of train.protocols / train.eval_report."""

from __future__ import annotations

import json

import numpy as np
import pytest

from curate.archive import Sample
from curate.config import build_config, load_presets
from curate.pipeline import split_of
from rap_model.geometry import make_transform
from rap_model import __version__
from train.baselines import FpfhRansacConfig
from train.eval_report import ecdf, markdown, summarize, write_report
from train.evaluate import MethodResult, load_eval_config
from train.correspondences import correspondence_rmse
from train.protocols import (BENCHMARKS, PAIRWISE_CRITERIA, PairwiseCriterion, ProtocolConfig, criterion_for,
                             parse_assignments, score_sample)
from train.validate import score_registration


def rotation_z(degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def make_sample(n_views: int = 2, overlap: float = 0.5, seed: int = 0, spread: float = 5.0) -> Sample:
    rng = np.random.default_rng(seed)
    sizes = np.full(n_views, 40, dtype=np.int32)
    poses = np.stack([make_transform(rotation_z(rng.uniform(-90, 90)), rng.normal(scale=2.0, size=3))
                      for _ in range(n_views)])
    poses[0] = np.eye(4)
    matrix = np.full((n_views, n_views), overlap)
    np.fill_diagonal(matrix, 1.0)
    return Sample(key=f"s{seed}", meta={"overlap": matrix.tolist()}, poses=poses, view_sizes=sizes,
                  keypoints=rng.uniform(-spread, spread, size=(int(sizes.sum()), 3)).astype(np.float32),
                  features=np.zeros((int(sizes.sum()), 33), np.float32))


def perturbed(sample: Sample, view: int, degrees: float = 0.0, shift=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The true poses with view `view` turned by `degrees` about its own z axis and moved by `shift` in
    the frame of view 0 (the identity here): its relative pose to view 0 has exactly RE = degrees and
    TE = |shift|."""
    poses = sample.poses.copy()
    poses[view] = make_transform(np.eye(3), np.asarray(shift)) @ poses[view] @ make_transform(rotation_z(degrees),
                                                                                              np.zeros(3))
    return poses


@pytest.mark.parametrize("criterion", [c for c in PAIRWISE_CRITERIA if c.measure == "pose"], ids=lambda c: c.benchmark)
def test_pose_criteria_on_constructed_errors(criterion):
    dataset = criterion.datasets[0]
    sample = make_sample()
    below_te, above_te = 0.95 * criterion.max_te, 1.05 * criterion.max_te
    below_re, above_re = 0.95 * criterion.max_re_deg, 1.05 * criterion.max_re_deg
    cases = {(below_te, 0.0): True, (above_te, 0.0): False, (0.0, below_re): True, (0.0, above_re): False,
             (below_te, below_re): True, (above_te, below_re): False, (below_te, above_re): False}
    for (te, re), expected in cases.items():
        score = score_sample(sample, dataset, perturbed(sample, 1, re, (te, 0.0, 0.0)))
        assert score.benchmark == criterion.benchmark
        assert score.re_deg[0] == pytest.approx(re, abs=1e-6) and score.te[0] == pytest.approx(te, abs=1e-6)
        assert score.pairwise_success is expected, (te, re)


def strip(x0: float, length: float, spacing: float = 0.04) -> np.ndarray:
    """Points of the plane z = 0 on a grid over [x0, x0 + length) x [0, 1) m."""
    xs, ys = np.meshgrid(np.arange(x0, x0 + length - 1e-9, spacing), np.arange(0.0, 1.0 - 1e-9, spacing))
    return np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)


def make_geometric_pair(target_world: np.ndarray, source_world: np.ndarray, voxel_iou: float = 0.5) -> Sample:
    """A two-view sample of these world points: view 0 (target) at the identity, view 1 (source) at a
    turned and shifted pose, each view's points stored in its own frame."""
    pose = make_transform(rotation_z(30.0), np.array([0.4, -0.2, 0.1]))
    source = (source_world - pose[:3, 3]) @ pose[:3, :3]  # inv(pose) applied
    keypoints = np.concatenate([target_world, source]).astype(np.float32)
    return Sample(key="pair", meta={"overlap": [[1.0, voxel_iou], [voxel_iou, 1.0]]},
                  poses=np.stack([np.eye(4), pose]), view_sizes=np.array([len(target_world), len(source)], np.int32),
                  keypoints=keypoints, features=np.zeros((len(keypoints), 33), np.float32))


def about(point, degrees: float, axis: int = 2) -> np.ndarray:
    """A rotation by `degrees` about the line through `point` along coordinate axis `axis` (world frame)."""
    turn = np.roll(np.roll(rotation_z(degrees), axis - 2, axis=0), axis - 2, axis=1)
    return make_transform(turn, np.asarray(point) - turn @ np.asarray(point))


@pytest.mark.parametrize("shared, benchmark", [(0.6, "3DMatch"), (0.2, "3DLoMatch"), (0.05, None)])
def test_3dmatch_split_follows_the_point_overlap_not_the_voxel_iou(shared, benchmark):
    # Two 2 m strips sharing `shared` of their length: the point overlap ratio is `shared`, whatever the
    # voxel IoU curation recorded (0.9 here, which alone would make every pair a 3DMatch one).
    target, source = strip(0.0, 2.0), strip(2.0 * (1 - shared), 2.0)
    sample = make_geometric_pair(target, source, voxel_iou=0.9)
    score = score_sample(sample, "3dmatch", sample.poses)
    assert score.pair_overlap == pytest.approx(shared, abs=0.02)
    assert score.benchmark == benchmark
    if benchmark is not None:
        assert score.rmse == pytest.approx(0.0, abs=1e-5) and score.pairwise_success is True
        # Correspondences: the source points within 5 cm of the target, i.e. up to 5 cm past its last column.
        assert score.correspondences == np.sum(source[:, 0] <= target[:, 0].max() + 0.05 + 1e-9)


def test_rmse_counts_the_true_correspondences_only():
    # The source covers the overlap (x in [0, 1)) and a long part beyond the target (x in [1, 8)); half the
    # target overlaps (the larger direction's share, so a 3DMatch pair). A
    # rotation about the overlap's centre moves the overlap little and the far part much: the benchmark's
    # RMSE (over the overlap) passes it; the RMSE over every source point would fail it.
    target_world, source_world = strip(-1.0, 2.0), strip(0.0, 8.0)
    sample = make_geometric_pair(target_world, source_world)
    overlap_centre = np.array([0.5, 0.48, 0.0])
    for degrees, expected in ((15.0, True), (40.0, False)):
        poses = sample.poses.copy()
        poses[1] = about(overlap_centre, degrees) @ poses[1]
        score = score_sample(sample, "3dmatch", poses)
        overlap = source_world[source_world[:, 0] <= target_world[:, 0].max() + 0.04 + 1e-9]  # 5 cm radius
        est = about(overlap_centre, degrees)
        expected_rmse = correspondence_rmse(overlap, np.eye(4), est)
        all_points_rmse = correspondence_rmse(source_world, np.eye(4), est)
        assert score.benchmark == "3DMatch" and score.rmse == pytest.approx(expected_rmse, rel=0.02)
        assert all_points_rmse > 0.2 and score.pairwise_success is expected, (score.rmse, all_points_rmse)
    # The opposite case: an error about the far end moves the overlap by more than the far part's share hides.
    poses = sample.poses.copy()
    poses[1] = about([7.5, 0.5, 0.0], 2.0) @ poses[1]
    score = score_sample(sample, "3dmatch", poses)
    assert correspondence_rmse(source_world, np.eye(4), about([7.5, 0.5, 0.0], 2.0)) < 0.2
    assert score.rmse > 0.2 and score.pairwise_success is False


def test_rmse_criterion_on_translations_and_rotations():
    sample = make_geometric_pair(strip(0.0, 2.0), strip(0.8, 2.0))
    for shift, expected in ((0.19, True), (0.21, False)):
        # A pure translation error moves every point by it: the RMSE equals the shift.
        score = score_sample(sample, "3dmatch", perturbed(sample, 1, 0.0, (0.0, shift, 0.0)))
        assert score.benchmark == "3DMatch" and score.rmse == pytest.approx(shift)
        assert score.pairwise_success is expected
    # A rotation of 10 degrees about the source view's origin with TE 0 still moves the overlap: RMSE, not TE, decides.
    score = score_sample(sample, "3dmatch", perturbed(sample, 1, 10.0))
    assert score.te[0] == pytest.approx(0.0, abs=1e-6) and score.rmse > 0.2 and score.pairwise_success is False


def test_a_pair_without_true_correspondences_fails_an_assigned_rmse_benchmark():
    sample = make_geometric_pair(strip(0.0, 1.0), strip(3.0, 1.0))  # disjoint
    score = score_sample(sample, "rgbd", sample.poses, {"rgbd": "3DMatch"})
    assert score.benchmark == "3DMatch" and score.correspondences == 0 and score.pair_overlap == 0.0
    assert score.rmse == float("inf") and score.pairwise_success is False


def test_protocol_radii_decide_the_correspondences():
    # Source points 4 cm from the target's plane: correspondences at the 5 cm default, none at 3 cm.
    sample = make_geometric_pair(strip(0.0, 1.0), strip(0.0, 1.0) + [0.0, 0.0, 0.04])
    assert score_sample(sample, "rgbd", sample.poses, {"rgbd": "3DMatch"}).correspondences == len(strip(0.0, 1.0))
    tight = ProtocolConfig(correspondence_radius=0.03)
    assert score_sample(sample, "rgbd", sample.poses, {"rgbd": "3DMatch"}, tight).correspondences == 0
    # The overlap ratio has its own radius: 3 cm sees no overlap, 5 cm sees all of it.
    assert score_sample(sample, "3dmatch", sample.poses).benchmark is None
    wide = ProtocolConfig(overlap_radius=0.05)
    assert score_sample(sample, "3dmatch", sample.poses, protocol=wide).pair_overlap == 1.0
    for key in ("correspondence_radius", "overlap_radius"):
        with pytest.raises(ValueError, match=key):
            ProtocolConfig(**{key: 0.0})


def test_criterion_lookup_and_assignment():
    assert criterion_for("kitti", 0.05).benchmark == "KITTI"
    assert criterion_for("modelnet40", 0.9).benchmark == "ModelNet"
    assert criterion_for("3dmatch", 1.0).benchmark == "3DMatch"
    assert criterion_for("3dmatch", 0.3).benchmark == "3DMatch"
    assert criterion_for("3dmatch", 0.1).benchmark == "3DLoMatch"
    assert criterion_for("3dmatch", 0.05) is None  # below 3DLoMatch's range
    assert criterion_for("synthetic", 0.5) is None
    assign = parse_assignments(["synthetic=kitti"])
    assert assign == {"synthetic": "KITTI"} and criterion_for("synthetic", 0.5, assign) is BENCHMARKS["kitti"]
    for bad in ("synthetic", "=KITTI", "synthetic=Mars"):
        with pytest.raises(ValueError, match="DATASET=BENCHMARK"):
            parse_assignments([bad])


def test_criteria_table_is_the_papers():
    # The supplement's "Summary of the testing datasets used for pairwise registration evaluation", row by row.
    table = {c.benchmark: (c.measure, c.max_te, c.max_re_deg, c.max_rmse, c.paper_pairs) for c in PAIRWISE_CRITERIA}
    assert table == {"ModelNet": ("pose", 0.1, 5.0, None, 1266), "3DMatch": ("rmse", None, None, 0.2, 1623),
                     "3DLoMatch": ("rmse", None, None, 0.2, 1781), "NSS": ("pose", 0.2, 10.0, None, 1125),
                     "ETH": ("pose", 2.0, 5.0, None, 713), "KITTI": ("pose", 2.0, 5.0, None, 555)}
    assert list(table) == ["ModelNet", "3DMatch", "3DLoMatch", "NSS", "ETH", "KITTI"]


def test_every_benchmark_scores_curated_presets_and_eth_is_one():
    presets = load_presets()
    for criterion in PAIRWISE_CRITERIA:
        assert all(dataset in presets for dataset in criterion.datasets), criterion
    # ETH's benchmark pairs, curated with the eth preset, are held out and scored by ETH's criterion.
    config = build_config("eth", "scan")
    assert config.search.n_max == 2 and config.dataset == "eth"
    for scene in ("gazebo_summer", "gazebo_winter", "wood_autumn", "wood_summer"):
        assert split_of(f"eth_{scene}_scan_000000", scene, config) == "val"
    assert criterion_for("eth", 0.4).benchmark == "ETH"
    assert presets["eth"]["scenario"] == "Switzerland; park" and presets["eth"]["sensor"] == "Hokuyo"


def test_inconsistent_criteria_are_refused():
    with pytest.raises(ValueError, match="pose criterion"):
        PairwiseCriterion("X", ("x",), "pose", max_te=1.0)
    with pytest.raises(ValueError, match="rmse criterion"):
        PairwiseCriterion("X", ("x",), "rmse", max_rmse=0.2, max_te=1.0)
    with pytest.raises(ValueError, match="overlap range"):
        PairwiseCriterion("X", ("x",), "rmse", max_rmse=0.2, overlap=(0.5, 0.3))


def test_correspondence_rmse_of_a_rotation():
    points = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    turned = make_transform(rotation_z(90.0), np.zeros(3))
    assert correspondence_rmse(points, np.eye(4), turned) == pytest.approx(np.sqrt(2.0))
    assert correspondence_rmse(np.zeros((0, 3)), np.eye(4), turned) == float("inf")


def test_multiview_scores_and_sparse_view():
    sample = make_sample(n_views=4, overlap=0.4, seed=1)
    exact = score_sample(sample, "kitti", make_transform(rotation_z(33.0), np.ones(3)) @ sample.poses)  # any gauge
    assert exact.benchmark is None and exact.pairwise_success is None  # pairwise benchmarks take two views only
    assert exact.sparse_view and exact.edge_success.all() and len(exact.re_deg) == 6
    assert exact.chamfer == pytest.approx(0.0, abs=1e-6)
    wrong = score_sample(sample, "kitti", perturbed(sample, 2, 40.0))
    assert wrong.edge_success.sum() == 3  # the three edges of view 2 fail
    pair = make_sample(n_views=2)
    assert not score_sample(pair, "kitti", pair.poses).sparse_view  # the sparse-view protocol starts at 3 views


def test_summary_tables_and_report(tmp_path):
    pair_ok, pair_bad = make_sample(seed=2), make_sample(seed=3)
    multi = make_sample(n_views=3, seed=4)
    scores = [score_sample(pair_ok, "kitti", pair_ok.poses),
              score_sample(pair_bad, "kitti", perturbed(pair_bad, 1, 0.0, (3.0, 0.0, 0.0))),
              score_sample(multi, "synthetic", multi.poses)]
    summary = summarize(MethodResult("m", scores, 1.5))
    assert summary["pairwise"]["KITTI"]["success"] == 0.5 and summary["pairwise"]["KITTI"]["samples"] == 2
    assert summary["pairwise_average"] == 0.5
    assert summary["multiview"]["synthetic"] == {"edge_success": 1.0, "graph_success": 1.0, "samples": 1, "edges": 3}
    assert summary["multiview"]["kitti"]["graph_success"] == 0.5
    assert list(summary["sparse_view"]) == ["synthetic"]  # two-view samples are not sparse-view ones
    text = markdown([summary])
    assert "| Method | KITTI | Avg. |" in text and "| m | 50.00 | 50.00 |" in text and "| m | synthetic | 100.00" in text
    assert "| pairs | 2 | |" in text and "| paper's pairs | 555 | |" in text
    config = load_eval_config(None, ["baseline.voxel_size=0.05", "protocol.correspondence_radius=0.04"])
    json_path, md_path = write_report([summary], tmp_path, config)
    record = json.loads(json_path.read_text())
    assert record["methods"][0]["pairwise"]["KITTI"]["samples"] == 2
    assert record["software_version"] == __version__
    assert record["config"]["baseline"]["voxel_size"] == 0.05
    assert record["config"]["protocol"]["correspondence_radius"] == 0.04
    assert record["config"]["baseline"]["max_iteration"] == FpfhRansacConfig().max_iteration
    assert md_path.read_text() == text


def test_ecdf():
    values, fraction = ecdf(np.array([3.0, 1.0, 2.0, 2.0]))
    np.testing.assert_array_equal(values, [1.0, 2.0, 2.0, 3.0])
    np.testing.assert_array_equal(fraction, [0.25, 0.5, 0.75, 1.0])


def test_a_pair_without_curated_overlap_is_scored_on_its_one_edge():
    """A ModelNet pair may have zero voxel IoU (its preset allows it): rap-eval scores it, not crashes."""
    sample = make_sample(overlap=0.0)
    exact = score_sample(sample, "modelnet40", sample.poses)
    assert exact.re_deg.shape == (1,) and exact.benchmark == "ModelNet" and exact.pairwise_success is True
    turned = score_sample(sample, "modelnet40", perturbed(sample, 1, degrees=10.0))
    assert turned.re_deg[0] == pytest.approx(10.0, abs=1e-6) and turned.pairwise_success is False


def test_validation_scores_a_pair_without_curated_overlap_as_rap_eval_does():
    sample = make_sample(overlap=0.0)
    scores = score_registration(sample, perturbed(sample, 1, degrees=10.0))
    assert scores.rotation_error_deg.shape == (1,)
    assert scores.rotation_error_deg[0] == pytest.approx(score_sample(sample, "modelnet40", perturbed(
        sample, 1, degrees=10.0)).re_deg[0])
