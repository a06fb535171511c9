"""Issue 16, row 4: one writer per output folder. A second curate on a folder being written exits 2
with "OUT is being written by pid N on HOST" and leaves the first run's work intact; the lock of a
killed run is taken over with a warning."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from curate.archive import read_manifest
from curate.cli import main

FAST = ["--set", "features.voxel_size=0.5", "--set", "keyframes.min_distance=0.5", "--no-progress", "--workers", "1",
        "--descriptor", "fpfh"]


def args(synthetic_recording: Path, out: Path) -> list[str]:
    return ["--dataset", "synthetic", "--root", str(synthetic_recording), "--out", str(out), *FAST]


def wait_for_holder(lock: Path, proc: subprocess.Popen) -> str:
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if lock.exists() and lock.read_text().strip():
            return lock.read_text().strip()
        time.sleep(0.02)
    raise AssertionError("the first run never took the lock")


def test_second_run_on_a_folder_being_written_exits_2(synthetic_recording, tmp_path, capsys):
    out = tmp_path / "out"
    first = subprocess.Popen([sys.executable, "-m", "curate.cli", *args(synthetic_recording, out)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        holder = wait_for_holder(out / ".lock", first)
        assert holder == f"{first.pid} {socket.gethostname()}"
        capsys.readouterr()
        assert main(args(synthetic_recording, out)) == 2
        err = capsys.readouterr().err.strip()
        assert err == (f"curate: error: {out} is being written by pid {first.pid} on {socket.gethostname()}; "
                       f"wait for it to finish or use another --out")
    finally:
        _, first_err = first.communicate(timeout=300)
    assert first.returncode == 0, first_err
    assert len(read_manifest(out)[0]) > 0
    assert (out / ".lock").read_text() == ""  # released


def test_lock_of_a_killed_run_is_taken_over_with_a_warning(synthetic_recording, tmp_path, capsys):
    out = tmp_path / "out"
    first = subprocess.Popen([sys.executable, "-m", "curate.cli", *args(synthetic_recording, out)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    holder = wait_for_holder(out / ".lock", first)
    os.killpg(first.pid, signal.SIGKILL)
    first.wait()
    capsys.readouterr()
    assert main(args(synthetic_recording, out)) == 0
    err = capsys.readouterr().err
    assert f"taking over the lock of pid {holder.split()[0]}" in err
    assert len(read_manifest(out)[0]) > 0
