from dataclasses import replace
from functools import lru_cache

import numpy as np
import pytest

from curate.config import SearchConfig
from curate.stages.overlap import is_connected, overlap_matrix, voxel_keys
from curate.stages.search import SearchResult, ViewGeometry, search_samples, target_count


def road(n_keyframes, visible=15.0, spacing=1.0):
    """Keyframes 1 m apart on a straight road; a view sees the road `visible` metres around each of
    its sensor positions (voxel keys at 1 m, world frame)."""
    positions = np.zeros((n_keyframes, 3))
    positions[:, 0] = np.arange(n_keyframes) * spacing

    @lru_cache(maxsize=None)
    def geometry(start, length):
        x = np.arange(positions[start, 0] - visible, positions[start + length - 1, 0] + visible + 1.0)
        points = np.stack([x + 0.5, np.full_like(x, 0.5), np.full_like(x, 0.5)], axis=1)
        return ViewGeometry(keys=voxel_keys(points, 1.0), centre=points.mean(axis=0))

    return geometry, positions


# The literal rules of the first tests: every IoU above eps_overlap is an edge, N is not lowered on failure.
SCAN = SearchConfig(beta=0.2, t_max=20, n_min=2, n_max=5, f_min=1, f_max=1, d_max=25.0, eps_overlap=0.05,
                    eps_overlap_max=1.0, fallback=False)


def assert_valid(result: SearchResult, cfg: SearchConfig, n_keyframes: int, geometry):
    assert result.attempts == len(result.samples) + sum(result.rejections.values())
    assert len(result.samples) <= result.targets
    assert sum(s.attempts for s in result.samples) <= result.attempts
    seen = set()
    for sample in result.samples:
        intervals = sample.intervals
        assert cfg.n_min <= len(intervals) <= cfg.n_max
        assert intervals == sorted(intervals)
        for (start, length), (next_start, _) in zip(intervals, intervals[1:]):
            assert start + length <= next_start  # disjoint: views share no keyframe
        for start, length in intervals:
            assert cfg.f_min <= length <= cfg.f_max and 0 <= start and start + length <= n_keyframes
        views = [geometry(start, length) for start, length in intervals]
        centres = np.stack([v.centre for v in views])
        distances = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
        assert distances.max() <= cfg.d_max and distances[np.triu_indices(len(views), 1)].min() >= cfg.d_min
        np.testing.assert_array_equal(sample.overlap, overlap_matrix([v.keys for v in views]))
        assert is_connected(sample.overlap, cfg.eps_overlap, cfg.eps_overlap_max)
        assert 1 <= sample.attempts <= cfg.t_max * ((cfg.n_max - cfg.n_min + 1) if cfg.fallback else 1)
        key = tuple(intervals)
        assert key not in seen
        seen.add(key)


@pytest.mark.parametrize("proposal", ["local", "uniform"])
def test_every_accepted_sample_satisfies_algorithm_2(proposal):
    geometry, positions = road(120)
    result = search_samples(120, geometry, SCAN, np.random.default_rng(0), positions, proposal=proposal)
    assert result.targets == 24
    assert len(result.samples) > 0
    assert_valid(result, SCAN, 120, geometry)


def test_local_proposal_finds_samples_where_uniform_rarely_does():
    geometry, positions = road(1000, visible=10.0)
    cfg = replace(SCAN, beta=0.03, t_max=3, d_max=20.0, n_max=4)
    local = search_samples(1000, geometry, cfg, np.random.default_rng(1), positions, proposal="local")
    uniform = search_samples(1000, geometry, cfg, np.random.default_rng(1), positions, proposal="uniform")
    assert_valid(local, cfg, 1000, geometry)
    assert_valid(uniform, cfg, 1000, geometry)
    assert len(local.samples) >= 0.8 * local.targets
    assert len(uniform.samples) <= 0.2 * uniform.targets
    assert uniform.rejections["centre_distance"] > 0


def test_submap_intervals_have_several_keyframes():
    geometry, positions = road(300)
    cfg = replace(SCAN, f_max=12, d_max=60.0, eps_overlap=0.02, beta=0.1)
    result = search_samples(300, geometry, cfg, np.random.default_rng(2), positions)
    assert_valid(result, cfg, 300, geometry)
    lengths = [length for s in result.samples for _, length in s.intervals]
    assert max(lengths) > 1 and min(lengths) >= 1


