import math

import numpy as np
import pytest
import torch
from scipy import stats

from rap_model.canonical import canonicalize, pack_samples
from rap_model.flow import (
    TIME_SAMPLERS,
    LogitNormalTimes,
    UShapedTimes,
    build_time_sampler,
    flow_matching_loss,
    flow_matching_step,
    interpolate,
)
from rap_model.model import build_model


def u_shaped_cdf(t, a=4.0):
    """CDF of the density ~ cosh(a (2t - 1)) on [0, 1]."""
    t = np.asarray(t, dtype=np.float64)
    return (np.sinh(a * (2 * t - 1)) + np.sinh(a)) / (2 * np.sinh(a))


def draws(sampler, n=20000, seed=0):
    return sampler(n, torch.Generator().manual_seed(seed)).numpy().astype(np.float64)


def test_u_shaped_matches_the_analytic_cdf():
    t = draws(build_time_sampler("u_shaped"))
    t_min = float(np.float32(0.01))  # the clamp bound as the float32 draws hold it
    assert t.min() >= t_min and t.max() <= 1.0
    # The clamp puts the mass of [0, 0.01) on 0.01 ...
    clamped = t == t_min
    assert np.isclose(clamped.mean(), u_shaped_cdf(0.01), atol=0.005)
    # ... and above it the draws follow the analytic CDF (KS needs a continuous law: condition on t > 0.01).
    above = lambda x, a=4.0: (u_shaped_cdf(x, a) - u_shaped_cdf(t_min, a)) / (1 - u_shaped_cdf(t_min, a))
    assert stats.kstest(t[~clamped], above).pvalue > 1e-3
    # The test has power: a different shape parameter is rejected outright.
    other = draws(UShapedTimes(a=2.0))
    assert stats.kstest(other[other > t_min], above).pvalue < 1e-6


def test_logit_normal_and_uniform_match_their_cdfs():
    t = draws(build_time_sampler("logit_normal", mean=0.5, std=0.8, t_min=0.0))
    logit_normal_cdf = lambda x: stats.norm.cdf((np.log(x) - np.log1p(-x) - 0.5) / 0.8)
    assert stats.kstest(t, logit_normal_cdf).pvalue > 1e-3
    assert stats.kstest(draws(LogitNormalTimes(t_min=0.0)), logit_normal_cdf).pvalue < 1e-6
    u = draws(build_time_sampler("uniform", t_min=0.0))
    assert stats.kstest(u, "uniform").pvalue > 1e-3


@pytest.mark.parametrize("name", sorted(TIME_SAMPLERS))
def test_time_samplers_are_seeded_and_clamped(name):
    sampler = build_time_sampler(name, t_min=0.2)
    a = sampler(500, torch.Generator().manual_seed(3))
    b = sampler(500, torch.Generator().manual_seed(3))
    c = sampler(500, torch.Generator().manual_seed(4))
    assert a.dtype == torch.float32 and a.shape == (500,)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert float(a.min()) >= np.float32(0.2) and float(a.max()) <= 1.0


def test_build_time_sampler_rejects_bad_names_and_options():
    with pytest.raises(ValueError, match="unknown time sampler"):
        build_time_sampler("beta")
    with pytest.raises(ValueError, match="bad option"):
        build_time_sampler("uniform", a=4.0)
    with pytest.raises(ValueError, match="t_min"):
        build_time_sampler("u_shaped", t_min=1.0)


def test_interpolation_runs_from_target_to_noise():
    x0, x1 = torch.randn(5, 3), torch.randn(5, 3)
    t = torch.tensor([0.0, 1.0, 0.25, 0.5, 0.75])
    x_t = interpolate(x0, x1, t)
    assert torch.equal(x_t[0], x0[0]) and torch.equal(x_t[1], x1[1])
    torch.testing.assert_close(x_t[2], 0.75 * x0[2] + 0.25 * x1[2])


def test_loss_weightings():
    # Two samples: one token with squared error 3 per coordinate, three tokens with error 0.
    cu_samples = torch.tensor([0, 1, 4], dtype=torch.int32)
    target = torch.zeros(4, 3)
    velocity = torch.zeros(4, 3)
    velocity[0] = math.sqrt(3.0)
    token_loss, per_sample = flow_matching_loss(velocity, target, cu_samples, "token")
    sample_loss, _ = flow_matching_loss(velocity, target, cu_samples, "sample")
    torch.testing.assert_close(per_sample, torch.tensor([3.0, 0.0]))
    torch.testing.assert_close(token_loss, torch.tensor(3.0 / 4))
    torch.testing.assert_close(sample_loss, torch.tensor(3.0 / 2))
    torch.testing.assert_close(token_loss, torch.nn.functional.mse_loss(velocity, target))
    with pytest.raises(ValueError, match="weighting"):
        flow_matching_loss(velocity, target, cu_samples, "view")
    with pytest.raises(ValueError, match="shape"):
        flow_matching_loss(velocity[:3], target, cu_samples)


def _batch(n_samples=2, dim=8, seed=0):
    rng = np.random.default_rng(seed)
    samples = []
    for _ in range(n_samples):
        sizes = rng.integers(5, 12, size=3)
        keypoints = [rng.standard_normal((k, 3)) for k in sizes]
        features = [rng.standard_normal((k, dim)) for k in sizes]
        poses = np.broadcast_to(np.eye(4), (3, 4, 4))
        samples.append(canonicalize(keypoints, features, poses, train=True, rng=rng))
    return pack_samples(samples)


class ExactVelocity(torch.nn.Module):
    """Knows the targets: (x_t - x0) / t is exactly x1 - x0 on the interpolation path."""

    def __init__(self, x0):
        super().__init__()
        self.x0 = x0

    def forward(self, x_t, t, cond, features, scales, anchor, cu_views, cu_samples):
        t_tokens = torch.repeat_interleave(t, torch.diff(cu_samples.long()))
        return (x_t - self.x0) / t_tokens[:, None]


def test_step_targets_the_path_velocity():
    batch = _batch()
    generator = torch.Generator().manual_seed(0)
    step = flow_matching_step(ExactVelocity(batch.x0), batch, build_time_sampler("u_shaped"), generator)
    assert float(step.loss) < 1e-9
    assert step.t.shape == (2,) and step.per_sample_loss.shape == (2,)


def test_step_with_the_model_is_seeded_and_differentiable():
    batch = _batch()
    torch.manual_seed(0)
    model = build_model("tiny", descriptor_dim=8)
    sampler = build_time_sampler("u_shaped")
    first = flow_matching_step(model, batch, sampler, torch.Generator().manual_seed(5))
    again = flow_matching_step(model, batch, sampler, torch.Generator().manual_seed(5))
    other = flow_matching_step(model, batch, sampler, torch.Generator().manual_seed(6))
    assert torch.isfinite(first.loss) and first.loss.requires_grad
    assert torch.equal(first.loss, again.loss) and torch.equal(first.t, again.t)
    assert not torch.equal(first.t, other.t)
    first.loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters() if p.requires_grad)


def test_step_needs_targets():
    rng = np.random.default_rng(0)
    sample = canonicalize([rng.standard_normal((6, 3))] * 2, [rng.standard_normal((6, 8))] * 2)
    with pytest.raises(ValueError, match="targets"):
        flow_matching_step(build_model("tiny", descriptor_dim=8), pack_samples([sample]), build_time_sampler("uniform"))
