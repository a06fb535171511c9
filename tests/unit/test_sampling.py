import numpy as np
import pytest
import torch

from rap_model.canonical import canonicalize, pack_samples
from rap_model.geometry import (
    apply_segment_transforms,
    invert_transform,
    make_transform,
    segment_kabsch,
    transform_points,
    uniform_rotation,
)
from rap_model.model import build_model
from rap_model.sampling import SamplerConfig, sample_flow


def packed_batch(seeds=(0, 1), sizes=(14, 20, 9), dim=8):
    samples = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        world = rng.uniform(-5, 5, (sum(sizes), 3))
        poses = np.stack([make_transform(uniform_rotation(rng), rng.uniform(-5, 5, 3)) for _ in sizes])
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        keypoints = [transform_points(invert_transform(p), world[a:b]) for p, a, b in zip(poses, offsets[:-1], offsets[1:])]
        features = [rng.standard_normal((k, dim)) for k in sizes]
        samples.append(canonicalize(keypoints, features, poses))
    return pack_samples(samples)


class TowardsTarget(torch.nn.Module):
    """The exact velocity field of a single known target: v = (x_t - target) / t, plus an optional
    smooth state-dependent term so that the end point depends on the noise."""

    def __init__(self, target, wobble=0.0):
        super().__init__()
        self.target = target
        self.wobble = wobble

    def forward(self, x_t, t, cond, features, scales, anchor, cu_views, cu_samples):
        t_tokens = torch.repeat_interleave(t, torch.diff(cu_samples.long()))[:, None]
        return (x_t - self.target) / t_tokens + self.wobble * torch.sin(3.0 * x_t)


def kabsch_residual(batch, points):
    rotations, translations = segment_kabsch(batch.cond, points, batch.cu_views)
    return (apply_segment_transforms(batch.cond, rotations, translations, batch.cu_views) - points).abs().max().item()


def test_exact_field_reaches_a_rigid_target_with_and_without_forcing():
    batch = packed_batch()
    for forcing in (True, False):
        config = SamplerConfig(rigidity_forcing=forcing)
        result = sample_flow(TowardsTarget(batch.x0), batch, config, torch.Generator().manual_seed(0))
        torch.testing.assert_close(result.points, batch.x0, atol=1e-5, rtol=0)
        moved = apply_segment_transforms(batch.cond, result.rotations, result.translations, batch.cu_views)
        torch.testing.assert_close(moved, batch.x0, atol=1e-5, rtol=0)
        assert result.rigidity_rmse.max().item() < 1e-5


def test_rigidity_forcing_makes_each_view_exactly_rigid():
    batch = packed_batch()
    deformed = batch.x0 + 0.05 * torch.randn(batch.x0.shape, generator=torch.Generator().manual_seed(1))
    field = TowardsTarget(deformed)
    forced = sample_flow(field, batch, SamplerConfig(rigidity_forcing=True), torch.Generator().manual_seed(0))
    free = sample_flow(field, batch, SamplerConfig(rigidity_forcing=False), torch.Generator().manual_seed(0))
    assert kabsch_residual(batch, forced.points) < 1e-5
    assert kabsch_residual(batch, free.points) > 1e-2  # plain Euler lands on the non-rigid target
    torch.testing.assert_close(free.points, deformed, atol=1e-5, rtol=0)
    moved = apply_segment_transforms(batch.cond, forced.rotations, forced.translations, batch.cu_views)
    torch.testing.assert_close(moved, forced.points, atol=1e-6, rtol=0)
    # The kept generation's criterion: the per-sample RMS distance of the clean estimate to its projection.
    assert (forced.rigidity_rmse > 0.02).all() and (forced.rigidity_rmse < 0.12).all()


def test_sampling_is_deterministic_for_a_seed():
    batch = packed_batch()
    field = TowardsTarget(batch.x0, wobble=0.3)
    a = sample_flow(field, batch, SamplerConfig(), torch.Generator().manual_seed(3))
    b = sample_flow(field, batch, SamplerConfig(), torch.Generator().manual_seed(3))
    c = sample_flow(field, batch, SamplerConfig(), torch.Generator().manual_seed(4))
    assert torch.equal(a.points, b.points) and torch.equal(a.rotations, b.rotations)
    assert not torch.allclose(a.points, c.points)


