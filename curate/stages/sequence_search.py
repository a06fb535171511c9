"""Algorithm 2 over one sequence's keyframe store (stages.search with the store's geometry), and its
result as the run's state keeps it, so that a resumed run does not search again.

Per keyframe once: its centre and point count. A view's centre is their weighted mean; its keys come from
IntervalKeys (cached block unions), and only for attempts whose centres pass (search_samples' `centre`),
so that a proposal's cost does not grow with the keyframes of its views.
"""

from __future__ import annotations

import numpy as np

from ..config import SearchConfig
from .interval_keys import IntervalKeys
from .keyframe_store import KeyframeStore
from .search import SampleSpec, SearchResult, ViewGeometry, search_samples


def search_store(indices: np.ndarray, store: KeyframeStore, poses: np.ndarray, cfg: SearchConfig,
                 rng: np.random.Generator) -> SearchResult:
    """The samples of the keyframes `indices` (frame indices into `poses`, products in `store`)."""
    parts = [store.overlap_keys(int(f)) for f in indices]
    centres = np.stack([p[1] for p in parts]) if parts else np.zeros((0, 3))
    counts = np.array([p[2] for p in parts], np.float64)
    interval_keys = IntervalKeys(len(indices), lambda position: store.overlap_keys(int(indices[position]))[0])

    def centre(start: int, length: int) -> np.ndarray:
        weights = counts[start:start + length]
        return (centres[start:start + length] * weights[:, None]).sum(0) / weights.sum()

    def geometry(start: int, length: int) -> ViewGeometry:
        return ViewGeometry(interval_keys.union(start, length), centre(start, length))

    positions = poses[indices][:, :3, 3] if len(indices) else np.zeros((0, 3))
    return search_samples(len(indices), geometry, cfg, rng, keyframe_positions=positions, proposal=cfg.proposal,
                          centre=centre)


def result_state(indices: np.ndarray, result: SearchResult) -> dict:
    """What the run's state keeps of a search (JSON)."""
    return {
        "keyframes": indices.tolist(),
        "targets": result.targets,
        "attempts": result.attempts,
        "rejections": dict(result.rejections),
        "samples": [{"intervals": [list(map(int, i)) for i in s.intervals], "overlap": np.asarray(s.overlap).tolist(),
                     "attempts": s.attempts} for s in result.samples],
    }


def saved_result(saved: dict | None, indices: np.ndarray) -> SearchResult | None:
    """The kept search of these keyframes, or None where there is none (or it was of other keyframes)."""
    if saved is None or saved["keyframes"] != indices.tolist():
        return None
    return SearchResult(
        samples=[SampleSpec([tuple(i) for i in s["intervals"]], np.array(s["overlap"]), s["attempts"])
                 for s in saved["samples"]],
        attempts=saved["attempts"], rejections=saved["rejections"], targets=saved["targets"],
    )
