"""Issue 16, row 6: a full disk (a small tmpfs) during curation or under a checkpoint is one line,
"no space left on DEVICE writing PATH; N bytes free", exit 2, and no temporary is left behind."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from curate.cli import main as curate_main
from curate.synth.layouts import write_synthetic
from curate.synth.lidar import LidarModel
from train.cli import train_main

REPO = Path(__file__).resolve().parents[2]
TINY = REPO / "configs" / "tiny.yaml"
FAST = ["--set", "features.voxel_size=0.5", "--set", "keyframes.min_distance=0.5", "--no-progress", "--workers", "1",
        "--descriptor", "fpfh"]


@pytest.fixture
def small_disk(tmp_path):
    """A mounted tmpfs of a given size (root only; skipped elsewhere)."""
    mounted = []

    def mount(size: str) -> Path:
        point = tmp_path / f"disk{len(mounted)}"
        point.mkdir()
        result = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(point)], capture_output=True)
        if result.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here ({result.stderr.decode().strip()})")
        mounted.append(point)
        return point

    yield mount
    for point in mounted:
        subprocess.run(["umount", "-l", str(point)], check=False)


def one_line(err: str, device: Path) -> str:
    err = err.strip()
    assert len(err.splitlines()) == 1, err
    assert re.search(rf"error: no space left on {re.escape(str(device))} writing {re.escape(str(device))}/\S+; \d+ bytes free$",
                     err), err
    return err


def test_curation_onto_a_full_disk(small_disk, tmp_path, capsys):
    root = tmp_path / "recording"
    write_synthetic(root, frames=14, seed=3, sequences=("00",), lidar=LidarModel(beams=32, columns=900))
    disk = small_disk("160k")
    capsys.readouterr()
    assert curate_main(["--dataset", "synthetic", "--root", str(root), "--out", str(disk / "out"), *FAST]) == 2
    one_line(capsys.readouterr().err, disk)
    assert not [p for p in disk.rglob("*.tmp.*")]


def test_checkpoint_onto_a_full_disk(small_disk, curated_synthetic, capsys):
    disk = small_disk("256k")
    capsys.readouterr()
    code = train_main(["--config", str(TINY), f"data.manifests=[{{path: {curated_synthetic}}}]", f"out_dir={disk / 'run'}",
                       "loop.max_steps=2", "model.overrides={depth: 1}", "loop.tensorboard=false", "loop.val_every=0",
                       "loop.ckpt_every_steps=1"])
    assert code == 2
    err = capsys.readouterr().err
    one_line(err.strip().splitlines()[-1], disk)
    assert "Traceback" not in err
    assert not [p for p in disk.rglob("*.tmp.*")]
