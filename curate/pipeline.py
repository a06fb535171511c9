"""Curation of one recording, read top to bottom:

source -> keyframes -> per-keyframe products (read, deskew, voxelize, overlap keys, scan features)
-> sample search (Algorithm 2) -> per-sample views and features -> shards -> manifest and report.

Per-keyframe work runs once per keyframe, in a process pool, into a `KeyframeStore` on disk; samples
are built in the same pool and written in their search order, so a run is reproducible from its seed
whatever the number of workers, and a re-run after an interruption continues after the last complete
shard with the same samples an uninterrupted run makes.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import zlib
from collections import defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import yaml
from tqdm import tqdm

from . import __version__
from .config import KINDS, CurateConfig, RecordingConfig
from .errors import CurationError, FrameError
from .sources import RECORDING_LAYOUTS, open_source
from .stages.keyframe_store import KeyframeRecord, KeyframeStore, ScanFeatures
from .stages.keyframes import select_keyframes
from .stages.overlap import union_keys, voxel_keys
from .stages.search import SampleSpec, SearchResult, ViewGeometry, search_samples


@dataclass(frozen=True)
class SourceSpec:
    """How a worker process opens the recording (sources are re-opened per process, not pickled)."""

    dataset: str  # the dataset name recorded in the samples and their keys (the preset's, or --name)
    layout: str  # how the recording is stored (curate.sources.layout_of)
    root: str
    sequence: str
    poses: str | None = None
    times: str | None = None
    recording: RecordingConfig | None = None  # robot recordings: how they are read
    index: str | None = None  # robot recordings: the saved RecordingIndex (set by prepare_recording)
    point_time: bool = True  # False when deskewing is off: per-point time is not read

    def open(self):
        return open_source(self.dataset, self.root, self.sequence, layout=self.layout, poses=self.poses,
                           times=self.times, index=self.index, recording=self.recording,
                           point_time=self.point_time)


def prepare_recording(spec: SourceSpec, config: CurateConfig, out: Path, threads: int, progress: bool) -> SourceSpec:
    """A robot recording's index, built once (or reused) in out/state/, for every process to open."""
    from .sources.bags.files import find_recordings
    from .sources.bags.index import ensure_index

    if spec.layout not in RECORDING_LAYOUTS:
        return spec
    files = find_recordings(spec.layout, spec.root)[spec.sequence]
    path = out / "state" / f"{spec.dataset}-{spec.sequence}.recording.npz"
    odometry = {"max_range": config.recording.odometry_max_range, "min_range": config.deskew.min_range,
                "threads": threads}
    ensure_index(path, files, config.recording, poses_file=spec.poses, odometry=odometry, progress=progress)
    return replace(spec, index=str(path), recording=config.recording)


@dataclass
class RunOptions:
    out: Path
    workers: int = 1
    threads_per_worker: int = 1
    on_error: str = "fail"  # fail | skip
    keep_cache: bool = False
    progress: bool = True


@dataclass
class SequenceStats:
    dataset: str
    sequence: str
    kind: str
    frames: int = 0
    keyframes: int = 0
    skipped_frames: dict = field(default_factory=dict)  # frame index -> reason
    targets: int = 0
    attempts: int = 0
    accepted: int = 0
    rejected: dict = field(default_factory=dict)  # reason -> attempts
    seconds: dict = field(default_factory=dict)  # stage -> seconds (summed over workers)
    wall_seconds: float = 0.0
    peak_worker_rss_mb: float = 0.0  # largest resident set of any process that did per-frame work
    dropped_scans: dict = field(default_factory=dict)  # reason -> scans left out (outside the trajectory, ...)

    @property
    def name(self) -> str:
        return f"{self.dataset}/{self.sequence}/{self.kind}"

    def report_entry(self) -> dict:
        entry = {k: v for k, v in self.__dict__.items() if k not in ("dataset", "sequence", "kind")}
        entry["skipped_frames"] = [{"frame": int(f), "reason": r} for f, r in self.skipped_frames.items()]
        return entry


def report_stats(stats: list[SequenceStats]) -> dict:
    """The run's bookkeeping in the shape `curate.report` reads."""
    return {"sequences": {s.name: s.report_entry() for s in stats}}