def test_selection_keeps_the_most_rigid_generation_per_sample():
    batch = packed_batch(seeds=(0, 1, 2, 3))
    field = TowardsTarget(batch.x0, wobble=0.4)
    config = SamplerConfig(n_generations=4)
    selected = sample_flow(field, batch, config, torch.Generator().manual_seed(5))
    generator = torch.Generator().manual_seed(5)  # the same noise draws, one generation at a time
    singles = [sample_flow(field, batch, SamplerConfig(), generator) for _ in range(4)]
    rmse = torch.stack([s.rigidity_rmse for s in singles])
    best = rmse.argmin(dim=0)
    assert torch.equal(selected.generation, best)
    assert len(set(best.tolist())) > 1  # the samples of this batch pick different generations
    torch.testing.assert_close(selected.rigidity_rmse, rmse.min(dim=0).values)
    cu_samples, cu_sample_views = batch.cu_samples.long(), batch.cu_sample_views
    for b, g in enumerate(best.tolist()):
        tokens = slice(cu_samples[b], cu_samples[b + 1])
        views = slice(cu_sample_views[b], cu_sample_views[b + 1])
        assert torch.equal(selected.points[tokens], singles[g].points[tokens])
        assert torch.equal(selected.rotations[views], singles[g].rotations[views])
        assert torch.equal(selected.translations[views], singles[g].translations[views])


def test_given_noise_replaces_the_generator_and_views_are_equivariant():
    torch.manual_seed(0)
    model = build_model("tiny", descriptor_dim=8).eval()
    batch = packed_batch(seeds=(0,))
    noise = torch.randn(1, batch.n_tokens, 3, generator=torch.Generator().manual_seed(0))
    a = sample_flow(model, batch, SamplerConfig(), noise=noise)
    b = sample_flow(model, batch, SamplerConfig(), torch.Generator().manual_seed(0))
    assert torch.equal(a.points, b.points)
    # Reverse the view order (the anchor stays the anchor) and the noise with it: the output follows.
    cu = batch.cu_views.long().tolist()
    order = [2, 1, 0]
    tokens = torch.cat([torch.arange(cu[i], cu[i + 1]) for i in order])
    sizes = torch.tensor([cu[i + 1] - cu[i] for i in order])
    permuted = type(batch)(
        cond=batch.cond[tokens], features=batch.features[tokens], x0=batch.x0[tokens], scales=batch.scales,
        anchor=batch.anchor[tokens], cu_views=torch.cat([torch.zeros(1), sizes.cumsum(0)]).int(),
        cu_samples=batch.cu_samples, cu_sample_views=batch.cu_sample_views,
    )
    c = sample_flow(model, permuted, SamplerConfig(), noise=noise[:, tokens])
    torch.testing.assert_close(c.points, a.points[tokens], atol=1e-4, rtol=0)
    torch.testing.assert_close(c.rotations, a.rotations[order], atol=1e-4, rtol=0)


def test_untrained_model_gives_finite_rigid_output():
    torch.manual_seed(0)
    model = build_model("tiny", descriptor_dim=8).eval()
    batch = packed_batch()
    result = sample_flow(model, batch, SamplerConfig(steps=3, n_generations=2), torch.Generator().manual_seed(0))
    assert result.points.shape == (batch.n_tokens, 3) and torch.isfinite(result.points).all()
    assert result.rotations.shape == (batch.n_views, 3, 3) and result.translations.shape == (batch.n_views, 3)
    assert result.rigidity_rmse.shape == (2,) and result.generation.shape == (2,)
    det = torch.linalg.det(result.rotations.double())
    torch.testing.assert_close(det, torch.ones_like(det), atol=1e-5, rtol=0)
    assert kabsch_residual(batch, result.points) < 1e-5


def test_bad_config_and_noise():
    with pytest.raises(ValueError, match="steps"):
        SamplerConfig(steps=0)
    with pytest.raises(ValueError, match="n_generations"):
        SamplerConfig(n_generations=1.5)
    batch = packed_batch(seeds=(0,))
    with pytest.raises(ValueError, match="noise"):
        sample_flow(TowardsTarget(batch.x0), batch, SamplerConfig(n_generations=2), noise=torch.zeros(1, batch.n_tokens, 3))
