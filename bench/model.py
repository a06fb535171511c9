"""Benchmark of the RAP flow model: packed tokens against padded batches, and memory per token.

    OMP_NUM_THREADS=1 python bench/model.py --skip-memory   # CPU throughput, about 2 minutes
    OMP_NUM_THREADS=1 python bench/model.py                 # + rap_10 memory runs, about 25 minutes on 1 core
    python bench/model.py --device cuda                     # rap_10 in bf16, realistic sizes, MFU

1. Throughput: forward + backward tokens/s of the packed model (varlen attention over views and
   samples) against the same weights on a padded batch (every view padded to the longest view and
   every sample to the most views; attention masked through SDPA's attn_mask). Samples have
   2-16 views of 200-5,000 tokens; on CPU the token counts are scaled down (--token-scale) and a
   narrow model is used so that the padded run stays within minutes; what was used is printed.
2. Memory: peak memory of one forward + backward of rap_10 at 4k, 8k and 16k tokens, with and
   without activation checkpointing; on CPU as the peak RSS of a fresh subprocess per
   configuration, on CUDA as torch's peak allocation. Fitted bytes/token give the extrapolation
   to 110k tokens (the paper's per-GPU token budget).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rap_model.model import RAPModel, build_model, example_inputs  # noqa: E402

# Dense bf16 tensor-core peak, for model FLOP utilisation.
PEAK_BF16_FLOPS = {"H100": 989e12, "H200": 989e12, "A100": 312e12}


# ---------------------------------------------------------------- inputs

def draw_samples(rng: np.random.Generator, count: int, views: tuple[int, int], tokens: tuple[int, int],
                 token_scale: float) -> list[list[int]]:
    """View sizes per sample: views ~ U{views}, tokens per view ~ U{tokens} times token_scale."""
    low, high = (max(1, round(n * token_scale)) for n in tokens)
    return [rng.integers(low, high + 1, size=rng.integers(views[0], views[1] + 1)).tolist() for _ in range(count)]


def packed_batch(view_sizes: list[list[int]], descriptor_dim: int, device: torch.device, seed: int = 0) -> dict:
    return {name: value.to(device) for name, value in example_inputs(view_sizes, descriptor_dim, seed).items()}


@dataclass
class PaddedBatch:
    """The packed batch scattered into a (samples, max views, max view tokens) grid."""

    inputs: dict
    real_index: torch.Tensor  # grid position of each packed token
    view_mask: torch.Tensor  # (B * Vmax, 1, 1, Nmax) keys that exist
    sample_mask: torch.Tensor  # (B, 1, 1, Vmax * Nmax)
    shape: tuple[int, int, int]

    @classmethod
    def from_packed(cls, batch: dict, view_sizes: list[list[int]]) -> "PaddedBatch":
        device = batch["x_t"].device
        num_samples, max_views = len(view_sizes), max(map(len, view_sizes))
        max_tokens = max(n for sample in view_sizes for n in sample)
        positions = [b * max_views * max_tokens + v * max_tokens + i
                     for b, sample in enumerate(view_sizes) for v, n in enumerate(sample) for i in range(n)]
        real_index = torch.tensor(positions, device=device)
        grid = num_samples * max_views * max_tokens
        valid = torch.zeros(grid, dtype=torch.bool, device=device)
        valid[real_index] = True

        def scatter(values: torch.Tensor) -> torch.Tensor:
            out = values.new_zeros((grid,) + values.shape[1:])
            out[real_index] = values
            return out

        view_mask = valid.view(num_samples * max_views, max_tokens)
        # A view that does not exist has no keys; let it attend to its padding so softmax stays finite.
        view_mask = view_mask | ~view_mask.any(dim=1, keepdim=True)
        token_sample = torch.arange(num_samples, device=device).repeat_interleave(max_views * max_tokens)
        inputs = dict(x_t=scatter(batch["x_t"]), cond=scatter(batch["cond"]), features=scatter(batch["features"]),
                      token_scale=batch["scales"][token_sample], anchor=scatter(batch["anchor"]), t=batch["t"],
                      token_sample=token_sample)
        return cls(inputs, real_index, view_mask[:, None, None, :],
                   valid.view(num_samples, 1, 1, max_views * max_tokens), (num_samples, max_views, max_tokens))

    def attention_functions(self):
        num_samples, max_views, max_tokens = self.shape

        def masked(q, k, v, groups, length, mask):
            def grid(x):
                return x.reshape(groups, length, *x.shape[1:]).transpose(1, 2)
            out = F.scaled_dot_product_attention(grid(q), grid(k), grid(v), attn_mask=mask)
            return out.transpose(1, 2).reshape(q.shape)

        def view_attention(q, k, v):
            return masked(q, k, v, num_samples * max_views, max_tokens, self.view_mask)

        def global_attention(q, k, v):
            return masked(q, k, v, num_samples, max_views * max_tokens, self.sample_mask)

        return view_attention, global_attention

    @property
    def grid_tokens(self) -> int:
        num_samples, max_views, max_tokens = self.shape
        return num_samples * max_views * max_tokens


# ---------------------------------------------------------------- steps

def packed_step(model: RAPModel, batch: dict, target: torch.Tensor) -> None:
    F.mse_loss(model(**batch), target).backward()


def padded_step(model: RAPModel, padded: PaddedBatch, target: torch.Tensor) -> None:
    view_attention, global_attention = padded.attention_functions()
    out = model.forward_tokens(**padded.inputs, view_attention=view_attention, global_attention=global_attention)
    F.mse_loss(out[padded.real_index], target).backward()


def timed(step, repeats: int, device: torch.device) -> float:
    """Median seconds of `step` after one warm-up call."""
    times = []
    for i in range(repeats + 1):
        synchronize(device)
        start = time.perf_counter()
        step()
        synchronize(device)
        if i > 0:
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def forward_matmul_flops(model: RAPModel, view_sizes: list[list[int]]) -> float:
    """Matmul FLOPs of one forward pass (2 per multiply-add); the per-sample timestep MLPs are negligible."""
    c = model.config
    tokens = sum(n for sample in view_sizes for n in sample)
    per_token = (c.dim * model.encoding_manager.input_dim
                 + c.depth * (2 * (3 * c.dim * c.dim + c.dim * c.dim) + 3 * c.dim * c.ff_hidden)
                 + c.dim * c.dim + c.dim * (c.dim // 2) + (c.dim // 2) * 3)
    # q k^T and attention-times-v: 2 * L^2 * dim multiply-adds per segment and branch.
    attention = c.depth * 2 * c.dim * (sum(n * n for sample in view_sizes for n in sample)
                                       + sum(sum(sample) ** 2 for sample in view_sizes))
    return 2.0 * (tokens * per_token + attention)


def peak_flops(device: torch.device) -> float | None:
    if device.type != "cuda":
        return None
    name = torch.cuda.get_device_name(device)
    return next((flops for key, flops in PEAK_BF16_FLOPS.items() if key in name), None)


# ---------------------------------------------------------------- 1. throughput

def throughput(args, device: torch.device) -> None:
    rng = np.random.default_rng(args.seed)
    torch.manual_seed(args.seed)
    overrides = {name: getattr(args, name) for name in ("depth", "dim", "heads") if getattr(args, name) is not None}
    model = build_model(args.model, **overrides).to(device).train()
    token_scale = args.token_scale
    view_sizes = draw_samples(rng, args.samples, (2, 16), (200, 5000), token_scale)
    batch = packed_batch(view_sizes, model.config.descriptor_dim, device, seed=args.seed)
    padded = PaddedBatch.from_packed(batch, view_sizes)
    target = torch.randn(batch["x_t"].shape, device=device)
    tokens = batch["x_t"].shape[0]
    grid = padded.grid_tokens

    c = model.config
    print(f"== packed vs padded, forward + backward, device {device} "
          f"({torch.get_num_threads()} threads)" + (" bf16 autocast" if device.type == "cuda" else " fp32"))
    print(f"model: depth {c.depth}, dim {c.dim}, heads {c.heads} (head dim {c.head_dim}), "
          f"{sum(p.numel() for p in model.parameters()):,} parameters")
    print(f"samples: {len(view_sizes)}, views per sample {[len(s) for s in view_sizes]}, "
          f"tokens per view in [{round(200 * token_scale)}, {round(5000 * token_scale)}] "
          f"(200-5000 x token scale {token_scale})")
    print(f"tokens: {tokens:,} real, {grid:,} in the padded grid {padded.shape}: "
          f"padding fraction {1 - tokens / grid:.1%}")

    packed_s = timed(lambda: (model.zero_grad(set_to_none=True), packed_step(model, batch, target)),
                     args.repeats, device)
    padded_s = timed(lambda: (model.zero_grad(set_to_none=True), padded_step(model, padded, target)),
                     args.repeats, device)
    print(f"packed: {packed_s:.3f} s/step, {tokens / packed_s:,.0f} real tokens/s")
    print(f"padded: {padded_s:.3f} s/step, {tokens / padded_s:,.0f} real tokens/s")
    print(f"packed / padded throughput: {padded_s / packed_s:.2f}x (target >= 1.3x)")
    flops = 3 * forward_matmul_flops(model, view_sizes)
    print(f"model matmul FLOPs per step (fwd + bwd = 3x fwd): {flops:.3e}, packed {flops / packed_s / 1e9:,.1f} GFLOP/s")
    peak = peak_flops(device)
    if peak is not None:
        print(f"model FLOP utilisation (packed): {flops / packed_s / peak:.1%} of {peak / 1e12:.0f} TFLOP/s bf16")


# ---------------------------------------------------------------- 2. memory

def memory_sizes(tokens: int, sample_tokens: int, view_tokens: int) -> list[list[int]]:
    """`tokens` split into samples of `sample_tokens` made of views of `view_tokens`."""
    samples = []
    while tokens > 0:
        size = min(sample_tokens, tokens)
        samples.append([view_tokens] * (size // view_tokens) + ([size % view_tokens] if size % view_tokens else []))
        tokens -= size
    return samples


def memory_probe(args, device: torch.device) -> dict:
    """Peak memory of one forward + backward step (run in a fresh process on CPU)."""
    torch.manual_seed(0)
    model = build_model(args.memory_model).to(device).train()
    model.set_activation_checkpointing(bool(args.probe_checkpointing))
    view_sizes = memory_sizes(args.probe_tokens, args.memory_sample_tokens, args.memory_view_tokens)
    batch = packed_batch(view_sizes, model.config.descriptor_dim, device)
    target = torch.randn(batch["x_t"].shape, device=device)
    # A small warm-up step first: lazily imported code and thread pools are not step memory.
    warm_up = packed_batch([[32, 32]], model.config.descriptor_dim, device)
    packed_step(model, warm_up, torch.zeros_like(warm_up["x_t"]))
    model.zero_grad(set_to_none=True)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        before = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        packed_step(model, batch, target)
        torch.cuda.synchronize(device)
        peak = torch.cuda.max_memory_allocated(device)
    else:
        # Reset the kernel's high-water mark (VmHWM) so that import and model-building peaks do not count.
        Path("/proc/self/clear_refs").write_text("5")
        before = _status_bytes("VmRSS")
        packed_step(model, batch, target)
        peak = _status_bytes("VmHWM")
    return {"tokens": args.probe_tokens, "checkpointing": bool(args.probe_checkpointing),
            "before_bytes": before, "peak_bytes": peak, "samples": len(view_sizes)}


def _status_bytes(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"no {field} in /proc/self/status")


def memory(args, device: torch.device) -> None:
    print(f"\n== peak memory of one forward + backward, {args.memory_model}, device {device}"
          + (" (bf16 autocast, torch peak allocation)" if device.type == "cuda" else
             " (fp32, peak RSS (VmHWM) of a fresh process per configuration)"))
    print(f"layout: samples of {args.memory_sample_tokens} tokens, views of {args.memory_view_tokens} tokens")
    for checkpointing in (False, True):
        results = []
        for tokens in args.memory_tokens:
            if device.type == "cuda":
                probe_args = argparse.Namespace(**{**vars(args), "probe_tokens": tokens,
                                                   "probe_checkpointing": int(checkpointing)})
                result = memory_probe(probe_args, device)
                torch.cuda.empty_cache()
            else:
                command = [sys.executable, __file__, "--device", "cpu", "--probe-tokens", str(tokens),
                           "--probe-checkpointing", str(int(checkpointing)), "--memory-model", args.memory_model,
                           "--memory-sample-tokens", str(args.memory_sample_tokens),
                           "--memory-view-tokens", str(args.memory_view_tokens)]
                # A fixed mmap threshold returns freed tensors to the OS at once, so that RSS follows live
                # memory instead of glibc's retained heap.
                env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536"}
                output = subprocess.run(command, check=True, capture_output=True, text=True, env=env).stdout
                result = json.loads(output.strip().splitlines()[-1])
            step_bytes = result["peak_bytes"] - result["before_bytes"]
            results.append((tokens, result["peak_bytes"], step_bytes))
            print(f"  checkpointing {'on ' if checkpointing else 'off'} {tokens:>6,} tokens: "
                  f"peak {result['peak_bytes'] / 2**30:6.2f} GiB, step {step_bytes / 2**30:6.2f} GiB "
                  f"= {step_bytes / tokens / 2**10:7.1f} KiB/token")
        tokens_arr = np.array([r[0] for r in results], dtype=float)
        slope, intercept = np.polyfit(tokens_arr, np.array([r[1] for r in results], dtype=float), 1)
        print(f"  fit: peak = {intercept / 2**30:.2f} GiB + {slope / 2**10:.1f} KiB/token x tokens; "
              f"at 110,000 tokens: {(intercept + slope * 110_000) / 2**30:.1f} GiB")


# ---------------------------------------------------------------- main

def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="auto", help="cpu, cuda or auto")
    parser.add_argument("--model", default="rap_10", help="named config for the throughput run")
    parser.add_argument("--depth", type=int, help="throughput model override (CPU default 2)")
    parser.add_argument("--dim", type=int, help="throughput model override (CPU default 64)")
    parser.add_argument("--heads", type=int, help="throughput model override (CPU default 1)")
    parser.add_argument("--samples", type=int, help="samples per batch (CPU default 4, CUDA 3)")
    parser.add_argument("--token-scale", type=float, help="scale of the 200-5000 tokens/view (CPU default 0.1, CUDA 1)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-throughput", action="store_true")
    parser.add_argument("--skip-memory", action="store_true")
    parser.add_argument("--memory-model", default="rap_10")
    parser.add_argument("--memory-tokens", type=lambda s: [int(x) for x in s.split(",")], default=[4096, 8192, 16384])
    parser.add_argument("--memory-sample-tokens", type=int, default=2048)
    parser.add_argument("--memory-view-tokens", type=int, default=512)
    parser.add_argument("--probe-tokens", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--probe-checkpointing", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.device == "auto":
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(args.device)
    if args.probe_tokens is not None:
        print(json.dumps(memory_probe(args, device)))
        return
    # CPU defaults keep the padded baseline (whose global attention spans 16 x the longest view)
    # within minutes; CUDA defaults are the real model at real sizes.
    cpu_defaults = dict(depth=2, dim=64, heads=1, samples=4, token_scale=0.1)
    cuda_defaults = dict(depth=None, dim=None, heads=None, samples=3, token_scale=1.0)
    for name, value in (cuda_defaults if device.type == "cuda" else cpu_defaults).items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    if not args.skip_throughput:
        throughput(args, device)
    if not args.skip_memory:
        memory(args, device)


if __name__ == "__main__":
    main()