def test_deterministic_for_a_seed():
    geometry, positions = road(150)

    def run(seed):
        r = search_samples(150, geometry, SCAN, np.random.default_rng(seed), positions)
        return [s.intervals for s in r.samples], r.attempts, r.rejections

    assert run(7) == run(7)
    assert run(7)[0] != run(8)[0]


def test_rejection_reasons_are_counted():
    geometry, positions = road(80, visible=0.0)  # disjoint intervals never share a voxel
    cfg = replace(SCAN, d_max=1e6, t_max=5)
    result = search_samples(80, geometry, cfg, np.random.default_rng(3), positions, target=4)
    assert result.samples == [] and result.attempts == 20
    assert result.rejections == {"disconnected": 20}


def test_duplicates_are_rejected():
    # Two keyframes and two single-keyframe views: one possible sample.
    cached, positions = road(2)
    calls = []

    def geometry(start, length):
        calls.append((start, length))
        return cached(start, length)

    cfg = replace(SCAN, n_min=2, n_max=2, t_max=4)
    result = search_samples(2, geometry, cfg, np.random.default_rng(0), positions, target=3)
    assert [s.intervals for s in result.samples] == [[(0, 1), (1, 1)]]
    assert result.attempts == 9 and result.rejections == {"duplicate": 8}
    assert calls == [(0, 1), (1, 1)]  # a duplicate is rejected before its geometry is asked for


def test_more_views_than_keyframes_are_never_drawn():
    geometry, positions = road(3, visible=5.0)
    cfg = replace(SCAN, n_max=8, d_max=100.0, t_max=50, beta=1.0)
    for proposal in ("local", "uniform"):
        result = search_samples(3, geometry, cfg, np.random.default_rng(4), positions, proposal=proposal)
        assert result.samples and all(len(s.intervals) <= 3 for s in result.samples)
        assert_valid(result, cfg, 3, geometry)
        assert "not_enough_keyframes" not in result.rejections


def test_long_intervals_that_do_not_fit_are_rejected_with_a_reason():
    geometry, positions = road(10, visible=5.0)
    cfg = replace(SCAN, n_min=2, n_max=2, f_min=5, f_max=9, t_max=10, d_max=100.0)
    result = search_samples(10, geometry, cfg, np.random.default_rng(5), positions, target=3, proposal="uniform")
    assert result.rejections.get("not_enough_keyframes", 0) > 0
    assert_valid(result, cfg, 10, geometry)


def test_target_count():
    assert target_count(120, SCAN) == 24
    assert target_count(2, SCAN) == 1  # at least one when n_min views fit
    assert target_count(1, SCAN) == 0
    assert target_count(0, SCAN) == 0
    geometry, positions = road(1)
    empty = search_samples(1, geometry, SCAN, np.random.default_rng(0), positions)
    assert (empty.targets, empty.attempts, empty.samples) == (0, 0, [])
    forced = search_samples(1, geometry, SCAN, np.random.default_rng(0), positions, target=2)
    assert forced.rejections == {"not_enough_keyframes": 2 * SCAN.t_max}


def test_bad_arguments():
    geometry, positions = road(20)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="unknown proposal"):
        search_samples(20, geometry, SCAN, rng, positions, proposal="greedy")
    with pytest.raises(ValueError, match="needs keyframe_positions"):
        search_samples(20, geometry, SCAN, rng)
    with pytest.raises(ValueError, match=r"shape \(20, 3\)"):
        search_samples(20, geometry, SCAN, rng, positions[:10])
    with pytest.raises(ValueError, match="n_min"):
        search_samples(20, geometry, replace(SCAN, n_min=0), rng, positions)
    with pytest.raises(ValueError, match="non-negative"):
        search_samples(20, geometry, SCAN, rng, positions, target=-1)
    # The literal algorithm needs no positions.
    assert search_samples(20, geometry, SCAN, rng, proposal="uniform").targets == 4


# ---------------------------------------------------------------- RAP's rules (the defaults)


