"""Issue 16, rows 7-9: bad input is one line and exit 2 (or skipped and counted with --on-error skip):
a scan under recording.min_points, coordinates beyond recording.max_coordinate, --workers under 1, bad
descriptor weights; sequence names with Unicode and spaces are curated."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from curate.archive import SampleReader, read_manifest
from curate.cli import main
from curate.synth.layouts import write_synthetic
from curate.synth.lidar import LidarModel

FAST = ["--set", "features.voxel_size=0.5", "--set", "keyframes.min_distance=0.5", "--no-progress", "--workers", "1",
        "--descriptor", "fpfh"]


@pytest.fixture
def damaged(synthetic_recording, tmp_path) -> Path:
    root = tmp_path / "recording"
    shutil.copytree(synthetic_recording, root)
    return root


def scan_path(root: Path, frame: int) -> Path:
    return root / "sequences" / "00" / "velodyne" / f"{frame:06d}.bin"


def one_line_error(capsys, *args) -> str:
    capsys.readouterr()
    assert main([str(a) for a in args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("curate: error:") and len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize("damage, expected", [
    ("one point", "1 points, fewer than recording.min_points=10"),
    ("far away", "100 of 100 points lie beyond recording.max_coordinate=100000 m"),
])
def test_tiny_and_far_scans_fail_or_are_skipped_and_counted(damaged, tmp_path, capsys, damage, expected):
    path = scan_path(damaged, 3)
    data = np.fromfile(path, np.float32).reshape(-1, 4)
    if damage == "one point":
        data = data[:1]
    else:
        data = data[:100].copy()
        data[:, :3] = 1e12
    data.tofile(path)
    args = ["--dataset", "synthetic", "--root", damaged, *FAST]
    err = one_line_error(capsys, *args, "--out", tmp_path / "fail")
    assert "00/3:" in err and expected in err
    assert main([str(a) for a in [*args, "--out", tmp_path / "skip", "--on-error", "skip"]]) == 0
    summary = capsys.readouterr().out
    assert "skipped frames (1)" in summary and "frame 3" in summary
    samples, _, _ = read_manifest(tmp_path / "skip")
    with SampleReader(tmp_path / "skip") as reader:
        frames = {v["reference_frame"] for key in samples["key"] for v in reader.open(key).meta["views"]}
    assert 3 not in frames and len(samples) > 0


@pytest.mark.parametrize("workers", ["0", "-3", "many"])
def test_workers_must_be_at_least_one_or_auto(synthetic_recording, tmp_path, capsys, workers):
    with pytest.raises(SystemExit) as exit_info:
        main(["--dataset", "synthetic", "--root", str(synthetic_recording), "--out", str(tmp_path / "out"), "--workers", workers])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "argument --workers:" in err and workers in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("content", [None, b"not a torch file", b""])
def test_bad_descriptor_weights_are_one_line(synthetic_recording, tmp_path, capsys, content):
    weights = tmp_path / "weights.pth"
    if content is not None:
        weights.write_bytes(content)
    err = one_line_error(capsys, "--dataset", "synthetic", "--root", synthetic_recording, "--out", tmp_path / "out", *FAST,
                         "--descriptor", "minispinnet", "--descriptor-weights", weights)
    assert f"descriptor minispinnet (--descriptor-weights {weights}):" in err
    assert "Traceback" not in err


def test_unicode_and_spaces_in_sequence_names_are_curated(tmp_path, capsys):
    name = "00 séq ü"
    root = tmp_path / "recording"
    write_synthetic(root, frames=10, seed=3, sequences=(name,), lidar=LidarModel(beams=32, columns=900))
    out = tmp_path / "out"
    assert main(["--dataset", "synthetic", "--root", str(root), "--out", str(out), *FAST]) == 0
    samples, shards, _ = read_manifest(out)
    assert len(samples) > 0 and set(samples["sequence"]) == {name}  # the manifest keeps the name
    assert all(key.isascii() and " " not in key and "." not in key for key in samples["key"])
    assert all(shard.isascii() and " " not in shard for shard in shards["shard"])
    with SampleReader(out) as reader:
        assert {reader.open(key).meta["sequence"] for key in reader.keys} == {name}
    assert main(["--dataset", "synthetic", "--root", str(root), "--out", str(out), *FAST]) == 0  # done: skipped
    assert read_manifest(out)[0].equals(samples)


def test_safe_names_keep_distinct_names_distinct():
    from curate.output import safe_name

    assert safe_name("00") == "00" and safe_name("drive_0005-sync") == "drive_0005-sync"
    slugs = {safe_name(n) for n in ["00 séq ü", "00 seq u", "00-seq-u.", "日本"]}
    assert len(slugs) == 4 and all(s.isascii() and s.replace("-", "").replace("_", "").isalnum() for s in slugs)
