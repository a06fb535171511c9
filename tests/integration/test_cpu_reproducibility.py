"""Issue 16, row 10: what the README and train.trainer claim: two uninterrupted CPU training runs with the
same number of threads (2 here; intra-op parallel kernels) give bit-identical losses."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

SCRIPT = """
import json, sys, torch
from pathlib import Path
from train.config import load_config
from train.loop import train
from train.plots import loss_curves
from train.runlog import read_metrics
torch.set_num_threads(2)
manifest, out, tiny = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
curves = []
for run in ("a", "b"):  # one after the other in one process, as a sweep or a test suite does
    config = load_config(tiny, [f"data.manifests=[{{path: {manifest}}}]", f"out_dir={out / run}", "loop.max_steps=8",
                         "model.overrides={depth: 1}", "loop.tensorboard=false", "loop.val_every=0",
                         "loop.ckpt_every_steps=0", "loop.log_every=1", "loop.progress=false"])
    train(config)
    curves.append(loss_curves(read_metrics(out / run / "metrics.jsonl"))["train"])
print(json.dumps(curves))
"""


def test_two_cpu_runs_with_two_threads_are_bit_identical(curated_synthetic, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "2"}
    result = subprocess.run([sys.executable, "-c", SCRIPT, str(curated_synthetic), str(tmp_path), str(REPO / "configs" / "tiny.yaml")],
                            capture_output=True, text=True, env=env, cwd=REPO, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    first, second = json.loads(result.stdout.strip().splitlines()[-1])
    assert len(first) == 8
    assert first == second  # exact float equality, every step
