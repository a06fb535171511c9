"""Curation, read top to bottom (CurationPipeline.run):

    for each sequence:
        prepare its source (registry: e.g. a robot recording's index pass) and open it
        select keyframes from poses alone (stages.keyframes)
        per keyframe, in the pool: read, deskew, voxelize, overlap keys, scan descriptors (tasks.KeyframeTask)
        for each sample kind:
            search samples (Algorithm 2, stages.search; its result kept for a resumed run)
            per sample, in the pool: views, keypoints, descriptors, encoded (tasks.SampleTask)
            write them in search order into shards (archive.shards), then the done marker
    the manifest over every complete shard of the folder, then the report

Samples are written in their search order, so a run is reproducible from its seed whatever the number
of workers, and a re-run after an interruption continues after the last complete shard with the samples
an uninterrupted run makes. A re-run also checks the finished pairs: a shard whose sidecar is lost is
kept when its bytes match the sha256 of the folder's last manifest, one that does not verify is moved
into OUT/quarantine and its samples are built again into the same shard (one writer per gap), so the
run ends with the uninterrupted run's manifest. One run at a time holds OUT (output.OutputFolder.lock).
Every path under OUT and every write belongs to output.OutputFolder. (A little over 350 lines: the
repair of damaged shards needs the search order, so it lives here with the run.)
"""

from __future__ import annotations

import json
import re
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from tqdm import tqdm

from rap_model.seeding import rng

from . import __version__
from .archive import ArchiveError, ShardWriter, read_manifest, write_manifest
from .archive.manifest import known_shards
from .archive.shards import scan_completed
from .config import KINDS, CurateConfig
from .errors import CurationError
from .output import OutputFolder, safe_name, shard_prefix
from .pool import TaskPool
from .report_figures import FigureDrawer, figure_names
from .sources import PrepareContext, SourceSpec, source_type
from .stages.features import descriptor_for, descriptor_id, descriptor_identity
from .stages.keyframe_store import KeyframeStore
from .stages.keyframes import select_keyframes
from .stages.view_cache import ViewCache
from .stages.search import SearchResult
from .stages.sequence_search import result_state, saved_result, search_store
from .tasks import KeyframeTask, SampleTask, build_sample, prepare_keyframe
from .stats import SequenceStats, add_seconds, report_stats
from .timing import StageTimer


@dataclass
class RunOptions:
    out: Path
    workers: int | str = 1  # or "auto" (curate.pool)
    threads_per_worker: int = 1
    on_error: str = "fail"  # fail | skip
    keep_cache: bool = False
    view_cache: bool = True  # describe each submap view once per sequence (stages.view_cache)
    progress: bool = True


def sample_key(dataset: str, sequence: str, kind: str, index: int) -> str:
    # WebDataset splits a key at its first dot: keys are dot-free (and ASCII: output.safe_name).
    return f"{dataset}_{safe_name(sequence)}_{kind}_{index:06d}"


def split_of(key: str, sequence: str, config: CurateConfig, held_out: bool = False) -> str:
    """held_out: the source says the sequence belongs to a test split (ModelNet40's official test objects);
    a benchmark's test scene is never training either."""
    if held_out or sequence in config.split.validation or config.split.is_test_scene(sequence):
        return "val"
    if config.split.validation_fraction > 0:
        return "val" if zlib.crc32(key.encode()) / 2**32 < config.split.validation_fraction else "train"
    return "train"


@dataclass
class Keyframes:
    """A sequence's keyframes whose products are in `store` (the skipped ones left out)."""

    indices: np.ndarray
    store: KeyframeStore
    skipped: dict  # frame index -> reason
    timer: StageTimer
    peak_rss_mb: float


