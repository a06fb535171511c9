"""Building blocks of the RAP flow model.

Module and parameter names follow the public RAP inference code, so that `state_dict()` keys match
its checkpoints one to one (see `rap_model.model` for the full nesting). Numerical layouts (order of
Fourier blocks, cos-before-sin timestep embedding, [q | k | v] and [value | gate] splits) follow it
too, so that the same weights give the same outputs.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

# (q, k, v) each (T, H, Dh) -> (T, H, Dh); the segment layout (views, samples, padding) is bound in.
AttentionFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]

LAYER_NORM_EPS = 1e-5


def fourier_features(x: torch.Tensor, num_frequencies: int) -> torch.Tensor:
    """[x, sin(f0 x), cos(f0 x), ..., sin(f_{F-1} x), cos(f_{F-1} x)] with f_k = 2^k: (N, d) -> (N, d(2F+1))."""
    frequencies = 2.0 ** torch.arange(num_frequencies, dtype=torch.float32, device=x.device)
    blocks = [x]
    for frequency in frequencies:
        scaled = x * frequency
        blocks += [torch.sin(scaled), torch.cos(scaled)]
    return torch.cat(blocks, dim=-1)


def fourier_dim(input_dim: int, num_frequencies: int) -> int:
    return input_dim * (2 * num_frequencies + 1)


def timestep_sinusoid(t: torch.Tensor, channels: int) -> torch.Tensor:
    """[cos(t w), sin(t w)] with w_i = exp(-ln(10000) i / (channels/2)): (B,) -> (B, channels)."""
    half = channels // 2
    exponent = -math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half
    angles = t.float()[:, None] * torch.exp(exponent)[None, :]
    return torch.cat([torch.cos(angles), torch.sin(angles)], dim=-1)


class TimestepEmbedder(nn.Module):
    """Sinusoid channels -> dim -> dim MLP (`linear_1`, SiLU, `linear_2`)."""

    def __init__(self, channels: int, dim: int):
        super().__init__()
        self.linear_1 = nn.Linear(channels, dim)
        self.linear_2 = nn.Linear(dim, dim)

    def forward(self, sinusoid: torch.Tensor) -> torch.Tensor:
        return self.linear_2(F.silu(self.linear_1(sinusoid)))


class AdaptiveLayerNorm(nn.Module):
    """LayerNorm without affine, modulated by the sample's timestep: norm(x) * (1 + scale) + shift.

    Each instance owns its timestep MLP (`timestep_embedder`) and its (scale, shift) head (`linear`).
    The embedding is computed once per sample and gathered to that sample's tokens.
    """

    def __init__(self, dim: int, timestep_channels: int):
        super().__init__()
        self.timestep_channels = timestep_channels
        self.timestep_embedder = TimestepEmbedder(timestep_channels, dim)
        self.linear = nn.Linear(dim, 2 * dim)
        self.norm = nn.LayerNorm(dim, eps=LAYER_NORM_EPS, elementwise_affine=False)

    def forward(self, x: torch.Tensor, t: torch.Tensor, token_sample: torch.Tensor) -> torch.Tensor:
        embedding = self.timestep_embedder(timestep_sinusoid(t, self.timestep_channels))
        scale, shift = self.linear(F.silu(embedding))[token_sample].chunk(2, dim=-1)
        return self.norm(x) * (1 + scale) + shift


class MultiHeadRMSNorm(nn.Module):
    """Per-head L2 normalisation with a learned (heads, head_dim) gain, times sqrt(head_dim)."""

    def __init__(self, heads: int, head_dim: int):
        super().__init__()
        self.scale = head_dim**0.5
        self.gamma = nn.Parameter(torch.ones(heads, head_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(x, dim=-1) * self.gamma * self.scale


class GEGLU(nn.Module):
    """`proj` to 2 * hidden; the first half is the value, the second the gate: value * gelu(gate)."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.proj = nn.Linear(dim, 2 * hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        value, gate = self.proj(x).chunk(2, dim=-1)
        return value * F.gelu(gate)


