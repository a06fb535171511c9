"""RAP's on-disk training data, both ways: export curated samples for RAP's training code, and read a
RAP data root back as a curated dataset.
(Over 350 lines: both directions (export, import) and both layouts (folder, HDF5) share the one set
of layout rules taken from RAP's dataset.py; split, they would drift apart.)

The layout is the one PRBonn/RAP's `rectified_point_flow/data/dataset.py` (PointCloudDataset) and
`datamodule.py` (PointCloudDataModule) read, and `dataset_process/utils/io_utils.py` writes:

    DATA_ROOT/<dataset>/data_split/{train,val}.txt   fragment paths relative to DATA_ROOT/<dataset>, one a line
    DATA_ROOT/<dataset>/num_points/{train,val}.txt   total points per fragment, same order (the dynamic batcher's estimate)
    DATA_ROOT/<dataset>/<key>_processed/part_XX.ply           one part (view): binary PLY, vertex x y z
    DATA_ROOT/<dataset>/<key>_processed/features_part_XX.npy  (K_i, D) float32, one row per vertex
    DATA_ROOT/<dataset>/<key>_processed/pose_part_XX.txt      4x4 world-from-view (np.loadtxt)
  or, rap-hdf5, one file DATA_ROOT/<dataset>/<dataset>.hdf5 with
    /data_split/<dataset>/{train,val}      fragment keys (bytes; RAP's converter drops "_processed")
    /num_points/<dataset>/{train,val}      int32 totals
    /<key>/<part>/{vertices, features, pose}

A part's points are keypoints; RAP's loader uses them as stored (no resampling, `_sample_points`).
Frames, as RAP expects them: training fragments are stored registered in the world frame (its
`_transform` centres the largest part, rotates and scales in training), validation fragments in each
view's own frame (in "val" it rotates nothing, so the parts are the unregistered input, as RAP's
demo.py writes user scans into a val split). `frame=` ("world" or "view") overrides both. The poses
in `pose_part_XX.txt` are world-from-view in either case, so the ground truth is never lost.

Beside RAP's files an export writes `rap_train_meta.json` into each fragment folder (an HDF5 attribute
of the fragment group) with the sample's curation metadata, and `rap_export.json` per dataset with the
frames used; RAP's reader ignores both (it globs `*.ply` and reads `features_<part>.npy`), and
`import_rap` uses them where present and RAP's conventions where not.

RAP's dataset.py needs trimesh and h5py at import; neither is a dependency here, so the tests read an
export with a reimplementation of its reading rules (`read_rap_root`), not with RAP's class itself.
"""

from __future__ import annotations

import glob
import sys
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rap_model.atomic_io import atomic_write, write_atomic

from .archive import SampleReader
from .archive.errors import ArchiveError
from .archive.manifest import sample_row, write_manifest
from .archive.sample_format import encode_sample
from .archive.shards import ShardWriter
from .errors import CurationError

FORMATS = ("rap-folder", "rap-hdf5")
FRAMES = ("world", "view")
DEFAULT_FRAMES = {"train": "world", "val": "view"}
SPLITS = ("train", "val")
META_FILE = "rap_train_meta.json"
EXPORT_FILE = "rap_export.json"
PROCESSED = "_processed"


class RapFormatError(CurationError):
    """A RAP data root that cannot be written or read (one line, naming the path)."""


def _h5py():
    try:
        import h5py
    except ImportError:
        raise RapFormatError("the rap-hdf5 format needs h5py: pip install 'rap-train[rap]'") from None
    return h5py


# --------------------------------------------------------------------------------------------------
# PLY (binary little-endian, double x y z: what open3d writes, and what trimesh's load_ply reads)


def ply_bytes(points: np.ndarray) -> bytes:
    points = np.ascontiguousarray(points, dtype="<f8")
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(points)}\nproperty double x\nproperty double y\nproperty double z\nend_header\n")
    return header.encode("ascii") + points.tobytes()


def read_ply_points(path: Path) -> np.ndarray:
    """(P, 3) float64 vertices of a PLY (any layout open3d reads)."""
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.io.read_point_cloud(str(path))
    points = np.asarray(cloud.points, dtype=np.float64)
    if len(points) == 0:
        raise RapFormatError(f"{path}: no vertices read")
    return points


