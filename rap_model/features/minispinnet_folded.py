"""MiniSpinNet's inference form: the same function as `MiniSpinNet` in evaluation mode, rearranged for speed.

- Every BatchNorm (running statistics) is folded into the convolution before it, so a layer is one
  convolution plus ReLU instead of three passes over the activations.
- The Conv3d over the 3 radial shells is a 3x3 Conv2d over 48 = 3 x 16 channels: its kernel spans all
  3 shells and the radius is not padded, so it sums exactly the same products.
- The activations are channels-last (NHWC), the layout oneDNN's CPU convolutions (and cuDNN's) run
  fastest on this 7 x 20 cylinder; the attention pool's 1x1 convolutions are then plain matrix products.

Measured on the 2-core development machine (AMD EPYC with AVX-512, one thread, CPU time of the
cylinder convolutions alone): 1.1-1.45x the module's NCHW form at 16-128 patches per batch, about
185 GFLOP/s (0.12 GFLOP per patch); whole descriptors 1.13-1.23x per CPU-second (medians of 4-6
alternated rounds, `python bench/descriptors.py --code OLD_TREE --threads 1`).
Not used, as measured: im2col + one matrix product per layer (3-6x slower), torch's non-oneDNN
convolution (1.6-2.4x slower), and `torch.compile` of this module (inductor, 5 % faster after 79 s of
compilation per process: it pays only after about a million descriptors). The results differ from the
module's by float rounding only (the folding reorders a few products; < 1e-5 on unit-norm descriptors,
tests/unit/test_minispinnet_folded.py).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch.profiler import record_function

from .minispinnet_geometry import AZIMUTH_BINS, CELL_SAMPLES, ELEVATION_BINS, RADIAL_BINS

_CELLS_PER_SHELL = ELEVATION_BINS * AZIMUTH_BINS


def _fold(conv: nn.Module, norm: nn.Module | None) -> tuple[torch.Tensor, torch.Tensor]:
    """(weight, bias) of conv followed by norm (evaluation mode) as one affine map."""
    weight, bias = conv.weight.detach(), conv.bias.detach()
    if norm is None:
        return weight.clone(), bias.clone()
    if norm.training:
        raise RuntimeError("MiniSpinNet runs in evaluation mode only (BatchNorm running statistics)")
    scale = torch.rsqrt(norm.running_var + norm.eps)
    shift = -norm.running_mean * scale
    if norm.affine:
        scale, shift = scale * norm.weight.detach(), shift * norm.weight.detach() + norm.bias.detach()
    return weight * scale.view(-1, *[1] * (weight.dim() - 1)), bias * scale + shift


def _circular_azimuth_pad(x: torch.Tensor) -> torch.Tensor:
    # Elevation is zero-padded by the convolution itself (padding=(1, 0)).
    return torch.cat([x[..., -1:], x, x[..., :1]], dim=-1)


class FoldedMiniSpinNet(nn.Module):
    """(3, B, 10, 420) voxelized patches -> (B, 32) descriptors, from a loaded `MiniSpinNet`.

    A snapshot of the network's weights at construction: build it again after loading other weights.
    """

    def __init__(self, net: nn.Module):
        super().__init__()
        conv, norm, _ = net.pnt_layer
        point_weight, point_bias = _fold(conv, norm)
        self.register_buffer("point_weight", point_weight.flatten(1))  # (16, 3)
        self.register_buffer("point_bias", point_bias[:, None])
        self.point_channels = point_weight.shape[0]

        ops = list(net.conv_net.ops)
        layers = []
        for i, conv in enumerate(ops):
            if not isinstance(conv, (nn.Conv2d, nn.Conv3d)):
                continue
            norm = ops[i + 1] if i + 1 < len(ops) and isinstance(ops[i + 1], nn.modules.batchnorm._BatchNorm) else None
            weight, bias = _fold(conv, norm)
            if weight.dim() == 5:  # (out, channel, shell, 3, 3) -> (out, shell * 16 + channel, 3, 3)
                weight = weight.permute(0, 2, 1, 3, 4).flatten(1, 2)
            layers.append((weight.contiguous(memory_format=torch.channels_last), bias, norm is not None))
        self.weights = nn.ParameterList([nn.Parameter(w, requires_grad=False) for w, _, _ in layers])
        self.biases = nn.ParameterList([nn.Parameter(b, requires_grad=False) for _, b, _ in layers])
        self.activated = [relu for _, _, relu in layers]

        first, first_norm, _, second, second_norm, _ = net.pool_layer
        w1, b1 = _fold(first, first_norm)
        w2, b2 = _fold(second, second_norm)
        self.register_buffer("pool_w1", w1.flatten(1).T.contiguous())  # (32, 16)
        self.register_buffer("pool_b1", b1)
        self.register_buffer("pool_w2", w2.flatten(1).T.contiguous())  # (16, 1)
        self.register_buffer("pool_b2", b2)

    def forward(self, samples: torch.Tensor) -> torch.Tensor:
        _, b, s, c = samples.shape
        if (s, c) != (CELL_SAMPLES, RADIAL_BINS * _CELLS_PER_SHELL):
            raise ValueError(f"MiniSpinNet samples must have shape (3, B, {CELL_SAMPLES}, {RADIAL_BINS * _CELLS_PER_SHELL}), got {tuple(samples.shape)}")
        with record_function("minispinnet.point_mlp"):
            x = self._point_mlp_max(samples, b)
        with record_function("minispinnet.cylindrical_convs"):
            for weight, bias, relu in zip(self.weights, self.biases, self.activated):
                x = F.conv2d(_circular_azimuth_pad(x), weight, bias, padding=(1, 0))
                if relu:
                    x = F.relu_(x)
        with record_function("minispinnet.attention_pool"):
            return self._attention_pool(x, b)

    def _point_mlp_max(self, samples: torch.Tensor, b: int) -> torch.Tensor:
        """max over samples of ReLU(BN(conv1x1)), as (B, 48, 7, 20) channels-last, channel = shell * 16 + c.

        With BatchNorm folded in, the map is affine and ReLU monotone: the max of the affine values
        followed by ReLU is the same number, on 10x fewer elements. The max is kept running over the 10
        sample slots, so the (16, B, 10, 420) values are never stored at once (measured 2.1x faster)."""
        slots = samples.view(3, b, CELL_SAMPLES, -1)
        extreme = torch.addmm(self.point_bias, self.point_weight, slots[:, :, 0].reshape(3, -1))
        for slot in range(1, CELL_SAMPLES):
            torch.maximum(extreme, torch.addmm(self.point_bias, self.point_weight, slots[:, :, slot].reshape(3, -1)), out=extreme)
        extreme = extreme.view(self.point_channels, b, RADIAL_BINS, _CELLS_PER_SHELL).relu_()
        # (16, B, shell, cell) -> memory (B, cell, shell, 16) = NHWC with channel shell * 16 + c.
        nhwc = extreme.permute(1, 3, 2, 0).reshape(b, ELEVATION_BINS, AZIMUTH_BINS, RADIAL_BINS * self.point_channels)
        return nhwc.permute(0, 3, 1, 2)

    def _attention_pool(self, x: torch.Tensor, b: int) -> torch.Tensor:
        """L2-normalised mean over the cylinder of x * ReLU(BN(conv1x1(ReLU(BN(conv1x1(x))))))."""
        rows = x.permute(0, 2, 3, 1).reshape(-1, x.shape[1])  # a view of the channels-last memory
        hidden = torch.addmm(self.pool_b1, rows, self.pool_w1).relu_()
        weight = torch.addmm(self.pool_b2, hidden, self.pool_w2).relu_()
        pooled = (rows * weight).view(b, -1, x.shape[1]).mean(dim=1)
        return F.normalize(pooled, p=2, dim=1)
