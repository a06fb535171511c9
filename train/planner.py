"""Dynamic token batching: each epoch's samples packed into per-GPU batches of at most `max_tokens`.

Every rank computes the same plan from (seed, epoch): no communication, and the plan plus a step
index is the whole position in an epoch (a resumed run re-plans the epoch and skips the done steps).

Packing, per epoch:
1. the epoch's samples (a mixture draw; a sample may appear more than once) are shuffled;
2. the shuffled order is cut into windows of about `lookahead` steps' worth of tokens
   (`lookahead * world_size * max_tokens`);
3. within a window, samples are ranked by estimated cost (largest first) and step groups of
   `world_size` bins are filled one after another: each sample goes to the bin of least cost that
   still has room for its tokens (first-fit-decreasing with longest-processing-time assignment).
   The first `world_size` samples of a group are similar in cost and land one per bin, and the
   smaller ones that follow even out the bins, so each step's ranks do about the same work;
   a group is only started while the window holds at least one step's worth of tokens, and what
   is left goes on to the next window (so small samples fill gaps instead of forming thin steps);
4. after the last window, groups are formed until fewer than `world_size` samples remain: those
   cannot give every rank a batch, so they are left out of this epoch and counted (`dropped_tail`,
   always < world_size; the shuffle differs per epoch, so it is not the same samples each time).
Every rank therefore has the same number of steps, and every batch holds at least one sample.

Estimated compute of a batch (`CostModel`): per token, the linear layers cost 40 d^2 multiply-adds
per layer (fused QKV 3 d^2 + output d^2 for each of the two attention branches, GEGLU 8 d^2 + 4 d^2);
per (query, key) pair attention costs 4 d (q k^T and the weighted sum of v, in both branches). In
units of one token's linear cost that is `tokens + (sum_i K_i^2 + K^2) / (10 d)` per sample, with
K_i the views' token counts (per-view attention) and K the sample's (global attention).

Oversize samples (more tokens than `max_tokens`) are cropped to `max_tokens`, dropping keypoints of
every view in proportion (`crop_view_sizes`; the dataset draws which ones), or skipped; both counted.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np

from rap_model import seeding
from rap_model.config_io import check_choices

from .errors import TrainConfigError, check

Oversize = Literal["crop", "skip"]  # what happens to a sample over max_tokens
_PLAN_STREAM = 0x504C414E  # seeds the epoch shuffle apart from the other streams drawn from the same seed


@dataclass(frozen=True)
class CostModel:
    """Estimated compute of a sample in units of one token's linear-layer cost."""

    linear: float = 1.0  # per token
    attention: float = 1.0 / (10 * 512)  # per (query, key) pair of view and of global attention; d = 512

    @classmethod
    def for_width(cls, dim: int) -> CostModel:
        """The cost model of a transformer of width `dim` (attention pair cost 4 d over 40 d^2)."""
        if dim <= 0:
            raise ValueError(f"CostModel.for_width: dim must be positive, got {dim}")
        return cls(attention=1.0 / (10 * dim))

    def __call__(self, tokens: np.ndarray, sum_sq_view_tokens: np.ndarray) -> np.ndarray:
        tokens = np.asarray(tokens, dtype=np.float64)
        return self.linear * tokens + self.attention * (np.asarray(sum_sq_view_tokens, dtype=np.float64) + tokens**2)


def estimated_cost(tokens: np.ndarray, sum_sq_view_tokens: np.ndarray, cost_model: CostModel = CostModel()) -> np.ndarray:
    """Per-sample estimated compute: linear term plus the quadratic attention terms of views and sample."""
    return cost_model(tokens, sum_sq_view_tokens)


@dataclass(frozen=True)
class PlannerConfig:
    """The planner's settings; the `data` section of the training config (train.data.DataConfig) extends it."""

    max_tokens: int = 110_000  # per GPU and step (the paper's budget)
    oversize: Oversize = "crop"  # a sample over max_tokens: "crop" (drop keypoints per view in proportion) or "skip"
    lookahead: float = 8.0  # window of samples ranked together, in steps' worth of tokens

    def __post_init__(self):
        check_choices(self, TrainConfigError)
        check(isinstance(self.max_tokens, int) and not isinstance(self.max_tokens, bool) and self.max_tokens > 0,
              "max_tokens", f"must be a positive integer, got {self.max_tokens!r}")
        check(self.lookahead >= 1.0, "lookahead", f"must be at least 1 (step's worth), got {self.lookahead!r}")


