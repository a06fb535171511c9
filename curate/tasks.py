"""The two units of work the pool runs, as typed tasks and results:

- KeyframeTask -> KeyframeResult: read one keyframe, deskew it, voxelize it, store its overlap keys and
  (for scan samples) its keypoints and descriptors in the KeyframeStore; once per keyframe.
- SampleTask -> SampleResult: one accepted sample's views (a keyframe, or F keyframes accumulated), their
  keypoints and descriptors, encoded as shard members with its manifest row.

Each worker process keeps its opened source between tasks (sources are re-opened per process from their
SourceSpec, never pickled) and its built descriptor (curate.stages.features).
"""

from __future__ import annotations

import resource
from dataclasses import dataclass

import numpy as np

from rap_model.seeding import int_seed, rng

from .archive import encode_sample, sample_row
from .config import KINDS, CurateConfig
from .errors import FrameError
from .sources import SourceSpec
from .stages.deskew import crop_frame, deskew_frame, wants_deskew
from .stages.features import describe_view
from .stages.keyframe_store import KeyframeRecord, KeyframeStore, ScanFeatures
from .stages.overlap import overlap_subsample, voxel_keys
from .stages.view_cache import ViewCache, view_address
from .stages.view_blocks import ViewBlocks
from .timing import StageTimer

_OPEN: dict = {}  # this process's opened source: {"spec": SourceSpec, "source": FrameSource}
_BLOCKS: dict = {}  # this process's submap blocks (stages.view_blocks) of one store: {"at": ..., "blocks": ViewBlocks}


def init_worker(threads: int) -> None:
    """The set-up of a process that runs tasks, a pool's worker or this one: open3d's threads (one per
    worker keeps a pool from oversubscribing) and verbosity. OpenMP's thread count is set where a pool
    starts (TaskPool), not here: in this process it would leak into everything started after the run."""
    import open3d as o3d

    o3d.utility.set_max_threads(threads)
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)


def _source(spec: SourceSpec):
    if _OPEN.get("spec") != spec:
        _OPEN.update(spec=spec, source=spec.open())
    return _OPEN["source"]


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def view_seed(config: CurateConfig, dataset: str, sequence: str, *indices: int) -> int:
    """The descriptor seed of a view (rap_model.seeding): scan views by keyframe, submap views by their
    first and last keyframe and length, so that a view drawn into several samples is one view (stages.view_cache)."""
    return int_seed(config.seed, dataset, sequence, KINDS.index(config.kind), *indices)


@dataclass(frozen=True)
class KeyframeTask:
    spec: SourceSpec
    frame: int
    config: CurateConfig
    store_dir: str
    scan_features: bool  # also keypoints + descriptors of the keyframe as a scan view


@dataclass
class KeyframeResult:
    frame: int
    error: str | None  # a bad frame (FrameError), for --on-error
    seconds: dict
    peak_rss_mb: float


def check_scan(points: np.ndarray, config, sequence: str, frame: int) -> None:
    """A scan too small to describe, or with coordinates no sensor measures (a unit or parsing error),
    is a bad frame (FrameError: refused, or skipped and counted with --on-error skip)."""
    limits = config.recording
    if len(points) < limits.min_points:
        raise FrameError(f"{sequence}/{frame}: {len(points)} points, fewer than recording.min_points="
                         f"{limits.min_points}", sequence, frame)
    reach = np.abs(points).max(axis=1)
    far = reach > limits.max_coordinate
    if far.any():
        raise FrameError(f"{sequence}/{frame}: {int(far.sum())} of {len(points)} points lie beyond "
                         f"recording.max_coordinate={limits.max_coordinate:g} m from the scan origin "
                         f"(farthest {float(reach.max()):.3g} m; wrong unit or a corrupt file?)", sequence, frame)


def prepare_keyframe(task: KeyframeTask) -> KeyframeResult:
    config, timer = task.config, StageTimer()
    source = _source(task.spec)
    store = KeyframeStore(task.store_dir)
    try:
        with timer("read"):
            frame = source.read(task.frame)
        check_scan(frame.points, config, task.spec.sequence, task.frame)
        if wants_deskew(config.deskew, source.deskewed, frame):
            with timer("deskew"):
                frame = deskew_frame(frame, *source.trajectory, config.deskew)  # cropped too
        else:
            frame = crop_frame(frame, config.deskew)
        with timer("views"):
            from rap_model.features.keypoints import voxel_downsample

            points = voxel_downsample(frame.points, config.features.voxel_size)
            if len(points) == 0:
                raise FrameError(f"{task.spec.sequence}/{task.frame}: no points left after the range crop and voxelization",
                                 task.spec.sequence, task.frame)
            world = points.astype(np.float64) @ frame.pose[:3, :3].T + frame.pose[:3, 3]
            sampled = overlap_subsample(world, config.search.overlap_points,
                                        rng(config.seed, task.spec.dataset, task.spec.sequence, task.frame, "overlap"))
            keys = voxel_keys(sampled, config.search.overlap_voxel(config.features.voxel_size))
        store.put_frame(KeyframeRecord(task.frame, frame.pose, points, keys, world.mean(axis=0)))
        if task.scan_features:
            with timer("descriptors"):
                view = describe_view(points, config, view_seed(config, task.spec.dataset, task.spec.sequence, task.frame),
                                     frame.pose)
                store.put_scan_features(task.frame, ScanFeatures(view.keypoints, view.features))
    except FrameError as e:
        message = str(e) if e.sequence is not None else f"sequence {task.spec.sequence}: {e}"
        return KeyframeResult(task.frame, message, timer.as_dict(), peak_rss_mb())
    return KeyframeResult(task.frame, None, timer.as_dict(), peak_rss_mb())