# --------------------------------------------------------------------------------------------------
# Export


@dataclass
class ExportSummary:
    datasets: dict[str, dict[str, int]]  # dataset -> split -> samples
    frames: dict[str, str]
    paths: list[Path]


def export_rap(curated: str | Path, to: str | Path, format: str = "rap-folder", frame: str | None = None,
               progress=None) -> ExportSummary:
    """Write the samples of the curated folder `curated` under the data root `to` in RAP's layout."""
    if format not in FORMATS:
        raise RapFormatError(f"unknown export format {format!r}; choose one of {', '.join(FORMATS)}")
    if frame is not None and frame not in FRAMES:
        raise RapFormatError(f"unknown frame {frame!r}; choose one of {', '.join(FRAMES)}")
    frames = {split: frame or DEFAULT_FRAMES[split] for split in SPLITS}
    h5py = _h5py() if format == "rap-hdf5" else None
    to = Path(to)
    counts: dict[str, dict[str, int]] = {}
    fragments: dict[str, dict[str, list[tuple[str, int]]]] = {}  # dataset -> split -> [(fragment, points)]
    h5_files: dict[str, object] = {}
    paths: list[Path] = []
    try:
        with SampleReader(curated) as reader:
            for i, key in enumerate(reader.keys):
                sample = reader.open(key, dense=False)
                dataset, split = str(sample.meta["dataset"]), str(sample.meta["split"])
                if split not in SPLITS:
                    raise RapFormatError(f"{curated}: sample {key} has split {split!r}, RAP reads {', '.join(SPLITS)}")
                root = to / dataset
                views = sample.views()
                parts = [(f"part_{j:02d}", _in_frame(v.keypoints, v.pose, frames[split]), v.features, v.pose)
                         for j, v in enumerate(views)]
                meta = {**sample.meta, "key": key, "rap_frame": frames[split]}
                if h5py is None:
                    fragment = key + PROCESSED
                    folder = root / fragment
                    folder.mkdir(parents=True, exist_ok=True)
                    for name, points, features, pose in parts:
                        write_atomic(folder / f"{name}.ply", ply_bytes(points))
                        with atomic_write(folder / f"features_{name}.npy") as f:
                            np.save(f, np.ascontiguousarray(features, dtype=np.float32))
                        write_atomic(folder / f"pose_{name}.txt", _pose_text(pose))
                    write_atomic(folder / META_FILE, json.dumps(meta, indent=1, default=_json_default) + "\n")
                else:
                    fragment = key
                    if dataset not in h5_files:
                        root.mkdir(parents=True, exist_ok=True)
                        path = root / f"{dataset}.hdf5"
                        h5_files[dataset] = (h5py.File(_temporary(path), "w"), path)
                    h5 = h5_files[dataset][0]
                    group = h5.create_group(fragment)
                    group.attrs[META_FILE] = json.dumps(meta, default=_json_default)
                    for name, points, features, pose in parts:
                        part = group.create_group(name[len("part_"):])  # "00", "01", ...: sorted is view order
                        part.create_dataset("vertices", data=np.asarray(points, dtype=np.float64))
                        part.create_dataset("features", data=np.asarray(features, dtype=np.float32))
                        part.create_dataset("pose", data=np.asarray(pose, dtype=np.float64))
                fragments.setdefault(dataset, {s: [] for s in SPLITS})[split].append((fragment, sample.n_tokens))
                counts.setdefault(dataset, {s: 0 for s in SPLITS})[split] += 1
                if progress is not None:
                    progress(i + 1, len(reader.keys), key)
        for dataset, by_split in fragments.items():
            root = to / dataset
            info = {"format": "rap-train rap-export", "layout": format, "frames": frames,
                    "curated": str(Path(curated).resolve()), "samples": counts[dataset]}
            if h5py is None:
                for split, entries in by_split.items():
                    (root / "data_split").mkdir(parents=True, exist_ok=True)
                    (root / "num_points").mkdir(parents=True, exist_ok=True)
                    write_atomic(root / "data_split" / f"{split}.txt", "".join(f"{f}\n" for f, _ in entries))
                    write_atomic(root / "num_points" / f"{split}.txt", "".join(f"{n}\n" for _, n in entries))
            else:
                h5 = h5_files[dataset][0]
                for split, entries in by_split.items():
                    h5.create_dataset(f"data_split/{dataset}/{split}", data=[f.encode() for f, _ in entries])
                    h5.create_dataset(f"num_points/{dataset}/{split}", data=np.array([n for _, n in entries], np.int32))
                h5.attrs[EXPORT_FILE] = json.dumps(info)
            write_atomic(root / EXPORT_FILE, json.dumps(info, indent=1) + "\n")
            paths.append(root)
        for dataset, (h5, path) in h5_files.items():
            h5.close()
            os.replace(_temporary(path), path)
        h5_files.clear()
    finally:
        for h5, path in h5_files.values():  # an interrupted HDF5 export leaves no final file
            h5.close()
            Path(_temporary(path)).unlink(missing_ok=True)
    return ExportSummary(counts, frames, paths)


