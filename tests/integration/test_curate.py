"""The whole curation stage through its CLI: real KITTI, synthetic recordings, resume, bad input."""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import webdataset as wds
from scipy.spatial import cKDTree

from curate.archive import SampleReader, read_manifest
from curate.cli import main
from curate.sources import open_source
from curate.synth.layouts import write_synthetic
from curate.synth.lidar import LidarModel

# Small, fast settings: coarser voxels and FPFH keep it cheap; the logic under test is the same.
FAST = ["--set", "features.voxel_size=0.5", "--set", "keyframes.min_distance=0.5", "--no-progress", "--descriptor", "fpfh"]
SMALL_LIDAR = LidarModel(beams=32, columns=900)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synthetic")
    write_synthetic(root, frames=14, seed=3, sequences=("00", "01"), lidar=SMALL_LIDAR)
    return root


def curate(*args: str) -> int:
    return main([str(a) for a in args])


def samples_of(out: Path) -> dict[str, dict[str, np.ndarray]]:
    with SampleReader(out) as reader:
        result = {}
        for key in reader.keys:
            s = reader.open(key)
            result[key] = {"poses": s.poses, "view_sizes": s.view_sizes, "keypoints": s.keypoints,
                           "features": s.features, "meta": s.meta}
        return result


def assert_same_samples(a: Path, b: Path) -> None:
    sa, sb = samples_of(a), samples_of(b)
    assert list(sa) == list(sb)
    for key in sa:
        for name in ("poses", "view_sizes", "keypoints", "features"):
            np.testing.assert_array_equal(sa[key][name], sb[key][name], err_msg=f"{key} {name}")
        assert sa[key]["meta"] == sb[key]["meta"]


# --- real KITTI ---------------------------------------------------------------------------------


def test_kitti_scan_samples_have_ground_truth_poses_and_register(kitti_dataset, tmp_path):
    out = tmp_path / "out"
    assert curate("--dataset", "kitti", "--root", kitti_dataset, "--out", out, "--workers", 1,
                  "--set", "keyframes.min_distance=0.5", "--set", "search.beta=1", "--set", "output.store_dense=true",
                  "--descriptor", "fpfh", "--no-progress") == 0
    source = open_source("kitti", kitti_dataset, "00")
    samples, shards, run_info = read_manifest(out)
    assert len(samples) >= 3 and set(samples["split"]) == {"train"} and set(samples["kind"]) == {"scan"}
    with SampleReader(out) as reader:
        for key in reader.keys:
            sample = reader.open(key)
            frames = [v["reference_frame"] for v in sample.meta["views"]]
            np.testing.assert_array_equal(sample.poses, source.poses[frames])
            row = samples.set_index("key").loc[key]
            assert row["n_tokens"] == sample.n_tokens and row["n_views"] == len(frames)
            # Registered with their poses, the dense views lie on each other where they overlap, far
            # better than with the second view shifted by half a metre. Above-ground points only: the
            # rings a spinning LiDAR draws on flat ground match under any shift along the road.
            views = sample.views()
            world = [v.dense.astype(np.float64) @ v.pose[:3, :3].T + v.pose[:3, 3] for v in views]
            tree = cKDTree(world[0])
            near = (np.linalg.norm(views[1].dense, axis=1) < 25.0) & (views[1].dense[:, 2] > -1.2)
            registered = tree.query(world[1][near])[0]
            shifted = tree.query(world[1][near] + [0.5, 0.5, 0.0])[0]
            assert np.median(registered) < 0.3 and np.median(registered) < 0.6 * np.median(shifted), key
            assert (registered < 0.15).mean() > 2 * (shifted < 0.15).mean(), key
    # The shards table's checksums are the files' and WebDataset streams the same samples.
    for _, shard in shards.iterrows():
        assert hashlib.sha256((out / shard["shard"]).read_bytes()).hexdigest() == shard["sha256"]
    urls = [str(out / s) for s in shards["shard"]]
    streamed = [item["__key__"] for item in wds.WebDataset(urls, shardshuffle=False)]
    assert streamed == list(samples["key"])
    assert (out / "report" / "views.png").stat().st_size > 0
    assert run_info["config"]["scan"]["search"]["eps_overlap"] == 0.01  # the paper's KITTI scan row


