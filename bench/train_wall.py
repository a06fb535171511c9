"""`rap-train` as a user pays for it: the whole process wall against the time in training steps.

    OMP_NUM_THREADS=1 python -m bench.train_wall [--code /work/main .] [--repeats 2] [--set loop.max_steps=15]

Each run is a fresh `rap-train --config configs/tiny.yaml` process of each `--code` tree (the first is
the baseline; trees alternate, so that a shared machine's load hits them alike) on the tiny config's
data, made first as its header says (`curate synth` + `curate`, in --out). The process times
`Trainer.train_step` (a wrapper installed before training starts, the only change to the run), and the
metrics.jsonl records give the loop (run record to stop record). Prints per tree the medians of: wall,
CPU seconds (the process and its children), seconds in training steps, in the loop (steps and the
validations and checkpoints the config asks for), the share of the wall outside training steps (target
<= 20 %), the fixed cost outside the loop (imports, building, the loss plot) and its share, and the ratio
of each tree's wall to the baseline's.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "tiny.yaml"

RUNNER = """import json, sys, time
from train.trainer import Trainer
spent = {"steps": 0, "seconds": 0.0}
untimed = Trainer.train_step
def train_step(self, *args, **kwargs):
    start = time.perf_counter()
    try:
        return untimed(self, *args, **kwargs)
    finally:
        spent["seconds"] += time.perf_counter() - start
        spent["steps"] += 1
Trainer.train_step = train_step
from train.cli import train_main
rc = train_main(sys.argv[2:])
with open(sys.argv[1], "w") as handle:
    json.dump(spent, handle)
sys.exit(rc)
"""


def make_data(out: Path) -> Path:
    """The tiny config's data (its header's commands), once."""
    data = out / "data"
    if (data / "synthetic" / "manifest.parquet").is_file():
        return data
    shutil.rmtree(data, ignore_errors=True)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    commands = [["synth", "--out", str(data / "synthetic-recording"), "--frames", "14", "--sequences", "00", "01"],
                ["--dataset", "synthetic", "--root", str(data / "synthetic-recording"), "--out", str(data / "synthetic"),
                 "--workers", "1", "--no-progress", "--set", "features.voxel_size=0.5", "--set", "keyframes.min_distance=0.5"]]
    for args in commands:
        subprocess.run([sys.executable, "-m", "curate.cli", *args], check=True, env=env, stdout=subprocess.DEVNULL)
    return data


def run_train(code: Path, data: Path, out: Path, assignments: list[str]) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    spent_path = out / "spent.json"
    args = ["--config", str(CONFIG), f"data.manifests=[{{path: {data / 'synthetic'}}}]", f"out_dir={out / 'run'}",
            "loop.progress=false", *assignments]
    env = dict(os.environ, PYTHONPATH=str(code), OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    cpu_before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", RUNNER, str(spent_path), *args], capture_output=True, text=True,
                          cwd=code, env=env)
    wall = time.perf_counter() - start
    cpu_after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"rap-train ({code}) failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")
    if not (out / "run" / "loss_curves.png").is_file():
        raise SystemExit(f"rap-train ({code}) left no loss_curves.png")
    records = [json.loads(line) for line in (out / "run" / "metrics.jsonl").read_text().splitlines()]
    spent = json.loads(spent_path.read_text())
    return {"wall": wall, "cpu": (cpu_after.ru_utime + cpu_after.ru_stime) - (cpu_before.ru_utime + cpu_before.ru_stime),
            "steps": spent["steps"], "step_seconds": spent["seconds"], "loop": records[-1]["time"] - records[0]["time"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--code", type=Path, nargs="+", default=[REPO], help="source trees; the first is the baseline")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--out", type=Path, default=Path("/tmp/rap-bench-train-wall"))
    p.add_argument("--set", dest="assignments", action="append", default=[], help="config overrides, KEY=VALUE")
    args = p.parse_args()

    data = make_data(args.out)
    runs: dict[int, list[dict]] = {i: [] for i in range(len(args.code))}
    for repeat in range(args.repeats):
        for i, code in enumerate(args.code):
            runs[i].append(run_train(code.resolve(), data, args.out / f"run-{i}-{repeat}", args.assignments))

    median = {i: {key: statistics.median(r[key] for r in rs) for key in rs[0]} for i, rs in runs.items()}
    print(f"\nrap-train --config configs/tiny.yaml {' '.join(args.assignments)}, OMP_NUM_THREADS="
          f"{os.environ.get('OMP_NUM_THREADS', '1')}, medians of {args.repeats}; trees: "
          + ", ".join(f"[{i}] {c}" for i, c in enumerate(args.code)))
    print("| tree | steps | wall [s] | CPU [s] | in steps [s] | loop [s] | outside steps / wall | outside loop [s] "
          "| outside loop / wall | wall ratio [0]/tree |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for i, m in median.items():
        print(f"| [{i}] | {m['steps']:.0f} | {m['wall']:.2f} | {m['cpu']:.2f} | {m['step_seconds']:.2f} | {m['loop']:.2f} "
              f"| {100 * (m['wall'] - m['step_seconds']) / m['wall']:.0f} % | {m['wall'] - m['loop']:.2f} "
              f"| {100 * (m['wall'] - m['loop']) / m['wall']:.0f} % | {median[0]['wall'] / m['wall']:.2f}x |")


if __name__ == "__main__":
    main()
