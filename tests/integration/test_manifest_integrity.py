"""Issue 16, row 3: single-bit flips of manifest.parquet are refused everywhere it is read (reader,
`curate inspect`, training) with one line naming the file; the column ranges are checked on load (row
named) even without the checksum; `curate verify` lists every problem."""

from __future__ import annotations

import random
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from curate.archive import ArchiveError, SampleReader, read_manifest
from curate.cli import main as curate_main
from train.cli import train_main

REPO = Path(__file__).resolve().parents[2]
TINY = REPO / "configs" / "tiny.yaml"


@pytest.fixture
def folder(curated_synthetic, tmp_path) -> Path:
    out = tmp_path / "curated"
    shutil.copytree(curated_synthetic, out)
    return out


def flip(path: Path, bit: int) -> None:
    data = bytearray(path.read_bytes())
    data[bit // 8] ^= 1 << (bit % 8)
    path.write_bytes(bytes(data))


def test_every_single_bit_flip_is_refused_by_every_reader(folder, capsys):
    manifest = folder / "manifest.parquet"
    original = manifest.read_bytes()
    bits = random.Random(16).sample(range(8 * len(original)), 40)
    for bit in bits:
        manifest.write_bytes(original)
        flip(manifest, bit)
        with pytest.raises(ArchiveError, match="manifest.parquet"):
            read_manifest(folder)
        with pytest.raises(ArchiveError, match="manifest.parquet"):
            SampleReader(folder).keys
        capsys.readouterr()
        assert curate_main(["inspect", str(folder)]) == 2, f"bit {bit}"
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "manifest.parquet" in err, err
    manifest.write_bytes(original)
    assert len(read_manifest(folder)[0]) > 0


def silent_flip(path: Path) -> int:
    """A bit whose flip parquet reads without complaint and that changes the values read (the flips
    that went unnoticed before the checksum)."""
    original = path.read_bytes()
    table = pq.read_table(path)
    for bit in random.Random(3).sample(range(8 * len(original)), 8 * len(original)):
        flip(path, bit)
        try:
            changed = not pq.read_table(path).equals(table)
        except Exception:  # noqa: BLE001 - pyarrow raises many kinds on a damaged file
            changed = False
        if changed:
            return bit
        path.write_bytes(original)
    raise AssertionError("no silent bit flip found")


def test_training_refuses_a_flipped_manifest(folder, tmp_path, capsys):
    silent_flip(folder / "manifest.parquet")
    code = train_main(["--config", str(TINY), f"data.manifests=[{{path: {folder}}}]", f"out_dir={tmp_path / 'run'}",
                       "loop.max_steps=1", "loop.tensorboard=false", "loop.val_every=0"])
    assert code == 2
    err = capsys.readouterr().err
    assert "manifest.parquet" in err and "Traceback" not in err


def rewrite(folder: Path, column: str, change) -> None:
    """Rewrite manifest.parquet with one value changed, as an editor would, without the checksum."""
    path = folder / "manifest.parquet"
    table = pq.read_table(path)
    values = table.column(column).to_pylist()
    values[1] = change(values[1])
    table = table.set_column(table.column_names.index(column), column, pa.array(values, table.schema.field(column).type))
    pq.write_table(table, path)
    (folder / "manifest.sha256").unlink()


@pytest.mark.parametrize("column, change, message", [
    ("n_tokens", lambda v: 4_600_000_000, "size_keypoints does not match"),
    ("n_tokens", lambda v: v + 1, "size_keypoints does not match"),
    ("n_views", lambda v: v + 2, "does not match n_views"),
    ("span_size", lambda v: v + 10**9, "outside its shard"),
    ("offset_keypoints", lambda v: -5, "outside the sample's span"),
    ("max_view_tokens", lambda v: 0, "max_view_tokens"),
])
def test_column_ranges_are_checked_on_load(folder, column, change, message):
    key = pq.read_table(folder / "manifest.parquet").column("key")[1].as_py()
    rewrite(folder, column, change)
    with pytest.raises(ArchiveError, match=f"manifest.parquet: row 1 \\(sample {key}\\): .*{message}"):
        read_manifest(folder)


def test_verify_lists_every_problem(folder):
    command = [sys.executable, "-m", "curate.cli", "verify", str(folder)]
    clean = subprocess.run(command, capture_output=True, text=True)
    assert clean.returncode == 0, clean.stdout + clean.stderr

    shards = sorted((folder / "shards").glob("*.tar"))
    flip(shards[0], 8 * 1500)
    (shards[1].with_name(shards[1].name + ".json")).write_text("{")
    flip(folder / "manifest.parquet", 8 * 300)
    damaged = subprocess.run(command, capture_output=True, text=True)
    assert damaged.returncode == 1
    lines = damaged.stdout.strip().splitlines()
    assert any("manifest.parquet" in line and "manifest.sha256" in line for line in lines), lines
    assert any(shards[0].name in line and "sha256" in line for line in lines), lines
    assert any(shards[1].name + ".json" in line for line in lines), lines
    assert "Traceback" not in damaged.stderr
