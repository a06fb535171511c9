"""Export to RAP's training-data layout and read it back (issue 15, part 4).

RAP's PointCloudDataset (rectified_point_flow/data/dataset.py) imports trimesh and h5py at module
level, neither of which this project depends on, so it cannot run here: `rap_dataset_fragments` below
REIMPLEMENTS its reading rules (the split file, sorted `*.ply` per fragment read as PLY vertices,
`features_<part>.npy` beside each, `num_points/<split>.txt` in the same order; for HDF5 the
`/data_split/<dataset>/<split>` keys and the sorted part groups with `vertices`/`features`), written
independently of curate.rap_format's own reader."""

import glob
import os
from pathlib import Path

import numpy as np
import pytest

from curate.archive import SampleReader
from curate.cli import main as curate_main


def _ply_vertices(path: Path) -> np.ndarray:
    """Binary little-endian PLY vertices (what trimesh's load_ply returns as "vertices")."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[1] == "format binary_little_endian 1.0"
    n = int(next(line for line in header if line.startswith("element vertex")).split()[-1])
    types = {"double": "<f8", "float": "<f4"}
    props = [line.split() for line in header if line.startswith("property")]
    dtype = np.dtype([(name, types[kind]) for _, kind, name in props])
    table = np.frombuffer(data[end:], dtype=dtype, count=n)
    return np.stack([table[a].astype(np.float64) for a in "xyz"], axis=1)


def rap_dataset_fragments(dataset_dir: Path, split: str):
    """dataset.py's folder rules: (fragment, [(points, features)]) per line of data_split/<split>.txt."""
    frags = [line.strip() for line in (dataset_dir / "data_split" / f"{split}.txt").read_text().splitlines() if line.strip()]
    num_points = [int(line) for line in (dataset_dir / "num_points" / f"{split}.txt").read_text().split()]
    assert len(num_points) == len(frags)
    out = []
    for frag, n_points in zip(frags, num_points):
        plies = sorted(glob.glob(os.path.join(dataset_dir, frag, "*.ply")))
        assert 2 <= len(plies) <= 64
        parts = []
        for ply in plies:
            stem = os.path.splitext(os.path.basename(ply))[0]
            features = np.load(os.path.join(dataset_dir, frag, f"features_{stem}.npy"))
            parts.append((_ply_vertices(Path(ply)), features))
        assert sum(len(p) for p, _ in parts) == n_points
        out.append((frag, parts))
    return out


@pytest.fixture(scope="module")
def samples(curated_synthetic):
    with SampleReader(curated_synthetic) as reader:
        return {key: reader.open(key, dense=False) for key in reader.keys}


def test_export_rap_folder_layout_and_frames(curated_synthetic, samples, tmp_path):
    root = tmp_path / "rap_data"
    assert curate_main(["export", str(curated_synthetic), "--format", "rap-folder", "--to", str(root), "--no-progress"]) == 0
    dataset_dir = root / "synthetic"
    seen = set()
    for split, frame in (("train", "world"), ("val", "view")):
        fragments = rap_dataset_fragments(dataset_dir, split)
        assert fragments
        for frag, parts in fragments:
            key = frag.removesuffix("_processed")
            sample = samples[key]
            assert sample.meta["split"] == split and len(parts) == sample.n_views
            for j, ((points, features), view) in enumerate(zip(parts, sample.views())):
                assert features.dtype == np.float32 and features.shape == (len(view.keypoints), 33)
                np.testing.assert_array_equal(features, view.features)
                pose = np.loadtxt(dataset_dir / frag / f"pose_part_{j:02d}.txt")
                np.testing.assert_array_equal(pose, view.pose)
                expected = view.keypoints @ view.pose[:3, :3].T + view.pose[:3, 3] if frame == "world" else view.keypoints
                np.testing.assert_allclose(points, expected, atol=1e-9)
            seen.add(key)
    assert seen == set(samples)
    # --frame view puts the training parts in their view frames too.
    view_root = tmp_path / "rap_view"
    assert curate_main(["export", str(curated_synthetic), "--format", "rap-folder", "--to", str(view_root),
                        "--frame", "view", "--no-progress"]) == 0
    frag, parts = rap_dataset_fragments(view_root / "synthetic", "train")[0]
    np.testing.assert_allclose(parts[0][0], samples[frag.removesuffix("_processed")].views()[0].keypoints, atol=1e-9)


def _assert_same(imported_dir, samples, atol):
    with SampleReader(imported_dir) as reader:
        assert set(reader.keys) == set(samples)
        for key in reader.keys:
            back, original = reader.open(key, dense=False), samples[key]
            assert back.meta["split"] == original.meta["split"]
            np.testing.assert_array_equal(back.view_sizes, original.view_sizes)
            np.testing.assert_array_equal(back.poses, original.poses)
            np.testing.assert_array_equal(back.features, original.features)
            np.testing.assert_allclose(back.keypoints, original.keypoints, atol=atol, rtol=0)
            np.testing.assert_allclose(back.meta["overlap"], original.meta["overlap"])
            assert back.meta["descriptor"]["name"] == original.meta["descriptor"]["name"]