def test_kitti_default_descriptor_is_rap_minispinnet(kitti_dataset, tmp_path):
    """No descriptor flags: 32-d unit-norm MiniSpinNet with the packaged weights in RAP's extraction convention,
    and per view K = floor(alpha_s V(4 v_d)) keypoints, clipped to the scan bounds [300, 10000]."""
    from rap_model.features.keypoints import occupied_voxels, remove_outliers, voxel_downsample

    out = tmp_path / "out"
    assert curate("--dataset", "kitti", "--root", kitti_dataset, "--out", out, "--workers", 1,
                  "--set", "search.n_max=2", "--set", "output.store_dense=true", "--no-progress") == 0
    samples, _, _ = read_manifest(out)
    assert len(samples) >= 1 and set(samples["descriptor"]) == {"minispinnet"} and set(samples["descriptor_dim"]) == {32}
    with SampleReader(out) as reader:
        for key in reader.keys:
            sample = reader.open(key)
            identity = sample.meta["descriptor"]
            assert {k: identity[k] for k in ("name", "dim", "weights", "convention", "patch_neighbours", "align",
                                             "radius", "patch_context", "frame")} == {
                "name": "minispinnet", "dim": 32, "weights": "packaged:minispinnet_3dmatch", "convention": "rap",
                "patch_neighbours": 512, "align": "z", "radius": 5.0, "patch_context": "unfiltered", "frame": "gravity"}
            assert sample.features.shape == (sample.n_tokens, 32)
            np.testing.assert_allclose(np.linalg.norm(sample.features, axis=1), 1.0, atol=1e-5)
            assert sample.meta["params"]["v_c"] == 1.0 and (sample.meta["params"]["k_min"], sample.meta["params"]["k_max"]) == (300, 10000)
            for view, size in zip(sample.views(), sample.view_sizes):
                # The view as describe_view samples it: rotated by its pose (z up), voxelized, outliers removed.
                level = voxel_downsample(view.dense.astype(np.float64) @ view.pose[:3, :3].T, 0.25)
                kept = remove_outliers(level, 20, 2.5)
                assert size == min(max(int(0.2 * occupied_voxels(kept, 1.0)), 300), 10000, len(kept)), key


# --- synthetic recordings -----------------------------------------------------------------------


def test_synthetic_scan_and_submap_samples(synthetic, tmp_path):
    out = tmp_path / "out"
    assert curate("--dataset", "synthetic", "--root", synthetic, "--out", out, "--kind", "both", "--workers", 1,
                  "--set", "submap.search.f_max=3", *FAST) == 0
    samples, _, _ = read_manifest(out)
    assert set(samples["kind"]) == {"scan", "submap"}
    assert set(samples[samples["sequence"] == "01"]["split"]) == {"val"}  # the synthetic preset validates on 01
    assert set(samples[samples["sequence"] == "00"]["split"]) == {"train"}
    with SampleReader(out) as reader:
        for key in samples["key"]:
            sample = reader.open(key)
            frames = [v["frames"] for v in sample.meta["views"]]
            flat = [f for view in frames for f in view]
            assert len(flat) == len(set(flat)), f"{key}: views share frames"
            assert all(np.all(np.diff(view) > 0) for view in frames)
            assert sample.features.shape == (sample.n_tokens, 33)
            overlap = np.array(sample.meta["overlap"])
            assert overlap.shape == (sample.n_views, sample.n_views)
            if sample.meta["kind"] == "scan":
                assert all(len(view) == 1 for view in frames)
    assert any(len(v["frames"]) > 1 for key in samples["key"][samples["kind"] == "submap"]
               for v in SampleReader(out).open(key).meta["views"])


def test_the_range_crop_applies_to_frames_that_are_not_deskewed(synthetic, tmp_path):
    # The synthetic recording is undistorted (no per-point time): no deskewing, and the crop still applies.
    out = tmp_path / "out"
    assert curate("--dataset", "synthetic", "--root", synthetic, "--out", out, "--workers", 1,
                  "--set", "deskew.max_range=25", "--set", "output.store_dense=true", *FAST) == 0
    with SampleReader(out) as reader:
        for key in reader.keys:
            for view in reader.open(key).views():
                assert np.linalg.norm(view.dense, axis=1).max() < 25.0, key
                assert np.linalg.norm(view.keypoints, axis=1).max() < 25.0, key