def _temporary(path: Path) -> str:
    return str(path) + ".tmp"


def _in_frame(keypoints: np.ndarray, pose: np.ndarray, frame: str) -> np.ndarray:
    points = np.asarray(keypoints, dtype=np.float64)
    return points @ pose[:3, :3].T + pose[:3, 3] if frame == "world" else points


def _pose_text(pose: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.17g}" for v in row) + "\n" for row in np.asarray(pose, dtype=np.float64))


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


# --------------------------------------------------------------------------------------------------
# Reading a RAP data root (RAP's rules) and importing it as a curated dataset


@dataclass
class RapPart:
    name: str
    points: np.ndarray  # (K, 3) float64, as stored
    features: np.ndarray | None  # (K, D) float32
    pose: np.ndarray | None  # (4, 4) world-from-view, when stored


@dataclass
class RapFragment:
    dataset: str
    split: str
    fragment: str
    parts: list[RapPart]
    meta: dict | None  # rap_train_meta.json, when written by export_rap
    frame: str  # the frame the parts are stored in


def dataset_paths(data_root: Path) -> dict[str, Path]:
    """RAP's datamodule discovery (datamodule.py `_initialize_dataset_paths`): each folder of the root
    is a dataset, read from `<name>/<name>.hdf5` when that exists, else as folders; a root-level
    `<name>.hdf5` is a dataset too."""
    if not data_root.is_dir():
        raise RapFormatError(f"{data_root}: no such RAP data root")
    names = {p.name for p in data_root.iterdir() if p.is_dir()} | \
        {p.name.split(".")[0] for p in data_root.iterdir() if p.suffix == ".hdf5"}
    found = {}
    for name in sorted(names):
        folder = data_root / name
        if (folder / f"{name}.hdf5").is_file():
            found[name] = folder / f"{name}.hdf5"
        elif folder.is_dir():
            found[name] = folder
        elif (data_root / f"{name}.hdf5").is_file():
            found[name] = data_root / f"{name}.hdf5"
    return found


def _split_lines(folder: Path, split: str) -> list[str]:
    """dataset.py `_build_fragment_list`: data_split/<split>.txt, else <split>_random.txt."""
    for name in (f"{split}.txt", f"{split}_random.txt"):
        path = folder / "data_split" / name
        if path.is_file() and path.stat().st_size > 0:
            return [line.strip() for line in path.read_text().splitlines() if line.strip()]
    return []


def _frames_of(export_info: dict | None) -> dict[str, str]:
    return dict((export_info or {}).get("frames") or DEFAULT_FRAMES)