class CurationPipeline:
    """(sequence, kind) jobs into one output folder, with one process pool."""

    def __init__(self, configs: dict[str, CurateConfig], options: RunOptions):
        recordings = {json.dumps(c.recording.__dict__, sort_keys=True) for c in configs.values()}
        if len(recordings) > 1:
            raise CurationError("config: the recording section must be the same for every sample kind")
        self.configs = configs  # kind -> config
        self.options = options
        self.out = OutputFolder(options.out)
        self.pool = TaskPool(options.workers, options.threads_per_worker, options.progress)
        self.known: dict = {}  # shard name -> what the folder's previous manifest recorded (to verify a shard)
        self.repairs: list[str] = []  # what was found damaged, moved aside and rebuilt: for the summary

    def warn(self, message: str) -> None:
        self.repairs.append(message)
        print(f"curate: warning: {message}", file=sys.stderr, flush=True)

    def scan(self, prefix: str, config: CurateConfig | None, allow_gaps: bool) -> list:
        """The prefix's complete shards; what does not verify is moved into OUT/quarantine (and said)."""
        moved: list = []
        records = scan_completed(self.out.shards, prefix, fingerprint=None if config is None else config.fingerprint(),
                                 known=self.known, quarantine=self.out.quarantine, moved=moved, allow_gaps=allow_gaps)
        for path, target, reason in moved:
            self.warn(f"{path}: {reason}; moved to {target}, its samples are curated again")
        return records

    def run(self, specs: list[SourceSpec], on_written: Callable[[list[SequenceStats]], None] | None = None
            ) -> list[SequenceStats]:
        """Curate every sequence, then write the manifest and the report over the whole output folder.
        `on_written(stats)` is called once manifest and summary are written, before the report's PNGs
        (the slow part), so that a caller shows the summary without waiting; all of it holds OUT's lock."""
        for config in self.configs.values():  # a bad descriptor (weights file) fails here, before any work
            descriptor_for(config.descriptor)
        # The report's helper imports matplotlib while the run curates; a fork of this process, it starts
        # before OUT's lock is taken, so that it never holds the lock (a killed run's lock is free at once).
        self.figures = FigureDrawer()
        try:
            self.out.lock()  # one writer per output folder, for the whole run
        except BaseException:
            self.figures.close()
            raise
        try:
            self.out.claim(self.configs)
            try:
                self.known = known_shards(self.out.root)
            except ArchiveError as e:
                self.warn(f"{e}; shards whose sidecars are lost cannot be checked against it")
            stats: list[SequenceStats] = []
            try:
                for spec in tqdm(specs, desc="sequences", unit="seq", disable=not self.options.progress or len(specs) < 2):
                    stats.extend(self.curate_sequence(spec))
                self.pool.close()
            except BaseException:
                self.pool.terminate()
                raise
            self.write_manifest_and_report(stats, on_written)
        finally:
            self.figures.close()
            self.out.release()
        return stats

    # -- one sequence ----------------------------------------------------------------------------

    def curate_sequence(self, spec: SourceSpec) -> list[SequenceStats]:
        """All configured kinds of one sequence; finished (sequence, kind) pairs are skipped."""
        todo = [k for k in self.configs if not self.out.is_done(shard_prefix(spec.dataset, spec.sequence, k))
                or not self._done_is_intact(spec, k)]
        results = [self._load_done(spec, k) for k in self.configs if k not in todo]
        if not todo:
            return results
        start, timer = time.perf_counter(), StageTimer()
        spec = self._prepare(spec, self.configs[todo[0]], timer)
        source = spec.open()
        with timer("keyframes"):
            keyframes = select_keyframes(source.poses, source.times, self.configs[todo[0]].keyframes)
        # Kinds whose per-keyframe products agree (same deskew, v_d, v_overlap) share one store.
        groups: dict[Path, list[str]] = {}
        for kind in todo:
            groups.setdefault(self.out.keyframe_store(spec.dataset, spec.sequence, self.configs[kind]), []).append(kind)
        for store_dir, kinds in groups.items():
            products = self.prepare_keyframes(spec, keyframes, KeyframeStore(store_dir), kinds)
            for position, kind in enumerate(kinds):
                stats = self.curate_kind(spec, source, kind, products)
                stats.frames, stats.keyframes = len(source), len(keyframes)
                stats.skipped_frames = products.skipped
                stats.peak_worker_rss_mb = max(stats.peak_worker_rss_mb, products.peak_rss_mb)
                add_seconds(stats.seconds, timer.as_dict() | (products.timer.as_dict() if position == 0 else {}))
                stats.dropped_scans = source.describe().get("dropped", {})
                stats.wall_seconds = time.perf_counter() - start
                self.out.write_state(shard_prefix(spec.dataset, spec.sequence, kind), "done", stats.__dict__)
                results.append(stats)
            if not self.options.keep_cache:
                products.store.remove()
                for kind in kinds:
                    self.view_cache(spec, self.configs[kind]).remove()
        return results

    def view_cache(self, spec: SourceSpec, config: CurateConfig) -> ViewCache:
        identity = descriptor_for(config.descriptor).identity()
        return ViewCache(self.out.view_cache(spec.dataset, spec.sequence, config, identity))

    def _prepare(self, spec: SourceSpec, config: CurateConfig, timer: StageTimer) -> SourceSpec:
        """The source type's once-per-sequence step (a robot recording's index), if it has one."""
        prepare = source_type(spec.source_type).prepare
        if prepare is None:
            return spec
        threads = self.pool.workers * self.options.threads_per_worker
        with timer("recording index"):
            return prepare(spec, PrepareContext(self.out.state, config, threads, self.options.progress))

    def prepare_keyframes(self, spec: SourceSpec, keyframes: np.ndarray, store: KeyframeStore, kinds: list[str]) -> Keyframes:
        """Per-keyframe products into the store (resumed: those present are kept)."""
        need_scan = "scan" in kinds
        config = self.configs["scan" if need_scan else kinds[0]]
        tasks = [KeyframeTask(spec, int(f), config, str(store.directory), need_scan) for f in keyframes
                 if not store.has(int(f)) or (need_scan and not store.has(int(f), "scan"))]
        timer, skipped, peak = StageTimer(), {}, 0.0
        for result in self.pool.map(prepare_keyframe, tasks, f"{spec.sequence} keyframes"):
            timer.add(result.seconds)
            peak = max(peak, result.peak_rss_mb)
            if result.error is not None:
                if self.options.on_error != "skip":
                    raise CurationError(result.error)
                skipped[result.frame] = result.error
        usable = np.array([f for f in keyframes if store.has(int(f))], dtype=np.int64)
        return Keyframes(usable, store, dict(sorted(skipped.items())), timer, peak)

    def _done_is_intact(self, spec: SourceSpec, kind: str) -> bool:
        """Whether a finished (sequence, kind) still has all its samples in shards that verify; if not,
        its done marker is cleared so that what is missing is curated again."""
        prefix = shard_prefix(spec.dataset, spec.sequence, kind)
        records = self.scan(prefix, self.configs[kind], allow_gaps=True)
        expected = self.out.read_state(prefix, "done").get("accepted")
        present = sum(r.samples for r in records)
        if present == expected and [r.index for r in records] == list(range(len(records))):
            return True
        self.warn(f"{self.out.shards}/{prefix}-*.tar: {present} of {expected} samples in complete shards; "
                  f"curating the missing ones again")
        self.out.clear_done(prefix)
        return False

    def _load_done(self, spec: SourceSpec, kind: str) -> SequenceStats:
        return SequenceStats(**self.out.read_state(shard_prefix(spec.dataset, spec.sequence, kind), "done"))

    # -- one (sequence, kind) ----------------------------------------------------------------------

    def curate_kind(self, spec: SourceSpec, source, kind: str, keyframes: Keyframes) -> SequenceStats:
        config = self.configs[kind]
        prefix = shard_prefix(spec.dataset, spec.sequence, kind)
        stats = SequenceStats(spec.dataset, spec.sequence, kind)
        timer = StageTimer()
        with timer("overlap search"):
            result = self.search(spec, kind, keyframes, source.poses)
        stats.targets, stats.attempts = result.targets, result.attempts
        stats.accepted, stats.rejected = len(result.samples), dict(result.rejections)

        self.out.shards.mkdir(parents=True, exist_ok=True)
        records = self.scan(prefix, config, allow_gaps=True)
        done_keys = {key for record in records for key in record.keys}
        meta_base = self.sample_meta(spec, source, config)
        view_cache = None
        if config.kind != "scan" and self.options.view_cache:  # scan views are described once in the keyframe store
            view_cache = str(self.view_cache(spec, config).directory)
        held_out = bool(getattr(source, "held_out", False))
        frame_name = getattr(source, "frame_name", None)  # the source's own name of a frame (its file), if it has one
        tasks = []
        for index, sample in enumerate(result.samples):
            key = sample_key(spec.dataset, spec.sequence, kind, index)
            if key not in done_keys:
                intervals = [[int(f) for f in keyframes.indices[s:s + n]] for s, n in sample.intervals]
                names = None if frame_name is None else [[frame_name(f) for f in view] for view in intervals]
                tasks.append(SampleTask(key, index, intervals, sample.overlap, config, str(keyframes.store.directory),
                                        meta_base, split_of(key, spec.sequence, config, held_out), names,
                                        view_cache))
        # Samples are written in search order and shards close at fixed bounds, so the samples missing
        # before a complete shard (one moved aside) rebuild exactly the shards of that gap: one writer per gap.
        first_of_shard = [(_sample_index(r.keys[0]), r.index) for r in records]
        writer, writer_start = None, None
        try:
            for built in self.pool.map(build_sample, tasks, f"{spec.sequence} {kind} samples"):
                timer.add(built.seconds)
                stats.peak_worker_rss_mb = max(stats.peak_worker_rss_mb, built.peak_rss_mb)
                start = _gap_start(first_of_shard, _sample_index(built.key))
                with timer("writing"):
                    if writer is None or writer_start != start:
                        if writer is not None:
                            writer.close()
                        writer = ShardWriter(self.out.shards, prefix, config.output.shard_max_samples,
                                             config.output.shard_max_bytes, start_index=start,
                                             fingerprint=config.fingerprint())
                        writer_start = start
                    writer.write(built.key, built.members, built.row)
            with timer("writing"):
                if writer is not None:
                    writer.close()
        except BaseException:
            if writer is not None:
                writer.abort()
            raise
        stats.seconds = timer.as_dict()
        return stats

    def sample_meta(self, spec: SourceSpec, source, config: CurateConfig) -> dict:
        """What every sample of one (sequence, kind) records in its meta.json."""
        meta = {
            "dataset": spec.dataset,
            "sequence": spec.sequence,
            "kind": config.kind,
            "seed": config.seed,
            "config_fingerprint": config.fingerprint(),
            "version": __version__,
            "params": {
                "v_d": config.features.voxel_size,
                "v_c": config.features.coverage,
                "alpha_s": config.features.alpha_s,
                "k_min": config.features.k_min,
                "k_max": config.features.k_max,
                "d_max": config.search.d_max if np.isfinite(config.search.d_max) else None,  # None: no limit (JSON has no inf)
                "eps_overlap": config.search.eps_overlap,
                "v_overlap": config.search.overlap_voxel(config.features.voxel_size),
                "deskew": config.deskew.mode,
                "source_deskewed": bool(source.deskewed),
            },
            "descriptor": descriptor_identity(config),
            "source": source.describe(),
        }
        # What makes two descriptors incomparable, as one manifest column, so that training can refuse to mix them.
        meta["descriptor_id"] = descriptor_id(meta["descriptor"])
        return meta

    def search(self, spec: SourceSpec, kind: str, keyframes: Keyframes, poses: np.ndarray) -> SearchResult:
        """Algorithm 2; its result is kept so that a resumed run does not search again."""
        config = self.configs[kind]
        prefix = shard_prefix(spec.dataset, spec.sequence, kind)
        result = saved_result(self.out.read_state(prefix, "search"), keyframes.indices)
        if result is None:
            result = search_store(keyframes.indices, keyframes.store, poses, config.search,
                                  rng(config.seed, spec.dataset, spec.sequence, KINDS.index(kind)))
            self.out.write_state(prefix, "search", result_state(keyframes.indices, result))
        return result

    # -- the whole folder --------------------------------------------------------------------------

    def write_manifest_and_report(self, stats: list[SequenceStats],
                                  on_written: Callable[[list[SequenceStats]], None] | None = None) -> None:
        """Manifest over every complete shard in the folder (earlier runs' too), the report's summary,
        `on_written(stats)`, then the report's figures."""
        from .report import write_summary

        names = (_SHARD_FILE.match(p.name) for p in self.out.shards.glob("*.tar*"))
        prefixes = sorted({m.group(1) for m in names if m is not None})
        records = [r for prefix in prefixes for r in self.scan(prefix, None, allow_gaps=False)]
        any_config = next(iter(self.configs.values()))
        run_info = {
            "version": __version__,
            "seed": any_config.seed,
            "config": {k: c.to_dict() for k, c in self.configs.items()},
            "fingerprint": {k: c.fingerprint() for k, c in self.configs.items()},
        }
        write_manifest(self.out.root, records, run_info)
        samples = read_manifest(self.out.root)[0]
        write_summary(self.out.report, samples, report_stats(stats), figure_names(samples))
        if on_written is not None:
            on_written(stats)
        self.figures.draw(self.out.report, self.out.root, samples)


_SHARD_FILE = re.compile(r"^(.+)-\d{6,}\.tar(\.json)?$")


def _sample_index(key: str) -> int:
    return int(key.rsplit("_", 1)[1])


def _gap_start(first_of_shard: list[tuple[int, int]], sample: int) -> int:
    """Index of the first shard to write `sample` into: after the last complete shard that starts before it."""
    start = 0
    for first_sample, shard in first_of_shard:
        if first_sample > sample:
            break
        start = shard + 1
    return start