def test_round_trip_folder(curated_synthetic, samples, tmp_path):
    root = tmp_path / "rap_data"
    assert curate_main(["export", str(curated_synthetic), "--format", "rap-folder", "--to", str(root), "--no-progress"]) == 0
    back = tmp_path / "back"
    assert curate_main(["--source", "rap", "--root", str(root), "--out", str(back), "--no-progress"]) == 0
    _assert_same(back, samples, atol=2e-5)  # world-frame parts: float32 keypoints through float64 world coordinates
    # The imported folder is a training dataset like any curated one (and mixes with its source: one descriptor).
    from train.cli import train_main

    repo = Path(__file__).resolve().parents[2]
    assert train_main(["--config", str(repo / "configs" / "tiny.yaml"),
                       f"data.manifests=[{{path: {back}}}, {{path: {curated_synthetic}}}]", f"out_dir={tmp_path / 'run'}",
                       "loop.max_steps=1", "loop.tensorboard=false", "data.max_tokens=1200", "loop.val_every=0"]) == 0


def test_foreign_rap_root_without_our_metadata(curated_synthetic, samples, tmp_path):
    """RAP data written by RAP's tools carry no rap_train_meta.json: poses, frames by RAP's convention."""
    root = tmp_path / "rap_data"
    assert curate_main(["export", str(curated_synthetic), "--format", "rap-folder", "--to", str(root), "--no-progress"]) == 0
    for meta in root.glob("synthetic/*/rap_train_meta.json"):
        meta.unlink()
    (root / "synthetic" / "rap_export.json").unlink()
    back = tmp_path / "back"
    assert curate_main(["--source", "rap", "--root", str(root), "--out", str(back), "--descriptor", "fpfh",
                        "--no-progress"]) == 0
    with SampleReader(back) as reader:
        assert len(reader.keys) == len(samples)
        for key in reader.keys:
            sample = reader.open(key, dense=False)
            original = samples[key.removeprefix("synthetic_")]
            np.testing.assert_array_equal(sample.features, original.features)
            np.testing.assert_allclose(sample.keypoints, original.keypoints, atol=2e-5, rtol=0)
            assert sample.meta["source"]["frame"] == ("world" if original.meta["split"] == "train" else "view")
            overlap = np.asarray(sample.meta["overlap"])
            assert overlap.shape == (sample.n_views,) * 2 and np.allclose(np.diag(overlap), 1)


def test_view_frame_part_without_pose_is_refused(curated_synthetic, tmp_path, capsys):
    root = tmp_path / "rap_data"
    assert curate_main(["export", str(curated_synthetic), "--format", "rap-folder", "--to", str(root), "--no-progress"]) == 0
    val = (root / "synthetic" / "data_split" / "val.txt").read_text().split()[0]
    (root / "synthetic" / val / "pose_part_01.txt").unlink()
    assert curate_main(["--source", "rap", "--root", str(root), "--out", str(tmp_path / "back"), "--no-progress"]) == 2
    assert "without pose_part_01.txt: no ground truth" in capsys.readouterr().err
    assert not (tmp_path / "back" / "manifest.parquet").exists()


def test_round_trip_hdf5(curated_synthetic, samples, tmp_path):
    h5py = pytest.importorskip("h5py")
    root = tmp_path / "rap_h5"
    assert curate_main(["export", str(curated_synthetic), "--format", "rap-hdf5", "--to", str(root), "--no-progress"]) == 0
    path = root / "synthetic" / "synthetic.hdf5"  # datamodule.py: <name>/<name>.hdf5 comes first
    with h5py.File(path, "r") as h5:  # dataset.py's HDF5 rules
        for split in ("train", "val"):
            frags = [r.decode() for r in h5["data_split"]["synthetic"][split][:]]
            assert len(h5["num_points"]["synthetic"][split]) == len(frags)
            for frag in frags:
                original = samples[frag]
                parts = sorted(h5[frag].keys())
                assert len(parts) == original.n_views
                for name, view in zip(parts, original.views()):
                    np.testing.assert_array_equal(h5[frag][name]["features"][:], view.features)
                    vertices = h5[frag][name]["vertices"][:]
                    if split == "val":
                        np.testing.assert_allclose(vertices, view.keypoints, atol=1e-9)
    back = tmp_path / "back"
    assert curate_main(["--source", "rap", "--root", str(root), "--out", str(back), "--no-progress"]) == 0
    _assert_same(back, samples, atol=2e-5)