def read_rap_root(data_root: str | Path, min_parts: int = 2, max_parts: int = 64):
    """Every fragment of a RAP data root, by RAP's reading rules (dataset.py): parts = sorted
    `*.ply` of the fragment folder with `features_<part>.npy` beside each, or the sorted part groups of
    the HDF5 fragment with `vertices` and `features`; fragments outside [min_parts, max_parts] skipped."""
    data_root = Path(data_root)
    for dataset, path in dataset_paths(data_root).items():
        if path.suffix == ".hdf5":
            yield from _read_hdf5(dataset, path, min_parts, max_parts)
            continue
        info_path = path / EXPORT_FILE
        frames = _frames_of(json.loads(info_path.read_text()) if info_path.is_file() else None)
        for split in SPLITS:
            for fragment in _split_lines(path, split):
                folder = path / fragment
                plies = sorted(glob.glob(os.path.join(folder, "*.ply")))
                if not min_parts <= len(plies) <= max_parts:
                    continue
                parts = []
                for ply in map(Path, plies):
                    stem = ply.stem
                    feature_path, pose_path = folder / f"features_{stem}.npy", folder / f"pose_{stem}.txt"
                    features = np.load(feature_path, allow_pickle=False) if feature_path.is_file() else None
                    pose = np.loadtxt(pose_path, dtype=np.float64) if pose_path.is_file() else None
                    parts.append(RapPart(stem, read_ply_points(ply), features, pose))
                meta_path = folder / META_FILE
                meta = json.loads(meta_path.read_text()) if meta_path.is_file() else None
                yield RapFragment(dataset, split, fragment, parts, meta, (meta or {}).get("rap_frame", frames[split]))


def _read_hdf5(dataset: str, path: Path, min_parts: int, max_parts: int):
    h5py = _h5py()
    with h5py.File(path, "r") as h5:
        info = json.loads(h5.attrs[EXPORT_FILE]) if EXPORT_FILE in h5.attrs else None
        frames = _frames_of(info)
        for split in SPLITS:
            splits = h5["data_split"][dataset] if "data_split" in h5 and dataset in h5["data_split"] else {}
            key = split if split in splits else f"{split}_random"
            if key not in splits:
                continue
            for fragment in (raw.decode() for raw in splits[key][:]):
                if fragment not in h5:
                    continue
                group = h5[fragment]
                names = sorted(group.keys())  # dataset.py _load_from_h5: sorted(group.keys())
                if not min_parts <= len(names) <= max_parts:
                    continue
                parts = [RapPart(f"part_{name}", np.asarray(group[name]["vertices"][:], dtype=np.float64),
                                 np.asarray(group[name]["features"][:]) if "features" in group[name] else None,
                                 np.asarray(group[name]["pose"][:], dtype=np.float64) if "pose" in group[name] else None)
                         for name in names]
                meta = json.loads(group.attrs[META_FILE]) if META_FILE in group.attrs else None
                yield RapFragment(dataset, split, fragment, parts, meta, (meta or {}).get("rap_frame", frames[split]))


def import_rap(data_root: str | Path, out: str | Path, *, dataset: str | None = None, descriptor: str | None = None,
               overlap_voxel: float | None = None, progress=None) -> Path:
    """Write the fragments of RAP data root `data_root` as a curated folder `out` (shards + manifest).

    A part's points become a view's keypoints in its own frame: stored in the world frame (training
    fragments, or as `rap_train_meta.json` says) they are moved by the inverse of `pose_<part>.txt`
    (the identity when a world-frame fragment has no poses: the parts are registered as stored);
    a view-frame fragment without poses has no ground truth and is refused. The overlap matrix is the
    exported one, else voxel IoU at `overlap_voxel` (default: 3x the median keypoint spacing)."""
    out = Path(out)
    if (out / "manifest.parquet").exists():
        raise RapFormatError(f"{out}: already holds a curated dataset; import into a new folder")
    writers: dict[str, ShardWriter] = {}  # shard prefix -> writer
    names: dict[str, int] = {}
    descriptors = set()
    count = 0
    try:
        count = _import_fragments(data_root, out, writers, names, descriptors, dataset, descriptor, overlap_voxel, progress)
    except BaseException:
        for writer in writers.values():  # a failed import leaves no partial shard
            writer.abort()
        raise
    if count == 0:
        raise RapFormatError(f"{data_root}: no fragments with 2 to 64 parts in data_split/{{train,val}}")
    records = [record for writer in writers.values() for record in writer.close()]
    try:
        from . import __version__

        return write_manifest(out, records, {
            "version": __version__, "seed": None, "samples": count,
            "config": {"source": "rap", "data_root": str(Path(data_root).resolve()), "dataset": dataset,
                       "descriptor": descriptor, "overlap_voxel": overlap_voxel}})
    except ArchiveError as error:
        raise RapFormatError(str(error)) from None


