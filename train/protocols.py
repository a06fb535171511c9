"""The paper's evaluation protocols as data, and the scoring of one registered sample under them.

Pairwise benchmarks (supplement, "Summary of the testing datasets used for pairwise registration
evaluation"): a two-view sample of a benchmark's dataset succeeds when its relative pose meets the
benchmark's criterion:

    ModelNet             TE < 0.1 m and RE < 5 deg
    3DMatch, 3DLoMatch   correspondence RMSE < 0.2 m
    NSS                  TE < 0.2 m and RE < 10 deg
    ETH, KITTI           TE < 2 m and RE < 5 deg

3DMatch and 3DLoMatch are one dataset split by the pair's overlap: 3DMatch pairs overlap by more
than 30 %, 3DLoMatch pairs by 10-30 %. Their measure is the correspondence RMSE over the pair's
ground-truth correspondences (`train.correspondences`). The overlap that splits them is Predator's
point overlap ratio under the true pose, not curation's voxel IoU. Both are computed on the
sample's stored points (dense views where curated with `output.store_dense`), so the split follows
the benchmark's definition, though not its official pair lists. `ProtocolConfig` holds the two radii.

Multi-view (every sample with a valid edge): edge and graph success at 15 deg / 2.5 % of the
ground-truth registered cloud's longest axis (`rap_model.metrics`), and for the sparse-view protocol
(3 <= N <= 12 views) the mean RE and TE over valid edges and the Chamfer distance after global
alignment.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Mapping

import numpy as np

from curate.archive import Sample
from rap_model.geometry import invert_transform
from rap_model.metrics import DEFAULT_THRESHOLDS, evaluate_multiview, scoring_overlap

from .correspondences import correspondence_rmse, pair_geometry, view_points
from .errors import check

Measure = Literal["pose", "rmse"]  # TE and RE thresholds, or a correspondence-RMSE threshold
SPARSE_VIEWS = (3, 12)  # the supplement's sparse-view protocol: 3 <= N <= 12


@dataclass(frozen=True)
class ProtocolConfig:
    """The `protocol` section of rap-eval's config: the radii of the 3DMatch / 3DLoMatch protocol."""

    correspondence_radius: float = 0.05  # m: a true correspondence (RAP's evaluator: 5 cm)
    overlap_radius: float = 0.03  # m: the overlap ratio's neighbour distance (Predator's cal_overlap.py)

    def __post_init__(self):
        for key in ("correspondence_radius", "overlap_radius"):
            check(getattr(self, key) > 0, key, f"must be positive, got {getattr(self, key)}")


@dataclass(frozen=True)
class PairwiseCriterion:
    """A pairwise benchmark: the manifest datasets it scores, the overlap range of its pairs and its
    success thresholds (metres, degrees)."""

    benchmark: str
    datasets: tuple[str, ...]
    measure: Measure
    max_te: float | None = None
    max_re_deg: float | None = None
    max_rmse: float | None = None
    overlap: tuple[float, float] = (0.0, 1.0)  # [low, high) of the pair's overlap; high 1.0 includes 1.0
    paper_pairs: int | None = None  # the supplement's "# Samples" of the benchmark's test set

    def __post_init__(self):
        if self.measure == "pose" and (self.max_te is None or self.max_re_deg is None or self.max_rmse is not None):
            raise ValueError(f"{self.benchmark}: a pose criterion needs max_te and max_re_deg only")
        if self.measure == "rmse" and (self.max_rmse is None or self.max_te is not None or self.max_re_deg is not None):
            raise ValueError(f"{self.benchmark}: an rmse criterion needs max_rmse only")
        low, high = self.overlap
        if not 0.0 <= low < high <= 1.0:
            raise ValueError(f"{self.benchmark}: overlap range must satisfy 0 <= low < high <= 1, got {self.overlap}")

    def covers(self, overlap: float) -> bool:
        low, high = self.overlap
        return low <= overlap < high or (high == 1.0 and overlap == 1.0)

    def success(self, re_deg: float, te: float, rmse: float) -> bool:
        if self.measure == "rmse":
            return bool(rmse < self.max_rmse)
        return bool(te < self.max_te and re_deg < self.max_re_deg)

    def describe(self) -> str:
        if self.measure == "rmse":
            return f"RMSE < {self.max_rmse:g} m"
        return f"TE < {self.max_te:g} m, RE < {self.max_re_deg:g} deg"


# The supplement's table, in its row order (the main text's column order). `datasets` are curate's
# dataset presets (manifests/datasets.yaml), the manifest's `dataset` column.
PAIRWISE_CRITERIA: tuple[PairwiseCriterion, ...] = (
    PairwiseCriterion("ModelNet", ("modelnet40",), "pose", max_te=0.1, max_re_deg=5.0, paper_pairs=1266),
    PairwiseCriterion("3DMatch", ("3dmatch",), "rmse", max_rmse=0.2, overlap=(0.3, 1.0), paper_pairs=1623),
    PairwiseCriterion("3DLoMatch", ("3dmatch",), "rmse", max_rmse=0.2, overlap=(0.1, 0.3), paper_pairs=1781),
    PairwiseCriterion("NSS", ("nss",), "pose", max_te=0.2, max_re_deg=10.0, paper_pairs=1125),
    PairwiseCriterion("ETH", ("eth",), "pose", max_te=2.0, max_re_deg=5.0, paper_pairs=713),
    PairwiseCriterion("KITTI", ("kitti",), "pose", max_te=2.0, max_re_deg=5.0, paper_pairs=555),
)
BENCHMARKS: dict[str, PairwiseCriterion] = {c.benchmark.lower(): c for c in PAIRWISE_CRITERIA}


