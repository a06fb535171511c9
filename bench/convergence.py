"""Convergence on the embedded synthetic data: does the model learn, and when does it pass the
classical baseline?

    OMP_NUM_THREADS=2 python -m bench.convergence --model small --steps 1200 --slices 6
    OMP_NUM_THREADS=2 python -m bench.convergence --model tiny --steps 300 --slices 6 --val-samples 12

On two CPU cores shared with other jobs (load 6-8), `small` took about 25 s per step (20 steps of
<= 2,000 tokens in 511 s) and `tiny` 2-7 s, so CPU runs there use `tiny` (unloaded: tiny 0.42 s).
Measured (2026-12-24, tiny, 900 steps, 12 held-back samples, 167 edges): the training loss fell from
~1.0 to ~0.15, but held-back edge success stayed at 0-0.6 % (identity 19.2 %, FPFH + RANSAC 88.0 %)
and the median RE rose from 38 to 81 deg after step 300: on 30 training samples the model fits its
training set and does not generalize to sequence 01. It did not pass the baseline.

1. Data: the synthetic LiDAR recording (`curate synth`, sequences 00 and 01) curated into scan
   samples with dense views (`output.store_dense`), made once under --work. The synthetic preset
   validates on sequence 01: those samples are held back and never trained on.
2. References, once: the identity (views left in place) and FPFH + RANSAC + ICP
   (`train.baselines`) on the first --val-samples held-back samples.
3. Training: `train.loop.train` of --model (configs/tiny.yaml's loop, data and optimizer settings
   otherwise) for --steps optimizer steps in --slices equal slices, each slice resuming the run's
   checkpoint. After each slice the raw (not EMA) weights register the same held-back samples with
   the rigidity-forcing sampler, scored as `rap-eval --protocol paper` scores them (`train.evaluate`).
4. Output: the learning curve (edge and graph success at 15 deg / 2.5 %, pairwise success of the
   two-view samples by KITTI's criterion, median RE and TE) per slice beside the references, the
   seconds per training step, and convergence.png / convergence.json under --work.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from rap_model.atomic_io import write_atomic

ASSIGN = {"synthetic": "KITTI"}  # the synthetic recording is KITTI-like LiDAR: its pairs scored by KITTI's criterion


def make_data(work: Path, frames: int) -> Path:
    curated = work / "synthetic"
    if (curated / "manifest.parquet").is_file():
        return curated
    recording = work / "recording"
    steps = [["synth", "--out", str(recording), "--frames", str(frames), "--sequences", "00", "01", "--seed", "0"],
             ["--dataset", "synthetic", "--root", str(recording), "--out", str(curated), "--workers", "1",
              "--kind", "scan", "--seed", "0", "--set", "features.voxel_size=0.5", "--set",
              "keyframes.min_distance=0.5", "--set", "output.store_dense=true"]]
    for args in steps:
        subprocess.run([sys.executable, "-m", "curate.cli", *args], check=True, stdout=subprocess.DEVNULL)
    return curated


def curve_point(result) -> dict:
    edges = np.concatenate([s.edge_success for s in result.scores])
    re = np.concatenate([s.re_deg for s in result.scores])
    te = np.concatenate([s.te for s in result.scores])
    pairs = [s.pairwise_success for s in result.scores if s.pairwise_success is not None]
    return {"edge_success": float(edges.mean()), "graph_success": float(np.mean([s.edge_success.all()
                                                                                   for s in result.scores])),
            "pair_success": float(np.mean(pairs)) if pairs else None, "pairs": len(pairs),
            "re_median_deg": float(np.median(re)), "te_median": float(np.median(te)), "seconds": result.seconds}


def row(label: str, p: dict) -> str:
    pair = "-" if p["pair_success"] is None else f"{p['pair_success']:.2%}"
    return (f"{label:>16} {p['edge_success']:>8.2%} {p['graph_success']:>8.2%} {pair:>8} "
            f"{p['re_median_deg']:>10.2f} {p['te_median']:>10.3f}")


def plot(curve: list[dict], references: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [p["step"] for p in curve]
    figure, axes = plt.subplots(1, 3, figsize=(14, 4))
    panels = (("edge_success", "edge success (15 deg / 2.5 %)"), ("re_median_deg", "median RE [deg]"),
              ("te_median", "median TE [m]"))
    for ax, (key, label) in zip(axes, panels):
        ax.plot(steps, [p[key] for p in curve], "o-", label="model")
        for (name, ref), style in zip(references.items(), ("--", ":")):
            ax.axhline(ref[key], linestyle=style, color="grey" if name == "identity" else "tab:red", label=name)
        ax.set_xlabel("optimizer step")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].plot(steps, [p["graph_success"] for p in curve], "s-", label="model, graph success")
    axes[0].legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="small", help="rap_model.model config name (small, tiny, ...)")
    parser.add_argument("--steps", type=int, default=1200, help="optimizer steps in total")
    parser.add_argument("--slices", type=int, default=6, help="evaluations, after equal slices of the steps")
    parser.add_argument("--val-samples", type=int, default=16, help="held-back samples registered per evaluation")
    parser.add_argument("--frames", type=int, default=60, help="frames per synthetic sequence")
    parser.add_argument("--max-tokens", type=int, default=2000, help="tokens per training batch")
    parser.add_argument("--sampling-steps", type=int, default=10, help="Euler steps of the sampler")
    parser.add_argument("--work", type=Path, default=Path("bench_out/convergence"))
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="more training overrides")
    args = parser.parse_args()
    if args.steps < args.slices or args.slices < 1:
        parser.error("--steps must be at least --slices >= 1")

    from rap_model.checkpoint import load_checkpoint
    from rap_model.sampling import SamplerConfig
    from train.cli import export_checkpoint
    from train.config import load_config
    from train.distributed import init_distributed
    from train.evaluate import evaluate_method, load_eval_samples
    from train.loop import train

    args.work.mkdir(parents=True, exist_ok=True)
    data = make_data(args.work, args.frames)
    samples = load_eval_samples([data], "val", args.val_samples)
    print(f"held back: {len(samples)} samples of sequence 01, {sum(s.sample.n_views for s in samples)} views; "
          f"two-view samples scored by KITTI's pairwise criterion")
    references = {}
    for method in ("identity", "fpfh-ransac"):
        references[method] = curve_point(evaluate_method(method, samples, ASSIGN))
        print(f"{method}: {references[method]['seconds']:.1f} s")

    run_dir = args.work / f"run_{args.model}"
    shutil.rmtree(run_dir, ignore_errors=True)  # a fresh run: an old one's checkpoints would be resumed
    overrides = [f"data.manifests=[{{path: {data}}}]", f"out_dir={run_dir}", f"model.name={args.model}",
                 "loop.epochs=1000000", "loop.val_every=0", "loop.ckpt_every_steps=0", "loop.log_every=10",
                 "loop.tensorboard=false", "validation.loss_samples=0", "validation.sampling_samples=0",
                 f"data.max_tokens={args.max_tokens}", "optim.milestones_epochs=[]", *args.set]
    sampler = SamplerConfig(steps=args.sampling_steps)
    dist = init_distributed("cpu")
    curve, train_seconds = [], 0.0
    header = f"{'':>16} {'edge':>8} {'graph':>8} {'pair':>8} {'RE med':>10} {'TE med':>10}"
    for k in range(1, args.slices + 1):
        step = round(k * args.steps / args.slices)
        config = load_config(Path("configs/tiny.yaml"), [*overrides, f"loop.max_steps={step}"])
        start = time.perf_counter()
        result = train(config, resume="auto")
        train_seconds += time.perf_counter() - start
        export = args.work / f"export_{args.model}"
        export_checkpoint(run_dir, "native", export, ema=False)
        model = load_checkpoint(export)
        point = curve_point(evaluate_method("rap", samples, ASSIGN, model=model, sampler=sampler, dist=dist))
        point.update(step=step, train_seconds=train_seconds, loss=result.last_loss)
        curve.append(point)
        print(f"slice {k}/{args.slices}: step {step}, train loss {result.last_loss:.4f}, "
              f"{train_seconds / step:.2f} s per step so far\n{header}")
        for name, ref in references.items():
            print(row(name, ref))
        for p in curve:
            print(row(f"step {p['step']}", p))
        sys.stdout.flush()

    plot(curve, references, args.work / "convergence.png")
    passed = next((p["step"] for p in curve if p["edge_success"] > references["fpfh-ransac"]["edge_success"]), None)
    rising = curve[-1]["edge_success"] > curve[0]["edge_success"]
    write_atomic(args.work / "convergence.json", json.dumps(
        {"model": args.model, "curve": curve, "references": references, "passed_baseline_at": passed,
         "seconds_per_step": train_seconds / args.steps}, indent=2) + "\n")
    print(f"\nmodel {args.model}: {train_seconds / args.steps:.2f} s per training step (resumption included); "
          f"edge success {'rose' if rising else 'did not rise'} from {curve[0]['edge_success']:.2%} "
          f"(step {curve[0]['step']}) to {curve[-1]['edge_success']:.2%} (step {curve[-1]['step']}); "
          + (f"first above FPFH + RANSAC ({references['fpfh-ransac']['edge_success']:.2%}) at step {passed}"
             if passed is not None else
             f"not above FPFH + RANSAC ({references['fpfh-ransac']['edge_success']:.2%}) within {args.steps} steps"))
    print(f"wrote {args.work / 'convergence.png'} and {args.work / 'convergence.json'}")


if __name__ == "__main__":
    main()
