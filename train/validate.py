"""Validation: the flow-matching loss on validation samples, and registration of a subset scored with
the paper's metrics.

Samples are canonicalized in inference mode (no random rotation or scale jitter) and packed, in the
order given, into batches of at most `max_tokens` tokens (a larger sample forms a batch alone). Batch
b is evaluated by rank b mod world_size with noise seeded by (seed, b), so the numbers do not depend
on the number of ranks and are comparable between validations of one run.

A run validates the same samples again and again, and their inference-mode canonicalization is
deterministic: `PreparedBatches` keeps each rank's batches as prepared (opened, canonicalized, packed,
in host memory) up to PREPARED_TOKENS, so that later validations only run the model. A sample that
is unreadable or degenerate is reported when its batch is first prepared and counted in bad_samples
by every validation.

- loss: the configured weighting ("token": mean over all tokens; "sample": mean of the per-sample
  means) over the first `loss_samples` samples.
- sampling: the first `sampling_samples` samples are registered by the Euler sampler with rigidity
  forcing (`rap_model.sampling`) and their poses lifted to metric ones. On every valid (overlapping)
  view pair (every pair where none overlaps, `rap_model.metrics.scoring_overlap`): RE and TE of the relative pose; an edge succeeds below 15 degrees and 2.5 % of the
  ground-truth registered keypoint cloud's longest bounding-box axis (the paper's thresholds), a
  sample's graph succeeds when all its edges do. Edge success is pooled over all edges; RE and TE
  are given as mean and median over edges, TE in the data's metric unit.

`ValidationConfig` (the `validation` section of the training config) is the sampler's
`rap_model.sampling.SamplerConfig` plus how many samples each part measures.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch

from curate.archive import ArchiveError, Sample
from rap_model import seeding
from rap_model.canonical import CanonicalConfig, CanonicalSample, PackedBatch, canonicalize, lift_poses, pack_samples
from rap_model.flow import TimeSampler, flow_matching_step
from rap_model.metrics import (DEFAULT_THRESHOLDS, bbox_longest_axis, registered_cloud, relative_pose_errors,
                               scoring_overlap, valid_edges)
from rap_model.sampling import SamplerConfig, sample_flow

from .distributed import Distributed
from .errors import check

_VALIDATION_STREAM = 0x56414C  # keeps validation noise apart from the training streams of the same seed

# The packed tokens of the batches a PreparedBatches keeps on one rank. A token is held three times (the
# sample as stored, its canonical form, the packed batch), each 3 + D float32 (D the descriptor's
# dimension) plus a few bytes: about 0.45 GB at 32-d descriptors, 1024 validation samples of 1,000
# tokens on one rank or of 8,000 tokens on eight. Batches past the cap are prepared at every validation.
PREPARED_TOKENS = 1 << 20


@dataclass(frozen=True)
class ValidationConfig(SamplerConfig):
    """The sampler's steps, rigidity_forcing and n_generations (Euler steps; generations per sample, the
    most rigid kept), plus the number of samples validated."""

    loss_samples: int = 512  # validation samples whose loss is measured (the first ones of the split's fixed order)
    sampling_samples: int = 32  # of those, samples registered by the rigidity-forcing sampler and scored

    def __post_init__(self):
        super().__post_init__()
        for key in ("loss_samples", "sampling_samples"):
            check(getattr(self, key) >= 0, key, f"must be >= 0, got {getattr(self, key)}")


@dataclass
class _ValSample:
    sample_id: int
    sample: Sample
    canonical: CanonicalSample


class PreparedBatches:
    """The validation batches of one rank, kept as prepared for the validations of a run: one
    `open_sample` and canonical config for all of them (a run's). The first `max_tokens` packed tokens
    are kept; 0 keeps none, every batch is then prepared when used."""

    def __init__(self, max_tokens: int = PREPARED_TOKENS):
        self.max_tokens = max_tokens
        self.tokens = 0  # packed tokens kept
        self._batches: dict[tuple[int, ...], tuple[list[_ValSample], PackedBatch | None, int]] = {}

    def get(self, ids: list[int], open_sample: Callable[[int], Sample],
            canonical: CanonicalConfig) -> tuple[list[_ValSample], PackedBatch | None, int]:
        """(usable samples, their packed batch in host memory or None when there is none, skipped count)."""
        key = tuple(ids)
        found = self._batches.get(key)
        if found is None:
            batch, skipped = _open(ids, open_sample, canonical)
            found = batch, pack_samples([item.canonical for item in batch]) if batch else None, skipped
            tokens = 0 if found[1] is None else found[1].n_tokens
            if self.max_tokens and self.tokens + tokens <= self.max_tokens:
                self._batches[key] = found
                self.tokens += tokens
        return found


@dataclass(frozen=True)
class EdgeScores:
    """The scored edges of one registered sample."""

    rotation_error_deg: np.ndarray  # (E,)
    translation_error: np.ndarray  # (E,) metric
    normalized_translation_error: np.ndarray  # (E,) / longest bounding-box axis of the GT keypoint cloud

    @property
    def success(self) -> np.ndarray:
        return ((self.rotation_error_deg < DEFAULT_THRESHOLDS.rotation_deg)
                & (self.normalized_translation_error < DEFAULT_THRESHOLDS.translation_ratio))


def score_registration(sample: Sample, poses_est: np.ndarray) -> EdgeScores:
    """RE and TE on the scored edges of `sample` (`scoring_overlap`) for estimated poses (N, 4, 4) in any
    global frame."""
    edges = valid_edges(sample.n_views, scoring_overlap(sample.meta["overlap"]))
    keypoints = [view.keypoints for view in sample.views()]
    extent = bbox_longest_axis(registered_cloud(keypoints, sample.poses))
    re, te = relative_pose_errors(sample.poses, poses_est, edges)
    return EdgeScores(re, te, te / extent)


def validate(
    model: torch.nn.Module,
    open_sample: Callable[[int], Sample],
    ids: Sequence[int],
    tokens: Sequence[int],
    *,
    config: ValidationConfig,
    canonical: CanonicalConfig,
    time_sampler: TimeSampler,
    weighting: str,
    max_tokens: int,
    dist: Distributed,
    seed: int,
    prepared: PreparedBatches | None = None,
) -> dict[str, float]:
    """Validation metrics (identical on every rank) of `model` on samples `ids` with token counts
    `tokens` (for packing), each opened by `open_sample(id)` on the rank that evaluates it; `prepared`
    keeps batches for the next validations of the same samples (None: none kept).

    Keys: loss, loss_samples, loss_tokens, bad_samples (unreadable or degenerate, skipped with a
    warning), and with sampling: edge_success, graph_success, re_mean_deg, re_median_deg, te_mean, te_median,
    te_norm_median, sampled, edges.
    """
    if len(ids) != len(tokens):
        raise ValueError(f"validate: {len(ids)} sample ids but {len(tokens)} token counts")
    loss_batches = _pack(ids[:config.loss_samples], tokens[:config.loss_samples], max_tokens)
    sampling_batches = _pack(ids[:config.sampling_samples], tokens[:config.sampling_samples], max_tokens)
    prepared = PreparedBatches(0) if prepared is None else prepared
    token_sum = sample_sum = n_tokens = n_samples = bad = 0.0
    scores: list[EdgeScores] = []
    was_training = model.training
    model.eval()
    try:
        # Inference mode rather than no_grad: the same kernels and numbers, without the version counters
        # and view tracking no_grad still keeps (the batches it makes are used in validation only).
        with torch.inference_mode():
            for batch, packed, generator, skipped in _batches(loss_batches, open_sample, canonical, prepared,
                                                              dist, seed, 0):
                bad += skipped
                if packed is None:
                    continue
                step = flow_matching_step(model, packed, time_sampler, generator, weighting="token")
                token_sum += float(step.loss) * packed.n_tokens
                sample_sum += float(step.per_sample_loss.sum())
                n_tokens += packed.n_tokens
                n_samples += packed.n_samples
            for _, sample, poses, skipped in _registered(model, sampling_batches, open_sample, config, canonical,
                                                         prepared, dist, seed):
                bad += skipped
                if sample is not None:
                    scores.append(score_registration(sample, poses))
    finally:
        model.train(was_training)

    token_sum, sample_sum, n_tokens, n_samples, bad = dist.all_reduce([token_sum, sample_sum, n_tokens, n_samples, bad])
    metrics = {"loss_samples": n_samples, "loss_tokens": n_tokens, "bad_samples": bad}
    if n_samples:
        metrics["loss"] = token_sum / n_tokens if weighting == "token" else sample_sum / n_samples
    all_scores = [score for part in dist.all_gather_object(scores) for score in part]
    if all_scores:
        metrics.update(_summary(all_scores))
    return metrics


def register_samples(model: torch.nn.Module, open_sample: Callable[[int], Sample], ids: Sequence[int],
                     tokens: Sequence[int], *, config: SamplerConfig, canonical: CanonicalConfig, max_tokens: int,
                     dist: Distributed, seed: int) -> dict[int, np.ndarray]:
    """{sample id: metric poses (N, 4, 4) anchor-from-view} of the readable samples among `ids`
    that this rank registers, with the noise `validate` uses for its sampling part."""
    if len(ids) != len(tokens):
        raise ValueError(f"register_samples: {len(ids)} sample ids but {len(tokens)} token counts")
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():  # as in validate
            return {sample_id: poses for sample_id, sample, poses, _ in _registered(
                model, _pack(ids, tokens, max_tokens), open_sample, config, canonical, PreparedBatches(0), dist, seed)
                if sample is not None}
    finally:
        model.train(was_training)


def _registered(model, batches: list, open_sample: Callable[[int], Sample], config: SamplerConfig,
                canonical: CanonicalConfig, prepared: PreparedBatches, dist: Distributed, seed: int):
    """Per registered sample: (id, sample, metric poses, 0); per batch with skipped samples also
    (None, None, None, their number). The sampling noise of batch b is stream 1 of `_batches`."""
    for batch, packed, generator, skipped in _batches(batches, open_sample, canonical, prepared, dist, seed, 1):
        if skipped:
            yield None, None, None, skipped
        if packed is None:
            continue
        result = sample_flow(model, packed, config, generator)
        rotations = result.rotations.double().cpu().numpy()
        translations = result.translations.double().cpu().numpy()
        view_offsets = packed.cu_sample_views.tolist()
        for i, item in enumerate(batch):
            views = slice(view_offsets[i], view_offsets[i + 1])
            yield item.sample_id, item.sample, lift_poses(item.canonical, rotations[views], translations[views]), 0


def _summary(scores: list[EdgeScores]) -> dict[str, float]:
    re = np.concatenate([s.rotation_error_deg for s in scores])
    te = np.concatenate([s.translation_error for s in scores])
    te_norm = np.concatenate([s.normalized_translation_error for s in scores])
    success = np.concatenate([s.success for s in scores])
    return {
        "edge_success": float(success.mean()),
        "graph_success": float(np.mean([s.success.all() for s in scores])),
        "re_mean_deg": float(re.mean()),
        "re_median_deg": float(np.median(re)),
        "te_mean": float(te.mean()),
        "te_median": float(np.median(te)),
        "te_norm_median": float(np.median(te_norm)),
        "sampled": float(len(scores)),
        "edges": float(len(re)),
    }


def _pack(ids: Sequence[int], tokens: Sequence[int], max_tokens: int) -> list[list[int]]:
    """Greedy packing in the given order; a sample over the budget forms a batch alone."""
    batches: list[list[int]] = []
    current: list[int] = []
    current_tokens = 0
    for sample_id, count in zip(ids, tokens):
        if current and current_tokens + count > max_tokens:
            batches.append(current)
            current, current_tokens = [], 0
        current.append(int(sample_id))
        current_tokens += int(count)
    if current:
        batches.append(current)
    return batches


def degenerate(sample: Sample) -> str | None:
    """Why a sample that decoded cleanly cannot be registered, or None. The archive accepts these (a
    view may be empty), but canonicalization needs keypoints in every view and an anchor view (the
    largest) with some extent to set the scale."""
    sizes = np.asarray(sample.view_sizes)
    if (sizes == 0).any():
        return f"view {int(np.argmax(sizes == 0))} has no keypoints"
    anchor = sample.views()[int(np.argmax(sizes))].keypoints
    if not np.ptp(anchor, axis=0).max() > 0:
        return f"the anchor view's {len(anchor)} keypoints all coincide"
    return None


def _open(ids: list[int], open_sample: Callable[[int], Sample],
          canonical: CanonicalConfig) -> tuple[list[_ValSample], int]:
    """The usable samples of a batch, canonicalized for inference, and how many were skipped: unreadable
    (ArchiveError) or degenerate. Any other error is a bug and keeps its traceback."""
    items = []
    for sample_id in ids:
        try:
            sample = open_sample(sample_id)
        except ArchiveError as error:
            _skipped(sample_id, str(error))
            continue
        problem = degenerate(sample)
        if problem is not None:
            _skipped(sample_id, f"sample {sample.key}: {problem}")
            continue
        views = sample.views()
        items.append(_ValSample(sample_id, sample, canonicalize(
            [v.keypoints for v in views], [v.features for v in views], sample.poses, train=False, config=canonical)))
    return items, len(ids) - len(items)


def _skipped(sample_id: int, reason: str) -> None:
    print(f"rap-train: warning: validation sample {sample_id} skipped: {reason}", file=sys.stderr, flush=True)


def _batches(batches: list, open_sample: Callable[[int], Sample], canonical: CanonicalConfig,
             prepared: PreparedBatches, dist: Distributed, seed: int, stream: int):
    """This rank's batches: (readable samples, their packed batch on the device or None when none is
    readable, the batch's noise generator, the number of skipped samples)."""
    for b, batch_ids in _mine(batches, dist):
        batch, packed, skipped = prepared.get(batch_ids, open_sample, canonical)
        packed = None if packed is None else packed.to(dist.device)
        yield batch, packed, torch.Generator().manual_seed(seeding.int_seed(seed, _VALIDATION_STREAM, stream, b)), skipped


def _mine(batches: list, dist: Distributed):
    return ((b, batch) for b, batch in enumerate(batches) if b % dist.world_size == dist.rank)


