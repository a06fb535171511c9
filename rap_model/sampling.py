"""Euler sampling of the flow from noise (t = 1) to the registered cloud (t = 0), with rigidity forcing.

At each of K uniform steps from t to t' = t - 1/K the model's velocity v gives the clean estimate
y0 = x_t - t v. Plain Euler steps x_t' = x_t - (t - t') v. Rigidity forcing (the paper's Sec. 3.3)
instead replaces y0 by its per-view rigid projection Pi(y0) = R_i cond_i + t_i (Kabsch from the
view's condition points onto y0) and re-noises it with the ORIGINAL noise x1:
x_t' = (1 - t') Pi(y0) + t' x1, so the final state is exactly rigid per view.

The rigidity RMSE of a generation is the root-mean-square distance between y0 and Pi(y0) over a
sample's tokens, averaged over the K steps (the public code's default selection criterion); with
several generations each sample keeps the one with the lowest value.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from .canonical import PackedBatch
from .config_io import check
from .geometry import apply_segment_transforms, segment_ids, segment_kabsch, segment_mean

# model(x_t, t, cond, features, scales, anchor, cu_views, cu_samples) -> velocity (T, 3)
VelocityField = Callable[..., torch.Tensor]


@dataclass(frozen=True)
class SamplerConfig:
    steps: int = 10
    rigidity_forcing: bool = True
    n_generations: int = 1

    def __post_init__(self):  # a ConfigError (a ValueError) naming the field
        for name in ("steps", "n_generations"):
            value = getattr(self, name)
            check(isinstance(value, int) and not isinstance(value, bool) and value >= 1, name,
                  f"must be a positive integer, got {value!r}")


@dataclass
class SampleResult:
    """The selected generation of every sample of a packed batch, in the canonical frame."""

    points: torch.Tensor  # (T, 3) final points x_0
    rotations: torch.Tensor  # (V, 3, 3) per view: condition points -> its part of `points`
    translations: torch.Tensor  # (V, 3)
    rigidity_rmse: torch.Tensor  # (B,) selection criterion of the chosen generation, canonical units
    generation: torch.Tensor  # (B,) int64 index of the chosen generation


@torch.no_grad()
def sample_flow(
    model: VelocityField,
    batch: PackedBatch,
    config: SamplerConfig = SamplerConfig(),
    generator: torch.Generator | None = None,
    noise: torch.Tensor | None = None,
) -> SampleResult:
    """Sample every sample of `batch` `config.n_generations` times and keep the most rigid one.

    The noise x1 of generation g is `noise[g]` when given (n_generations, T, 3), else the g-th
    (T, 3) draw from `generator` (made on the generator's device, then moved to the batch's), so a
    seed fixes the result on any device. The model is used as given (the caller chooses eval mode
    and precision).
    """
    shape = (config.n_generations, batch.n_tokens, 3)
    if noise is not None and tuple(noise.shape) != shape:
        raise ValueError(f"noise must be (n_generations, T, 3) = {shape}, got {tuple(noise.shape)}")
    noise_device = generator.device if generator is not None else "cpu"
    generations = []
    for g in range(config.n_generations):
        if noise is None:
            x1 = torch.randn(shape[1:], generator=generator, device=noise_device)
        else:
            x1 = noise[g]
        x1 = x1.to(batch.device, torch.float32)
        generations.append(_generate(model, batch, x1, config.steps, config.rigidity_forcing))
    if len(generations) == 1:
        return generations[0]
    return _select(generations, batch)


def _generate(
    model: VelocityField, batch: PackedBatch, x1: torch.Tensor, steps: int, rigidity_forcing: bool
) -> SampleResult:
    cond = batch.cond.float()
    x = x1
    rmse_sum = torch.zeros(batch.n_samples, dtype=torch.float64, device=batch.device)
    for k in range(steps):
        t, t_next = 1.0 - k / steps, 1.0 - (k + 1) / steps
        times = torch.full((batch.n_samples,), t, device=batch.device)
        velocity = model(
            x, times, batch.cond, batch.features, batch.scales, batch.anchor, batch.cu_views, batch.cu_samples
        ).float()
        clean = x - t * velocity
        rotations, translations = segment_kabsch(cond, clean, batch.cu_views)
        rigid = apply_segment_transforms(cond, rotations, translations, batch.cu_views)
        residual = (clean - rigid).to(torch.float64).square().sum(dim=-1)
        rmse_sum += segment_mean(residual, batch.cu_samples).sqrt()
        if rigidity_forcing:
            x = (1.0 - t_next) * rigid + t_next * x1
        else:
            x = x - (t - t_next) * velocity
    if not rigidity_forcing:
        rotations, translations = segment_kabsch(cond, x, batch.cu_views)
    return SampleResult(
        points=x,
        rotations=rotations,
        translations=translations,
        rigidity_rmse=(rmse_sum / steps).float(),
        generation=torch.zeros(batch.n_samples, dtype=torch.int64, device=batch.device),
    )


def _select(generations: list[SampleResult], batch: PackedBatch) -> SampleResult:
    rmse = torch.stack([g.rigidity_rmse for g in generations])  # (G, B)
    best = rmse.argmin(dim=0)  # (B,)
    token_choice = best[segment_ids(batch.cu_samples, batch.n_tokens)]
    view_choice = best[segment_ids(batch.cu_sample_views, batch.n_views)]
    tokens = torch.arange(batch.n_tokens, device=batch.device)
    views = torch.arange(batch.n_views, device=batch.device)
    return SampleResult(
        points=torch.stack([g.points for g in generations])[token_choice, tokens],
        rotations=torch.stack([g.rotations for g in generations])[view_choice, views],
        translations=torch.stack([g.translations for g in generations])[view_choice, views],
        rigidity_rmse=rmse[best, torch.arange(batch.n_samples, device=batch.device)],
        generation=best,
    )
