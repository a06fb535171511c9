"""Benchmark of the local descriptors on a real KITTI scan: descriptors/s, peak memory, profile.

    python bench/descriptors.py                  # MiniSpinNet on CPU (and CUDA when present) vs FPFH
    python bench/descriptors.py --threads 1      # single-threaded torch
    python bench/descriptors.py --keypoints 500 --repeats 1
    python bench/descriptors.py --fpfh-baseline /work/main   # FPFH of another source tree, same run
    python bench/descriptors.py --chunk-sizes 16 32 64 128 --thread-counts 1 2  # MiniSpinNet batch x threads
    python bench/descriptors.py --code /work/main --threads 1 --rounds 4  # MiniSpinNet of another tree, same run

The scan (KITTI 00 frame 0, ~124k points) is downsampled as curation does (voxel v_d = 0.25 m,
statistical outlier removal) and described at --keypoints farthest-point keypoints on a patch
radius of 20 v_d. Each configuration runs in a fresh subprocess, so its peak RSS is its own; the
time is the best of --repeats runs after one warm-up. A profiled run of MiniSpinNet on CPU then
splits its time into its stages (record_function labels inside the descriptor). With CUDA present,
MiniSpinNet on CUDA is a row of the table and --device cuda sweeps its batch sizes.

On a shared machine wall-clock rates move with the other jobs' load; comparisons therefore alternate
the configurations in rounds and also report descriptors per CPU-second (process CPU time, all threads).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
# A worker may measure another source tree's descriptors (--fpfh-baseline): its packages come first.
sys.path.insert(0, os.environ.get("RAP_BENCH_CODE", str(REPO)))

from rap_model.features import KeypointConfig, build_descriptor  # noqa: E402
from rap_model.features.keypoints import farthest_point_sampling, remove_outliers, voxel_downsample  # noqa: E402

TARGET_RATE, TARGET_PEAK_MB = 600, 2048  # MiniSpinNet on CPU, 2 cores (issue 14; peak RSS from issue 11)

STAGES = (
    "minispinnet.ball_query",
    "minispinnet.patches",
    "minispinnet.voxelize",
    "minispinnet.point_mlp",
    "minispinnet.cylindrical_convs",
    "minispinnet.attention_pool",
)


def shared_dir() -> Path:
    return Path(os.environ.get("RAP_SHARED", REPO.parent / "shared"))


def load_view(keypoints: int) -> tuple[np.ndarray, np.ndarray, int, float]:
    data = Path(os.environ.get("RAP_TEST_DATA", shared_dir() / "data"))
    scan = data / "kitti" / "dataset" / "sequences" / "00" / "velodyne" / "000000.bin"
    if not scan.is_file():
        raise SystemExit(f"KITTI scan not found at {scan} (set RAP_TEST_DATA or RAP_SHARED)")
    raw = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)[:, :3]
    cfg = KeypointConfig(voxel_size=0.25)
    down = remove_outliers(voxel_downsample(raw, cfg.voxel_size), cfg.outlier_neighbors, cfg.outlier_std_ratio)
    return down, down[farthest_point_sampling(down, keypoints)], len(raw), cfg.patch_radius


def make_descriptor(name: str, device: str, chunk_size: int | None = None):
    if name == "fpfh":
        return build_descriptor("fpfh")
    weights = shared_dir() / "weights" / "buffer_kitti_desc.pth"
    if not weights.is_file():
        raise SystemExit(f"MiniSpinNet weights not found at {weights} (set RAP_SHARED)")
    options = {} if chunk_size is None else {"chunk_size": chunk_size}
    return build_descriptor("minispinnet", weights=weights, device=device, **options)


def rss_mb() -> float:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def worker(args) -> dict:
    """One configuration in this (fresh) process; prints a JSON line."""
    import torch

    torch.set_num_threads(args.threads)
    down, keypoints, raw_points, radius = load_view(args.keypoints)
    desc = make_descriptor(args.descriptor, args.device, args.chunk_size)
    cuda = args.device == "cuda"
    desc.compute(down, keypoints[: min(64, len(keypoints))], radius)  # warm-up (allocations, kernels)
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    before = rss_mb()
    times, cpu_times = [], []
    for _ in range(args.repeats):
        start, cpu_start = time.perf_counter(), time.process_time()
        features = desc.compute(down, keypoints, radius)
        if cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
        cpu_times.append(time.process_time() - cpu_start)
    assert features.shape == (len(keypoints), desc.dim)
    result = {
        "descriptor": desc.name,
        "device": args.device,
        "threads": args.threads if desc.name == "minispinnet" else "open3d",
        "points": len(down),
        "raw_points": raw_points,
        "keypoints": len(keypoints),
        "seconds": min(times),
        "seconds_median": float(np.median(times)),
        "cpu_seconds": min(cpu_times),
        "rss_before_mb": before,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "gpu_peak_mb": torch.cuda.max_memory_allocated() / 2**20 if cuda else None,
    }
    if args.profile:
        result["profile"] = profile(desc, down, keypoints, radius)
    return result


def profile(desc, down, keypoints, radius) -> dict:
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        start = time.perf_counter()  # inside: the profiler's own start and stop take seconds
        desc.compute(down, keypoints, radius)
        total = time.perf_counter() - start
    stages = {name: 0.0 for name in STAGES}
    for event in prof.key_averages():
        if event.key in stages:
            stages[event.key] = event.cpu_time_total / 1e6
    stages["total (profiled)"] = total
    return stages


def run_worker(argv: list[str], code: Path | None = None) -> dict:
    env = dict(os.environ) if code is None else dict(os.environ, RAP_BENCH_CODE=str(code.resolve()))
    out = subprocess.run([sys.executable, __file__, "--worker", *argv], capture_output=True, text=True, env=env)
    if out.returncode != 0:
        raise SystemExit(f"worker {argv} failed:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def rates(r: dict) -> tuple[float, float]:
    """(descriptors per wall second, per CPU second) of a worker's result."""
    return r["keypoints"] / r["seconds"], r["keypoints"] / r["cpu_seconds"]