def _import_fragments(data_root, out, writers, names, descriptors, dataset, descriptor, overlap_voxel, progress) -> int:
    from .stages.overlap import overlap_matrix, voxel_keys

    count = 0
    for fragment in read_rap_root(data_root):
        where = f"{data_root}: {fragment.dataset}/{fragment.fragment}"
        views, poses, features = [], [], []
        for part in fragment.parts:
            if part.features is None:
                raise RapFormatError(f"{where}/{part.name}: no features (features_{part.name}.npy); "
                                     "curated samples need per-point descriptors")
            if len(part.features) != len(part.points):
                raise RapFormatError(f"{where}/{part.name}: {len(part.features)} feature rows for {len(part.points)} points")
            pose = part.pose
            if pose is None:
                if fragment.frame == "view":
                    raise RapFormatError(f"{where}/{part.name}: stored in its view frame without pose_{part.name}.txt: "
                                         "no ground truth to curate")
                pose = np.eye(4)
            pose = np.asarray(pose, dtype=np.float64)
            if pose.shape != (4, 4):
                raise RapFormatError(f"{where}/{part.name}: pose has shape {pose.shape}, expected (4, 4)")
            points = part.points
            if fragment.frame == "world":
                points = (points - pose[:3, 3]) @ pose[:3, :3]
            views.append(points)
            poses.append(pose)
            features.append(np.asarray(part.features, dtype=np.float32))
        dims = {f.shape[1] for f in features}
        if len(dims) != 1:
            raise RapFormatError(f"{where}: parts have descriptors of different widths {sorted(dims)}")
        meta = fragment.meta or {}
        name = str(dataset or meta.get("dataset") or fragment.dataset)
        descriptor_name = descriptor or (meta.get("descriptor") or {}).get("name") or "rap"
        descriptors.add((descriptor_name, dims.pop()))
        if len(descriptors) > 1:
            raise RapFormatError(f"{data_root}: fragments with different descriptors {sorted(descriptors)}")
        sequence = str(meta.get("sequence") or (Path(fragment.fragment).parent.name or "00"))
        kind = str(meta.get("kind") or "rap")
        key = meta.get("key") or _key_of(name, fragment.fragment, names)
        overlap = meta.get("overlap")
        if overlap is None:
            v = overlap_voxel or 3.0 * _median_spacing(views[0])
            overlap = overlap_matrix([voxel_keys(p, v, pose) for p, pose in zip(views, poses)])
        overlap = np.asarray(overlap, dtype=np.float64)
        view_sizes = np.array([len(p) for p in views], dtype=np.int32)
        sample_meta = {**{k: v for k, v in meta.items() if k not in ("rap_frame",)}, "key": key, "dataset": name,
                       "sequence": sequence, "kind": kind, "split": fragment.split, "overlap": overlap.tolist(),
                       "descriptor": {**(meta.get("descriptor") or {}), "name": descriptor_name,
                                      "dim": int(features[0].shape[1])},
                       "source": {"type": "rap", "root": str(data_root), "dataset": fragment.dataset,
                                  "fragment": fragment.fragment, "frame": fragment.frame}}
        members = encode_sample(key, sample_meta, np.stack(poses), view_sizes, np.concatenate(views),
                                np.concatenate(features))
        row = sample_row(split=fragment.split, dataset=name, sequence=sequence, kind=kind, view_sizes=view_sizes,
                         overlap=overlap, descriptor=descriptor_name, descriptor_dim=int(features[0].shape[1]),
                         sum_sq_view_tokens=int((view_sizes.astype(np.int64) ** 2).sum()))
        if "descriptor_id" in meta:  # as curate writes it (curate/tasks.py), so training sees one descriptor
            row["descriptor_id"] = meta["descriptor_id"]
        prefix = "".join(c if c.isalnum() or c in "_-" else "-" for c in f"{name}-{sequence}-{kind}")
        if prefix not in writers:
            writers[prefix] = ShardWriter(out / "shards", prefix, 256, 1 << 30)
        writers[prefix].write(key, members, row)
        count += 1
        if progress is not None:
            progress(count, key)
    return count


