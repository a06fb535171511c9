"""The paper's pairwise criteria applied to constructed poses, the benchmark lookup, the per-sample
scores and the report tables of train.protocols / train.eval_report."""

from __future__ import annotations

import json

import numpy as np
import pytest

from curate.archive import Sample
from rap_model.geometry import make_transform
from train.eval_report import ecdf, markdown, summarize, write_report
from train.evaluate import MethodResult
from train.protocols import (BENCHMARKS, PAIRWISE_CRITERIA, PairwiseCriterion, criterion_for, pair_rmse,
                             parse_assignments, score_sample)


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


@pytest.mark.parametrize("overlap, benchmark", [(0.5, "3DMatch"), (0.2, "3DLoMatch")])
def test_rmse_criterion_splits_3dmatch_by_overlap(overlap, benchmark):
    sample = make_sample(overlap=overlap)
    for shift, expected in ((0.19, True), (0.21, False)):
        # A pure translation error moves every point by it: the RMSE equals the shift.
        score = score_sample(sample, "3dmatch", perturbed(sample, 1, 0.0, (0.0, shift, 0.0)))
        assert score.benchmark == benchmark and score.rmse == pytest.approx(shift)
        assert score.pairwise_success is expected
    # A rotation of 5 degrees with TE 0 still moves the points: RMSE, not TE, decides.
    score = score_sample(sample, "3dmatch", perturbed(sample, 1, 5.0))
    assert score.te[0] == pytest.approx(0.0, abs=1e-9) and score.rmse > 0.2 and score.pairwise_success is False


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
    table = {c.benchmark: (c.measure, c.max_te, c.max_re_deg, c.max_rmse) for c in PAIRWISE_CRITERIA}
    assert table == {"ModelNet": ("pose", 0.1, 5.0, None), "3DMatch": ("rmse", None, None, 0.2),
                     "3DLoMatch": ("rmse", None, None, 0.2), "NSS": ("pose", 0.2, 10.0, None),
                     "ETH": ("pose", 2.0, 5.0, None), "KITTI": ("pose", 2.0, 5.0, None)}


def test_inconsistent_criteria_are_refused():
    with pytest.raises(ValueError, match="pose criterion"):
        PairwiseCriterion("X", ("x",), "pose", max_te=1.0)
    with pytest.raises(ValueError, match="rmse criterion"):
        PairwiseCriterion("X", ("x",), "rmse", max_rmse=0.2, max_te=1.0)
    with pytest.raises(ValueError, match="overlap range"):
        PairwiseCriterion("X", ("x",), "rmse", max_rmse=0.2, overlap=(0.5, 0.3))


def test_pair_rmse_of_a_rotation():
    points = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    turned = make_transform(rotation_z(90.0), np.zeros(3))
    assert pair_rmse(points, np.eye(4), turned) == pytest.approx(np.sqrt(2.0))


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
    json_path, md_path = write_report([summary], tmp_path)
    assert json.loads(json_path.read_text())[0]["pairwise"]["KITTI"]["samples"] == 2
    assert md_path.read_text() == text


def test_ecdf():
    values, fraction = ecdf(np.array([3.0, 1.0, 2.0, 2.0]))
    np.testing.assert_array_equal(values, [1.0, 2.0, 2.0, 3.0])
    np.testing.assert_array_equal(fraction, [0.25, 0.5, 0.75, 1.0])