def shard_prefix(dataset: str, sequence: str, kind: str) -> str:
    return f"{dataset}-{sequence}-{kind}"


def sample_key(dataset: str, sequence: str, kind: str, index: int) -> str:
    # WebDataset splits a key at its first dot: keys are dot-free.
    return f"{dataset}_{sequence}_{kind}_{index:06d}".replace(".", "-")


def search_rng(seed: int, dataset: str, sequence: str, kind: str) -> np.random.Generator:
    # crc32, not hash(): Python salts string hashes per process.
    return np.random.default_rng([seed, zlib.crc32(dataset.encode()), zlib.crc32(sequence.encode()), KINDS.index(kind)])


def split_of(key: str, sequence: str, config: CurateConfig) -> str:
    if sequence in config.split.validation:
        return "val"
    if config.split.validation_fraction > 0:
        return "val" if zlib.crc32(key.encode()) / 2**32 < config.split.validation_fraction else "train"
    return "train"


# ----------------------------------------------------------------------------------------------
# Worker side. Each process keeps its opened source and built descriptor between tasks.

_WORKER: dict = {}


def _init_worker(threads: int) -> None:
    # open3d and kiss-icp start their own threads; one per worker keeps the pool from oversubscribing.
    os.environ["OMP_NUM_THREADS"] = str(threads)
    import open3d as o3d

    o3d.utility.set_max_threads(threads)
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    _WORKER["threads"] = threads


def _source(spec: SourceSpec):
    if _WORKER.get("source_spec") != spec:
        _WORKER["source"] = spec.open()
        _WORKER["source_spec"] = spec
    return _WORKER["source"]


def _descriptor(config: CurateConfig):
    key = json.dumps(config.descriptor.__dict__, sort_keys=True, default=str)
    if _WORKER.get("descriptor_key") != key:
        _WORKER["descriptor"] = config.descriptor.build()
        _WORKER["descriptor_key"] = key
    return _WORKER["descriptor"]