class PlanItem(NamedTuple):
    """One sample of a batch: its index id, the token count to crop it to (None: whole), and its draw
    (the how-many-th occurrence of this sample in the epoch; part of its augmentation seed)."""

    sample: int
    crop_tokens: int | None
    draw: int


@dataclass(frozen=True)
class PlanStats:
    samples: int  # drawn for the epoch
    planned: int  # in batches (cropped ones included)
    cropped: int
    skipped_oversize: int  # over max_tokens with oversize="skip", or more views than max_tokens
    dropped_tail: int  # left at the end, fewer than world_size
    steps: int  # per rank
    mean_fill: float  # mean over all batches of tokens / max_tokens
    min_fill: float
    mean_imbalance: float  # mean over steps of max / mean estimated cost across ranks
    max_imbalance: float

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class EpochPlan:
    """`batches[rank][step]`: the PlanItems of that rank's batch; all ranks have `n_steps` batches."""

    epoch: int
    world_size: int
    max_tokens: int
    batches: list[list[list[PlanItem]]]
    tokens: np.ndarray  # (steps, world_size) int64 tokens per batch
    cost: np.ndarray  # (steps, world_size) float64 estimated cost per batch
    stats: PlanStats

    @property
    def n_steps(self) -> int:
        return len(self.tokens)

    @property
    def fill(self) -> np.ndarray:
        """(steps, world_size) tokens / max_tokens."""
        return self.tokens / self.max_tokens

    @property
    def imbalance(self) -> np.ndarray:
        """(steps,) max / mean estimated cost across ranks."""
        return self.cost.max(axis=1) / self.cost.mean(axis=1)

    def rank_batches(self, rank: int, start_step: int = 0) -> list[list[PlanItem]]:
        """This rank's batches from `start_step` on (a resumed epoch)."""
        if not 0 <= rank < self.world_size:
            raise ValueError(f"rank {rank} is outside the plan's world size {self.world_size}")
        if not 0 <= start_step <= self.n_steps:
            raise ValueError(f"start step {start_step} is outside epoch {self.epoch}'s {self.n_steps} steps")
        return self.batches[rank][start_step:]


def crop_view_sizes(view_sizes: np.ndarray, target: int) -> np.ndarray:
    """Per-view token counts summing to `target`, each view keeping its share (largest remainder),
    at least one token and at most what it has. Unchanged when the sample has at most `target`."""
    sizes = np.asarray(view_sizes, dtype=np.int64)
    total = int(sizes.sum())
    if total <= target:
        return sizes.copy()
    if target < len(sizes):
        raise ValueError(f"cannot crop {len(sizes)} views to {target} tokens: every view keeps at least one")
    quota = sizes * (target / total)
    kept = np.clip(np.floor(quota).astype(np.int64), 1, sizes)
    remainder = quota - kept
    while (short := target - int(kept.sum())) != 0:
        # Hand out (or take back) single tokens by fractional remainder; at most n_views rounds in all.
        step = 1 if short > 0 else -1
        room = kept < sizes if step > 0 else kept > 1
        order = np.argsort(-remainder if step > 0 else remainder, kind="stable")
        chosen = order[room[order]][: abs(short)]
        kept[chosen] += step
        remainder[chosen] -= step
    return kept


