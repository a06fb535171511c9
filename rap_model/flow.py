"""Flow matching: the interpolation path, the time samplers and the training loss.

The path is x_t = (1 - t) x0 + t x1 with x0 the canonical registered points and x1 ~ N(0, I), so the
velocity the model learns is x1 - x0, and t = 1 is pure noise. One t is drawn per sample and shared
by its tokens. `FlowConfig` (the `flow` section of the training config) picks the time sampler and
the loss weighting.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Literal, Protocol, get_args

import torch

from .canonical import PackedBatch
from .config_io import check, check_choices
from .geometry import segment_ids, segment_mean

Weighting = Literal["token", "sample"]  # see flow_matching_loss
TimeSamplerName = Literal["u_shaped", "logit_normal", "uniform"]  # the keys of TIME_SAMPLERS
WEIGHTINGS: tuple[str, ...] = get_args(Weighting)


# --------------------------------------------------------------------------------------------------
# Time samplers


class TimeSampler(Protocol):
    """Draws n times in [t_min, 1] from `generator` (on the generator's device; CPU when None)."""

    def __call__(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor: ...


def _uniform(n: int, generator: torch.Generator | None) -> torch.Tensor:
    device = generator.device if generator is not None else "cpu"
    return torch.rand(n, generator=generator, device=device, dtype=torch.float64)


@dataclass(frozen=True)
class UShapedTimes:
    """Density proportional to cosh(a (2t - 1)) on [0, 1] (more weight near both ends), clamped.

    Inverse-CDF draw of the reference code: u ~ U(-1, 1), t = (asinh(u sinh a) / a + 1) / 2.
    """

    a: float = 4.0
    t_min: float = 0.01

    def __call__(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        u = 2.0 * _uniform(n, generator) - 1.0
        t = (torch.asinh(u * math.sinh(self.a)) / self.a + 1.0) / 2.0
        return t.clamp(self.t_min, 1.0).float()


@dataclass(frozen=True)
class LogitNormalTimes:
    """t = sigmoid(N(mean, std^2)), clamped."""

    mean: float = 0.0
    std: float = 1.0
    t_min: float = 0.01

    def __call__(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        device = generator.device if generator is not None else "cpu"
        z = torch.randn(n, generator=generator, device=device, dtype=torch.float64)
        return torch.sigmoid(self.mean + self.std * z).clamp(self.t_min, 1.0).float()


@dataclass(frozen=True)
class UniformTimes:
    """t ~ U(0, 1), clamped."""

    t_min: float = 0.01

    def __call__(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        return _uniform(n, generator).clamp(self.t_min, 1.0).float()


TIME_SAMPLERS: dict[str, Callable[..., TimeSampler]] = {
    "u_shaped": UShapedTimes,
    "logit_normal": LogitNormalTimes,
    "uniform": UniformTimes,
}
assert tuple(TIME_SAMPLERS) == get_args(TimeSamplerName)


def build_time_sampler(name: str, **options) -> TimeSampler:
    """The time sampler called `name` ("u_shaped", "logit_normal", "uniform") with its options."""
    if name not in TIME_SAMPLERS:
        raise ValueError(f"unknown time sampler {name!r}; available: {', '.join(TIME_SAMPLERS)}")
    try:
        sampler = TIME_SAMPLERS[name](**options)
    except TypeError as error:
        raise ValueError(f"bad option for time sampler {name!r}: {error}") from None
    if not 0.0 <= sampler.t_min < 1.0:
        raise ValueError(f"time sampler {name!r}: t_min must be in [0, 1), got {sampler.t_min}")
    return sampler


@dataclass(frozen=True)
class FlowConfig:
    """The training objective: how times are drawn and how the loss averages."""

    time_sampler: TimeSamplerName = "u_shaped"
    u_shaped_a: float = 4.0  # density ~ cosh(a (2t - 1)); only for u_shaped
    t_min: float = 0.01  # times are clamped to [t_min, 1]
    weighting: Weighting = "token"  # loss average over all tokens ("token", the reference's) or per sample

    def __post_init__(self):  # a ConfigError (a ValueError) naming the field
        check_choices(self)
        check(self.u_shaped_a > 0, "u_shaped_a", f"must be positive, got {self.u_shaped_a}")
        check(0 <= self.t_min < 1, "t_min", f"must be in [0, 1), got {self.t_min}")

    def build_sampler(self) -> TimeSampler:
        options = {"t_min": self.t_min}
        if self.time_sampler == "u_shaped":
            options["a"] = self.u_shaped_a
        return build_time_sampler(self.time_sampler, **options)


# --------------------------------------------------------------------------------------------------
# Path and loss


def interpolate(x0: torch.Tensor, x1: torch.Tensor, t_tokens: torch.Tensor) -> torch.Tensor:
    """x_t = (1 - t) x0 + t x1 for packed points (T, 3) and per-token times (T,)."""
    t = t_tokens[:, None].to(x0.dtype)
    return (1.0 - t) * x0 + t * x1


def flow_matching_loss(
    velocity: torch.Tensor, target: torch.Tensor, cu_samples: torch.Tensor, weighting: str = "token"
) -> tuple[torch.Tensor, torch.Tensor]:
    """MSE between predicted and target velocities (T, 3): (scalar loss, per-sample loss (B,)).

    Squared errors are averaged over the 3 coordinates (torch's `mse_loss` convention), then
    - "token" (default): over all packed tokens, so every token weighs the same. This is the loss of
      the public RAP training code (`F.mse_loss(..., reduction="mean")` over the packed batch), the
      one the released checkpoints were trained with; large samples (submaps of many keypoints)
      weigh in proportion to their size.
    - "sample": per sample over its tokens, then over samples: each (sample, t) draw weighs the same,
      the literal reading of the paper's expectation over (t, X).
    """
    if weighting not in WEIGHTINGS:
        raise ValueError(f"unknown loss weighting {weighting!r}; choose one of {WEIGHTINGS}")
    if velocity.shape != target.shape:
        raise ValueError(f"velocity {tuple(velocity.shape)} and target {tuple(target.shape)} differ in shape")
    per_token = (velocity.float() - target.float()).square().mean(dim=-1)
    per_sample = segment_mean(per_token, cu_samples)
    loss = per_token.mean() if weighting == "token" else per_sample.mean()
    return loss, per_sample


@dataclass
class FlowStep:
    """One training forward: the loss to back-propagate and what it was made of (for logging)."""

    loss: torch.Tensor  # scalar
    per_sample_loss: torch.Tensor  # (B,), detached
    t: torch.Tensor  # (B,)


def flow_matching_step(
    model: torch.nn.Module,
    batch: PackedBatch,
    time_sampler: TimeSampler,
    generator: torch.Generator | None = None,
    weighting: str = "token",
) -> FlowStep:
    """Draw t per sample and x1 per token from `generator`, predict the velocity, return the loss.

    The draws happen on the generator's device and then move to the batch's, so one seed gives the
    same noise on CPU and GPU.
    """
    if batch.x0 is None:
        raise ValueError("flow_matching_step needs a batch with targets x0 (canonicalize with poses)")
    device = batch.device
    t = time_sampler(batch.n_samples, generator).to(device)
    noise_device = generator.device if generator is not None else "cpu"
    x1 = torch.randn(batch.n_tokens, 3, generator=generator, device=noise_device).to(device)
    t_tokens = t[segment_ids(batch.cu_samples, batch.n_tokens)]
    x_t = interpolate(batch.x0, x1, t_tokens)
    velocity = model(x_t, t, batch.cond, batch.features, batch.scales, batch.anchor, batch.cu_views, batch.cu_samples)
    loss, per_sample = flow_matching_loss(velocity, x1 - batch.x0, batch.cu_samples, weighting)
    return FlowStep(loss=loss, per_sample_loss=per_sample.detach(), t=t)
