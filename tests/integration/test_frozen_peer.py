"""Issue 16, row 2: a frozen peer cannot hold a job. With rank 1 stopped (SIGSTOP) and rank 0 blocked in
the step's all_reduce, SIGTERM to rank 0 ends it within preempt_exit_timeout_s + 10 s with exit 76 (the
forced exit), and the last good checkpoint stays intact."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path


from train.checkpoint import latest_valid_state, list_checkpoints
from train.config import load_config
from train.runlog import read_metrics

REPO = Path(__file__).resolve().parents[2]
TINY = REPO / "configs" / "tiny.yaml"
EXIT_TIMEOUT_S = 5


def steps_logged(out: Path) -> int:
    try:
        return max((r["step"] for r in read_metrics(out / "metrics.jsonl") if r["kind"] == "train"), default=0)
    except (ValueError, FileNotFoundError):
        return 0


def test_sigterm_ends_a_rank_blocked_on_a_frozen_peer(curated_synthetic, tmp_path, worker_pids):
    out = tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "RANK", "WORLD_SIZE", "LOCAL_RANK",
                                                                    "MASTER_"))}
    env["OMP_NUM_THREADS"] = "1"
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
               "-m", "train.cli", "--config", str(TINY), f"data.manifests=[{{path: {curated_synthetic}}}]",
               f"out_dir={out}", "loop.max_steps=100000", "model.overrides={depth: 1}", "loop.tensorboard=false",
               "loop.val_every=0", "loop.ckpt_every_steps=2", "loop.log_every=1", "data.max_tokens=1000",
               f"loop.preempt_exit_timeout_s={EXIT_TIMEOUT_S}", "loop.process_group_timeout_s=1200"]
    launcher = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                start_new_session=True)
    workers = {}
    try:
        deadline = time.monotonic() + 180
        while steps_logged(out) < 3 or not list_checkpoints(out / "checkpoints"):
            assert launcher.poll() is None and time.monotonic() < deadline, launcher.stdout.read()
            time.sleep(0.05)
        workers = worker_pids(launcher.pid)
        assert sorted(workers) == [0, 1]
        os.kill(workers[1], signal.SIGSTOP)
        time.sleep(3)  # rank 0 is now blocked in the next step's all_reduce, waiting for rank 1
        good = latest_valid_state(out / "checkpoints")
        assert good is not None
        sent = time.monotonic()
        os.kill(workers[0], signal.SIGTERM)
        rank0 = workers[0]
        while Path(f"/proc/{rank0}").exists() and Path(f"/proc/{rank0}/stat").read_text().split()[2] != "Z":
            assert time.monotonic() - sent < EXIT_TIMEOUT_S + 10, "rank 0 is still blocked on its frozen peer"
            time.sleep(0.1)
        elapsed = time.monotonic() - sent
    finally:
        for pid in workers.values():
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
        try:
            os.killpg(launcher.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        output = launcher.communicate(timeout=60)[0]
    assert elapsed < EXIT_TIMEOUT_S + 10
    assert "forcing exit 76" in output, output[-3000:]
    after = latest_valid_state(out / "checkpoints")
    assert after is not None and after[0] >= good[0]  # the last good checkpoint is intact and loads


def test_process_group_timeout_is_a_config_key_well_under_30_minutes(tmp_path):
    config = load_config(TINY, [f"out_dir={tmp_path}"])
    assert 0 < config.loop.process_group_timeout_s <= 600
