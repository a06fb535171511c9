"""The submap view cache: each view described once per sequence, samples byte-identical without it,
a resumed run reuses what an interrupted one described."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest

from curate.archive import SampleReader
from curate.cli import main
from curate.synth.layouts import write_synthetic
from curate.synth.lidar import LidarModel

# Views of 1-2 keyframes out of ~14, drawn into many samples: the same view recurs across samples.
SUBMAP = ["--dataset", "synthetic", "--kind", "submap", "--workers", "1", "--no-progress", "--sequences", "00",
          "--set", "features.voxel_size=0.5", "--set", "keyframes.min_distance=0.5", "--set", "search.f_max=2",
          "--set", "search.n_max=3", "--set", "search.beta=1"]


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("view_cache") / "recording"
    write_synthetic(root, frames=14, seed=3, sequences=("00",), lidar=LidarModel(beams=32, columns=900))
    return root


def curate(recording: Path, out: Path, *extra: str) -> None:
    assert main([*SUBMAP, "--root", str(recording), "--out", str(out), *extra]) == 0


def shard_digests(out: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted((out / "shards").glob("*.tar"))}


def views_of(out: Path) -> list[tuple[int, ...]]:
    with SampleReader(out) as reader:
        return [tuple(v["frames"]) for key in reader.keys for v in reader.open(key).meta["views"]]


def done(out: Path) -> dict:
    return json.loads((out / "state" / "synthetic-00-submap.done.json").read_text())


def test_samples_are_byte_identical_with_and_without_the_cache(recording, tmp_path):
    cached, uncached = tmp_path / "cached", tmp_path / "uncached"
    curate(recording, cached, "--keep-cache")
    curate(recording, uncached, "--no-view-cache")
    assert shard_digests(cached) and shard_digests(cached) == shard_digests(uncached)
    views = views_of(cached)
    entries = list((cached / "state" / "views").glob("*/view-*.npz"))
    # Views recur across samples, and each distinct one is described (and stored) once.
    assert len(set(views)) < len(views) and len(entries) == len(set(views))
    assert not (uncached / "state" / "views").exists()


def test_a_resumed_run_reuses_the_described_views(recording, tmp_path):
    out = tmp_path / "out"
    curate(recording, out, "--keep-cache")
    reference = shard_digests(out)
    assert done(out)["seconds"].get("descriptors", 0.0) > 0
    # An interrupted run: its shards and done marker gone, its state (search result, view cache) kept.
    shutil.rmtree(out / "shards")
    for path in [out / "manifest.parquet", out / "state" / "synthetic-00-submap.done.json"]:
        path.unlink()
    curate(recording, out, "--keep-cache")
    assert shard_digests(out) == reference
    assert done(out)["seconds"].get("descriptors", 0.0) == 0.0  # every view read back, none described


def test_a_different_feature_config_does_not_read_the_cache(recording, tmp_path):
    out = tmp_path / "out"
    curate(recording, out, "--keep-cache")
    other = tmp_path / "other"
    shutil.copytree(out / "state" / "views", other / "state" / "views")
    curate(recording, other, "--set", "features.alpha_s=0.1")
    assert done(other)["seconds"].get("descriptors", 0.0) > 0
    # Its own cache is removed when the sequence is done; the other config's entries are left alone.
    assert [p.name for p in (other / "state" / "views").iterdir()] == [p.name for p in (out / "state" / "views").iterdir()]