def _key_of(dataset: str, fragment: str, used: dict[str, int]) -> str:
    stem = fragment[:-len(PROCESSED)] if fragment.endswith(PROCESSED) else fragment
    key = "".join(c if c.isalnum() or c in "_-" else "-" for c in f"{dataset}_{stem}").strip("-") or "rap"
    used[key] = used.get(key, 0) + 1
    return key if used[key] == 1 else f"{key}-{used[key]}"


def _median_spacing(points: np.ndarray) -> float:
    from scipy.spatial import cKDTree  # scipy is a core dependency

    distances, _ = cKDTree(points).query(points, k=2)
    return float(np.median(distances[:, 1])) or 1.0


# --------------------------------------------------------------------------------------------------
# Command lines: `curate export OUT --format rap-folder|rap-hdf5 --to DIR`, `curate --source rap --root DIR --out OUT`


def export_main(argv: list[str]) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="curate export", description="Write a curated folder in RAP's training-data "
                                "layout (rectified_point_flow/data/dataset.py), a data root for RAP's data_root.")
    p.add_argument("curated", type=Path, help="curated folder (shards + manifest)")
    p.add_argument("--format", required=True, choices=FORMATS, help="folders of PLY + npy, or one HDF5 file per dataset")
    p.add_argument("--to", required=True, type=Path, help="RAP data root to write (one folder per dataset)")
    p.add_argument("--frame", choices=FRAMES, default=None,
                   help="frame of every part (default: train in the world frame, val in each view's frame)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    def progress(done, total, key):
        if not args.no_progress and (done == total or done % 100 == 0):
            print(f"curate export: {done}/{total} samples ({key})", file=sys.stderr, flush=True)

    try:
        summary = export_rap(args.curated, args.to, args.format, args.frame, progress=progress)
    except ArchiveError as error:
        raise RapFormatError(str(error)) from None
    for dataset, counts in summary.datasets.items():
        print(f"wrote {args.to / dataset} ({args.format}): {counts['train']} train samples "
              f"({summary.frames['train']} frame), {counts['val']} val samples ({summary.frames['val']} frame)")
    return 0


def import_main(argv: list[str]) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="curate --source rap", description="Read a RAP data root (folders or HDF5, "
                                "as RAP's dataset.py reads them) as a curated dataset.")
    p.add_argument("--source", choices=["rap"], required=True)
    p.add_argument("--root", required=True, type=Path, help="RAP data root (DATA_ROOT/<dataset>/...)")
    p.add_argument("--out", required=True, type=Path, help="curated folder to write")
    p.add_argument("--name", default=None, help="dataset name of the samples (default: the exported one, else the folder's)")
    p.add_argument("--dataset", default=None, help=argparse.SUPPRESS)  # presets do not apply to curated data
    p.add_argument("--descriptor", default=None, help="descriptor name recorded for the features (default: the "
                   "exported one, else 'rap')")
    p.add_argument("--overlap-voxel", type=float, default=None, help="voxel size of the overlap IoU where none is stored")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    def progress(done, key):
        if not args.no_progress and done % 100 == 0:
            print(f"curate --source rap: {done} samples ({key})", file=sys.stderr, flush=True)

    path = import_rap(args.root, args.out, dataset=args.name, descriptor=args.descriptor,
                      overlap_voxel=args.overlap_voxel, progress=progress)
    with SampleReader(args.out, verify_checksums=False) as reader:
        print(f"wrote {path}: {len(reader.keys)} samples from {args.root}")
    return 0


def is_rap_source(argv: list[str]) -> bool:
    """Whether a `curate` command line asks for `--source rap`."""
    return "--source=rap" in argv or any(a == "--source" and b == "rap" for a, b in zip(argv, argv[1:]))
