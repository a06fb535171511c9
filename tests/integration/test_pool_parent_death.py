"""Issue 16, row 11: `kill -9` of curate leaves no process behind: its pool workers die with it
(parent-death signal and a watchdog), instead of finishing their task first."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from curate.synth.layouts import write_synthetic
from curate.synth.lidar import LidarModel
from processes import alive


def descendants(pid: int) -> set[int]:
    found, pending = set(), [pid]
    while pending:
        current = pending.pop()
        try:
            children = [int(c) for c in Path(f"/proc/{current}/task/{current}/children").read_text().split()]
        except FileNotFoundError:
            continue
        found.update(children)
        pending += children
    return found


def test_kill_9_of_curate_leaves_no_worker(tmp_path):
    root = tmp_path / "recording"
    write_synthetic(root, frames=12, seed=3, sequences=("00",), lidar=LidarModel(beams=64, columns=1800))
    # Small voxels: each keyframe task takes seconds, the time a worker would outlive its parent.
    command = [sys.executable, "-m", "curate.cli", "--dataset", "synthetic", "--root", str(root), "--out",
               str(tmp_path / "out"), "--workers", "2", "--no-progress", "--set", "features.voxel_size=0.05",
               "--set", "keyframes.min_distance=0.5", "--descriptor", "fpfh"]
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 120
        workers: set[int] = set()
        while time.time() < deadline and len(workers) < 3:  # the forkserver and its 2 workers
            workers = descendants(proc.pid)
            time.sleep(0.05)
        assert len(workers) >= 3, "the pool never started"
        while time.time() < deadline and not [p for p in (tmp_path / "out" / "cache").rglob("*") if p.is_file()]:
            time.sleep(0.05)  # until the workers have finished a keyframe: they are inside the next ones
        workers = descendants(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        killed = time.monotonic()
        while any(alive(pid) for pid in workers) and time.monotonic() - killed < 10:
            time.sleep(0.02)
        lived = time.monotonic() - killed
        assert not any(alive(pid) for pid in workers)
        assert lived < 1.0, f"workers outlived curate by {lived:.1f} s"
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
