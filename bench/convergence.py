"""Convergence on the embedded synthetic data: does the model learn, and when does it pass the
classical baseline?

    OMP_NUM_THREADS=1 python -m bench.convergence                      # tiny, 1500 steps, ~30 min on 1 core
    OMP_NUM_THREADS=1 python -m bench.convergence --steps 3000 --slices 10 --extend   # on to 3000 steps
    python -m bench.convergence --device cuda --model small --steps 20000 --slices 20  # on a GPU (never run: none lent yet)
    python -m bench.convergence --rotation yaw_tilt --max-range 100    # RAP's own rule at the full range

1. Data: the synthetic LiDAR recording (`curate synth`: --train-sequences scenes 00, 02, 03, ... and
   sequence 01, --frames each) curated into scan samples with dense views (`output.store_dense`),
   made once under --work. The synthetic preset validates on sequence 01: those samples are held
   back and never trained on. Scans are cropped to --max-range (deskew.max_range).
2. References, once (cached in --work/references.json by sample keys): the identity (views left in
   place) and FPFH + RANSAC + ICP (`train.baselines`) on the first --val-samples held-back samples.
3. Training: `train.loop.train` of --model (configs/tiny.yaml's loop, data and optimizer settings
   otherwise) for --steps optimizer steps in --slices equal slices, each slice resuming the run's
   checkpoint. After each slice the raw (not EMA) weights register the held-back samples, and
   --fit-samples training samples without augmentation, with the rigidity-forcing sampler, scored as
   `rap-eval --protocol paper` scores them (`train.evaluate`).
4. Output: the learning curve (edge and graph success at 15 deg / 2.5 %, pairwise success of the
   two-view samples by KITTI's criterion, median RE and TE, the first estimate's error) per slice
   beside the references, the seconds per training step, and convergence.png / convergence.json
   under --work (written after every slice; --extend goes on from them).

Measured 2026-12-25 on the 2-core development machine (no GPU) with the defaults: 7 training scenes
of 40 frames (140 samples of 2-8 views of 300 keypoints, MiniSpinNet), 12 held-back samples (167
edges), tiny, 8,000 tokens per step, 0.90 s per step on one core; 1500 steps, then `--steps 3000
--slices 10 --extend`, 45 min of training in all. "first est." is `first_estimate_error` (1: every
point at the centroid; the references' from their poses):

    step                    300   600   900  1200  1500  1800  2100  2400  2700  3000  identity  FPFH+RANSAC
    held back: edge [%]     0.6   1.8   3.6   2.4   0.6   3.0   3.0   4.8   3.6   5.4    11.4      33.5
    held back: first est.  .609  .505  .439  .395  .433  .457  .445  .428  .425  .416    .498      .822
    held back: RE med [deg] 28.6  31.9  28.0  29.0  26.1  28.4  29.1  30.7  29.7  29.8   28.3      10.4
    held back: TE med [m]  12.9  13.6  12.6  12.6  12.7  12.8  12.8  11.7  12.0  12.3     9.7       8.4
    fit (8 train): edge [%] 0.0   1.7   9.2   8.4   5.9   9.2  10.9  10.9  11.8  22.7
    fit: first est.        .431  .237  .132  .080  .097  .086  .060  .071  .068  .057

The model learns, and more slowly on held-back scenes than on its training samples: held-back edge
success rises from 0.6 % to 5.4 % (noisily: 167 edges) and the first estimate's error falls from 0.61
to 0.42, below the identity's 0.50 from step 900 on; on the training samples edge success reaches
22.7 % and the error 0.06. Within 3,000 CPU steps it passes neither the identity's edge success nor FPFH +
RANSAC's (whose failures are gross, hence its first-estimate error of 0.82). From step 1200 the
held-back error stays near 0.42 while the fit's keeps falling: 140 training samples are too few for
this model to generalize further. With the crop the canonical unit is ~60 m (1.5 x the anchor's
farthest keypoint), so the 2.5 % TE threshold (~2 m) is ~0.03 units.

Earlier runs (before the range crop applied to undistorted recordings, i.e. at the full 100 m range,
where the identity scored 25.8 % and FPFH + RANSAC 100 %) showed no held-back trend within 1,500 steps:
`--rotation none`: 0-4.2 %; RAP's rule `--rotation yaw_tilt` (every view turned by a uniform yaw):
0-1.8 % up to step 600 with the median RE between 25 and 146 deg. A sanity check of capacity: tiny
trained on 4 training samples alone (one full batch, AdamW 3e-3, 600 steps) reached a median RE of
6.7 deg against the identity's 13.7, but its TE (10.8 m) stayed above the identity's (6.5 m).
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


def make_data(work: Path, frames: int, train_sequences: int, beta: float, max_range: float) -> Path:
    """The curated set under work/, made once per (frames, sequences, beta, range): sequence 01 held back."""
    sequences = ["01", *(f"{k:02d}" for k in [0, *range(2, train_sequences + 1)])]
    curated = work / f"synthetic_f{frames}_s{train_sequences}_b{beta:g}_r{max_range:g}"
    if (curated / "manifest.parquet").is_file():
        return curated
    recording = work / f"recording_f{frames}_s{train_sequences}"
    if not recording.is_dir():  # written aside and renamed: an interrupted write is not taken for a recording
        partial = recording.with_name(recording.name + ".partial")
        shutil.rmtree(partial, ignore_errors=True)
        curate(["synth", "--out", str(partial), "--frames", str(frames), "--sequences", *sequences, "--seed", "0"])
        partial.rename(recording)
    # An interrupted curation resumes where it stopped (curate skips finished sequences).
    curate(["--dataset", "synthetic", "--root", str(recording), "--out", str(curated), "--kind", "scan",
            "--seed", "0", "--set", "features.voxel_size=0.5", "--set", "keyframes.min_distance=0.5",
            "--set", f"search.beta={beta}", "--set", f"deskew.max_range={max_range}",
            "--set", "output.store_dense=true"])
    return curated


def curate(args: list[str]) -> None:
    subprocess.run([sys.executable, "-m", "curate.cli", *args], check=True, stdout=subprocess.DEVNULL)


def references(work: Path, samples) -> dict[str, dict]:
    """The identity's and FPFH + RANSAC's curve points on `samples`, cached under work/ by sample keys
    (RANSAC takes minutes; the samples and the baseline's settings fix its result)."""
    from train.evaluate import MethodResult, estimate_poses
    from train.protocols import score_sample

    cache = work / "references.json"
    keys = [s.sample.key for s in samples]
    if cache.is_file():
        stored = json.loads(cache.read_text())
        if stored["keys"] == keys and all("first_estimate_error" in m for m in stored["methods"].values()):
            return stored["methods"]
    methods = {}
    for method in ("identity", "fpfh-ransac"):
        poses, seconds = estimate_poses(method, samples)
        scores = [score_sample(s.sample, s.dataset, p, ASSIGN) for s, p in zip(samples, poses)]
        methods[method] = curve_point(MethodResult(method, scores, seconds))
        methods[method]["first_estimate_error"] = pose_estimate_error(samples, poses)
        print(f"{method}: {seconds:.1f} s")
    write_atomic(cache, json.dumps({"keys": keys, "methods": methods}, indent=2) + "\n")
    return methods


def curve_point(result) -> dict:
    edges = np.concatenate([s.edge_success for s in result.scores])
    re = np.concatenate([s.re_deg for s in result.scores])
    te = np.concatenate([s.te for s in result.scores])
    pairs = [s.pairwise_success for s in result.scores if s.pairwise_success is not None]
    return {"edge_success": float(edges.mean()), "graph_success": float(np.mean([s.edge_success.all()
                                                                                   for s in result.scores])),
            "pair_success": float(np.mean(pairs)) if pairs else None, "pairs": len(pairs),
            "re_median_deg": float(np.median(re)), "te_median": float(np.median(te)), "seconds": result.seconds}


def first_estimate_error(model, samples, device, seed: int = 0) -> float:
    """The sampler's first clean estimate from pure noise (t = 1: x1 - v), its mean squared error against
    the registered target x0 divided by mean |x0|^2 per coordinate, over `samples` canonicalized for
    inference. 1 is what predicting every point at the centroid scores (the target is centred), 0 a
    perfect registration in one step: the part of registration the model has learned, read from one
    forward per sample and far less noisy than the success rate of a few hundred edges."""
    import torch

    from rap_model.canonical import pack_samples

    generator = torch.Generator().manual_seed(seed)
    error = target = 0.0
    with torch.no_grad():
        for s in samples:
            batch = pack_samples([registered(s.sample, s.sample.poses)]).to(device)
            x1 = torch.randn(batch.n_tokens, 3, generator=generator).to(device)
            velocity = model(x1, torch.ones(1, device=device), batch.cond, batch.features, batch.scales, batch.anchor,
                             batch.cu_views, batch.cu_samples).float()
            error += float((x1 - velocity - batch.x0).square().sum())
            target += float(batch.x0.square().sum())
    return error / target


def pose_estimate_error(samples, poses) -> float:
    """`first_estimate_error` of the registration by `poses` (N, 4, 4) per sample: the registered target
    those poses give, against the true one, in the same canonical frame."""
    error = target = 0.0
    for s, estimate in zip(samples, poses):
        truth = registered(s.sample, s.sample.poses).x0
        error += float(np.square(registered(s.sample, estimate).x0 - truth).sum())
        target += float(np.square(truth).sum())
    return error / target


def registered(sample, poses):
    """`sample` canonicalized for inference, its target x0 the views registered by `poses` (N, 4, 4)."""
    from rap_model.canonical import canonicalize

    views = sample.views()
    return canonicalize([v.keypoints for v in views], [v.features for v in views], poses)


def row(label: str, p: dict) -> str:
    pair = "-" if p["pair_success"] is None else f"{p['pair_success']:.2%}"
    return (f"{label:>16} {p['edge_success']:>8.2%} {p['graph_success']:>8.2%} {pair:>8} "
            f"{p['re_median_deg']:>10.2f} {p['te_median']:>10.3f}")


def plot(curve: list[dict], losses: dict[int, float], refs: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [p["step"] for p in curve]
    figure, axes = plt.subplots(1, 5, figsize=(22, 4))
    axes[0].plot(sorted(losses), [losses[k] for k in sorted(losses)], color="black")
    axes[0].set_yscale("log")
    axes[0].set_ylabel("training loss (per log window)")
    panels = (("edge_success", "edge success (15 deg / 2.5 %)"), ("re_median_deg", "median RE [deg]"),
              ("te_median", "median TE [m]"), ("first_estimate_error", "first estimate's error / centroid's"))
    for ax, (key, label) in zip(axes[1:], panels):
        ax.plot(steps, [p["held_back"][key] for p in curve], "o-", label="model, held back")
        ax.plot(steps, [p["fit"][key] for p in curve], "s--", alpha=0.7, label="model, training samples")
        if key == "first_estimate_error":
            ax.axhline(1.0, linestyle="-.", color="black", alpha=0.5, label="every point at the centroid")
        for (name, ref), style in zip(refs.items(), ("--", ":")):
            ax.axhline(ref[key], linestyle=style, color="grey" if name == "identity" else "tab:red",
                       label=f"{name}, held back")
        ax.set_ylabel(label)
    for ax in axes:
        ax.set_xlabel("optimizer step")
        ax.grid(True, alpha=0.3)
    axes[1].legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


# The options that make a run what it is: --extend goes on only from a run that had the same ones.
RUN_OPTIONS = ("model", "val_samples", "fit_samples", "frames", "train_sequences", "beta", "max_range", "rotation",
               "max_tokens", "sampling_steps", "set")


def extended_curve(args, parser) -> list[dict]:
    """The curve of --work's last run, checked to be the start of the run --extend asks for."""
    stored = args.work / "convergence.json"
    if not stored.is_file():
        parser.error(f"--extend: {stored} does not exist (no run to go on from)")
    run = json.loads(stored.read_text())
    differ = [name for name in RUN_OPTIONS if run["args"].get(name) != str(getattr(args, name))]
    if differ:
        parser.error(f"--extend: {stored} was made with other --{', --'.join(n.replace('_', '-') for n in differ)}")
    curve = run["curve"]
    slice_steps = round(int(run["args"]["steps"]) / int(run["args"]["slices"]))
    done = curve[-1]["step"]
    if round(len(curve) * args.steps / args.slices) != done or done >= args.steps:
        parser.error(f"--extend: {stored} ends at step {done} with slices of {slice_steps} steps; ask for more "
                     f"--steps in slices of that length (e.g. --steps {2 * done} --slices {2 * done // slice_steps})")
    return curve


def main() -> None:

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="tiny", help="rap_model.model config name (tiny, small, ...)")
    parser.add_argument("--steps", type=int, default=1500, help="optimizer steps in total")
    parser.add_argument("--slices", type=int, default=5, help="evaluations, after equal slices of the steps")
    parser.add_argument("--val-samples", type=int, default=12, help="held-back samples registered per evaluation")
    parser.add_argument("--fit-samples", type=int, default=8,
                        help="training samples registered per evaluation (without augmentation): the fit")
    parser.add_argument("--frames", type=int, default=40, help="frames per synthetic sequence")
    parser.add_argument("--train-sequences", type=int, default=7,
                        help="synthetic sequences trained on (00, 02, 03, ...); 01 is held back")
    parser.add_argument("--beta", type=float, default=0.5, help="search.beta: samples per keyframe")
    parser.add_argument("--max-range", type=float, default=40.0,
                        help="deskew.max_range [m]: the scans' crop (the synthetic LiDAR sees 100 m)")
    parser.add_argument("--rotation", choices=("yaw_tilt", "so3", "none"), default="none",
                        help="the manifest's training rotation (train.augment; the synthetic preset's is yaw_tilt)")
    parser.add_argument("--max-tokens", type=int, default=8000, help="tokens per training batch")
    parser.add_argument("--sampling-steps", type=int, default=10, help="Euler steps of the sampler")
    parser.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu",
                        help="training and registration device (auto: CUDA when present)")
    parser.add_argument("--work", type=Path, default=Path("bench_out/convergence"))
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="more training overrides")
    parser.add_argument("--extend", action="store_true",
                        help="go on from --work's last run (its convergence.json and checkpoint) to --steps, with "
                             "slices as long as that run's: the curve an uninterrupted run would give")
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
    from train.plots import loss_curves
    from train.runlog import read_metrics

    curve = extended_curve(args, parser) if args.extend else []  # checked before any work
    args.work.mkdir(parents=True, exist_ok=True)
    data = make_data(args.work, args.frames, args.train_sequences, args.beta, args.max_range)
    held_back = load_eval_samples([data], "val", args.val_samples)
    fit = load_eval_samples([data], "train", args.fit_samples)
    print(f"held back: {len(held_back)} samples of sequence 01, {sum(s.sample.n_views for s in held_back)} views; "
          f"fit: {len(fit)} training samples; two-view samples scored by KITTI's pairwise criterion")
    refs = references(args.work, held_back)

    run_dir = args.work / f"run_{args.model}"
    if not args.extend:
        shutil.rmtree(run_dir, ignore_errors=True)  # a fresh run: an old one's checkpoints would be resumed
    overrides = [f"data.manifests=[{{path: {data}, rotation: {args.rotation}}}]", f"out_dir={run_dir}", f"model.name={args.model}",
                 "loop.epochs=1000000", "loop.val_every=0", "loop.ckpt_every_steps=0", "loop.log_every=10",
                 "loop.tensorboard=false", "validation.loss_samples=0", "validation.sampling_samples=0",
                 f"data.max_tokens={args.max_tokens}", "optim.milestones_epochs=[]", f"device={args.device}", *args.set]
    sampler = SamplerConfig(steps=args.sampling_steps)
    dist = init_distributed(args.device)
    train_seconds = curve[-1]["train_seconds"] if curve else 0.0
    header = f"{'':>22} {'edge':>8} {'graph':>8} {'pair':>8} {'RE med':>10} {'TE med':>10}"
    for k in range(len(curve) + 1, args.slices + 1):
        step = round(k * args.steps / args.slices)
        config = load_config(Path("configs/tiny.yaml"), [*overrides, f"loop.max_steps={step}"])
        start = time.perf_counter()
        result = train(config, resume="auto")
        train_seconds += time.perf_counter() - start
        export = args.work / f"export_{args.model}"
        export_checkpoint(run_dir, "native", export, ema=False)
        model = load_checkpoint(export).to(dist.device)
        point = {"step": step, "train_seconds": train_seconds, "loss": result.last_loss}
        for name, samples in (("held_back", held_back), ("fit", fit)):
            point[name] = curve_point(evaluate_method("rap", samples, ASSIGN, model=model, sampler=sampler, dist=dist))
            point[name]["first_estimate_error"] = first_estimate_error(model, samples, dist.device)
        curve.append(point)
        print(f"slice {k}/{args.slices}: step {step}, train loss {result.last_loss:.4f}, "
              f"{train_seconds / step:.2f} s per step so far\n{header}")
        for name, ref in refs.items():
            print(row(f"{name}, held back", ref))
        for p in curve:
            print(row(f"step {p['step']}, held back", p["held_back"]))
            print(row(f"step {p['step']}, fit", p["fit"]))
        print("first estimate's error / centroid's (1 = nothing learned): "
              + ", ".join(f"{name} {ref['first_estimate_error']:.3f}" for name, ref in refs.items()) + ", "

              + ", ".join(f"step {p['step']}: held back {p['held_back']['first_estimate_error']:.3f}, "
                          f"fit {p['fit']['first_estimate_error']:.3f}" for p in curve))
        sys.stdout.flush()
        baseline = refs["fpfh-ransac"]["edge_success"]
        passed = next((p["step"] for p in curve if p["held_back"]["edge_success"] > baseline), None)
        # after every slice: a run cut short keeps its curve, and --extend goes on from it
        write_atomic(args.work / "convergence.json", json.dumps(
            {"model": args.model, "data": str(data), "args": {k: str(v) for k, v in vars(args).items()},
             "curve": curve, "references": refs, "passed_baseline_at": passed, "seconds_per_step": train_seconds / step},
            indent=2) + "\n")

    losses = loss_curves(read_metrics(run_dir / "metrics.jsonl"))["train"]
    plot(curve, losses, refs, args.work / "convergence.png")
    first, last = curve[0]["held_back"], curve[-1]["held_back"]
    print(f"\nmodel {args.model}: {train_seconds / args.steps:.2f} s per training step (resumption included); "
          f"held-back edge success {'rose' if last['edge_success'] > first['edge_success'] else 'did not rise'} "
          f"from {first['edge_success']:.2%} (step {curve[0]['step']}) to {last['edge_success']:.2%} "
          f"(step {curve[-1]['step']}), median RE {first['re_median_deg']:.1f} -> {last['re_median_deg']:.1f} deg; "
          + (f"first above FPFH + RANSAC ({baseline:.2%}) at step {passed}" if passed is not None else
             f"not above FPFH + RANSAC ({baseline:.2%}) within {args.steps} steps"))
    print(f"wrote {args.work / 'convergence.png'} and {args.work / 'convergence.json'}")


if __name__ == "__main__":
    main()
