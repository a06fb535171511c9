"""Token-budget planner: coverage, budget, equal steps, determinism, resume, cropping, statistics."""

from collections import Counter

import numpy as np
import pytest

from train.planner import CostModel, PlannerConfig, TokenBudgetPlanner, crop_view_sizes, estimated_cost


def paper_like(count: int, seed: int = 0, views=(2, 16), tokens=(200, 5000)):
    """Per-sample (tokens, sum of squared view tokens, views, view sizes) like the paper's data."""
    rng = np.random.default_rng(seed)
    sizes = [rng.integers(tokens[0], tokens[1] + 1, rng.integers(views[0], views[1] + 1)) for _ in range(count)]
    return (np.array([s.sum() for s in sizes]), np.array([(s.astype(np.int64) ** 2).sum() for s in sizes]),
            np.array([len(s) for s in sizes]), sizes)


def planner_for(count=600, world_size=4, max_tokens=40_000, seed=0, **config):
    tokens, sum_sq, views, _ = paper_like(count, seed=1, tokens=(100, 2000))
    return TokenBudgetPlanner(tokens, sum_sq, views, world_size=world_size,
                              config=PlannerConfig(max_tokens=max_tokens, **config), seed=seed)


def planned_items(plan):
    return [item for rank in plan.batches for batch in rank for item in batch]


@pytest.mark.parametrize("world_size", [1, 3, 8])
def test_every_sample_once_within_budget_and_equal_steps(world_size):
    planner = planner_for(world_size=world_size)
    plan = planner.plan(0)
    items = planned_items(plan)
    counts = Counter(item.sample for item in items)
    assert max(counts.values()) == 1
    # Only the tail (fewer than world_size samples) may be left out, and it is counted.
    assert len(counts) == len(planner.tokens) - plan.stats.dropped_tail
    assert plan.stats.dropped_tail < world_size and plan.stats.planned == len(items)
    assert all(len(rank) == plan.n_steps for rank in plan.batches)
    for rank in range(world_size):
        for step, batch in enumerate(plan.batches[rank]):
            assert batch, "every rank has a sample in every step"
            tokens = sum(planner.tokens[item.sample] for item in batch)
            assert tokens <= 40_000 and plan.tokens[step, rank] == tokens


def test_deterministic_from_seed_and_epoch():
    a, b = planner_for(seed=5), planner_for(seed=5)
    assert a.plan(3).batches == b.plan(3).batches
    assert a.plan(3).batches != a.plan(4).batches
    assert a.plan(3).batches != planner_for(seed=6).plan(3).batches