def test_same_seed_gives_same_samples_with_any_worker_count(synthetic, tmp_path, monkeypatch):
    one, two = tmp_path / "one", tmp_path / "two"
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert curate("--dataset", "synthetic", "--root", synthetic, "--out", one, "--workers", 1, *FAST) == 0
    assert curate("--dataset", "synthetic", "--root", synthetic, "--out", two, "--workers", 2, *FAST) == 0
    assert_same_samples(one, two)
    # Workers get one OpenMP thread each, this process's environment (what it starts later) is left alone.
    assert os.environ["OMP_NUM_THREADS"] == "3"
    other = tmp_path / "other"
    assert curate("--dataset", "synthetic", "--root", synthetic, "--out", other, "--workers", 1, "--seed", 7, *FAST) == 0
    assert [s["meta"]["views"] for s in samples_of(other).values()] != [s["meta"]["views"] for s in samples_of(one).values()]


def test_finished_sequences_are_skipped(synthetic, tmp_path, capsys):
    out = tmp_path / "out"
    assert curate("--dataset", "synthetic", "--root", synthetic, "--out", out, "--sequences", "00", "--workers", 1, *FAST) == 0
    before = {p.name: p.stat().st_mtime_ns for p in (out / "shards").iterdir()}
    assert curate("--dataset", "synthetic", "--root", synthetic, "--out", out, "--workers", 1, *FAST) == 0
    after = {p.name: p.stat().st_mtime_ns for p in (out / "shards").iterdir()}
    assert all(after[name] == t for name, t in before.items())  # sequence 00 was not redone
    samples, _, _ = read_manifest(out)
    assert set(samples["sequence"]) == {"00", "01"}  # the manifest covers both runs


