"""Two-process DDP (gloo, launched by torchrun through the rap-train entry point) on a small curated_synthetic set:
the loss decreases, both ranks take the same steps on unequal data, the result equals one process
with the same global batch (2 micro-batches), and a signal to one rank stops all of them together."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from train.checkpoint import latest_valid_state, list_checkpoints
from train.config import load_config
from train.loop import train
from train.plots import loss_curves
from train.runlog import read_metrics

REPO = Path(__file__).resolve().parents[2]
TINY = REPO / "configs" / "tiny.yaml"
STEPS = 8


def overrides(manifest: Path, out_dir: Path, *extra: str) -> list[str]:
    return [f"data.manifests=[{{path: {manifest}}}]", f"out_dir={out_dir}", f"loop.max_steps={STEPS}",
            "model.overrides={depth: 1}", "loop.tensorboard=false", "loop.val_every=0", "loop.ckpt_every_steps=4",
            "validation.loss_samples=3", "validation.sampling_samples=1", "data.max_tokens=1000", *extra]


def torchrun(manifest: Path, out_dir: Path) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "RANK", "WORLD_SIZE", "LOCAL_RANK",
                                                                    "MASTER_"))}
    env["OMP_NUM_THREADS"] = "1"
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
               "-m", "train.cli", "--config", str(TINY), *overrides(manifest, out_dir), "--resume", "auto"]
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


def records(out_dir: Path) -> list[dict]:
    try:
        return read_metrics(out_dir / "metrics.jsonl")
    except ValueError:  # a line being written
        return []


def train_losses(out_dir: Path) -> dict[int, float]:
    return loss_curves(read_metrics(out_dir / "metrics.jsonl"))["train"]


def assert_close_curves(a: dict[int, float], b: dict[int, float]) -> None:
    assert sorted(a) == sorted(b)
    np.testing.assert_allclose([a[s] for s in sorted(a)], [b[s] for s in sorted(b)], rtol=1e-5)


def assert_close_weights(a: Path, b: Path) -> None:
    wa, wb = latest_valid_state(a / "checkpoints")[1]["model"], latest_valid_state(b / "checkpoints")[1]["model"]
    for key in wa:
        torch.testing.assert_close(wa[key], wb[key], rtol=1e-4, atol=1e-5, msg=key)


@pytest.fixture
def ranks_threads():
    """In-process training with the ranks' one thread (torchrun() gives them OMP_NUM_THREADS=1): a sum
    split over another number of threads rounds differently, beyond the curves' tolerance."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def ddp_run(curated_synthetic, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ddp") / "run"
    process = torchrun(curated_synthetic, out)
    output, _ = process.communicate(timeout=300)
    assert process.returncode == 0, output
    return out


def test_two_ranks_train_together_like_one_process_with_two_micro_batches(curated_synthetic, ddp_run, tmp_path,
                                                                            ranks_threads):
    history = read_metrics(ddp_run / "metrics.jsonl")
    run = next(r for r in history if r["kind"] == "run")
    assert (run["launcher"], run["world_size"]) == ("torchrun", 2)
    stop = history[-1]
    assert stop["status"] == "finished"
    assert stop["rank_steps"] == [STEPS, STEPS]
    assert stop["rank_tokens"][0] != stop["rank_tokens"][1]  # unequal data, the same number of steps
    losses = train_losses(ddp_run)
    steps = sorted(losses)
    assert steps == list(range(1, STEPS + 1))
    assert np.mean([losses[s] for s in steps[-3:]]) < np.mean([losses[s] for s in steps[:3]])

    single = tmp_path / "single"
    result = train(load_config(TINY, overrides(curated_synthetic, single, "loop.micro_batches=2")))
    assert result.status == "finished" and result.local_tokens == sum(stop["rank_tokens"])
    assert_close_curves(train_losses(single), losses)
    assert_close_weights(single, ddp_run)


def test_a_signal_to_one_rank_stops_all_ranks_at_one_step(curated_synthetic, ddp_run, tmp_path, worker_pids,
                                                        ranks_threads):
    out = tmp_path / "run"
    process = torchrun(curated_synthetic, out)
    deadline = time.monotonic() + 180
    while not any(r["kind"] == "train" and r["step"] >= 2 for r in records(out)):
        assert process.poll() is None and time.monotonic() < deadline, process.stdout.read()
        time.sleep(0.05)
    workers = worker_pids(process.pid)
    assert sorted(workers) == [0, 1]
    os.kill(workers[1], signal.SIGUSR1)  # rank 1 only: rank 0 learns of it through the step's all_reduce
    output, _ = process.communicate(timeout=180)
    assert process.returncode != 0  # torchrun reports the workers' exit code 75
    history = read_metrics(out / "metrics.jsonl")
    stop = history[-1]
    assert stop["status"] == "preempted", output
    assert stop["rank_steps"][0] == stop["rank_steps"][1] == stop["step"] < STEPS
    assert list_checkpoints(out / "checkpoints")[0].name == f"step_{stop['step']:09d}.pt"
    assert output.count("SIGUSR1 received") == 1  # printed by rank 0

    # The same plan continues in one process with two micro-batches per step.
    resumed = train(load_config(TINY, overrides(curated_synthetic, out, "loop.micro_batches=2")), resume="auto")
    assert resumed.status == "finished" and resumed.local_steps == STEPS - stop["step"]
    assert_close_curves(train_losses(out), train_losses(ddp_run))
    assert_close_weights(out, ddp_run)