class TokenBudgetPlanner:
    """Plans epochs of token-budget batches for `world_size` ranks.

    Per-sample arrays (one entry per sample id of the index): `tokens` (K), `sum_sq_view_tokens`
    (sum over views of K_i^2) and `n_views`."""

    def __init__(
        self,
        tokens: np.ndarray,
        sum_sq_view_tokens: np.ndarray,
        n_views: np.ndarray,
        *,
        world_size: int,
        config: PlannerConfig = PlannerConfig(),
        cost_model: CostModel = CostModel(),
        seed: int = 0,
    ):
        self.tokens = np.asarray(tokens, dtype=np.int64)
        self.sum_sq_view_tokens = np.asarray(sum_sq_view_tokens, dtype=np.int64)
        self.n_views = np.asarray(n_views, dtype=np.int64)
        if not (self.tokens.ndim == 1 and self.tokens.shape == self.sum_sq_view_tokens.shape == self.n_views.shape):
            raise ValueError(
                "planner: tokens, sum_sq_view_tokens and n_views must be 1-D arrays of one length, got shapes "
                f"{self.tokens.shape}, {self.sum_sq_view_tokens.shape}, {self.n_views.shape}"
            )
        bad = np.flatnonzero((self.tokens < 1) | (self.n_views < 1) | (self.n_views > self.tokens))
        if len(bad):
            i = int(bad[0])
            raise ValueError(f"planner: sample {i} has {self.tokens[i]} tokens in {self.n_views[i]} views")
        if not isinstance(world_size, int) or world_size < 1:
            raise ValueError(f"planner: world_size must be a positive integer, got {world_size!r}")
        if not isinstance(seed, int) or seed < 0:
            raise ValueError(f"planner: seed must be a non-negative integer, got {seed!r}")
        self.world_size = world_size
        self.config = config
        self.cost_model = cost_model
        self.seed = seed

    def plan(self, epoch: int, sample_ids: np.ndarray | None = None) -> EpochPlan:
        """The plan of `epoch` for the samples drawn for it (default: every sample once)."""
        if not isinstance(epoch, (int, np.integer)) or epoch < 0:
            raise ValueError(f"planner: epoch must be a non-negative integer, got {epoch!r}")
        epoch = int(epoch)
        ids = np.arange(len(self.tokens)) if sample_ids is None else np.asarray(sample_ids, dtype=np.int64)
        if ids.ndim != 1 or (len(ids) and (ids.min() < 0 or ids.max() >= len(self.tokens))):
            raise ValueError(f"planner: sample ids must be a 1-D array of ids in [0, {len(self.tokens)})")
        max_tokens = self.config.max_tokens
        draws = _occurrences(ids)

        tokens = self.tokens[ids]
        sum_sq = self.sum_sq_view_tokens[ids].astype(np.float64)
        oversize = tokens > max_tokens
        croppable = oversize & (self.config.oversize == "crop") & (self.n_views[ids] <= max_tokens)
        keep = ~oversize | croppable
        # A cropped view keeps its share of the tokens, so its K_i^2 scales with the square of the ratio.
        ratio = np.where(croppable, max_tokens / tokens, 1.0)
        sum_sq = np.where(croppable, sum_sq * ratio**2, sum_sq)
        tokens = np.where(croppable, max_tokens, tokens)
        cost = self.cost_model(tokens, sum_sq)

        rng = seeding.rng(self.seed, _PLAN_STREAM, epoch)
        order = np.flatnonzero(keep)[rng.permutation(int(keep.sum()))]
        groups, dropped = _pack(tokens[order], cost[order], self.world_size, max_tokens, self.config.lookahead)

        n_steps = len(groups)
        batches: list[list[list[PlanItem]]] = [[] for _ in range(self.world_size)]
        step_tokens = np.zeros((n_steps, self.world_size), dtype=np.int64)
        step_cost = np.zeros((n_steps, self.world_size), dtype=np.float64)
        id_list, draw_list = ids.tolist(), draws.tolist()
        crop_list = [max_tokens if c else None for c in croppable.tolist()]
        for step, group in enumerate(groups):
            for rank, members in enumerate(group):
                positions = order[members]
                batches[rank].append([PlanItem(id_list[p], crop_list[p], draw_list[p]) for p in positions.tolist()])
                step_tokens[step, rank] = tokens[positions].sum()
                step_cost[step, rank] = cost[positions].sum()

        fill = step_tokens / max_tokens
        imbalance = step_cost.max(axis=1) / step_cost.mean(axis=1) if n_steps else np.ones(0)
        stats = PlanStats(
            samples=len(ids),
            planned=int(sum(len(m) for g in groups for m in g)),
            cropped=int(croppable.sum()) - int(croppable[order[dropped]].sum()),
            skipped_oversize=int((~keep).sum()),
            dropped_tail=len(dropped),
            steps=n_steps,
            mean_fill=float(fill.mean()) if n_steps else 0.0,
            min_fill=float(fill.min()) if n_steps else 0.0,
            mean_imbalance=float(imbalance.mean()) if n_steps else 1.0,
            max_imbalance=float(imbalance.max()) if n_steps else 1.0,
        )
        return EpochPlan(epoch, self.world_size, max_tokens, batches, step_tokens, step_cost, stats)