def test_near_duplicate_views_make_no_edge():
    """Views 1 m apart on a road they see 15 m of overlap by ~0.94: above the 0.8 cap, so no sample pairs
    neighbouring keyframes; without the cap (eps_overlap_max = 1) they are accepted."""
    geometry, positions = road(60)
    capped = replace(SCAN, eps_overlap_max=0.8, n_max=2, beta=0.5)
    result = search_samples(60, geometry, capped, np.random.default_rng(0), positions)
    assert_valid(result, capped, 60, geometry)
    assert result.samples and all(s.overlap[0, 1] <= 0.8 for s in result.samples)
    assert all(b - a > 1 for s in result.samples for (a, _), (b, _) in [s.intervals])
    uncapped = search_samples(60, geometry, replace(capped, eps_overlap_max=1.0), np.random.default_rng(0), positions)
    assert any(s.overlap[0, 1] > 0.8 for s in uncapped.samples)
    assert not is_connected(np.array([[1.0, 0.9], [0.9, 1.0]]), 0.1, 0.8)
    assert is_connected(np.array([[1.0, 0.5], [0.5, 1.0]]), 0.1, 0.8)


def test_minimum_centre_distance():
    geometry, positions = road(80)
    cfg = replace(SCAN, d_min=6.0, n_max=3, t_max=30)
    result = search_samples(80, geometry, cfg, np.random.default_rng(1), positions)
    assert result.samples and result.rejections.get("centres_too_close", 0) > 0
    assert_valid(result, cfg, 80, geometry)


@pytest.mark.parametrize("proposal", ["local", "uniform"])
def test_a_centre_callable_gives_the_same_result_and_spares_keys_of_rejected_attempts(proposal):
    geometry, positions = road(120)
    cfg = replace(SCAN, n_min=3, n_max=3, d_min=3.0, d_max=12.0, f_max=6, t_max=15)
    plain = search_samples(120, geometry, cfg, np.random.default_rng(4), positions, proposal=proposal)
    asked = []

    def counted(start, length):
        asked.append((start, length))
        return geometry(start, length)

    centres = search_samples(120, counted, cfg, np.random.default_rng(4), positions, proposal=proposal,
                             centre=lambda start, length: geometry(start, length).centre)
    assert [s.intervals for s in centres.samples] == [s.intervals for s in plain.samples]
    assert all(np.array_equal(a.overlap, b.overlap) for a, b in zip(centres.samples, plain.samples))
    assert centres.rejections == plain.rejections and centres.attempts == plain.attempts
    assert plain.rejections.get("centre_distance", 0) + plain.rejections.get("centres_too_close", 0) > 0
    # Keys are asked for only by the attempts that pass the centre checks (accepted or disconnected), 3 views each.
    assert len(asked) == 3 * (len(plain.samples) + plain.rejections.get("disconnected", 0))


def test_fallback_lowers_the_number_of_views():
    """Views see 3 m of road and all centres must lie within d_max = 2.5 m: at most 3 neighbouring keyframes
    fit. Drawing N in {4, 5} never succeeds; the fallback goes down to 3 or 2 views and succeeds."""
    geometry, positions = road(40, visible=1.0)
    cfg = replace(SCAN, n_min=2, n_max=5, d_max=2.5, t_max=10, eps_overlap=0.05, beta=0.25)
    plain = search_samples(40, geometry, replace(cfg, fallback=False), np.random.default_rng(2), positions)
    fallback = search_samples(40, geometry, replace(cfg, fallback=True), np.random.default_rng(2), positions)
    assert_valid(fallback, replace(cfg, fallback=True), 40, geometry)
    assert len(fallback.samples) > len(plain.samples)
    assert {len(s.intervals) for s in fallback.samples} <= {2, 3}
    assert max(s.attempts for s in fallback.samples) > cfg.t_max  # some needed a lower N


def test_frames_per_view_follow_the_truncated_gaussian():
    """F ~ the reference's truncated Gaussian: mean f_min + 0.2 (f_max - f_min) before truncation, so most
    submaps are short; "uniform" is U{f_min, f_max}."""
    from curate.stages.search import draw_frames

    cfg = SearchConfig(f_min=1, f_max=600)
    gaussian = draw_frames(cfg, np.random.default_rng(0), 20000)
    uniform = draw_frames(replace(cfg, frames="uniform"), np.random.default_rng(0), 20000)
    assert gaussian.min() >= 1 and gaussian.max() <= 600 and uniform.min() >= 1 and uniform.max() <= 600
    # Truncated N(120.8, 209.65) on [1, 600]: mean ~ 214; uniform: 300.5.
    assert 200 < gaussian.mean() < 230 and 290 < uniform.mean() < 311
    assert np.median(gaussian) < np.median(uniform) - 80
    np.testing.assert_array_equal(gaussian, draw_frames(cfg, np.random.default_rng(0), 20000))
    assert (draw_frames(SearchConfig(f_min=3, f_max=3), np.random.default_rng(0), 5) == 3).all()