class FeedForward(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        # Index 1 is the reference's dropout slot (p = 0); keeping it keeps the output Linear at
        # `net.2`, the key the released checkpoints use.
        self.net = nn.Sequential(GEGLU(dim, hidden), nn.Identity(), nn.Linear(hidden, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class AlternatingAttentionBlock(nn.Module):
    """Per-view attention, global (per-sample) attention and a GEGLU feed-forward, each pre-norm residual.

    The attention functions are passed in, so that one block serves the packed model and a padded
    baseline alike; the attribute names give the reference keys (`self_*`, `global_*`, `ff_norm`, `ff`).
    """

    def __init__(self, dim: int, heads: int, ff_hidden: int, timestep_channels: int):
        super().__init__()
        if dim % heads != 0:
            raise ValueError(f"dim {dim} is not divisible by heads {heads}")
        self.heads = heads
        self.head_dim = dim // heads
        for branch in ("self", "global"):
            self.add_module(f"{branch}_prenorm", AdaptiveLayerNorm(dim, timestep_channels))
            self.add_module(f"{branch}_qkv_proj", nn.Linear(dim, 3 * dim, bias=False))
            self.add_module(f"{branch}_out_proj", nn.Linear(dim, dim))
            self.add_module(f"{branch}_q_norm", MultiHeadRMSNorm(heads, self.head_dim))
            self.add_module(f"{branch}_k_norm", MultiHeadRMSNorm(heads, self.head_dim))
        self.ff_norm = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)
        self.ff = FeedForward(dim, ff_hidden)

    def forward(
        self,
        hidden: torch.Tensor,
        t: torch.Tensor,
        token_sample: torch.Tensor,
        view_attention: AttentionFn,
        global_attention: AttentionFn,
    ) -> torch.Tensor:
        hidden = hidden + self._attend("self", hidden, t, token_sample, view_attention)
        hidden = hidden + self._attend("global", hidden, t, token_sample, global_attention)
        return hidden + self.ff(self.ff_norm(hidden))

    def _attend(self, branch: str, hidden: torch.Tensor, t: torch.Tensor, token_sample: torch.Tensor,
                attention: AttentionFn) -> torch.Tensor:
        x = getattr(self, f"{branch}_prenorm")(hidden, t, token_sample)
        qkv = getattr(self, f"{branch}_qkv_proj")(x).view(-1, 3, self.heads, self.head_dim)
        q, k, v = qkv.unbind(dim=1)
        # The fp32 gain promotes q and k under autocast; bring them back to the value dtype so that
        # the attention kernel sees one dtype.
        q = getattr(self, f"{branch}_q_norm")(q).to(v.dtype)
        k = getattr(self, f"{branch}_k_norm")(k).to(v.dtype)
        out = attention(q, k, v).reshape(hidden.shape[0], -1)
        return getattr(self, f"{branch}_out_proj")(out)


class InputEncoder(nn.Module):
    """Per-token input: [fourier(cond), fourier(x_t), fourier(scale), descriptor] -> `emb_proj`."""

    def __init__(self, descriptor_dim: int, dim: int, num_frequencies: int):
        super().__init__()
        self.num_frequencies = num_frequencies
        self.input_dim = 2 * fourier_dim(3, num_frequencies) + fourier_dim(1, num_frequencies) + descriptor_dim
        self.emb_proj = nn.Linear(self.input_dim, dim)

    def forward(self, x_t: torch.Tensor, cond: torch.Tensor, token_scale: torch.Tensor,
                features: torch.Tensor) -> torch.Tensor:
        encoded = torch.cat(
            [
                fourier_features(cond, self.num_frequencies),
                fourier_features(x_t, self.num_frequencies),
                fourier_features(token_scale[:, None], self.num_frequencies),
                features,
            ],
            dim=-1,
        )
        return self.emb_proj(encoded)