def _occurrences(ids: np.ndarray) -> np.ndarray:
    """For each entry, how many equal ids come before it."""
    order = np.argsort(ids, kind="stable")
    sorted_ids = ids[order]
    starts = np.flatnonzero(np.r_[True, sorted_ids[1:] != sorted_ids[:-1]]) if len(ids) else np.zeros(0, np.int64)
    group_start = np.repeat(starts, np.diff(np.r_[starts, len(ids)]))
    draws = np.empty(len(ids), dtype=np.int64)
    draws[order] = np.arange(len(ids)) - group_start
    return draws


def _pack(
    tokens: np.ndarray, cost: np.ndarray, world_size: int, max_tokens: int, lookahead: float
) -> tuple[list[list[np.ndarray]], np.ndarray]:
    """Step groups of `world_size` bins over positions 0..n-1 (in shuffled order), and the positions left
    out at the end. See the module docstring for the rule."""
    n = len(tokens)
    step_capacity = world_size * max_tokens
    window_tokens = lookahead * step_capacity
    # Window k ends just after the sample at which the running token count reaches k windows' worth.
    cumulative = np.cumsum(tokens)
    full_windows = int(cumulative[-1] // window_tokens) if n else 0
    cuts = np.searchsorted(cumulative, window_tokens * np.arange(1, full_windows + 1)) + 1
    window_ends = sorted(set(np.minimum(cuts, n).tolist()) | {n})

    groups: list[list[np.ndarray]] = []
    pending = np.zeros(0, dtype=np.int64)  # positions carried over, in rank order
    start = 0
    for w, end in enumerate(window_ends):
        last = w == len(window_ends) - 1
        window = np.concatenate([pending, np.arange(start, end)])
        start = end
        # Rank by cost, largest first; ties keep the shuffled order.
        ranked = window[np.lexsort((window, -cost[window]))]
        while len(ranked) >= world_size and (last or tokens[ranked].sum() >= step_capacity):
            members, ranked = _fill_group(ranked, tokens, cost, world_size, max_tokens)
            groups.append(members)
        pending = ranked
    return groups, np.sort(pending)


def _fill_group(
    ranked: np.ndarray, tokens: np.ndarray, cost: np.ndarray, world_size: int, max_tokens: int
) -> tuple[list[np.ndarray], np.ndarray]:
    """One step group from `ranked` positions (cost descending): (members per bin, positions left).

    Plain Python over the bins: for a few dozen bins that is several times faster than numpy calls."""
    bin_tokens = [0] * world_size
    bin_cost = [0.0] * world_size
    members: list[list[int]] = [[] for _ in range(world_size)]
    placed = np.zeros(len(ranked), dtype=bool)
    rank_tokens = tokens[ranked]
    # The smallest sample from each rank on: once no bin has room for it, the group is done.
    suffix_min = np.minimum.accumulate(rank_tokens[::-1])[::-1].tolist()
    bins = range(world_size)
    largest_room = max_tokens
    for i, (position, t, c) in enumerate(zip(ranked.tolist(), rank_tokens.tolist(), cost[ranked].tolist())):
        if largest_room < suffix_min[i]:
            break
        if t > largest_room:
            continue
        # The least-cost bin usually has room; else the least-cost one that does. An empty bin has
        # cost 0, so the first world_size samples land one per bin.
        b = min(bins, key=bin_cost.__getitem__)
        if bin_tokens[b] + t > max_tokens:
            b = min((b for b in bins if bin_tokens[b] + t <= max_tokens), key=bin_cost.__getitem__)
        bin_tokens[b] += t
        bin_cost[b] += c
        members[b].append(position)
        placed[i] = True
        largest_room = max_tokens - min(bin_tokens)
    return [np.array(m, dtype=np.int64) for m in members], ranked[~placed]
