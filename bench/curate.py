"""Curation throughput on the synthetic recording: time per stage, frames/s and samples/s, 1 vs 2 workers.

    python -m bench.curate [--frames 200] [--kind scan] [--workers 1 2] [--out /tmp/rap-bench-curate]

Prints, from one run each:
- seconds per stage (summed over workers: read, keyframes, deskew, views, overlap search,
  descriptors, encode, writing), wall time, frames/s and samples/s;
- the share that everything but descriptor computation adds on top of it (target <= 30 %);
- the speed-up of N workers over 1 (target >= 1.7x for 2 workers, one thread each);
- keyframe records computed against views used by samples (per-keyframe work is done once);
- peak RSS of the main process and of the largest worker, for two recording lengths (memory is bounded
  by the frames a sample needs, not the length of the sequence).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

STAGES = ["read", "keyframes", "deskew", "views", "overlap search", "descriptors", "encode", "writing"]


def run_curate(root: Path, out: Path, kind: str, workers: int, extra: list[str]) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    args = ["--dataset", "synthetic", "--root", str(root), "--out", str(out), "--kind", kind,
            "--workers", str(workers), "--sequences", "00", "--no-progress", "--keep-cache", *extra]
    # A fresh process per run, so that peak RSS and worker start-up are measured as a user sees them.
    code = ("import json, resource, sys\n"
            "from curate.cli import main\n"
            "rc = main(sys.argv[1:])\n"
            "usage = {'self': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,"
            " 'children': resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}\n"
            "print('BENCH', json.dumps(usage))\n"
            "sys.exit(rc)\n")
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0 or "BENCH" not in proc.stdout:
        raise SystemExit(f"curate failed:\n{proc.stdout}\n{proc.stderr}")
    rss = json.loads(proc.stdout.split("BENCH", 1)[1])
    done = json.loads((out / "state" / f"synthetic-00-{kind}.done.json").read_text())
    records = len(list((out / "cache").glob("*/frame-*.npz")))
    views = 0
    from curate.archive import SampleReader

    with SampleReader(out) as reader:
        for key in reader.keys:
            views += reader.open(key).n_views
    rss_mb = {"self": rss["self"] / 1024, "children": done["peak_worker_rss_mb"]}
    return {"wall": wall, "done": done, "rss_mb": rss_mb, "records": records,
            "views": views}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--kind", default="scan", choices=["scan", "submap"])
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--out", type=Path, default=Path("/tmp/rap-bench-curate"))
    p.add_argument("--set", dest="assignments", action="append", default=[])
    args = p.parse_args()
    from curate.synth.layouts import write_synthetic

    extra = [a for s in args.assignments for a in ("--set", s)]
    lengths = sorted({args.frames // 2, args.frames})
    roots = {}
    for frames in lengths:
        root = args.out / f"recording-{frames}"
        if not (root / "synthetic.json").exists():
            shutil.rmtree(root, ignore_errors=True)
            t0 = time.perf_counter()
            write_synthetic(root, frames=frames, seed=0, sequences=("00",))
            print(f"synthetic recording: {frames} frames in {time.perf_counter() - t0:.1f} s")
        roots[frames] = root

    results = {w: run_curate(roots[args.frames], args.out / f"curated-{w}", args.kind, w, extra) for w in args.workers}
    base = results[args.workers[0]]
    print(f"\n{args.kind} samples from {args.frames} frames (~120k points each), "
          f"{base['done']['keyframes']} keyframes, {base['done']['accepted']} samples")
    header = "| stage | " + " | ".join(f"{w} worker{'s' if w > 1 else ''} [s]" for w in args.workers) + " |"
    print(header)
    print("|" + "---|" * (len(args.workers) + 1))
    for stage in STAGES:
        print(f"| {stage} | " + " | ".join(f"{results[w]['done']['seconds'].get(stage, 0.0):.2f}" for w in args.workers) + " |")
    print("| wall (process) | " + " | ".join(f"{results[w]['wall']:.1f}" for w in args.workers) + " |")
    print("| frames/s | " + " | ".join(f"{args.frames / results[w]['wall']:.2f}" for w in args.workers) + " |")
    print("| samples/s | " + " | ".join(f"{results[w]['done']['accepted'] / results[w]['wall']:.2f}" for w in args.workers) + " |")
    print("| peak RSS main / worker [MB] | " + " | ".join(
        f"{results[w]['rss_mb']['self']:.0f} / {results[w]['rss_mb']['children']:.0f}" for w in args.workers) + " |")

    seconds = base["done"]["seconds"]
    descriptors = seconds.get("descriptors", 0.0)
    other = sum(v for k, v in seconds.items() if k != "descriptors")
    print(f"\neverything but descriptors adds {100 * other / descriptors:.1f} % on top of descriptor time (target <= 30 %)")
    for w in args.workers[1:]:
        print(f"speed-up {w} workers / {args.workers[0]}: {base['wall'] / results[w]['wall']:.2f}x (target >= 1.7x for 2)")
    print(f"keyframe records computed: {base['records']} for {base['done']['keyframes']} keyframes; "
          f"views used by samples: {base['views']} (per-keyframe work once, not per sample)")

    if len(lengths) > 1:
        short = run_curate(roots[lengths[0]], args.out / "curated-short", args.kind, args.workers[0], extra)
        print(f"peak RSS main / worker: {lengths[0]} frames {short['rss_mb']['self']:.0f} / "
              f"{short['rss_mb']['children']:.0f} MB, {args.frames} frames {base['rss_mb']['self']:.0f} / "
              f"{base['rss_mb']['children']:.0f} MB (ratio {base['rss_mb']['self'] / short['rss_mb']['self']:.2f})")


if __name__ == "__main__":
    main()
