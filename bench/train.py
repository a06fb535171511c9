"""Training-side benchmark: token planner packing, loader throughput, optimizer overhead.

    OMP_NUM_THREADS=1 python -m bench.train                  # all three, about 20 minutes on one CPU core
    OMP_NUM_THREADS=1 python -m bench.train --skip-optimizer # planner, loader and trainer overhead
    OMP_NUM_THREADS=1 python -m bench.train --only-overhead  # trainer overhead alone, a few minutes

1. Planner: fill (tokens per batch / max_tokens) and rank imbalance (max / mean estimated cost per
   step) on a paper-like distribution (2-16 views of 200-5,000 tokens) at 110k tokens per GPU, for 1,
   8 and 32 ranks; planning time, also for 140k samples at 32 ranks. Targets at 32 ranks: fill >= 95 %,
   mean imbalance <= 1.10.
2. Loader: tokens/s of the real data path in one process (= one DataLoader worker): SampleReader
   positioned reads, decoding, canonicalization with augmentation, packing, on an archive of
   realistic-size samples written with the curation's shard and manifest writers (random content,
   MiniSpinNet-sized 32-d descriptors). The archive was just written, so it is in the page cache: this
   is the CPU cost, not the disk's. Against one GPU's consumption at 110k tokens per step, with the
   paper's pace (about 120k iterations in 3 days: 2.16 s per step). Target >= 3x per worker.
3. Optimizer on CPU, rap_10: the Muon + AdamW step against an AdamW-only step over all parameters;
   the extra time against an estimated training step at 110k tokens. The step is estimated from
   measured forward + backward times at small sizes, fitted (least squares) as a * tokens + b * pairs
   (attention pairs = sum over views of K_i^2 plus sum over samples of K^2; layouts: tiny segments,
   one 1,024-token view, two such views), evaluated at the mean tokens and pairs of the planner's
   110k batches; and, conservatively, with attention as fast per FLOP as the linear layers.
   The Muon step is timed on one transformer layer (a depth-1 rap_10, whose 12 matrices are those
   of every layer) and multiplied by the depth: rap_10's layers are identical, and a full CPU Muon
   step takes a quarter of an hour. torch's Muon runs Newton-Schulz in bf16,
   which CPUs without bf16 instructions emulate slowly; the FLOP ratio is printed alongside.
4. Trainer overhead: tokens/s of `Trainer.train_step` (its reductions, per-step generator, loss
   scaling, gradient clipping, lr schedule, EMA when configured, counters) against a bare loop of
   forward + backward + optimizer step + zero_grad over the very same model, optimizers and batch
   (one planner batch of a small archive, loaded once: the loader is section 2's business). The two
   are timed alternately, --overhead-repeats times each, and compared by their medians, so that
   load from other processes hits both alike. Target: the trainer within 10 % of the bare loop.

(Over 350 lines: the four sections share the archive writer, the batch builder and the timers.)
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from curate.archive import SampleReader, ShardWriter, decode_sample, encode_sample, sample_row, write_manifest
from rap_model.canonical import PackedBatch, canonicalize, pack_samples
from rap_model.flow import build_time_sampler, flow_matching_step
from rap_model.geometry import uniform_rotation
from rap_model.model import build_model, example_inputs
from train.data import ManifestDataset, PlanBatchSampler, SampleIndex, build_loader
from train.optim import build_optimizer
from train.planner import PlannerConfig, TokenBudgetPlanner

MAX_TOKENS = 110_000
STEP_SECONDS = 3 * 24 * 3600 / 120_000  # the paper: about 120k iterations in three days
VIEWS = (2, 16)
VIEW_TOKENS = (200, 5000)


def paper_like_views(rng: np.random.Generator, count: int, views: tuple[int, int] = VIEWS,
                     view_tokens: tuple[int, int] = VIEW_TOKENS) -> list[np.ndarray]:
    return [rng.integers(view_tokens[0], view_tokens[1] + 1, rng.integers(views[0], views[1] + 1)) for _ in range(count)]


def planner_arrays(views: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (np.array([v.sum() for v in views]), np.array([(v.astype(np.int64) ** 2).sum() for v in views]),
            np.array([len(v) for v in views]))


# ---------------------------------------------------------------- 1. planner

def bench_planner(samples: int, seed: int) -> dict:
    print(f"\n1. planner: {samples} samples, {VIEWS[0]}-{VIEWS[1]} views of {VIEW_TOKENS[0]}-{VIEW_TOKENS[1]} tokens, "
          f"max_tokens {MAX_TOKENS:,}")
    tokens, sum_sq, n_views = planner_arrays(paper_like_views(np.random.default_rng(seed), samples))
    print(f"{'ranks':>6} {'steps':>6} {'fill':>7} {'min fill':>9} {'imbalance':>10} {'p95':>6} {'max':>6} "
          f"{'dropped':>8} {'seconds':>8}")
    results = {}
    for world_size in (1, 8, 32):
        planner = TokenBudgetPlanner(tokens, sum_sq, n_views, world_size=world_size, seed=seed)
        start = time.perf_counter()
        plan = planner.plan(0)
        seconds = time.perf_counter() - start
        s = plan.stats
        print(f"{world_size:6d} {s.steps:6d} {s.mean_fill:7.2%} {s.min_fill:9.2%} {s.mean_imbalance:10.4f} "
              f"{np.percentile(plan.imbalance, 95):6.3f} {s.max_imbalance:6.3f} {s.dropped_tail:8d} {seconds:8.2f}")
        results[world_size] = plan
    big = planner_arrays(paper_like_views(np.random.default_rng(seed + 1), 140_000))
    start = time.perf_counter()
    TokenBudgetPlanner(*big, world_size=32, seed=seed).plan(0)
    print(f"planning 140,000 samples for 32 ranks: {time.perf_counter() - start:.2f} s")
    plan = results[32]
    pairs = sum_sq + tokens**2  # per sample: view attention plus global attention
    batch_pairs = np.mean([pairs[[item.sample for item in batch]].sum() for rank in plan.batches for batch in rank])
    return {"fill": plan.stats.mean_fill, "imbalance": plan.stats.mean_imbalance,
            "batch_tokens": float(plan.tokens.mean()), "batch_pairs": float(batch_pairs)}


# ---------------------------------------------------------------- 2. loader

def write_realistic_archive(out: Path, count: int, seed: int, descriptor_dim: int = 32,
                            view_tokens: tuple[int, int] = VIEW_TOKENS) -> Path:
    rng = np.random.default_rng(seed)
    with ShardWriter(out, "bench-00-scan", 16, 2 * 10**9) as writer:
        for i, sizes in enumerate(paper_like_views(rng, count, view_tokens=view_tokens)):
            poses = np.tile(np.eye(4), (len(sizes), 1, 1))
            for pose in poses:
                pose[:3, :3] = uniform_rotation(rng)
                pose[:3, 3] = rng.normal(scale=20.0, size=3)
            total = int(sizes.sum())
            key = f"bench_00_scan_{i:06d}"
            overlap = np.full((len(sizes), len(sizes)), 0.3)
            meta = {"descriptor": {"name": "minispinnet", "dim": descriptor_dim}, "overlap": overlap}
            members = encode_sample(key, meta, poses=poses, view_sizes=sizes,
                                    keypoints=rng.normal(scale=30.0, size=(total, 3)).astype(np.float32),
                                    features=rng.random((total, descriptor_dim), dtype=np.float32))
            writer.write(key, members, sample_row(
                split="train", dataset="bench", sequence="00", kind="scan", view_sizes=sizes, overlap=overlap,
                descriptor="minispinnet", descriptor_dim=descriptor_dim, sum_sq_view_tokens=int((sizes**2).sum())))
    return write_manifest(out, writer.records, {"config": {}, "seed": seed, "version": "bench"})


def stage_times(index: SampleIndex, manifest: Path) -> dict[str, float]:
    """Seconds per stage over all samples, the way the dataset runs them (fresh reader: checksums included)."""
    seconds = {"read (incl. sha256)": 0.0, "decode": 0.0, "canonicalize": 0.0, "pack": 0.0}
    canonical = []
    with SampleReader(manifest) as reader:
        for i, key in enumerate(index.keys):
            t0 = time.perf_counter()
            members = reader.read_members(key, dense=False)
            t1 = time.perf_counter()
            sample = decode_sample({"__key__": key, **members})
            t2 = time.perf_counter()
            views = sample.views()
            canonical.append(canonicalize([v.keypoints for v in views], [v.features for v in views], sample.poses,
                                          train=True, rng=np.random.default_rng(i)))
            t3 = time.perf_counter()
            seconds["read (incl. sha256)"] += t1 - t0
            seconds["decode"] += t2 - t1
            seconds["canonicalize"] += t3 - t2
    t0 = time.perf_counter()
    for start in range(0, len(canonical), 4):
        pack_samples(canonical[start:start + 4])
    seconds["pack"] = time.perf_counter() - t0
    return seconds


def loader_pass(dataset: ManifestDataset, plan, workers: int, loader=None, sampler=None) -> tuple[float, int]:
    if loader is None:
        sampler = PlanBatchSampler(0)
        loader = build_loader(dataset, sampler, workers=workers)
    sampler.set_plan(plan)
    start = time.perf_counter()
    tokens = sum(batch.batch.n_tokens for batch in loader)
    return time.perf_counter() - start, tokens


def bench_loader(out: Path, samples: int, seed: int) -> dict:
    print(f"\n2. loader: {samples} realistic samples (2-16 views of 200-5,000 tokens, 32-d features) in {out}")
    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    manifest = write_realistic_archive(out, samples, seed)
    size = sum(p.stat().st_size for p in out.rglob("*.tar"))
    print(f"wrote {size / 1e6:.0f} MB in {time.perf_counter() - start:.1f} s")
    index = SampleIndex.from_manifests([manifest])
    total_tokens = int(index.tokens.sum())
    planner = TokenBudgetPlanner(index.tokens, index.sum_sq_view_tokens, index.n_views, world_size=1,
                                 config=PlannerConfig(max_tokens=MAX_TOKENS), seed=seed)

    seconds = stage_times(index, manifest)
    print("stage seconds over all samples: " + ", ".join(f"{k} {v:.2f}" for k, v in seconds.items()))
    dataset = ManifestDataset(index, seed=seed)
    cold, tokens = loader_pass(dataset, planner.plan(0), workers=0)
    warm, _ = loader_pass(dataset, planner.plan(1), workers=0)
    sampler = PlanBatchSampler(0)
    loader = build_loader(ManifestDataset(index, seed=seed), sampler, workers=2)
    first, _ = loader_pass(None, planner.plan(2), 2, loader, sampler)
    second, _ = loader_pass(None, planner.plan(3), 2, loader, sampler)
    need = MAX_TOKENS / STEP_SECONDS
    print(f"one GPU consumes {MAX_TOKENS:,} tokens per {STEP_SECONDS:.2f} s step = {need:,.0f} tokens/s")
    rows = [("1 worker, first epoch (shard sha256 included)", tokens / cold),
            ("1 worker, later epoch", tokens / warm),
            ("2 workers, first epoch (start-up, sha256)", tokens / first),
            ("2 workers, later epoch (2 shared cores)", tokens / second)]
    for label, rate in rows:
        print(f"  {label:48s} {rate:12,.0f} tokens/s  {rate / need:6.1f}x one GPU")
    del loader
    shutil.rmtree(out, ignore_errors=True)
    assert tokens == total_tokens
    return {"per_worker": tokens / warm, "per_worker_cold": tokens / cold, "need": need}


# ---------------------------------------------------------------- 3. optimizer

def random_batch(view_sizes: list[list[int]], descriptor_dim: int, seed: int = 0) -> PackedBatch:
    inputs = example_inputs(view_sizes, descriptor_dim, seed)
    return PackedBatch(
        cond=inputs["cond"], features=inputs["features"], x0=inputs["x_t"] * 0.3, scales=inputs["scales"],
        anchor=inputs["anchor"], cu_views=inputs["cu_views"], cu_samples=inputs["cu_samples"],
        cu_sample_views=torch.tensor([0] + [len(s) for s in view_sizes]).cumsum(0),
    )


def attention_pairs(view_sizes: list[list[int]]) -> int:
    return sum(sum(n * n for n in sample) + sum(sample) ** 2 for sample in view_sizes)


def forward_backward_seconds(model, view_sizes: list[list[int]]) -> float:
    batch = random_batch(view_sizes, model.config.descriptor_dim)
    sampler = build_time_sampler("u_shaped")
    start = time.perf_counter()
    flow_matching_step(model, batch, sampler, torch.Generator().manual_seed(0)).loss.backward()
    seconds = time.perf_counter() - start
    model.zero_grad(set_to_none=True)
    return seconds


def timed(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def newton_schulz_flops(shape: torch.Size, steps: int) -> float:
    m, n = sorted(shape)
    return steps * (4 * m * m * n + 2 * m**3)


def bench_optimizer(batch_tokens: float, batch_pairs: float) -> dict:
    print("\n3. optimizer step on CPU, rap_10")
    torch.manual_seed(0)
    model = build_model("rap_10")
    depth = model.config.depth
    for p in model.parameters():
        p.grad = torch.randn_like(p) * 1e-3

    adamw_all = torch.optim.AdamW(model.parameters(), lr=2e-4)
    adamw_all.step()  # creates the state
    t_adamw_all = timed(adamw_all.step, 3)
    del adamw_all
    optimizers = build_optimizer(model)
    optimizers.adamw.step()
    t_adamw_rest = timed(optimizers.adamw.step, 3)

    layer = build_model("rap_10", depth=1)
    for p in layer.parameters():
        p.grad = torch.randn_like(p) * 1e-3
    layer_muon = build_optimizer(layer).muon
    t_muon_layer = timed(layer_muon.step, 1)
    muon_matrices = [p for group in layer_muon.param_groups for p in group["params"]]
    ns_flops = depth * sum(newton_schulz_flops(p.shape, 5) for p in muon_matrices)

    t_muon_total = depth * t_muon_layer + t_adamw_rest
    added = t_muon_total - t_adamw_all
    print(f"AdamW over all {sum(p.numel() for p in model.parameters()):,} parameters: {t_adamw_all:.2f} s")
    print(f"Muon + AdamW: Muon {depth} x {t_muon_layer:.1f} s per layer "
          f"({ns_flops / depth / t_muon_layer / 1e9:.2f} GFLOP/s in bf16 Newton-Schulz) + AdamW rest "
          f"{t_adamw_rest:.2f} s = {t_muon_total:.1f} s; Muon adds {added:.1f} s")

    # Forward + backward of the full model at small sizes: a * tokens + b * pairs.
    for p in model.parameters():
        p.grad = None
    del optimizers
    layouts = {"tiny segments": [[16, 16]] * 32, "one 1,024-token view": [[1024]],
               "check: 2 views of 1,024": [[1024, 1024]]}
    forward_backward_seconds(model, [[64, 64]] * 2)  # warm-up
    measured = {name: (sum(map(sum, v)), attention_pairs(v), forward_backward_seconds(model, v))
                for name, v in layouts.items()}
    rows = np.array([[t, p] for t, p, _ in measured.values()], dtype=np.float64)
    (a, b), *_ = np.linalg.lstsq(rows, np.array([s for _, _, s in measured.values()]), rcond=None)
    for name, (tokens, pairs, seconds) in measured.items():
        print(f"  forward+backward {name:24s} {tokens:5d} tokens {pairs:>11,} pairs {seconds:7.2f} s "
              f"(fit {a * tokens + b * pairs:7.2f} s)")
    n_params = sum(p.numel() for p in model.parameters())
    flops_per_token, flops_per_pair = 6 * n_params, 12 * model.config.dim * depth  # forward + backward
    step = a * batch_tokens + b * batch_pairs
    # Conservative: attention as fast per FLOP as the linear layers (CPU attention is slower, which
    # makes the real step longer and Muon's share smaller).
    step_floor = a * (batch_tokens + batch_pairs * flops_per_pair / flops_per_token)
    print(f"estimated CPU training step at the planner's mean 110k batch ({batch_tokens:,.0f} tokens, "
          f"{batch_pairs:.3g} pairs): fitted {a * batch_tokens:,.0f} s linear + {b * batch_pairs:,.0f} s attention "
          f"= {step:,.0f} s; with attention at the linear layers' FLOP rate {step_floor:,.0f} s")
    step_flops = flops_per_token * batch_tokens + flops_per_pair * batch_pairs
    print(f"Muon adds {added / step:.2%} of a training step on this CPU ({added / step_floor:.2%} against the "
          f"conservative step); in FLOPs, Newton-Schulz {ns_flops / 1e12:.2f} TFLOP against "
          f"{step_flops / 1e12:.0f} TFLOP per step = {ns_flops / step_flops:.2%}")
    return {"added_fraction": added / step, "added_fraction_conservative": added / step_floor,
            "flop_fraction": ns_flops / step_flops}


# ---------------------------------------------------------------- 4. trainer overhead

def bench_trainer_overhead(out: Path, model_name: str, max_tokens: int, repeats: int, seed: int) -> dict:
    from train.config import load_config
    from train.distributed import StopSignals, init_distributed
    from train.trainer import Trainer

    print(f"\n4. trainer overhead: model {model_name}, one batch of <= {max_tokens:,} tokens, {repeats} steps each")
    shutil.rmtree(out, ignore_errors=True)
    manifest = write_realistic_archive(out / "data", 24, seed, descriptor_dim=33, view_tokens=(100, 400))
    config = load_config(None, [f"data.manifests=[{{path: {manifest.parent}}}]", f"out_dir={out / 'run'}",
                                f"model.name={model_name}", f"data.max_tokens={max_tokens}", "data.loader_workers=0",
                                "loop.tensorboard=false", "loop.progress=false", "device=cpu", f"seed={seed}"])
    dist = init_distributed("cpu")
    with StopSignals(config.loop.preempt_exit_timeout_s) as stop:
        trainer = Trainer(config, dist, stop)
        plan = trainer.start_epoch()
        micro_batches = next(iter(trainer.batches()))
        batch = micro_batches[0].batch
        model, optimizers, sampler = trainer.model, trainer.optimizers, trainer.time_sampler

        def bare() -> None:
            out = flow_matching_step(model, batch, sampler, torch.Generator().manual_seed(0), config.flow.weighting)
            out.loss.backward()
            optimizers.step()
            optimizers.zero_grad(set_to_none=True)

        def managed() -> None:
            trainer.train_step(micro_batches, plan)

        bare(), managed()  # warm-up: optimizer states, allocator
        times: dict[str, list[float]] = {"bare loop": [], "Trainer.train_step": []}
        for _ in range(repeats):
            for name, fn in (("bare loop", bare), ("Trainer.train_step", managed)):
                start = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - start)
    dist.close()
    shutil.rmtree(out, ignore_errors=True)
    rates = {name: batch.n_tokens / statistics.median(t) for name, t in times.items()}
    for name, t in times.items():
        print(f"  {name:20s} median {statistics.median(t):.3f} s (min {min(t):.3f}, max {max(t):.3f}) "
              f"= {rates[name]:,.0f} tokens/s")
    ratio = rates["Trainer.train_step"] / rates["bare loop"]
    # The fastest step of each is the one least disturbed by other processes on a shared machine.
    best = min(times["bare loop"]) / min(times["Trainer.train_step"])
    print(f"  {batch.n_tokens} tokens in {batch.n_samples} samples; EMA {config.optim.ema_decay}; "
          f"trainer / bare loop = {ratio:.3f} by medians, {best:.3f} by fastest steps")
    return {"ratio": ratio, "ratio_fastest": best}


# ---------------------------------------------------------------- main

def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=20_000, help="planner samples")
    parser.add_argument("--loader-samples", type=int, default=48, help="realistic samples written for the loader")
    parser.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "rap-bench-train")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-optimizer", action="store_true")
    parser.add_argument("--only-overhead", action="store_true", help="run section 4 alone")
    parser.add_argument("--overhead-model", default="small", help="model of section 4")
    parser.add_argument("--overhead-tokens", type=int, default=4000, help="max tokens of section 4's batch")
    parser.add_argument("--overhead-repeats", type=int, default=15)
    args = parser.parse_args()
    torch.set_num_threads(1)

    overhead = bench_trainer_overhead(args.out / "overhead", args.overhead_model, args.overhead_tokens,
                                      args.overhead_repeats, args.seed)
    if args.only_overhead:
        print(f"\nsummary: trainer at {overhead['ratio']:.1%} of the bare loop's tokens/s by medians, "
              f"{overhead['ratio_fastest']:.1%} by fastest steps (>= 90 %)")
        return
    planner = bench_planner(args.samples, args.seed)
    loader = bench_loader(args.out, args.loader_samples, args.seed)
    optimizer = None if args.skip_optimizer else bench_optimizer(planner["batch_tokens"], planner["batch_pairs"])

    print("\nsummary (targets):")
    print(f"  trainer at {overhead['ratio']:.1%} of the bare loop's tokens/s by medians, "
          f"{overhead['ratio_fastest']:.1%} by fastest steps (>= 90 %)")
    print(f"  planner at 32 ranks: fill {planner['fill']:.2%} (>= 95 %), imbalance {planner['imbalance']:.3f} (<= 1.10)")
    print(f"  loader per worker: {loader['per_worker'] / loader['need']:.1f}x one GPU's consumption (>= 3x)")
    if optimizer is not None:
        print(f"  Muon adds {optimizer['added_fraction']:.2%} of a 110k-token step on CPU, "
              f"{optimizer['added_fraction_conservative']:.2%} against the conservative step (<= 15 %); "
              f"{optimizer['flop_fraction']:.2%} in FLOPs")


if __name__ == "__main__":
    main()
