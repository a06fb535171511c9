"""Curation cost as a user pays it: the whole process wall, the sum of the stages, and the time in no
stage (imports, pool start-up, report), per sample kind; and how each stage scales with the frames.

    python -m bench.curate [--kitti] [--indoor 16 32] [--frames 16 32 64] [--kind scan submap] [--workers 1]
                           [--code /work/main .] [--descriptor minispinnet] [--set submap.search.f_max=8]

Each run is a fresh `curate` process on the KITTI preset's parameters (the synthetic recording carries
them; `--kitti` adds the real KITTI 00 frames of the test data; `--indoor N` the embedded indoor
recording of N depth frames, `curate synth --indoor`, curated as `--dataset rgbd --source tum` at 5 cm
voxels like the demo's), with `--code` naming the source trees
to run (the first is the baseline: each row then gives the ratio baseline / tree, all from this one
invocation, so that a shared machine's load affects both alike). Prints:
- per tree, kind and recording: process wall, stage sum (stage seconds summed over workers, as the
  done marker records them), wall - stage sum ("no stage"), descriptor seconds, and everything but
  descriptor computation as a share of the wall (target <= 30 % on a >= 1,000-frame recording);
  then each process's CPU seconds, the seconds after its summary (the report's figures), and the
  seconds of each stage;
- per tree and kind, the exponent of each stage's seconds (and the wall's) against the number of frames,
  a least-squares slope in log-log (target <= 1.1 for submaps at fixed F).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

RUNNER = ("import sys\n"
          "from curate.cli import main\n"
          "rc = main(sys.argv[1:])\n"
          "sys.exit(rc)\n")


def shared_dir() -> Path:
    return Path(os.environ.get("RAP_SHARED", REPO.parent / "shared"))


def run_curate(code: Path, dataset: list[str], root: Path, out: Path, kind: str, workers: str, extra: list[str]) -> dict:
    """One `curate` process of the tree `code` (its own packages first on the path); its wall and done markers.
    `dataset`: the arguments that name the preset and source (and the recording's own options)."""
    shutil.rmtree(out, ignore_errors=True)
    args = ["--dataset", *dataset, "--root", str(root), "--out", str(out), "--kind", kind, "--workers", workers,
            "--no-progress", *extra]
    env = dict(os.environ, PYTHONPATH=str(code), OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    cpu_before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", RUNNER, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=code, env=env)
    summary_at, lines = None, []
    for line in proc.stdout:  # the summary's last line says the figures come next: the report's share of the wall
        lines.append(line)
        if summary_at is None and line.startswith(f"wrote {out}/manifest.parquet"):
            summary_at = time.perf_counter()
    stderr = proc.stderr.read()
    proc.wait()
    wall = time.perf_counter() - t0
    cpu_after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"curate ({code}) failed:\n{''.join(lines)[-2000:]}\n{stderr[-4000:]}")
    done = [json.loads(p.read_text()) for p in sorted((out / "state").glob(f"*-{kind}.done.json"))]
    seconds: dict[str, float] = {}
    for marker in done:
        for stage, value in marker["seconds"].items():
            seconds[stage] = seconds.get(stage, 0.0) + value
    return {"wall": wall, "seconds": seconds, "samples": sum(d["accepted"] for d in done),
            "frames": sum(d["frames"] for d in done), "after_summary": t0 + wall - (summary_at or t0 + wall),
            "cpu": sum(getattr(cpu_after, f) - getattr(cpu_before, f) for f in ("ru_utime", "ru_stime"))}


def exponent(frames: list[int], values: list[float]) -> float:
    """Slope of log(value) against log(frames), least squares (nan where a value is not positive)."""
    values = np.asarray(values, dtype=np.float64)
    if len(frames) < 2 or (values <= 0).any():
        return float("nan")
    return float(np.polyfit(np.log(frames), np.log(values), 1)[0])


def synthetic_root(out: Path, frames: int) -> Path:
    from curate.synth.layouts import write_synthetic

    root = out / f"recording-{frames}"
    if not (root / "synthetic.json").exists():
        shutil.rmtree(root, ignore_errors=True)
        t0 = time.perf_counter()
        write_synthetic(root, frames=frames, seed=0, sequences=("00",))
        print(f"synthetic recording: {frames} frames in {time.perf_counter() - t0:.1f} s", flush=True)
    return root


def indoor_root(out: Path, frames: int) -> Path:
    from curate.synth.indoor import write_indoor

    root = out / f"recording-indoor-{frames}"
    if not (root / "room" / "truth.json").exists():
        shutil.rmtree(root, ignore_errors=True)
        t0 = time.perf_counter()
        write_indoor(root, frames=frames, seed=0)
        print(f"indoor recording: {frames} frames in {time.perf_counter() - t0:.1f} s", flush=True)
    return root


def indoor_arguments() -> list[str]:
    from curate.synth.indoor import INTRINSICS

    return ["rgbd", "--source", "tum", "--intrinsics", *(str(v) for v in (INTRINSICS.fx, INTRINSICS.fy, INTRINSICS.cx,
            INTRINSICS.cy)), "--set", "features.voxel_size=0.05"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, nargs="+", default=[16, 32, 64], help="synthetic recording lengths")
    p.add_argument("--kitti", action="store_true", help="also the real KITTI 00 frames of the test data")
    p.add_argument("--indoor", type=int, nargs="*", default=[], help="also indoor recordings of these lengths")
    p.add_argument("--kind", nargs="+", default=["scan", "submap"], choices=["scan", "submap"])
    p.add_argument("--workers", default="1", help="curate --workers (1: the stage sum is comparable to the wall)")
    p.add_argument("--code", type=Path, nargs="+", default=[REPO], help="source trees; the first is the baseline")
    p.add_argument("--descriptor", default="minispinnet", choices=["fpfh", "minispinnet"])
    p.add_argument("--out", type=Path, default=Path("/tmp/rap-bench-curate"))
    p.add_argument("--set", dest="assignments", action="append", default=[])
    args = p.parse_args()

    extra = [a for s in args.assignments for a in ("--set", s)]
    extra += ["--descriptor", args.descriptor]  # minispinnet: the packaged 3DMatch weights, curate's default
    recordings = [(["synthetic"], synthetic_root(args.out, n), f"synthetic {n}", n) for n in args.frames]
    recordings += [(indoor_arguments(), indoor_root(args.out, n), f"indoor {n}", None) for n in args.indoor]
    if args.kitti:
        kitti = Path(os.environ.get("RAP_TEST_DATA", shared_dir() / "data")) / "kitti" / "dataset"
        recordings.insert(0, (["kitti"], kitti, "KITTI 00", None))

    results: dict = {}
    for kind in args.kind:
        for dataset, root, label, _ in recordings:
            for i, code in enumerate(args.code):  # trees alternate per recording: load drifts hit all alike
                out = args.out / f"curated-{i}-{kind}-{label.replace(' ', '-')}"
                results[(i, kind, label)] = run_curate(code.resolve(), dataset, root, out, kind, args.workers, extra)

    print(f"\ndescriptor {args.descriptor}, --workers {args.workers}, trees: "
          + ", ".join(f"[{i}] {c}" for i, c in enumerate(args.code)))
    print("| tree | kind | recording | frames | samples | wall [s] | stage sum [s] | no stage [s] | descriptors [s] "
          "| not descriptors / wall | wall ratio [0]/tree |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for kind in args.kind:
        for _, _, label, _ in recordings:
            base = results[(0, kind, label)]
            for i in range(len(args.code)):
                r = results[(i, kind, label)]
                stage_sum = sum(r["seconds"].values())
                descriptors = r["seconds"].get("descriptors", 0.0)
                print(f"| [{i}] | {kind} | {label} | {r['frames']} | {r['samples']} | {r['wall']:.2f} | {stage_sum:.2f} "
                      f"| {r['wall'] - stage_sum:.2f} | {descriptors:.2f} | {100 * (r['wall'] - descriptors) / r['wall']:.0f} % "
                      f"| {base['wall'] / r['wall']:.2f}x |")

    print("\nCPU seconds of each curate process and the children it waited for (the report's helper; a pool's\n"
          "workers are the forkserver's, and not counted): on a shared machine the wall follows its load, CPU less")
    for kind in args.kind:
        for _, _, label, _ in recordings:
            print(f"{kind}, {label}: " + ", ".join(f"[{i}] {results[(i, kind, label)]['cpu']:.2f}"
                                                   for i in range(len(args.code))))
    print("\nseconds from the summary printed to the process's end (the report's figures, drawn while OUT is held)")
    for kind in args.kind:
        for _, _, label, _ in recordings:
            print(f"{kind}, {label}: " + ", ".join(f"[{i}] {results[(i, kind, label)]['after_summary']:.2f}"
                                                   for i in range(len(args.code))))

    print("\nseconds per stage (summed over workers)")
    for kind in args.kind:
        for _, _, label, _ in recordings:
            for i in range(len(args.code)):
                stages = results[(i, kind, label)]["seconds"]
                print(f"[{i}] {kind}, {label}: " + ", ".join(f"{k} {v:.2f}" for k, v in sorted(stages.items())))

    lengths = [n for _, _, _, n in recordings if n is not None]
    if len(lengths) > 1:
        print(f"\nexponent of seconds against frames ({', '.join(map(str, lengths))} frames)")
        for kind in args.kind:
            for i in range(len(args.code)):
                runs = [results[(i, kind, label)] for _, _, label, n in recordings if n is not None]
                stages = sorted({s for r in runs for s in r["seconds"]})
                row = {"wall": exponent(lengths, [r["wall"] for r in runs]),
                       "stage sum": exponent(lengths, [sum(r["seconds"].values()) for r in runs])}
                row |= {s: exponent(lengths, [r["seconds"].get(s, 0.0) for r in runs]) for s in stages}
                print(f"[{i}] {kind}: " + ", ".join(f"{k} {v:.2f}" for k, v in row.items()))


if __name__ == "__main__":
    main()
