"""Sample search over keyframe intervals (the paper's Algorithm 2, as RAP's public code samples it).

For each of the beta * M target samples: draw N ~ U{n_min, n_max} views, then up to t_max attempts of
N views with F_j keyframes each (F_j from a truncated Gaussian biased towards f_min, or U{f_min, f_max}),
as disjoint intervals of the keyframe list; with `fallback`, t_max attempts more with N - 1 views, and
so on down to n_min. An attempt is accepted when every pair of view centres is in [d_min, d_max] apart
and the graph with an edge wherever the voxel IoU is in [eps_overlap, eps_overlap_max] is connected.

Two proposals place the intervals; both are checked by exactly the conditions above:
- "uniform" (the literal algorithm): uniform over all placements of disjoint intervals. On a long
  sequence the views are almost never within d_max of each other.
- "local": the first interval uniformly, then each further one uniformly among the free placements
  whose reference keyframe lies within d_max of the first interval's (sensor positions, a cheap
  stand-in for view centres; the centre check stays exact).

Positions here are indices into the keyframe list, not frame indices.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..config import SearchConfig
from .overlap import is_connected, overlap_matrix
from .views import reference_offset

PROPOSALS = ("uniform", "local")


@dataclass(frozen=True)
class ViewGeometry:
    keys: np.ndarray  # sorted unique int64 voxel keys at v_overlap, world frame
    centre: np.ndarray  # (3,) world-frame centre of the view's points


@dataclass
class SampleSpec:
    intervals: list[tuple[int, int]]  # (start, length) in keyframe-list positions, sorted by start
    overlap: np.ndarray  # (N, N) voxel IoU, rows in the order of `intervals`
    attempts: int  # attempts this sample took (1 = first try)


@dataclass
class SearchResult:
    samples: list[SampleSpec]
    attempts: int  # all attempts made; equals len(samples) + sum(rejections.values())
    rejections: dict[str, int] = field(default_factory=dict)  # reason -> rejected attempts
    targets: int = 0  # samples aimed for


def target_count(n_keyframes: int, cfg: SearchConfig) -> int:
    """round(beta * M), at least 1 when the sequence can hold n_min views, else 0."""
    if n_keyframes < cfg.n_min * cfg.f_min:
        return 0
    return max(int(np.floor(cfg.beta * n_keyframes + 0.5)), 1)


def search_samples(
    n_keyframes: int,
    geometry: Callable[[int, int], ViewGeometry],
    cfg: SearchConfig,
    rng: np.random.Generator,
    keyframe_positions: np.ndarray | None = None,
    target: int | None = None,
    proposal: str = "local",
    centre: Callable[[int, int], np.ndarray] | None = None,
) -> SearchResult:
    """Algorithm 2 over M = n_keyframes keyframes.

    geometry(start, length): the view of keyframes [start, start + length) (cached by the caller).
    centre(start, length): the same view's centre alone, where the caller has it cheaper than its keys;
    then an attempt that fails a centre distance never asks for any of its views' keys (no key merging,
    whatever F), and the result is the same.
    keyframe_positions: (M, 3) world positions of the keyframes' sensors, needed by "local".
    target: samples to aim for; default target_count(M, cfg).
    N is drawn from U{n_min, min(n_max, M // f_min)}: more views than that can never be disjoint.
    A sample's `attempts` counts its attempts over all the numbers of views it tried.
    Deterministic for a given rng state (and a deterministic geometry).
    """
    if proposal not in PROPOSALS:
        raise ValueError(f"search: unknown proposal {proposal!r}; expected one of {', '.join(PROPOSALS)}")
    if n_keyframes < 0:
        raise ValueError(f"search: n_keyframes must be non-negative, got {n_keyframes}")
    if not (1 <= cfg.n_min <= cfg.n_max and 1 <= cfg.f_min <= cfg.f_max and cfg.t_max >= 1):
        raise ValueError(
            f"search: need 1 <= n_min <= n_max, 1 <= f_min <= f_max and t_max >= 1, got {cfg}"
        )
    if proposal == "local":
        if keyframe_positions is None:
            raise ValueError('search: the "local" proposal needs keyframe_positions')
        keyframe_positions = np.asarray(keyframe_positions, dtype=np.float64)
        if keyframe_positions.shape != (n_keyframes, 3):
            raise ValueError(
                f"search: keyframe_positions must have shape ({n_keyframes}, 3), got {keyframe_positions.shape}"
            )
    targets = target_count(n_keyframes, cfg) if target is None else target
    if targets < 0:
        raise ValueError(f"search: target must be non-negative, got {targets}")

    n_high = min(cfg.n_max, n_keyframes // cfg.f_min)
    samples: list[SampleSpec] = []
    rejections: dict[str, int] = {}
    accepted: set[tuple[tuple[int, int], ...]] = set()
    attempts = 0
    for _ in range(targets):
        tries = 0
        for n_views in _view_counts(n_high, cfg, rng):
            outcome = None
            for _ in range(cfg.t_max):
                attempts += 1
                tries += 1
                outcome = _attempt(n_keyframes, n_views, geometry, centre, cfg, rng, keyframe_positions, proposal,
                                   accepted)
                if not isinstance(outcome, str):
                    break
                rejections[outcome] = rejections.get(outcome, 0) + 1
            if outcome is not None and not isinstance(outcome, str):
                intervals, overlap = outcome
                accepted.add(tuple(intervals))
                samples.append(SampleSpec(intervals=intervals, overlap=overlap, attempts=tries))
                break
    return SearchResult(samples=samples, attempts=attempts, rejections=rejections, targets=targets)


def _view_counts(n_high: int, cfg: SearchConfig, rng: np.random.Generator) -> list[int | None]:
    """The numbers of views a target sample tries, in order: N ~ U{n_min, n_high}, then (fallback)
    N - 1, ..., n_min. [None] where no N fits (each attempt is then rejected as not_enough_keyframes)."""
    if n_high < cfg.n_min:
        return [None]
    first = int(rng.integers(cfg.n_min, n_high + 1))
    return list(range(first, cfg.n_min - 1, -1)) if cfg.fallback else [first]


def draw_frames(cfg: SearchConfig, rng: np.random.Generator, n_views: int) -> np.ndarray:
    """F_j for n_views views. The truncated Gaussian is the reference's: draws of N(mean, std) rounded to
    the nearest integer until one lies in [f_min, f_max], uniform after 100 misses."""
    if cfg.frames == "uniform" or cfg.f_min == cfg.f_max:
        return rng.integers(cfg.f_min, cfg.f_max + 1, size=n_views)
    span = cfg.f_max - cfg.f_min
    mean, std = cfg.f_min + cfg.f_mean * span, cfg.f_std * span
    lengths = np.empty(n_views, dtype=np.int64)
    for j in range(n_views):
        for _ in range(100):
            value = int(np.rint(rng.normal(mean, std)))
            if cfg.f_min <= value <= cfg.f_max:
                break
        else:
            value = int(rng.integers(cfg.f_min, cfg.f_max + 1))
        lengths[j] = value
    return lengths


def _attempt(
    n_keyframes: int,
    n_views: int | None,
    geometry: Callable[[int, int], ViewGeometry],
    centre_of: Callable[[int, int], np.ndarray] | None,
    cfg: SearchConfig,
    rng: np.random.Generator,
    positions: np.ndarray | None,
    proposal: str,
    accepted: set,
) -> tuple[list[tuple[int, int]], np.ndarray] | str:
    """One attempt with n_views views: the accepted (intervals, overlap matrix) or the reason it was rejected."""
    if n_views is None:
        return "not_enough_keyframes"
    lengths = draw_frames(cfg, rng, n_views)
    if proposal == "uniform":
        intervals = _place_uniform(n_keyframes, lengths, rng)
    else:
        intervals = _place_local(n_keyframes, lengths, rng, positions, cfg.d_max)
    if isinstance(intervals, str):
        return intervals
    intervals.sort()
    if tuple(intervals) in accepted:
        return "duplicate"

    # View by view, so that a centre too far from (or too near to) an earlier one spares the later views'
    # geometry (with centre_of, every view's keys).
    views: list[ViewGeometry] = []
    centres: list[np.ndarray] = []
    for start, length in intervals:
        if centre_of is None:
            views.append(geometry(start, length))
            centre = np.asarray(views[-1].centre, dtype=np.float64)
        else:
            centre = np.asarray(centre_of(start, length), dtype=np.float64)
        distances = [np.linalg.norm(centre - c) for c in centres]
        if any(d > cfg.d_max for d in distances):
            return "centre_distance"
        if any(d < cfg.d_min for d in distances):
            return "centres_too_close"
        centres.append(centre)
    if centre_of is not None:
        views = [geometry(start, length) for start, length in intervals]
    overlap = overlap_matrix([view.keys for view in views])
    if not is_connected(overlap, cfg.eps_overlap, cfg.eps_overlap_max):
        return "disconnected"
    return intervals, overlap


def _place_uniform(n_keyframes: int, lengths: np.ndarray, rng: np.random.Generator) -> list[tuple[int, int]] | str:
    """Disjoint intervals of the given lengths, uniform over all placements (stars and bars: the
    n views and the M - sum(lengths) unused keyframes in a random order)."""
    free = n_keyframes - int(lengths.sum())
    if free < 0:
        return "not_enough_keyframes"
    n_views = len(lengths)
    slots = np.sort(rng.choice(free + n_views, size=n_views, replace=False))
    # Interval j starts after the unused keyframes before it (slot_j - j) and the views before it.
    starts = slots - np.arange(n_views) + np.concatenate(([0], np.cumsum(lengths)[:-1]))
    return [(int(s), int(f)) for s, f in zip(starts, lengths)]


def _place_local(
    n_keyframes: int, lengths: np.ndarray, rng: np.random.Generator, positions: np.ndarray, d_max: float
) -> list[tuple[int, int]] | str:
    """The first interval anywhere; each further one among the free placements whose reference
    keyframe is within d_max of the first interval's reference keyframe."""
    first = int(lengths[0])
    if first > n_keyframes:
        return "not_enough_keyframes"
    start = int(rng.integers(0, n_keyframes - first + 1))
    anchor = positions[start + reference_offset(first)]
    near = np.linalg.norm(positions - anchor, axis=1) <= d_max
    used = np.zeros(n_keyframes, dtype=np.int64)
    used[start : start + first] = 1
    intervals = [(start, first)]
    for length in lengths[1:]:
        length = int(length)
        if length > n_keyframes:
            return "not_enough_keyframes"
        used_before = np.concatenate(([0], np.cumsum(used)))
        starts = np.arange(n_keyframes - length + 1)
        free = used_before[starts + length] == used_before[starts]
        candidates = np.flatnonzero(free & near[starts + reference_offset(length)])
        if len(candidates) == 0:
            return "no_room_nearby"
        start = int(candidates[rng.integers(len(candidates))])
        used[start : start + length] = 1
        intervals.append((start, length))
    return intervals