def sweep(args) -> None:
    """MiniSpinNet at each (threads, chunk size), in rounds; the median over rounds of each."""
    threads = args.thread_counts or [args.threads]
    print(f"MiniSpinNet {args.device}, {args.keypoints} keypoints, best of {args.repeats}, {args.rounds} rounds")
    seen: dict[tuple[int, int], list[tuple[float, float]]] = {}
    for _ in range(args.rounds):
        for t in threads:
            for chunk in args.chunk_sizes:
                r = run_worker(["--keypoints", str(args.keypoints), "--repeats", str(args.repeats), "--threads", str(t),
                                "--device", args.device, "--chunk-size", str(chunk)])
                seen.setdefault((t, chunk), []).append(rates(r))
                print(f"  threads {t}, chunk {chunk:>4}: {rates(r)[0]:.0f} desc/s, {rates(r)[1]:.0f} desc per CPU-s")
    print("median over rounds:")
    for (t, chunk), values in seen.items():
        wall, cpu = np.median(np.array(values), axis=0)
        print(f"  threads {t}, chunk {chunk:>4}: {wall:.0f} desc/s, {cpu:.0f} desc per CPU-s")


def compare_trees(args, common: list[str]) -> None:
    """This tree's MiniSpinNet against --code's, alternated in rounds (each tree at its own default chunk
    size unless --chunk-size is given)."""
    argv = common + ["--descriptor", "minispinnet", "--device", args.device]
    if args.chunk_size is not None:
        argv += ["--chunk-size", str(args.chunk_size)]
    print(f"MiniSpinNet {args.device}, {args.threads} threads, {args.keypoints} keypoints, best of {args.repeats}: "
          f"this tree against {args.code}, {args.rounds} rounds")
    wall_ratios, cpu_ratios = [], []
    for round_ in range(args.rounds):
        if round_ % 2:  # the order alternates too, so that neither tree always runs first
            ours, base = run_worker(argv), run_worker(argv, code=args.code)
        else:
            base, ours = run_worker(argv, code=args.code), run_worker(argv)
        (ow, oc), (bw, bc) = rates(ours), rates(base)
        wall_ratios.append(ow / bw)
        cpu_ratios.append(oc / bc)
        print(f"  this tree {ow:.0f} desc/s ({oc:.0f} per CPU-s), baseline {bw:.0f} desc/s ({bc:.0f} per CPU-s): "
              f"{ow / bw:.2f}x wall, {oc / bc:.2f}x CPU")
    print(f"median: {np.median(wall_ratios):.2f}x desc/s, {np.median(cpu_ratios):.2f}x desc per CPU-s "
          f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--keypoints", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--descriptor", default="minispinnet", help=argparse.SUPPRESS)
    parser.add_argument("--device", default="cpu", help="MiniSpinNet's device in --chunk-sizes and --code runs")
    parser.add_argument("--profile", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--chunk-size", type=int, default=None, help="MiniSpinNet keypoints per batch (default: its own)")
    parser.add_argument("--fpfh-baseline", type=Path, default=None,
                        help="another source tree: its FPFH measured in the same run, as a ratio")
    parser.add_argument("--chunk-sizes", type=int, nargs="+", default=None,
                        help="MiniSpinNet keypoints per batch to compare (desc/s and desc per CPU-s)")
    parser.add_argument("--thread-counts", type=int, nargs="+", default=None,
                        help="with --chunk-sizes: torch thread counts to compare (default: --threads)")
    parser.add_argument("--code", type=Path, default=None,
                        help="another source tree (e.g. /work/main): its MiniSpinNet against this tree's, alternated")
    parser.add_argument("--rounds", type=int, default=3, help="alternations of --chunk-sizes and --code runs")
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args)))
        return

    common = ["--keypoints", str(args.keypoints), "--repeats", str(args.repeats), "--threads", str(args.threads)]
    if args.fpfh_baseline is not None:
        print(f"FPFH, {args.keypoints} keypoints, best of {args.repeats}, this tree against {args.fpfh_baseline}")
        for _ in range(2):  # alternating, so that a drift in the machine's load hits both alike
            ours = run_worker(common + ["--descriptor", "fpfh"])
            base = run_worker(common + ["--descriptor", "fpfh"], code=args.fpfh_baseline)
            print(f"  this tree {ours['keypoints'] / ours['seconds']:.0f} desc/s "
                  f"({ours['keypoints'] / ours['cpu_seconds']:.0f} per CPU-s), baseline "
                  f"{base['keypoints'] / base['seconds']:.0f} desc/s ({base['keypoints'] / base['cpu_seconds']:.0f} "
                  f"per CPU-s): {base['seconds'] / ours['seconds']:.2f}x")
        return
    if args.code is not None:
        compare_trees(args, common)
        return
    if args.chunk_sizes:
        sweep(args)
        return

    import torch

    common = ["--keypoints", str(args.keypoints), "--repeats", str(args.repeats), "--threads", str(args.threads)]
    configs = [("fpfh", "cpu"), ("minispinnet", "cpu")] + ([("minispinnet", "cuda")] if torch.cuda.is_available() else [])
    results = [run_worker(common + ["--descriptor", name, "--device", device]) for name, device in configs]
    fpfh_rate = results[0]["keypoints"] / results[0]["seconds"]

    first = results[0]
    print(f"KITTI 00/000000: {first['raw_points']} points -> {first['points']} after v_d = 0.25 m; "
          f"{first['keypoints']} keypoints, radius 5 m; best of {args.repeats}")
    # desc per CPU-s (process CPU time, all threads) is the number that survives a shared machine.
    print(f"{'descriptor':<12} {'device':<6} {'threads':>7} {'seconds':>8} {'median':>8} {'desc/s':>8} "
          f"{'vs FPFH':>8} {'desc/CPU-s':>10} {'peak RSS MB':>12} {'RSS before':>11} {'GPU peak MB':>12}")
    for r in results:
        rate = r["keypoints"] / r["seconds"]
        gpu = f"{r['gpu_peak_mb']:.0f}" if r["gpu_peak_mb"] is not None else "-"
        print(f"{r['descriptor']:<12} {r['device']:<6} {r['threads']!s:>7} {r['seconds']:>8.2f} {r['seconds_median']:>8.2f} "
              f"{rate:>8.0f} {rate / fpfh_rate:>8.2f} {r['keypoints'] / r['cpu_seconds']:>10.0f} "
              f"{r['peak_rss_mb']:>12.0f} {r['rss_before_mb']:>11.0f} {gpu:>12}")

    cpu = next(r for r in results if r["descriptor"] == "minispinnet" and r["device"] == "cpu")
    cpu_rate = cpu["keypoints"] / cpu["seconds"]
    met = cpu_rate >= TARGET_RATE and cpu["peak_rss_mb"] < TARGET_PEAK_MB
    print(f"CPU target (>= {TARGET_RATE} desc/s on 2 cores, peak RSS < {TARGET_PEAK_MB} MB; this run {args.threads} "
          f"threads): {'met' if met else 'NOT met'} "
          f"({cpu_rate:.0f} desc/s, {cpu['peak_rss_mb']:.0f} MB; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")

    stages = run_worker(common + ["--repeats", "1", "--profile"])["profile"]
    total = stages.pop("total (profiled)")
    print(f"\nMiniSpinNet CPU profile ({args.threads} threads, profiled run {total:.2f} s):")
    for name, seconds in stages.items():
        print(f"  {name.removeprefix('minispinnet.'):<18} {seconds:7.2f} s  {100 * seconds / total:5.1f} %")


if __name__ == "__main__":
    main()
