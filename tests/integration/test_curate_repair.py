"""Issue 16, row 1: a rerun after damage to a finished output folder never deletes a shard that
verifies, moves aside the ones that do not, and rebuilds their samples: it ends with the uninterrupted
run's manifest."""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd
import pytest

from curate.archive import read_manifest
from curate.cli import main
from curate.synth.layouts import write_synthetic
from curate.synth.lidar import LidarModel

FAST = ["--set", "features.voxel_size=0.5", "--set", "keyframes.min_distance=0.5", "--no-progress", "--descriptor", "fpfh",
        "--set", "output.shard_max_samples=2", "--workers", "1"]


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> tuple[Path, list[str]]:
    root = tmp_path_factory.mktemp("repair")
    write_synthetic(root / "recording", frames=14, seed=3, sequences=("00",), lidar=LidarModel(beams=32, columns=900))
    args = ["--dataset", "synthetic", "--root", str(root / "recording"), *FAST]
    assert main([*args, "--out", str(root / "reference")]) == 0
    return root / "reference", args


def copy_of(reference: Path, tmp_path: Path) -> Path:
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    return out


def middle_shard(out: Path) -> Path:
    tars = sorted((out / "shards").glob("*.tar"))
    assert len(tars) >= 3, "the fixture should make several shards"
    return tars[len(tars) // 2]


def same_manifest(a: Path, b: Path) -> None:
    sa, ha, _ = read_manifest(a)
    sb, hb, _ = read_manifest(b)
    pd.testing.assert_frame_equal(sa, sb)
    pd.testing.assert_frame_equal(ha, hb)


def test_truncated_sidecar_keeps_the_shard_that_verifies(finished, tmp_path, capsys):
    reference, args = finished
    out = copy_of(reference, tmp_path)
    tar = middle_shard(out)
    original = tar.read_bytes()
    sidecar = tar.with_name(tar.name + ".json")
    sidecar.write_bytes(sidecar.read_bytes()[:40])
    capsys.readouterr()

    assert main([*args, "--out", str(out)]) == 0
    assert tar.read_bytes() == original  # never deleted nor rewritten: its bytes match shards.parquet
    assert sidecar.read_bytes() == (reference / "shards" / sidecar.name).read_bytes()  # rebuilt exactly
    same_manifest(reference, out)
    assert not (out / "quarantine").exists()


def test_corrupt_shard_is_moved_aside_and_rebuilt(finished, tmp_path, capsys):
    reference, args = finished
    out = copy_of(reference, tmp_path)
    tar = middle_shard(out)
    data = bytearray(tar.read_bytes())
    data[700] ^= 0x40
    tar.write_bytes(bytes(data))
    sidecar = tar.with_name(tar.name + ".json")
    sidecar.write_bytes(sidecar.read_bytes()[:40])
    capsys.readouterr()

    assert main([*args, "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert tar.name in err and "quarantine" in err
    assert (out / "quarantine" / tar.name).read_bytes() == bytes(data)  # kept aside, not deleted
    assert tar.read_bytes() == (reference / "shards" / tar.name).read_bytes()  # rebuilt byte for byte
    same_manifest(reference, out)


def test_deleted_shards_of_a_finished_sequence_are_rebuilt(finished, tmp_path, capsys):
    reference, args = finished
    out = copy_of(reference, tmp_path)
    tars = sorted((out / "shards").glob("*.tar"))
    for tar in (tars[0], tars[-1]):  # a gap at the start and a lost last shard
        tar.unlink()
    assert main([*args, "--out", str(out)]) == 0
    assert "samples in complete shards" in capsys.readouterr().err
    for tar in tars:
        assert tar.read_bytes() == (reference / "shards" / tar.name).read_bytes()
    same_manifest(reference, out)