def test_resume_from_a_step_reproduces_the_rest_of_the_epoch():
    full = planner_for(seed=2).plan(7)
    resumed = planner_for(seed=2).plan(7)  # a fresh process re-plans the epoch
    for rank in range(full.world_size):
        for start in (0, 1, full.n_steps // 2, full.n_steps):
            assert resumed.rank_batches(rank, start) == full.batches[rank][start:]
    with pytest.raises(ValueError, match="outside epoch 7"):
        full.rank_batches(0, full.n_steps + 1)
    with pytest.raises(ValueError, match="world size"):
        full.rank_batches(full.world_size, 0)


def test_mixture_draws_with_repeats_get_distinct_draw_numbers():
    planner = planner_for(world_size=2)
    ids = np.r_[np.arange(100), np.arange(50), np.arange(10)]
    plan = planner.plan(0, ids)
    seen = Counter((item.sample, item.draw) for item in planned_items(plan))
    assert max(seen.values()) == 1
    assert len(seen) + plan.stats.dropped_tail == len(ids)
    draws = Counter(item.draw for item in planned_items(plan))
    assert set(draws) <= {0, 1, 2}


def test_statistics_are_consistent_with_the_batches():
    plan = planner_for(world_size=4).plan(1)
    stats = plan.stats
    assert stats.steps == plan.n_steps and stats.samples == 600
    assert 0 < stats.min_fill <= stats.mean_fill <= 1
    assert stats.mean_fill == pytest.approx(plan.fill.mean())
    assert 1.0 <= stats.mean_imbalance <= stats.max_imbalance
    assert stats.max_imbalance == pytest.approx(plan.imbalance.max())
    # Costs per batch are the cost model's, summed.
    planner = planner_for(world_size=4)
    costs = estimated_cost(planner.tokens, planner.sum_sq_view_tokens)
    for rank in range(4):
        assert plan.cost[0, rank] == pytest.approx(sum(costs[i.sample] for i in plan.batches[rank][0]))


def test_packing_fills_batches_and_balances_ranks():
    tokens, sum_sq, views, _ = paper_like(3000, seed=3)
    plan = TokenBudgetPlanner(tokens, sum_sq, views, world_size=8).plan(0)
    assert plan.stats.mean_fill > 0.95
    assert plan.stats.mean_imbalance < 1.10


def test_cost_model_terms():
    cost = CostModel.for_width(64)
    # 2 views of 10 tokens: linear 20, attention (10^2 + 10^2 + 20^2) / 640.
    assert cost(np.array([20]), np.array([200]))[0] == pytest.approx(20 + 600 / 640)
    assert CostModel().attention == pytest.approx(1 / 5120)
    with pytest.raises(ValueError):
        CostModel.for_width(0)


def test_oversize_samples_are_cropped_or_skipped_and_counted():
    tokens = np.array([500, 3000, 800, 2500, 400, 600])
    views = np.array([2, 4, 3, 2, 1, 2])
    sum_sq = tokens**2 // views
    crop = TokenBudgetPlanner(tokens, sum_sq, views, world_size=1, config=PlannerConfig(max_tokens=1000)).plan(0)
    items = {item.sample: item for item in planned_items(crop)}
    assert crop.stats.cropped == 2 and crop.stats.skipped_oversize == 0
    assert items[1].crop_tokens == 1000 and items[3].crop_tokens == 1000 and items[0].crop_tokens is None
    assert crop.tokens.max() <= 1000

    skip = TokenBudgetPlanner(tokens, sum_sq, views, world_size=1,
                              config=PlannerConfig(max_tokens=1000, oversize="skip")).plan(0)
    assert skip.stats.skipped_oversize == 2 and skip.stats.cropped == 0
    assert {item.sample for item in planned_items(skip)} == {0, 2, 4, 5}
    for plan in (crop, skip):
        s = plan.stats
        assert s.planned + s.skipped_oversize + s.dropped_tail == s.samples == 6

    # A sample with more views than max_tokens cannot keep one token per view: skipped either way.
    few = TokenBudgetPlanner(np.array([50, 5]), np.array([50, 25]), np.array([50, 1]), world_size=1,
                             config=PlannerConfig(max_tokens=10)).plan(0)
    assert few.stats.skipped_oversize == 1 and few.stats.cropped == 0


def test_crop_view_sizes_keeps_proportions_and_total():
    rng = np.random.default_rng(0)
    for _ in range(200):
        sizes = rng.integers(1, 5000, rng.integers(1, 17))
        target = int(rng.integers(len(sizes), sizes.sum() + 1))
        kept = crop_view_sizes(sizes, target)
        assert kept.sum() == target
        assert (kept >= 1).all() and (kept <= sizes).all()
        # Within one token of the exact share, except where the one-token floor lifts a view.
        share = sizes * target / sizes.sum()
        assert (np.abs(kept - share) < 1 + (share < 1) * 1).all()
    np.testing.assert_array_equal(crop_view_sizes(np.array([4000, 2000, 2000]), 4000), [2000, 1000, 1000])
    np.testing.assert_array_equal(crop_view_sizes(np.array([5, 7]), 20), [5, 7])
    with pytest.raises(ValueError, match="at least one"):
        crop_view_sizes(np.array([5, 5, 5]), 2)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="one length"):
        TokenBudgetPlanner(np.array([5, 6]), np.array([25]), np.array([1, 1]), world_size=1)
    with pytest.raises(ValueError, match="sample 1 has 0 tokens"):
        TokenBudgetPlanner(np.array([5, 0]), np.array([25, 0]), np.array([1, 1]), world_size=1)
    with pytest.raises(ValueError, match="world_size"):
        TokenBudgetPlanner(np.array([5]), np.array([25]), np.array([1]), world_size=0)
    with pytest.raises(ValueError, match="oversize"):
        PlannerConfig(oversize="truncate")
    planner = TokenBudgetPlanner(np.array([5]), np.array([25]), np.array([1]), world_size=1)
    with pytest.raises(ValueError, match="sample ids"):
        planner.plan(0, np.array([3]))
    with pytest.raises(ValueError, match="epoch"):
        planner.plan(-1)


def test_fewer_samples_than_ranks_gives_an_empty_epoch():
    planner = TokenBudgetPlanner(np.array([5, 6]), np.array([25, 36]), np.array([1, 1]), world_size=4)
    plan = planner.plan(0)
    assert plan.n_steps == 0 and plan.stats.dropped_tail == 2
    assert all(rank == [] for rank in plan.batches)
