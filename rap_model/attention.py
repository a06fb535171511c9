"""Non-causal softmax attention over packed variable-length segments.

Tokens of many segments (the views of a batch, or its samples) are packed along the first axis with
no padding; `cu_seqlens` holds the cumulative segment offsets [0, n0, n0 + n1, ..., T]. Every backend
computes the same thing, softmax(q k^T / sqrt(Dh)) v within each segment, and none caps the length
of a segment.

Backends:
- "reference": exact, any device and dtype; one `scaled_dot_product_attention` call per group of
  equal-length segments.
- "torch_varlen": `torch.nn.attention.varlen.varlen_attn` (torch's built-in flash-attention kernel):
  CUDA, fp16/bf16, head dim a multiple of 8 and at most 256.
- "flash_attn": `flash_attn.flash_attn_varlen_func` (the kernel the public RAP code uses), when the
  package is installed: same constraints as "torch_varlen".
"auto" picks, for the tensors at hand, the first available of flash_attn, torch_varlen, reference;
the environment variable RAP_ATTENTION_BACKEND replaces "auto" by a fixed choice.
"""

from __future__ import annotations

import functools
import importlib.util
import os

from typing import Literal, get_args

import torch
import torch.nn.functional as F

Backend = Literal["reference", "torch_varlen", "flash_attn"]
AttentionBackend = Literal["auto", Backend]  # what a model or a config may ask for
BACKENDS: tuple[str, ...] = get_args(Backend)
_AUTO_ORDER = ("flash_attn", "torch_varlen", "reference")
BACKEND_ENV_VAR = "RAP_ATTENTION_BACKEND"

_FLASH_DTYPES = (torch.float16, torch.bfloat16)


def varlen_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    cu_seqlens: torch.Tensor,
    max_seqlen: int | None = None,
    backend: str = "auto",
) -> torch.Tensor:
    """Attention within each packed segment: q, k, v (T, H, Dh) -> (T, H, Dh).

    `cu_seqlens` (S+1,) integer offsets from 0 to T; `max_seqlen` is the longest segment (computed
    from `cu_seqlens` when None, which costs a device sync on CUDA).
    """
    _check_shapes(q, k, v, cu_seqlens)
    chosen = resolve_backend(backend, q)
    if chosen == "reference":
        return _reference_attention(q, k, v, cu_seqlens)
    if max_seqlen is None:
        max_seqlen = int(torch.diff(cu_seqlens).max()) if cu_seqlens.numel() > 1 else 0
    cu = cu_seqlens.to(device=q.device, dtype=torch.int32)
    q, k, v = q.contiguous(), k.contiguous(), v.contiguous()
    if chosen == "torch_varlen":
        from torch.nn.attention.varlen import varlen_attn

        return varlen_attn(q, k, v, cu, cu, max_seqlen, max_seqlen)
    from flash_attn import flash_attn_varlen_func

    return flash_attn_varlen_func(q, k, v, cu, cu, max_seqlen, max_seqlen, dropout_p=0.0, causal=False)


def resolve_backend(backend: str, q: torch.Tensor) -> str:
    """The concrete backend for `backend` ("auto" or a name in BACKENDS) and tensors like `q`."""
    if backend == "auto":
        backend = os.environ.get(BACKEND_ENV_VAR, "auto") or "auto"
        if backend == "auto":
            return next(name for name in _AUTO_ORDER if unavailable_reason(name, q) is None)
    if backend not in BACKENDS:
        raise ValueError(f"unknown attention backend {backend!r}; choose 'auto' or one of {', '.join(BACKENDS)}")
    reason = unavailable_reason(backend, q)
    if reason is not None:
        raise ValueError(f"attention backend {backend!r} cannot run here: {reason}")
    return backend


def unavailable_reason(backend: str, q: torch.Tensor) -> str | None:
    """Why `backend` cannot run on tensors like `q`, or None when it can."""
    if backend == "reference":
        return None
    if backend == "torch_varlen" and not _installed("torch.nn.attention.varlen"):
        return "this torch has no torch.nn.attention.varlen"
    if backend == "flash_attn" and not _installed("flash_attn"):
        return "the flash_attn package is not installed"
    if q.device.type != "cuda":
        return f"needs a CUDA tensor, got device {q.device}"
    if backend == "torch_varlen" and not torch.backends.cuda.is_flash_attention_available():
        return "torch was built without flash attention"
    if q.dtype not in _FLASH_DTYPES:
        return f"needs float16 or bfloat16, got {q.dtype} (run under autocast)"
    head_dim = q.shape[-1]
    if head_dim % 8 != 0 or head_dim > 256:
        return f"needs a head dim that is a multiple of 8 and at most 256, got {head_dim}"
    return None


@functools.cache
def _installed(module: str) -> bool:
    # Cached: backends are resolved on every attention call.
    return importlib.util.find_spec(module) is not None


def _check_shapes(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, cu_seqlens: torch.Tensor) -> None:
    if q.dim() != 3:
        raise ValueError(f"q must be (T, H, Dh), got shape {tuple(q.shape)}")
    if k.shape != q.shape or v.shape != q.shape:
        raise ValueError(f"q, k, v must have equal shapes, got {tuple(q.shape)}, {tuple(k.shape)}, {tuple(v.shape)}")
    if cu_seqlens.dim() != 1 or cu_seqlens.numel() < 1 or cu_seqlens.dtype.is_floating_point:
        raise ValueError(f"cu_seqlens must be a 1-D integer tensor, got {cu_seqlens.dtype} {tuple(cu_seqlens.shape)}")


def _reference_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, cu_seqlens: torch.Tensor) -> torch.Tensor:
    offsets = cu_seqlens.tolist()
    if offsets[0] != 0 or offsets[-1] != q.shape[0] or any(b < a for a, b in zip(offsets, offsets[1:])):
        raise ValueError(f"cu_seqlens must rise from 0 to T={q.shape[0]}, got {_abbreviate(offsets)}")
    starts_by_length: dict[int, list[int]] = {}
    for start, end in zip(offsets, offsets[1:]):
        if end > start:
            starts_by_length.setdefault(end - start, []).append(start)

    heads, head_dim = q.shape[1:]
    # Segments of equal length run as one batched call: views of similar size are common and the
    # per-call overhead dominates small segments on CPU.
    outputs, positions = [], []
    for length, starts in starts_by_length.items():
        index = (torch.tensor(starts, device=q.device)[:, None] + torch.arange(length, device=q.device)).reshape(-1)

        def segments(x: torch.Tensor) -> torch.Tensor:
            return x.index_select(0, index).view(len(starts), length, heads, head_dim).transpose(1, 2)

        out = F.scaled_dot_product_attention(segments(q), segments(k), segments(v))
        outputs.append(out.transpose(1, 2).reshape(-1, heads, head_dim))
        positions.append(index)
    if not outputs:
        return q.new_empty(q.shape)
    if len(outputs) == 1 and positions[0].numel() == q.shape[0]:
        return outputs[0]  # one group covering every token is already in token order
    return q.new_empty(q.shape).index_copy(0, torch.cat(positions), torch.cat(outputs))


def _abbreviate(values: list[int], keep: int = 6) -> str:
    if len(values) <= 2 * keep:
        return str(values)
    return f"[{', '.join(map(str, values[:keep]))}, ..., {', '.join(map(str, values[-keep:]))}]"