@dataclass(frozen=True)
class SampleTask:
    key: str
    index: int  # the sample's position in the search result
    intervals: list  # per view, its keyframe indices (one for scan samples)
    overlap: np.ndarray  # (N, N) voxel IoU
    config: CurateConfig
    store_dir: str
    meta_base: dict  # what every sample of the (sequence, kind) shares
    split: str
    frame_names: list | None = None  # per view, its frames' names in the source (file names), where it has them
    view_cache: str | None = None  # submap views' feature folder (stages.view_cache); None: every view described


@dataclass
class SampleResult:
    key: str
    members: dict  # shard member name -> bytes
    row: dict  # the manifest row
    seconds: dict
    peak_rss_mb: float


def build_sample(task: SampleTask) -> SampleResult:
    config, timer = task.config, StageTimer()
    store = KeyframeStore(task.store_dir)
    meta_base = task.meta_base
    poses, keypoints, features, dense, views_meta = [], [], [], [], []
    for view_index, frames in enumerate(task.intervals):
        reference = frames[len(frames) // 2]
        if config.kind == "scan":
            with timer("views"):
                record = store.frame(reference)
                scan = store.scan_features(reference)
            view_points, view_keypoints, view_features, pose = record.points, scan.keypoints, scan.features, record.pose
        else:
            view_points, view_keypoints, view_features, pose = _submap_view(task, store, frames, timer)
        poses.append(pose)
        keypoints.append(view_keypoints)
        features.append(view_features)
        dense.append(view_points)
        views_meta.append({"frames": [int(f) for f in frames], "reference_frame": int(reference)})
        if task.frame_names is not None:
            views_meta[-1]["frame_names"] = list(task.frame_names[view_index])
    with timer("encode"):
        sizes = np.array([len(k) for k in keypoints], np.int32)
        meta = dict(meta_base, key=task.key, split=task.split, views=views_meta, overlap=task.overlap.round(6).tolist())
        members = encode_sample(
            task.key,
            meta,
            poses=np.stack(poses).astype(np.float64),
            view_sizes=sizes,
            keypoints=np.concatenate(keypoints).astype(np.float32),
            features=np.concatenate(features).astype(np.float32),
            dense=np.concatenate(dense).astype(np.float32) if config.output.store_dense else None,
            dense_sizes=np.array([len(d) for d in dense], np.int32) if config.output.store_dense else None,
        )
        row = sample_row(split=task.split, dataset=meta_base["dataset"], sequence=meta_base["sequence"],
                         kind=config.kind, view_sizes=sizes, overlap=task.overlap,
                         descriptor=meta_base["descriptor"]["name"], descriptor_dim=int(meta_base["descriptor"]["dim"]),
                         sum_sq_view_tokens=int((sizes.astype(np.int64) ** 2).sum()),
                         descriptor_id=meta_base["descriptor_id"])
    return SampleResult(task.key, members, row, timer.as_dict(), peak_rss_mb())


def _submap_view(task: SampleTask, store: KeyframeStore, frames: list, timer: StageTimer):
    """(points, keypoints, features, pose) of a submap view; its keypoints and descriptors from the view
    cache where an earlier sample described it (points then None, unless the sample stores them)."""
    config = task.config
    cache = None if task.view_cache is None else ViewCache(task.view_cache)
    address = view_address(frames, frames[len(frames) // 2])
    with timer("views"):
        cached = None if cache is None else cache.get(address)
        if cached is not None and not config.output.store_dense:
            return None, cached.keypoints, cached.features, store.frame(frames[len(frames) // 2]).pose
        pose = store.frame(frames[len(frames) // 2]).pose
    with timer("accumulation"):  # its own stage: the per-keyframe voxelization is "views" too
        view_points = _view_blocks(store, config.features.voxel_size).view(frames, pose)
    if cached is not None:
        return view_points, cached.keypoints, cached.features, pose
    with timer("descriptors"):
        seed = view_seed(config, task.meta_base["dataset"], task.meta_base["sequence"], frames[0], frames[-1], len(frames))
        view = describe_view(view_points, config, seed, pose)
    if cache is not None:
        with timer("views"):
            cache.put(address, ScanFeatures(view.keypoints, view.features))
    return view_points, view.keypoints, view.features, pose


def _view_blocks(store: KeyframeStore, voxel_size: float) -> ViewBlocks:
    """This process's ViewBlocks of the store (those of an earlier store are dropped). Nothing writes to
    the store while samples are built, so a store written since (a new run into the same folder) has
    another inode or mtime."""
    info = store.directory.stat()
    at = (str(store.directory), info.st_ino, info.st_mtime_ns, float(voxel_size))
    if _BLOCKS.get("at") != at:
        def keyframe(frame: int):
            record = store.frame(frame)
            return record.points, record.pose

        _BLOCKS.update(at=at, blocks=ViewBlocks(keyframe, voxel_size))
    return _BLOCKS["blocks"]