def prepare_keyframe(task: tuple) -> tuple[int, str | None, dict, float]:
    """Read, deskew and voxelize one keyframe; store its overlap keys and (scan) features."""
    from rap_model.features import extract_view_features
    from rap_model.features.keypoints import voxel_downsample

    from .stages.deskew import deskew_frame, wants_deskew

    spec, frame_index, config, store_dir, scan_features = task
    seconds: dict = defaultdict(float)
    source = _source(spec)
    store = KeyframeStore(store_dir)
    try:
        t0 = time.perf_counter()
        frame = source.read(frame_index)
        seconds["read"] += time.perf_counter() - t0
        if wants_deskew(config.deskew, source.deskewed, frame):
            t0 = time.perf_counter()
            frame = deskew_frame(frame, *source.trajectory, config.deskew)
            seconds["deskew"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        points = voxel_downsample(frame.points, config.features.voxel_size)
        if len(points) == 0:
            raise FrameError(f"{spec.sequence}/{frame_index}: no points left after deskewing and voxelization",
                             spec.sequence, frame_index)
        world = points.astype(np.float64) @ frame.pose[:3, :3].T + frame.pose[:3, 3]
        keys = voxel_keys(world, config.search.overlap_voxel(config.features.voxel_size))
        seconds["views"] += time.perf_counter() - t0
        store.put_frame(KeyframeRecord(frame_index, frame.pose, points, keys, world.mean(axis=0)))
        if scan_features:
            t0 = time.perf_counter()
            view = extract_view_features(points, config.features, _descriptor(config), seed=frame_index)
            store.put_scan_features(frame_index, ScanFeatures(view.keypoints, view.features))
            seconds["descriptors"] += time.perf_counter() - t0
    except FrameError as e:
        message = str(e) if e.sequence is not None else f"sequence {spec.sequence}: {e}"
        return frame_index, message, dict(seconds), _peak_rss_mb()
    return frame_index, None, dict(seconds), _peak_rss_mb()


def build_sample(task: tuple) -> tuple[str, dict, dict, dict, float]:
    """Views, keypoints and descriptors of one accepted sample, encoded as shard members."""
    from rap_model.features import extract_view_features

    from .archive import encode_sample, sample_row
    from .stages.views import accumulate_view

    key, spec_intervals, overlap, config, store_dir, meta_base, split = task
    seconds: dict = defaultdict(float)
    store = KeyframeStore(store_dir)
    descriptor = _descriptor(config)
    poses, keypoints, features, dense, views_meta = [], [], [], [], []
    for view_index, frames in enumerate(spec_intervals):
        reference = frames[len(frames) // 2]
        t0 = time.perf_counter()
        if config.kind == "scan":
            record = store.frame(reference)
            scan = store.scan_features(reference)
            seconds["views"] += time.perf_counter() - t0
            view_points, view_keypoints, view_features = record.points, scan.keypoints, scan.features
            pose = record.pose
        else:
            records = [store.frame(f) for f in frames]
            view_points = accumulate_view([r.points for r in records], [r.pose for r in records],
                                          len(frames) // 2, config.features.voxel_size)
            pose = records[len(frames) // 2].pose
            seconds["views"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            seed = zlib.crc32(f"{key}/{view_index}".encode())
            view = extract_view_features(view_points, config.features, descriptor, seed=seed)
            view_keypoints, view_features = view.keypoints, view.features
            seconds["descriptors"] += time.perf_counter() - t0
        poses.append(pose)
        keypoints.append(view_keypoints)
        features.append(view_features)
        dense.append(view_points)
        views_meta.append({"frames": [int(f) for f in frames], "reference_frame": int(reference)})
    t0 = time.perf_counter()
    sizes = np.array([len(k) for k in keypoints], np.int32)
    meta = dict(meta_base, key=key, split=split, views=views_meta, overlap=overlap.round(6).tolist())
    members = encode_sample(
        key,
        meta,
        poses=np.stack(poses).astype(np.float64),
        view_sizes=sizes,
        keypoints=np.concatenate(keypoints).astype(np.float32),
        features=np.concatenate(features).astype(np.float32),
        dense=np.concatenate(dense).astype(np.float32) if config.output.store_dense else None,
        dense_sizes=np.array([len(d) for d in dense], np.int32) if config.output.store_dense else None,
    )
    row = sample_row(split=split, dataset=meta_base["dataset"], sequence=meta_base["sequence"], kind=config.kind,
                     view_sizes=sizes, overlap=overlap, descriptor=meta_base["descriptor"]["name"],
                     descriptor_dim=int(meta_base["descriptor"]["dim"]),
                     sum_sq_view_tokens=int((sizes.astype(np.int64) ** 2).sum()),
                     descriptor_id=meta_base["descriptor_id"])
    seconds["encode"] += time.perf_counter() - t0
    return key, members, row, dict(seconds), _peak_rss_mb()


# ----------------------------------------------------------------------------------------------
# Main side.


class Curator:
    """Runs (sequence, kind) jobs into one output folder with one process pool."""

    def __init__(self, configs: dict[str, CurateConfig], options: RunOptions):
        recordings = {json.dumps(c.recording.__dict__, sort_keys=True) for c in configs.values()}
        if len(recordings) > 1:
            raise CurationError("config: the recording section must be the same for every sample kind")
        self.configs = configs  # kind -> config
        self.options = options
        self.out = Path(options.out)
        self._pool = None

    # -- output folder ---------------------------------------------------------------------------

    def check_output_folder(self) -> None:
        """Refuse to mix samples of different configs in one folder."""
        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out / "curate.yaml"
        record = {
            "version": __version__,
            "fingerprints": {kind: c.fingerprint() for kind, c in self.configs.items()},
            "configs": {kind: c.to_dict() for kind, c in self.configs.items()},
        }
        if path.exists():
            previous = yaml.safe_load(path.read_text()) or {}
            for kind, fingerprint in record["fingerprints"].items():
                old = previous.get("fingerprints", {}).get(kind)
                if old is not None and old != fingerprint:
                    raise CurationError(
                        f"{path}: this output folder was made with a different {kind} config "
                        f"(fingerprint {old}, now {fingerprint}); use a new --out or the same config"
                    )
            record["fingerprints"] = {**previous.get("fingerprints", {}), **record["fingerprints"]}
            record["configs"] = {**previous.get("configs", {}), **record["configs"]}
        tmp = path.with_suffix(".yaml.tmp")
        tmp.write_text(yaml.safe_dump(record, sort_keys=False))
        os.replace(tmp, path)

    def _state(self, prefix: str, what: str) -> Path:
        return self.out / "state" / f"{prefix}.{what}.json"

    def _write_state(self, prefix: str, what: str, data: dict) -> None:
        path = self._state(prefix, what)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data, indent=1, default=_json_default))
        os.replace(tmp, path)

    # -- pool ------------------------------------------------------------------------------------

    def _map(self, fn, tasks: list, desc: str):
        """fn over tasks in order, in the pool (or in-process with one worker)."""
        bar = tqdm(total=len(tasks), desc=desc, unit="it", disable=not self.options.progress, leave=False)
        try:
            if self.options.workers <= 1:
                if "threads" not in _WORKER:
                    _init_worker(self.options.threads_per_worker)
                for task in tasks:
                    yield fn(task)
                    bar.update()
            else:
                for result in self._get_pool().imap(fn, tasks, chunksize=1):
                    yield result
                    bar.update()
        finally:
            bar.close()

    def _get_pool(self):
        if self._pool is None:
            import multiprocessing as mp

            # forkserver: workers start clean (no inherited open3d threads), cheaper than spawn.
            ctx = mp.get_context("forkserver")
            self._pool = ctx.Pool(self.options.workers, initializer=_init_worker,
                                  initargs=(self.options.threads_per_worker,))
        return self._pool

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool.join()
            self._pool = None

    def terminate(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None

    # -- one sequence ----------------------------------------------------------------------------

    def curate_sequence(self, spec: SourceSpec) -> list[SequenceStats]:
        """All configured kinds of one sequence; finished (sequence, kind) pairs are skipped."""
        kinds = [k for k in self.configs if not self._state(shard_prefix(spec.dataset, spec.sequence, k), "done").exists()]
        results = [self._load_done(spec, k) for k in self.configs if k not in kinds]
        if not kinds:
            return results
        wall = time.perf_counter()
        t0 = time.perf_counter()
        spec = prepare_recording(spec, self.configs[kinds[0]], self.out,
                                 self.options.workers * self.options.threads_per_worker, self.options.progress)
        t_index = time.perf_counter() - t0
        t0 = time.perf_counter()
        source = spec.open()
        keyframes = select_keyframes(source.poses, source.times, self.configs[kinds[0]].keyframes)
        t_keyframes = time.perf_counter() - t0
        # Kinds whose per-keyframe products agree (same deskew, v_d, v_overlap) share one store.
        groups: dict[Path, list[str]] = defaultdict(list)
        for kind in kinds:
            groups[self._store_dir(spec, self.configs[kind])].append(kind)
        for store_dir, group in groups.items():
            store = KeyframeStore(store_dir)
            usable, skipped, frame_seconds, frame_rss = self._prepare_keyframes(spec, keyframes, store, group)
            for i, kind in enumerate(group):
                stats = self._curate_kind(spec, source, kind, usable, store)
                stats.frames, stats.keyframes = len(source), len(keyframes)
                stats.skipped_frames = skipped
                stats.peak_worker_rss_mb = max(stats.peak_worker_rss_mb, frame_rss)
                _add(stats.seconds, frame_seconds if i == 0 else {})
                stats.seconds["keyframes"] = t_keyframes
                if spec.index is not None:
                    stats.seconds["recording index"] = t_index
                stats.dropped_scans = source.describe().get("dropped", {})
                stats.wall_seconds = time.perf_counter() - wall
                self._write_state(shard_prefix(spec.dataset, spec.sequence, kind), "done", stats.__dict__)
                results.append(stats)
            if not self.options.keep_cache:
                store.remove()
        return results

    def _prepare_keyframes(self, spec: SourceSpec, keyframes: np.ndarray, store: KeyframeStore, kinds: list[str]):
        """Per-keyframe products into the store; returns the usable keyframes and the skipped ones."""
        need_scan = "scan" in kinds
        config = self.configs["scan" if need_scan else kinds[0]]
        todo = [int(f) for f in keyframes if not store.has(int(f)) or (need_scan and not store.has(int(f), "scan"))]
        tasks = [(spec, f, config, store.directory, need_scan) for f in todo]
        seconds: dict = defaultdict(float)
        skipped: dict[int, str] = {}
        peak = 0.0
        for frame_index, error, part, rss in self._map(prepare_keyframe, tasks, f"{spec.sequence} keyframes"):
            _add(seconds, part)
            peak = max(peak, rss)
            if error is not None:
                if self.options.on_error != "skip":
                    raise CurationError(error)
                skipped[frame_index] = error
        usable = np.array([f for f in keyframes if store.has(int(f))], dtype=np.int64)
        return usable, dict(sorted(skipped.items())), dict(seconds), peak

    def _store_dir(self, spec: SourceSpec, config: CurateConfig) -> Path:
        # The store depends only on what changes per-keyframe products.
        parts = json.dumps([config.deskew.__dict__, config.features.voxel_size,
                            config.search.overlap_voxel(config.features.voxel_size)], sort_keys=True)
        return self.out / "cache" / f"{spec.dataset}-{spec.sequence}-{zlib.crc32(parts.encode()):08x}"

    def _load_done(self, spec: SourceSpec, kind: str) -> SequenceStats:
        data = json.loads(self._state(shard_prefix(spec.dataset, spec.sequence, kind), "done").read_text())
        return SequenceStats(**data)

    def _curate_kind(self, spec: SourceSpec, source, kind: str, keyframes: np.ndarray, store: KeyframeStore) -> SequenceStats:
        from .archive import ShardWriter
        from .archive.shards import resume_point, scan_completed

        config = self.configs[kind]
        prefix = shard_prefix(spec.dataset, spec.sequence, kind)
        stats = SequenceStats(spec.dataset, spec.sequence, kind)

        t0 = time.perf_counter()
        result = self._search(spec, kind, config, keyframes, store, source.poses)
        stats.seconds["overlap search"] = time.perf_counter() - t0
        stats.targets, stats.attempts = result.targets, result.attempts
        stats.accepted, stats.rejected = len(result.samples), dict(result.rejections)

        shard_dir = self.out / "shards"
        shard_dir.mkdir(parents=True, exist_ok=True)
        completed = scan_completed(shard_dir, prefix, fingerprint=config.fingerprint())
        done_keys, next_shard = resume_point(completed)
        descriptor = _descriptor(config)
        meta_base = {
            "dataset": spec.dataset,
            "sequence": spec.sequence,
            "kind": kind,
            "seed": config.seed,
            "config_fingerprint": config.fingerprint(),
            "version": __version__,
            "params": {
                "v_d": config.features.voxel_size,
                "v_c": config.features.coverage,
                "alpha_s": config.features.alpha_s,
                "k_min": config.features.k_min,
                "k_max": config.features.k_max,
                "d_max": config.search.d_max,
                "eps_overlap": config.search.eps_overlap,
                "v_overlap": config.search.overlap_voxel(config.features.voxel_size),
                "deskew": config.deskew.mode,
                "source_deskewed": bool(source.deskewed),
            },
            "descriptor": {**descriptor.identity(), "radius": config.features.patch_radius},
            "source": source.describe(),
        }
        # Everything that makes two descriptors incomparable (weights hash, convention, patch radius),
        # as one manifest column, so that training can refuse to mix them.
        meta_base["descriptor_id"] = hashlib.sha256(
            json.dumps(meta_base["descriptor"], sort_keys=True, default=str).encode()).hexdigest()[:16]
        tasks = []
        for index, sample in enumerate(result.samples):
            key = sample_key(spec.dataset, spec.sequence, kind, index)
            if key in done_keys:
                continue
            intervals = [[int(f) for f in keyframes[s:s + n]] for s, n in sample.intervals]
            tasks.append((key, intervals, sample.overlap, config, store.directory, meta_base,
                          split_of(key, spec.sequence, config)))
        writer = ShardWriter(shard_dir, prefix, config.output.shard_max_samples, config.output.shard_max_bytes,
                             start_index=next_shard, fingerprint=config.fingerprint())
        try:
            for key, members, row, seconds, rss in self._map(build_sample, tasks, f"{spec.sequence} {kind} samples"):
                _add(stats.seconds, seconds)
                stats.peak_worker_rss_mb = max(stats.peak_worker_rss_mb, rss)
                t0 = time.perf_counter()
                writer.write(key, members, row)
                stats.seconds["writing"] = stats.seconds.get("writing", 0.0) + time.perf_counter() - t0
            t0 = time.perf_counter()
            writer.close()
            stats.seconds["writing"] = stats.seconds.get("writing", 0.0) + time.perf_counter() - t0
        except BaseException:
            writer.abort()
            raise
        return stats

    def _search(self, spec: SourceSpec, kind: str, config: CurateConfig, keyframes: np.ndarray,
                store: KeyframeStore, poses: np.ndarray) -> SearchResult:
        """Algorithm 2; its result is kept so that a resumed run does not search again."""
        prefix = shard_prefix(spec.dataset, spec.sequence, kind)
        path = self._state(prefix, "search")
        if path.exists():
            data = json.loads(path.read_text())
            if data["keyframes"] == keyframes.tolist():
                return SearchResult(
                    samples=[SampleSpec([tuple(i) for i in s["intervals"]], np.array(s["overlap"]), s["attempts"])
                             for s in data["samples"]],
                    attempts=data["attempts"], rejections=data["rejections"], targets=data["targets"],
                )

        def geometry(start: int, length: int) -> ViewGeometry:
            parts = [store.overlap_keys(int(f)) for f in keyframes[start:start + length]]
            counts = np.array([p[2] for p in parts], np.float64)
            centre = (np.stack([p[1] for p in parts]) * counts[:, None]).sum(0) / counts.sum()
            return ViewGeometry(union_keys([p[0] for p in parts]), centre)

        positions = poses[keyframes][:, :3, 3] if len(keyframes) else np.zeros((0, 3))
        result = search_samples(len(keyframes), geometry, config.search, search_rng(config.seed, spec.dataset, spec.sequence, kind),
                                keyframe_positions=positions, proposal=config.search.proposal)
        self._write_state(prefix, "search", {
            "keyframes": keyframes.tolist(),
            "targets": result.targets,
            "attempts": result.attempts,
            "rejections": dict(result.rejections),
            "samples": [{"intervals": [list(map(int, i)) for i in s.intervals], "overlap": np.asarray(s.overlap).tolist(),
                         "attempts": s.attempts} for s in result.samples],
        })
        return result


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _add(total: dict, part: dict) -> None:
    for k, v in part.items():
        total[k] = total.get(k, 0.0) + v


def _json_default(value):
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(type(value))


def run_curation(specs: list[SourceSpec], configs: dict[str, CurateConfig], options: RunOptions) -> list[SequenceStats]:
    """Curate every sequence, then write the manifest and the report over the whole output folder."""
    curator = Curator(configs, options)
    curator.check_output_folder()
    stats: list[SequenceStats] = []
    try:
        for spec in tqdm(specs, desc="sequences", unit="seq", disable=not options.progress or len(specs) < 2):
            stats.extend(curator.curate_sequence(spec))
        curator.close()
    except BaseException:
        curator.terminate()
        raise
    write_outputs(options.out, configs, stats)
    return stats


def write_outputs(out: Path, configs: dict[str, CurateConfig], stats: list[SequenceStats]) -> None:
    """Manifest over every complete shard in the folder (earlier runs' too) and the report."""
    from .archive import SampleReader, read_manifest, write_manifest
    from .archive.shards import scan_completed
    from .report import write_report

    shard_dir = out / "shards"
    prefixes = sorted({p.name[: -len("-000000.tar.json")] for p in shard_dir.glob("*.tar.json")})
    records = [r for prefix in prefixes for r in scan_completed(shard_dir, prefix)]
    any_config = next(iter(configs.values()))
    run_info = {
        "version": __version__,
        "seed": any_config.seed,
        "config": {k: c.to_dict() for k, c in configs.items()},
        "fingerprint": {k: c.fingerprint() for k, c in configs.items()},
    }
    write_manifest(out, records, run_info)
    with SampleReader(out) as reader:
        write_report(out / "report", read_manifest(out)[0], report_stats(stats), reader)
