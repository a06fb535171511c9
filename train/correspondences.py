"""The ground-truth correspondences of a view pair, on which 3DMatch and 3DLoMatch define success.

The source view (view 1 of a two-view sample) is mapped into the target view (view 0) by the true
relative pose T_gt. A source point p corresponds when its nearest target point lies within
`correspondence_radius` of T_gt p. The correspondence RMSE of an estimated pose T_est is

    RMSE = sqrt(mean over the corresponding p of ||T_est p - T_gt p||^2).

This is what the 3DMatch benchmark bounds by 0.2 m. The Redwood/3DMatch protocol approximates the same
quantity to second order with the pair's information matrix, which is built from these
correspondences (Predator's `lib/benchmark.py` `computeTransformationErr`). RAP's evaluator builds the
correspondence set the same way, with a 5 cm radius (`rectified_point_flow/eval/evaluator.py`).
Points outside the overlap have no correspondence, so they do not count. A rotation error about the
overlap is then not inflated by the lever arm of the rest of the view, and the part the benchmark
can check decides the result.

The overlap ratio is Predator's `scripts/cal_overlap.py`: the share of one view's points that have a
point of the other view within `overlap_radius` (3 cm) under the true pose. Predator measures from the
lower-numbered fragment. A sample's view order means nothing, so the larger of the two directions is
used. 3DMatch pairs overlap by more than 30 % and 3DLoMatch pairs by 10-30 %.

The points are the views' dense clouds where the sample stores them (curate `output.store_dense`),
else their keypoints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from curate.archive import Sample


def view_points(sample: Sample) -> list[np.ndarray]:
    """Each view's points in its own frame: the dense view when stored, else the keypoints."""
    return [view.dense if view.dense is not None and len(view.dense) else view.keypoints for view in sample.views()]


def transform_points(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    return points @ transform[:3, :3].T + transform[:3, 3]


def nearest_distances(points: np.ndarray, others: np.ndarray, bound: float) -> np.ndarray:
    """(M,) distance from each of `points` to its nearest point of `others`, inf beyond `bound`."""
    from scipy.spatial import cKDTree

    if len(points) == 0 or len(others) == 0:
        return np.full(len(points), np.inf)
    distances, _ = cKDTree(np.asarray(others, dtype=np.float64)).query(points, k=1, distance_upper_bound=bound)
    return distances


@dataclass(frozen=True)
class PairGeometry:
    """A view pair under its true relative pose."""

    overlap: float  # Predator's overlap ratio, the larger direction
    correspondences: np.ndarray  # (C, 3) source points, in the source's frame, that have a true correspondence


def pair_geometry(source: np.ndarray, target: np.ndarray, relative_gt: np.ndarray, correspondence_radius: float,
                  overlap_radius: float) -> PairGeometry:
    """The correspondences and overlap of `source` (M, 3) mapped into `target`'s frame by `relative_gt`."""
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    mapped = transform_points(source, relative_gt)
    bound = max(correspondence_radius, overlap_radius)
    from_source = nearest_distances(mapped, target, bound)
    from_target = nearest_distances(target, mapped, overlap_radius)
    shares = [float(np.mean(d <= overlap_radius)) if len(d) else 0.0 for d in (from_source, from_target)]
    return PairGeometry(max(shares), source[from_source <= correspondence_radius])


def correspondence_rmse(points: np.ndarray, relative_gt: np.ndarray, relative_est: np.ndarray) -> float:
    """RMS distance between `points` (C, 3) mapped by the true and by the estimated relative pose (4, 4);
    inf when there are no points (no correspondence: nothing the benchmark could check)."""
    if len(points) == 0:
        return float("inf")
    difference = transform_points(points, relative_gt) - transform_points(points, relative_est)
    return float(np.sqrt(np.mean(np.sum(difference ** 2, axis=1))))