def test_resume_after_kill_9_gives_the_uninterrupted_samples(synthetic, tmp_path):
    args = ["--dataset", "synthetic", "--root", synthetic, "--workers", "2", "--set", "output.shard_max_samples=1",
            "--set", "search.beta=1.5", *FAST]
    reference = tmp_path / "reference"
    assert curate(*args, "--out", reference) == 0

    out = tmp_path / "interrupted"
    cmd = [sys.executable, "-m", "curate.cli", *map(str, args), "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and not list((out / "shards").glob("*-000001.tar.json")):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the CLI and its workers, as a node failure would
    proc.wait()
    assert list((out / "shards").glob("*.tar.json")), "the run was killed before writing a shard"
    assert not (out / "manifest.parquet").exists()

    assert curate(*args, "--out", out) == 0
    assert not list((out / "shards").glob("*.tmp.*"))
    assert_same_samples(reference, out)
    samples, _, _ = read_manifest(out)
    assert samples["key"].is_unique


def test_deskew_lowers_point_error_tenfold(tmp_path):
    from curate.config import DeskewConfig
    from curate.stages.deskew import deskew_frame

    root = tmp_path / "distorted"
    write_synthetic(root, frames=4, seed=1, sequences=("00",), distorted=True, lidar=SMALL_LIDAR)
    source = open_source("synthetic", root, "00")
    assert not source.deskewed
    for index in (1, 3):
        frame = source.read(index)
        truth = np.load(root / "sequences" / "00" / "truth" / f"{index:06d}.npy")
        before = np.linalg.norm(frame.points - truth, axis=1).mean()
        fixed = deskew_frame(frame, source.times, source.poses, DeskewConfig(max_range=1e9))
        after = np.linalg.norm(fixed.points - truth, axis=1).mean()
        assert before > 0.05 and after * 10 <= before, (before, after)


def test_distorted_recording_is_curated_with_deskewing(tmp_path):
    root = tmp_path / "distorted"
    write_synthetic(root, frames=8, seed=1, sequences=("00",), distorted=True, lidar=SMALL_LIDAR)
    out = tmp_path / "out"
    assert curate("--dataset", "synthetic", "--root", root, "--out", out, "--workers", 1, *FAST) == 0
    samples, _, _ = read_manifest(out)
    meta = SampleReader(out).open(samples["key"][0]).meta
    assert meta["params"]["deskew"] == "auto" and meta["params"]["source_deskewed"] is False


# --- bad input ----------------------------------------------------------------------------------


@pytest.fixture
def kitti_copy(kitti_dataset, tmp_path) -> Path:
    root = tmp_path / "kitti"
    shutil.copytree(kitti_dataset, root)
    return root


def run_failing(capsys, *args) -> str:
    assert curate(*args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("curate: error:") and len(err.splitlines()) == 1, err
    return err


def scan_path(root: Path, frame: int) -> Path:
    return root / "sequences" / "00" / "velodyne" / f"{frame:06d}.bin"


@pytest.mark.parametrize("damage, expected", [
    ("truncate", "000003.bin"),
    ("empty", "000003.bin"),
    ("nan", "000003.bin"),
])
def test_bad_frame_fails_or_is_skipped(kitti_copy, tmp_path, capsys, damage, expected):
    path = scan_path(kitti_copy, 3)
    data = np.fromfile(path, np.float32).reshape(-1, 4)
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[:-6])
    elif damage == "empty":
        path.write_bytes(b"")
    else:
        data[100, 0] = np.nan
        data.tofile(path)
    args = ["--dataset", "kitti", "--root", kitti_copy, "--workers", 1, *FAST]
    err = run_failing(capsys, *args, "--out", tmp_path / "fail")
    assert expected in err
    assert curate(*args, "--out", tmp_path / "skip", "--on-error", "skip") == 0
    summary = capsys.readouterr().out
    assert "skipped frames (1)" in summary and "frame 3" in summary
    samples, _, _ = read_manifest(tmp_path / "skip")
    frames = {v["reference_frame"] for key in samples["key"] for v in SampleReader(tmp_path / "skip").open(key).meta["views"]}
    assert 3 not in frames and len(samples) > 0


def test_short_poses_file(kitti_copy, tmp_path, capsys):
    poses = kitti_copy / "poses" / "00.txt"
    poses.write_text("\n".join(poses.read_text().splitlines()[:4]) + "\n")
    err = run_failing(capsys, "--dataset", "kitti", "--root", kitti_copy, "--out", tmp_path / "out", *FAST)
    assert "00.txt" in err


def test_malformed_calib(kitti_copy, tmp_path, capsys):
    calib = kitti_copy / "sequences" / "00" / "calib.txt"
    calib.write_text("\n".join(line for line in calib.read_text().splitlines() if not line.startswith("Tr")) + "\n")
    err = run_failing(capsys, "--dataset", "kitti", "--root", kitti_copy, "--out", tmp_path / "out", *FAST)
    assert "calib.txt" in err


def test_unknown_sequence(kitti_dataset, tmp_path, capsys):
    err = run_failing(capsys, "--dataset", "kitti", "--root", kitti_dataset, "--out", tmp_path / "out",
                      "--sequences", "07", *FAST)
    assert "07" in err and "00" in err


def test_output_folder_with_another_config_is_refused_and_left_intact(synthetic, tmp_path, capsys):
    out = tmp_path / "out"
    assert curate("--dataset", "synthetic", "--root", synthetic, "--out", out, "--workers", 1, *FAST) == 0
    capsys.readouterr()
    before = {p.name: p.read_bytes() for p in (out / "shards").iterdir()}
    manifest = (out / "manifest.parquet").read_bytes()
    err = run_failing(capsys, "--dataset", "synthetic", "--root", synthetic, "--out", out, "--workers", 1, *FAST,
                      "--set", "search.d_max=20")
    assert "curate.yaml" in err and "different" in err
    assert {p.name: p.read_bytes() for p in (out / "shards").iterdir()} == before
    assert (out / "manifest.parquet").read_bytes() == manifest


def test_bad_config_values_are_named(synthetic, tmp_path, capsys):
    err = run_failing(capsys, "--dataset", "synthetic", "--root", synthetic, "--out", tmp_path / "o",
                      "--set", "search.n_max=1", "--set", "search.n_min=2")
    assert "n_min" in err
    err = run_failing(capsys, "--dataset", "synthetic", "--root", synthetic, "--out", tmp_path / "o",
                      "--set", "search.bogus=1")
    assert "bogus" in err
    config = tmp_path / "c.yaml"
    config.write_text("search: [1, 2\n")
    err = run_failing(capsys, "--dataset", "synthetic", "--root", synthetic, "--out", tmp_path / "o", "--config", config)
    assert "c.yaml" in err
    err = run_failing(capsys, "--dataset", "nosuch", "--root", synthetic, "--out", tmp_path / "o")
    assert "nosuch" in err


def test_a_bug_keeps_its_traceback(tmp_path, monkeypatch):
    """curate exits 2 on CurationError only (bad input); any other exception is a bug and propagates."""
    from curate import cli as curate_cli

    def boom(argv):
        raise ValueError("boom")

    monkeypatch.setattr(curate_cli, "run_curate", boom)
    with pytest.raises(ValueError, match="boom"):
        curate("--dataset", "synthetic", "--root", tmp_path, "--out", tmp_path / "o")
