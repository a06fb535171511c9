"""Packed variable-length attention: the reference backend against dense masked attention, the
CUDA backends against the reference, backend selection and input errors."""

import importlib.util
import math

import pytest
import torch

from rap_model.attention import BACKEND_ENV_VAR, resolve_backend, unavailable_reason, varlen_attention

requires_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def packed(lengths: list[int], heads: int = 2, head_dim: int = 8, seed: int = 0, dtype=torch.float32):
    generator = torch.Generator().manual_seed(seed)
    total = sum(lengths)
    q, k, v = (torch.randn(total, heads, head_dim, generator=generator, dtype=dtype) for _ in range(3))
    cu_seqlens = torch.tensor([0] + lengths).cumsum(0).to(torch.int32)
    return q, k, v, cu_seqlens


def dense_masked_attention(q, k, v, cu_seqlens):
    """softmax(q k^T / sqrt(Dh)) v over all tokens, with scores across segments masked out."""
    segment = torch.searchsorted(cu_seqlens[1:].long(), torch.arange(q.shape[0]), right=True)
    scores = torch.einsum("thd,shd->hts", q.double(), k.double()) / math.sqrt(q.shape[-1])
    scores = scores.masked_fill(segment[:, None] != segment[None, :], float("-inf"))
    return torch.einsum("hts,shd->thd", scores.softmax(-1), v.double()).to(q.dtype)


@pytest.mark.parametrize("lengths", [
    [7, 3, 7, 1, 12, 3, 7],  # repeated lengths (grouped calls) mixed with unique ones
    [5, 5, 5, 5],  # one group covering every token
    [40],
    [1, 1, 2],
])
def test_reference_equals_dense_masked_attention(lengths):
    q, k, v, cu = packed(lengths)
    out = varlen_attention(q, k, v, cu, backend="reference")
    torch.testing.assert_close(out, dense_masked_attention(q, k, v, cu), rtol=1e-5, atol=1e-5)


def test_reference_gradients_equal_dense_gradients():
    q, k, v, cu = packed([6, 9, 6, 2], seed=1)
    grads = []
    for attention in (lambda *a: varlen_attention(*a, backend="reference"), dense_masked_attention):
        leaves = [x.clone().requires_grad_() for x in (q, k, v)]
        (attention(*leaves, cu) * torch.linspace(-1, 1, 8)).sum().backward()
        grads.append([leaf.grad for leaf in leaves])
    for ours, dense in zip(*grads):
        torch.testing.assert_close(ours, dense, rtol=1e-5, atol=1e-5)


def test_empty_segments_are_skipped():
    q, k, v, cu = packed([4, 6])
    with_empty = torch.tensor([0, 4, 4, 10], dtype=torch.int32)
    torch.testing.assert_close(varlen_attention(q, k, v, with_empty, backend="reference"),
                               varlen_attention(q, k, v, cu, backend="reference"))


def test_no_cap_on_segment_length():
    q, k, v, cu = packed([5000, 3], heads=1, head_dim=4, seed=2)
    out = varlen_attention(q, k, v, cu, backend="reference")
    torch.testing.assert_close(out[:16], dense_masked_attention(q[:5000], k[:5000], v[:5000], cu[:2])[:16],
                               rtol=1e-5, atol=1e-5)


def test_auto_on_cpu_is_reference_and_env_var_overrides(monkeypatch):
    q = torch.zeros(4, 2, 8)
    monkeypatch.delenv(BACKEND_ENV_VAR, raising=False)
    assert resolve_backend("auto", q) == "reference"
    monkeypatch.setenv(BACKEND_ENV_VAR, "torch_varlen")
    with pytest.raises(ValueError, match="'torch_varlen' cannot run here: .*CUDA"):
        resolve_backend("auto", q)
    assert resolve_backend("reference", q) == "reference"  # an explicit argument wins over the variable
    monkeypatch.setenv(BACKEND_ENV_VAR, "bogus")
    with pytest.raises(ValueError, match="unknown attention backend 'bogus'"):
        resolve_backend("auto", q)


def test_unavailable_reasons_on_cpu():
    q = torch.zeros(4, 2, 8)
    assert unavailable_reason("reference", q) is None
    assert unavailable_reason("torch_varlen", q) is not None
    assert unavailable_reason("flash_attn", q) is not None
    with pytest.raises(ValueError, match="cannot run here"):
        varlen_attention(q, q, q, torch.tensor([0, 4]), backend="flash_attn")


@pytest.mark.parametrize("make, message", [
    (lambda q, cu: (q[:, 0], q[:, 0], q[:, 0], cu), r"q must be \(T, H, Dh\)"),
    (lambda q, cu: (q, q[:-1], q, cu), "equal shapes"),
    (lambda q, cu: (q, q, q, cu.float()), "1-D integer tensor"),
    (lambda q, cu: (q, q, q, torch.tensor([0, 3, 9])), "rise from 0 to T=10"),
    (lambda q, cu: (q, q, q, torch.tensor([0, 6, 4, 10])), "rise from 0 to T=10"),
])
def test_bad_inputs(make, message):
    q, _, _, cu = packed([4, 6])
    with pytest.raises(ValueError, match=message):
        varlen_attention(*make(q, cu), backend="reference")


def _cuda_backend_matches_reference(backend: str):
    lengths = [300, 17, 300, 1, 1024, 65, 4096]
    q, k, v, cu = (x.cuda() for x in packed(lengths, heads=8, head_dim=64, seed=3))
    q, k, v = (x.to(torch.bfloat16).requires_grad_() for x in (q, k, v))
    out = varlen_attention(q, k, v, cu, max(lengths), backend=backend)
    expected = varlen_attention(*(x.detach().float().requires_grad_() for x in (q, k, v)), cu, backend="reference")
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), expected.detach(), rtol=2e-2, atol=2e-2)
    out.float().square().sum().backward()
    assert all(torch.isfinite(x.grad).all() for x in (q, k, v))


@pytest.mark.cuda
@requires_cuda
def test_torch_varlen_matches_reference():
    if unavailable_reason("torch_varlen", torch.zeros(1, 1, 64, device="cuda", dtype=torch.bfloat16)):
        pytest.skip("torch varlen attention is not available on this GPU")
    _cuda_backend_matches_reference("torch_varlen")


@pytest.mark.cuda
@requires_cuda
@pytest.mark.skipif(importlib.util.find_spec("flash_attn") is None, reason="flash_attn is not installed")
def test_flash_attn_matches_reference():
    _cuda_backend_matches_reference("flash_attn")


@pytest.mark.cuda
@requires_cuda
def test_auto_on_cuda_picks_a_kernel_for_bf16_and_reference_for_fp32(monkeypatch):
    monkeypatch.delenv(BACKEND_ENV_VAR, raising=False)
    q = torch.zeros(4, 2, 64, device="cuda")
    assert resolve_backend("auto", q) == "reference"
    if torch.backends.cuda.is_flash_attention_available() or importlib.util.find_spec("flash_attn"):
        assert resolve_backend("auto", q.bfloat16()) in ("flash_attn", "torch_varlen")