def parse_assignments(items: list[str]) -> dict[str, str]:
    """`DATASET=BENCHMARK` items (scoring another dataset's pairs by a benchmark's criterion, e.g. the
    synthetic LiDAR data by KITTI's) as {dataset: benchmark}; ValueError naming a bad item."""
    out = {}
    for item in items:
        dataset, sep, benchmark = item.partition("=")
        if not sep or not dataset or benchmark.lower() not in BENCHMARKS:
            raise ValueError(f"--assign {item!r}: expected DATASET=BENCHMARK with BENCHMARK one of "
                             f"{', '.join(c.benchmark for c in PAIRWISE_CRITERIA)}")
        out[dataset] = BENCHMARKS[benchmark.lower()].benchmark
    return out


def criterion_for(dataset: str, overlap: float, assign: Mapping[str, str] | None = None) -> PairwiseCriterion | None:
    """The benchmark scoring a pair of `dataset` with this overlap; None when no benchmark covers it.
    `assign` ({dataset: benchmark}) scores a dataset by a benchmark's thresholds, whatever the overlap."""
    if assign and dataset in assign:
        return BENCHMARKS[assign[dataset].lower()]
    for criterion in PAIRWISE_CRITERIA:
        if dataset in criterion.datasets and criterion.covers(overlap):
            return criterion
    return None


def measures(dataset: str, assign: Mapping[str, str] | None = None) -> set[str]:
    """The measures ("pose", "rmse") of the benchmarks that may score a pair of `dataset`."""
    if assign and dataset in assign:
        return {BENCHMARKS[assign[dataset].lower()].measure}
    return {c.measure for c in PAIRWISE_CRITERIA if dataset in c.datasets}


@dataclass(frozen=True)
class SampleScore:
    """One registered sample under every protocol that applies to it."""

    key: str
    dataset: str
    n_views: int
    re_deg: np.ndarray  # (E,) valid edges
    te: np.ndarray  # (E,) metres
    te_norm: np.ndarray  # (E,) / the GT registered cloud's longest axis
    edge_success: np.ndarray  # (E,) bool at 15 deg / 2.5 %
    chamfer: float  # metres, after global alignment
    benchmark: str | None = None  # two-view samples a pairwise benchmark covers
    pairwise_success: bool | None = None
    rmse: float | None = None  # RMSE-scored pairs: correspondence RMSE [m] (inf without correspondences)
    correspondences: int | None = None  # RMSE-scored pairs: source points with a true correspondence
    pair_overlap: float | None = None  # two-view samples: the overlap the benchmark was chosen by

    @property
    def sparse_view(self) -> bool:
        return SPARSE_VIEWS[0] <= self.n_views <= SPARSE_VIEWS[1]


def score_sample(sample: Sample, dataset: str, poses_est: np.ndarray, assign: Mapping[str, str] | None = None,
                 protocol: ProtocolConfig = ProtocolConfig()) -> SampleScore:
    """Score estimated poses (N, 4, 4), world-from-view in any global frame, of `sample` (from `dataset`)."""
    keypoints = [view.keypoints for view in sample.views()]
    overlap = np.asarray(sample.meta["overlap"], dtype=np.float64)
    metrics = evaluate_multiview(keypoints, sample.poses, poses_est, scoring_overlap(overlap))
    success = ((metrics.rotation_error_deg < DEFAULT_THRESHOLDS.rotation_deg)
               & (metrics.normalized_translation_error < DEFAULT_THRESHOLDS.translation_ratio))
    pairwise = {}
    if sample.n_views == 2:
        pairwise = _score_pair(sample, dataset, poses_est, overlap, metrics, assign, protocol)
    return SampleScore(sample.key, dataset, sample.n_views, metrics.rotation_error_deg, metrics.translation_error,
                       metrics.normalized_translation_error, success, metrics.chamfer_distance, **pairwise)


def _score_pair(sample: Sample, dataset: str, poses_est: np.ndarray, overlap: np.ndarray, metrics,
                assign: Mapping[str, str] | None, protocol: ProtocolConfig) -> dict:
    """The pairwise fields of a two-view sample's score: view 1 is the source, view 0 the target."""
    poses_gt = np.asarray(sample.poses, dtype=np.float64)
    poses_est = np.asarray(poses_est, dtype=np.float64)
    relative_gt = invert_transform(poses_gt[0]) @ poses_gt[1]
    geometry = None
    pair_overlap = float(max(overlap[0, 1], overlap[1, 0]))  # curation's voxel IoU, for pose criteria
    if "rmse" in measures(dataset, assign):
        target, source = view_points(sample)
        geometry = pair_geometry(source, target, relative_gt, protocol.correspondence_radius, protocol.overlap_radius)
        pair_overlap = geometry.overlap
    out: dict = {"pair_overlap": pair_overlap}
    criterion = criterion_for(dataset, pair_overlap, assign)
    if criterion is None:
        return out
    rmse = None
    if criterion.measure == "rmse":
        rmse = correspondence_rmse(geometry.correspondences, relative_gt, invert_transform(poses_est[0]) @ poses_est[1])
        out["correspondences"] = len(geometry.correspondences)
    out.update(benchmark=criterion.benchmark, rmse=rmse, pairwise_success=criterion.success(
        float(metrics.rotation_error_deg[0]), float(metrics.translation_error[0]), rmse))
    return out
