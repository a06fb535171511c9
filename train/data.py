"""Training data: curated manifests -> per-epoch mixtures -> canonical samples -> packed batches.

- `DataConfig`: the `data` section of the training config: the manifests and their weights, how
  they are loaded, and the planner's batching (it extends `train.planner.PlannerConfig`).
- `SampleIndex`: the small per-sample numbers of one or more manifests (key, source manifest,
  shard, tokens, views, sum of squared view tokens), for the planner and the mixture. It refuses
  manifests whose descriptors differ (a model takes one descriptor) and exposes the descriptor
  name and dimension for the model config. Arrays stay in the shards.
- `DatasetMixture`: per-manifest weights; an epoch draws round(weight * n) samples of a manifest of
  n samples, at most its sample limit (whole copies for weights above 1, plus a subset drawn without
  replacement), seeded by (seed, epoch, manifest). The per-manifest rules (sample limits, rotations,
  scale jitter) are `train.augment`'s.
- `ManifestDataset`: map-style over `LoadRequest`s (epoch, sample, crop_tokens, draw). Each process
  (DataLoader worker) reads a sample through its own `curate.archive.SampleReader` (one positioned
  read; a shard's sha256 is checked the first time the process reads from it), decodes it, crops it
  if asked and canonicalizes it by its manifest's config, in train mode with random rotations and
  scale jitter drawn from (seed, epoch, sample, draw): the same whatever the number of workers or ranks.
  A corrupt shard or sample is skipped with a `BadSampleWarning` and counted in the batch, or
  raised (on_bad_sample="fail"); a shard that failed once is not read again by that process.
- `PlanBatchSampler` + `build_loader`: one rank's batches of an `EpochPlan` from a start step,
  through a DataLoader whose workers persist across epochs (each verifies a shard once per run);
  `collate_samples` packs them into a `LoaderBatch` (the PackedBatch plus what was skipped).

(Over 350 lines on purpose: the stages share the sample identity (LoadRequest, the seeded streams)
and this is the one module of train that reads curate's archive; it is split once curate's archive
modules have settled in curate/archive/.)
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Literal, NamedTuple, Sequence, get_args

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
from torch.utils.data import DataLoader, Dataset, Sampler

from curate.archive import ArchiveError, Sample, SampleReader, decode_sample, manifest_path, read_tables
from rap_model import seeding
from rap_model.canonical import CanonicalConfig, CanonicalSample, PackedBatch, canonicalize, pack_samples

from .augment import DatasetRules
from .errors import TrainDataError, check
from .planner import EpochPlan, PlannerConfig, crop_view_sizes

BadSamplePolicy = Literal["skip", "fail"]  # a corrupt sample: warn and count it, or stop
BAD_SAMPLE_POLICIES: tuple[str, ...] = get_args(BadSamplePolicy)
SPLITS = ("train", "val", None)  # None: every sample
_MIXTURE_STREAM = 0x4D495854  # per-epoch draws of the mixture
_AUGMENT_STREAM = 0x41554721  # per-sample crops, rotations and scale jitter
_INDEX_COLUMNS = ["key", "shard", "split", "dataset", "n_views", "n_tokens", "sum_sq_view_tokens", "descriptor",
                  "descriptor_dim"]


class BadSampleWarning(UserWarning):
    """A sample was skipped because its shard or its own data is corrupt."""


# --------------------------------------------------------------------------------------------------
# Config


@dataclass(frozen=True, kw_only=True)
class ManifestSource(DatasetRules):
    """One curated dataset: its manifest (file or folder), its weight in the mixture, its data rules."""

    path: str
    weight: float = 1.0

    def __post_init__(self):
        super().__post_init__()
        check(self.weight > 0, "weight", f"must be positive, got {self.weight}")


@dataclass(frozen=True)
class DataConfig(PlannerConfig):
    """The planner's max_tokens, oversize and lookahead, plus the data's sources and loading."""

    manifests: list[ManifestSource] = field(default_factory=list)
    loader_workers: int = 4  # DataLoader worker processes per rank (0: load in the training process)
    verify_checksums: bool = True  # sha256 of each shard the first time a process opens it

    def __post_init__(self):
        super().__post_init__()
        check(len(self.manifests) > 0, "manifests", "give at least one {path, weight}")
        check(self.loader_workers >= 0, "loader_workers", f"must be >= 0, got {self.loader_workers}")


# --------------------------------------------------------------------------------------------------
# Index


@dataclass(frozen=True)
class SampleIndex:
    """Per-sample numbers of the samples of one split over several manifests; sample id = position."""

    manifests: tuple[Path, ...]  # manifest.parquet files; `source` indexes them
    datasets: tuple[tuple[str, ...], ...]  # per manifest: the dataset names in it
    descriptor_name: str
    descriptor_dim: int
    split: str | None  # None: all splits
    keys: tuple[str, ...]
    source: np.ndarray  # (S,) int32 manifest of each sample
    shard: np.ndarray  # (S,) int32 shard number within its manifest
    tokens: np.ndarray  # (S,) int64 keypoints
    n_views: np.ndarray  # (S,) int32
    sum_sq_view_tokens: np.ndarray  # (S,) int64 sum over views of K_i^2
    descriptor_id: str | None = None  # hash of the descriptor's weights and conventions (curate.stages.features.descriptor_id)

    @classmethod
    def from_manifests(cls, manifests: Sequence[str | Path], split: str | None = "train") -> SampleIndex:
        """The index of `split` ("train", "val", or None for all) over `manifests` (files or folders).
        A split may be empty (e.g. no validation samples); the descriptor is checked over all rows."""
        if len(manifests) == 0:
            raise ValueError("SampleIndex: no manifests given")
        if split not in SPLITS:
            raise ValueError(f"SampleIndex: split must be one of {SPLITS}, got {split!r}")
        paths = tuple(manifest_path(m).absolute() for m in manifests)
        duplicates = sorted({str(p) for p in paths if paths.count(p) > 1})
        if duplicates:
            raise TrainDataError(f"SampleIndex: manifest {duplicates[0]} is listed more than once")
        columns: dict[str, list[np.ndarray]] = {name: [] for name in ("source", "shard", "tokens", "n_views", "sum_sq")}
        keys: list[str] = []
        datasets, descriptors = [], []
        for source, path in enumerate(paths):
            table = _read_index_columns(path)
            descriptor = _single_descriptor(path, table)
            descriptors.append(descriptor)
            if split is not None:
                table = table.filter(pc.equal(table.column("split"), split))
            _, shard_numbers = np.unique(np.asarray(table.column("shard").to_pylist(), dtype=object), return_inverse=True)
            keys.extend(table.column("key").to_pylist())
            datasets.append(tuple(sorted(set(table.column("dataset").to_pylist()))))
            columns["source"].append(np.full(table.num_rows, source, dtype=np.int32))
            columns["shard"].append(shard_numbers.astype(np.int32).reshape(-1))
            columns["tokens"].append(table.column("n_tokens").to_numpy().astype(np.int64))
            columns["n_views"].append(table.column("n_views").to_numpy().astype(np.int32))
            columns["sum_sq"].append(table.column("sum_sq_view_tokens").to_numpy().astype(np.int64))
        mismatched = [(p, d) for p, d in zip(paths, descriptors) if d != descriptors[0]]
        if mismatched:
            (name0, dim0, id0), (path, (name, dim, id_)) = descriptors[0], mismatched[0]
            raise TrainDataError(
                f"manifests disagree on the descriptor: {paths[0]} has {name0} ({dim0}-d, id {id0}), {path} has "
                f"{name} ({dim}-d, id {id_}); a model takes one descriptor (same weights and conventions; the "
                "patch radius may follow each dataset's voxel size), so curate every dataset with the same one"
            )
        return cls(
            manifests=paths,
            datasets=tuple(datasets),
            descriptor_name=descriptors[0][0],
            descriptor_dim=descriptors[0][1],
            split=split,
            keys=tuple(keys),
            source=np.concatenate(columns["source"]),
            shard=np.concatenate(columns["shard"]),
            tokens=np.concatenate(columns["tokens"]),
            n_views=np.concatenate(columns["n_views"]),
            sum_sq_view_tokens=np.concatenate(columns["sum_sq"]),
            descriptor_id=descriptors[0][2],
        )

    def __len__(self) -> int:
        return len(self.keys)

    def source_samples(self, source: int) -> np.ndarray:
        """Sample ids of manifest `source`."""
        return np.flatnonzero(self.source == source)


def _read_index_columns(path: Path):
    if not path.is_file():
        raise ArchiveError(f"{path}: no manifest there")
    try:
        names = pq.read_schema(path).names
    except (OSError, ValueError) as e:
        raise ArchiveError(f"{path}: cannot read the manifest ({e})") from None
    missing = [c for c in _INDEX_COLUMNS if c not in names]
    if missing:
        raise ArchiveError(f"{path}: manifest lacks columns {', '.join(missing)} (written by an older curate? re-curate)")
    optional = [c for c in ("descriptor_id",) if c in names]
    samples, _, _ = read_tables(path, sample_columns=_INDEX_COLUMNS + optional)
    if samples.num_rows == 0:
        raise ArchiveError(f"{path}: the manifest lists no samples")
    return samples


def _single_descriptor(path: Path, table) -> tuple[str, int, str | None]:
    """(name, dim, id) of the manifest's descriptor; the id (a hash of weights and conventions, written
    by curate) is None for archives written without it."""
    ids = (table.column("descriptor_id").to_pylist() if "descriptor_id" in table.column_names
           else [None] * table.num_rows)
    triples = sorted(set(zip(table.column("descriptor").to_pylist(), table.column("descriptor_dim").to_pylist(), ids)),
                     key=str)
    if len(triples) != 1:
        listed = ", ".join(f"{name} ({dim}-d, id {id_})" for name, dim, id_ in triples)
        raise TrainDataError(f"{path}: samples with different descriptors in one manifest: {listed}")
    name, dim, id_ = triples[0]
    return name, int(dim), id_


# --------------------------------------------------------------------------------------------------
# Mixture


class DatasetMixture:
    """Per-manifest weights over a SampleIndex: which samples an epoch trains on."""

    def __init__(self, index: SampleIndex, weights: Sequence[float] | None = None, seed: int = 0,
                 limits: Sequence[int | None] | None = None):
        weights = [1.0] * len(index.manifests) if weights is None else [float(w) for w in weights]
        limits = [None] * len(index.manifests) if limits is None else list(limits)
        for name, values in (("weights", weights), ("limits", limits)):
            if len(values) != len(index.manifests):
                raise ValueError(f"DatasetMixture: {len(values)} {name} for {len(index.manifests)} manifests")
        if any(limit is not None and limit < 1 for limit in limits):
            raise ValueError(f"DatasetMixture: sample limits must be >= 1 or None, got {limits}")
        for path, w in zip(index.manifests, weights):
            if not (np.isfinite(w) and w >= 0):
                raise ValueError(f"DatasetMixture: weight of {path} must be finite and >= 0, got {w}")
        if not isinstance(seed, int) or seed < 0:
            raise ValueError(f"DatasetMixture: seed must be a non-negative integer, got {seed!r}")
        self.index = index
        self.weights = tuple(weights)
        self.seed = seed
        self._members = [index.source_samples(s) for s in range(len(index.manifests))]
        self.limits = tuple(limits)
        counts = [int(round(w * len(m))) for w, m in zip(weights, self._members)]
        self.counts = tuple(c if limit is None else min(c, limit) for c, limit in zip(counts, limits))
        if sum(self.counts) == 0:
            raise TrainDataError("DatasetMixture: the weights draw no samples")

    def epoch_samples(self, epoch: int) -> np.ndarray:
        """Sample ids of `epoch` (some may repeat), grouped by manifest; the planner shuffles them."""
        if epoch < 0:
            raise ValueError(f"DatasetMixture: epoch must be >= 0, got {epoch}")
        drawn = []
        for source, (members, count) in enumerate(zip(self._members, self.counts)):
            if count == 0:
                continue
            copies, rest = divmod(count, len(members))
            rng = seeding.rng(self.seed, _MIXTURE_STREAM, int(epoch), source)
            drawn += [np.tile(members, copies), np.sort(rng.choice(members, size=rest, replace=False))]
        return np.concatenate(drawn)

    def summary(self) -> str:
        lines = [f"data mixture ({self.index.split or 'all'} split, descriptor {self.index.descriptor_name} "
                 f"{self.index.descriptor_dim}-d):"]
        for source, path in enumerate(self.index.manifests):
            members = self._members[source]
            lines.append(
                f"  {path}: {', '.join(self.index.datasets[source]) or '-'}: {len(members)} samples, "
                f"{int(self.index.tokens[members].sum()):,} tokens, weight {self.weights[source]:g} "
                f"-> {self.counts[source]} per epoch"
                + ("" if self.limits[source] is None else f" (limit {self.limits[source]})")
            )
        return "\n".join(lines)


# --------------------------------------------------------------------------------------------------
# Dataset


class LoadRequest(NamedTuple):
    """What the loader asks the dataset for: a PlanItem of an epoch."""

    epoch: int
    sample: int
    crop_tokens: int | None = None
    draw: int = 0


@dataclass
class LoadedSample:
    request: LoadRequest
    key: str
    canonical: CanonicalSample


@dataclass
class BadSample:
    request: LoadRequest
    key: str
    reason: str


class ManifestDataset(Dataset):
    """Canonical training samples by LoadRequest; see the module docstring."""

    def __init__(
        self,
        index: SampleIndex,
        *,
        train: bool = True,
        canonical: CanonicalConfig | Sequence[CanonicalConfig] = CanonicalConfig(),
        seed: int = 0,
        on_bad_sample: str = "skip",
        verify_checksums: bool = True,
    ):
        if on_bad_sample not in BAD_SAMPLE_POLICIES:
            raise ValueError(f"ManifestDataset: on_bad_sample must be one of {BAD_SAMPLE_POLICIES}, got {on_bad_sample!r}")
        if not isinstance(seed, int) or seed < 0:
            raise ValueError(f"ManifestDataset: seed must be a non-negative integer, got {seed!r}")
        self.index = index
        self.train = train
        # one config, or one per manifest (train.augment.source_canonicals)
        self.canonicals = ((canonical,) * len(index.manifests) if isinstance(canonical, CanonicalConfig)
                           else tuple(canonical))
        if len(self.canonicals) != len(index.manifests):
            raise ValueError(f"ManifestDataset: {len(self.canonicals)} canonical configs for "
                             f"{len(index.manifests)} manifests")
        self.seed = seed
        self.on_bad_sample = on_bad_sample
        # Readers pickle as their paths and open files lazily, in whichever process reads.
        self.readers = [SampleReader(path, verify_checksums=verify_checksums) for path in index.manifests]
        self._failed_shards: dict[tuple[int, int], str] = {}  # (source, shard) -> first error, this process

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, request: LoadRequest) -> LoadedSample | BadSample:
        request = LoadRequest(*request)
        key = self.index.keys[request.sample]
        try:
            return LoadedSample(request, key, self.load(request))
        except ArchiveError as error:
            if self.on_bad_sample == "fail":
                raise
            warnings.warn(f"skipping sample {key}: {error}", BadSampleWarning, stacklevel=2)
            return BadSample(request, key, str(error))

    def open(self, sample: int) -> Sample:
        """The stored sample (without dense views), as curated. Raises ArchiveError if corrupt."""
        source, shard = int(self.index.source[sample]), int(self.index.shard[sample])
        key, manifest = self.index.keys[sample], self.index.manifests[source]
        failed = self._failed_shards.get((source, shard))
        if failed is not None:
            raise ArchiveError(f"{failed} (shard not read again)")
        try:
            members = self.readers[source].read_members(key, dense=False)
        except ArchiveError as error:
            # Open, size, checksum or short-read failures concern the shard (or its manifest entry):
            # remember them so that a bad shard is hashed and reported once per process.
            self._failed_shards[(source, shard)] = str(error)
            raise
        try:
            stored = decode_sample({"__key__": key, **members})
        except ArchiveError as error:
            raise ArchiveError(f"{manifest}: {error}") from None
        if stored.features.shape[1] != self.index.descriptor_dim:
            raise ArchiveError(f"{manifest}: sample {key}: features are {stored.features.shape[1]}-d, the manifest "
                               f"says {self.index.descriptor_dim}-d")
        return stored

    def load(self, request: LoadRequest) -> CanonicalSample:
        """Read, crop and canonicalize one sample (train mode: random rotations and scale jitter)."""
        stored = self.open(request.sample)
        rng = seeding.rng(self.seed, _AUGMENT_STREAM, request.epoch, request.sample, request.draw)
        keypoints, features = _views(stored, request.crop_tokens, rng)
        config = self.canonicals[int(self.index.source[request.sample])]
        try:
            return canonicalize(keypoints, features, stored.poses, train=self.train, config=config, rng=rng)
        except ValueError as error:
            raise ArchiveError(f"{self.index.manifests[int(self.index.source[request.sample])]}: sample {stored.key}: "
                               f"cannot canonicalize: {error}") from None


def _views(stored: Sample, crop_tokens: int | None, rng: np.random.Generator) -> tuple[list, list]:
    """Per-view keypoints and features; cropped to `crop_tokens` by a random subset of each view's
    keypoints, its size proportional to the view's (crop_view_sizes), order kept."""
    offsets = stored.view_offsets
    sizes = stored.view_sizes.astype(np.int64)
    kept = sizes if crop_tokens is None else crop_view_sizes(sizes, crop_tokens)
    keypoints, features = [], []
    for i, (n, k) in enumerate(zip(sizes.tolist(), kept.tolist())):
        rows = slice(offsets[i], offsets[i + 1]) if k == n else offsets[i] + np.sort(rng.choice(n, k, replace=False))
        keypoints.append(stored.keypoints[rows])
        features.append(stored.features[rows])
    return keypoints, features


# --------------------------------------------------------------------------------------------------
# Loader


@dataclass
class LoaderBatch:
    """One step's batch of one rank: the packed samples and the ones skipped as corrupt."""

    batch: PackedBatch | None  # None when every sample of the batch was skipped
    requests: list[LoadRequest]  # of the packed samples, in packing order
    keys: list[str]
    skipped: list[BadSample]

    @property
    def n_skipped(self) -> int:
        return len(self.skipped)

    def pin_memory(self) -> LoaderBatch:
        batch = None if self.batch is None else self.batch.pin_memory()
        return LoaderBatch(batch, self.requests, self.keys, self.skipped)


def collate_samples(items: Sequence[LoadedSample | BadSample]) -> LoaderBatch:
    loaded = [item for item in items if isinstance(item, LoadedSample)]
    skipped = [item for item in items if isinstance(item, BadSample)]
    batch = pack_samples([item.canonical for item in loaded]) if loaded else None
    return LoaderBatch(batch, [item.request for item in loaded], [item.key for item in loaded], skipped)


class PlanBatchSampler(Sampler):
    """Yields one rank's batches (lists of LoadRequest) of the plan set by `set_plan`."""

    def __init__(self, rank: int):
        if rank < 0:
            raise ValueError(f"PlanBatchSampler: rank must be >= 0, got {rank}")
        self.rank = rank
        self._plan: EpochPlan | None = None
        self._start_step = 0

    def set_plan(self, plan: EpochPlan, start_step: int = 0) -> None:
        """Use `plan` from `start_step` on (a resumed epoch) for the next iteration."""
        plan.rank_batches(self.rank, start_step)  # validates rank and step
        self._plan, self._start_step = plan, start_step

    @property
    def plan(self) -> EpochPlan:
        if self._plan is None:
            raise RuntimeError("PlanBatchSampler: call set_plan(plan, start_step) before iterating")
        return self._plan

    def __len__(self) -> int:
        return self.plan.n_steps - self._start_step

    def __iter__(self) -> Iterator[list[LoadRequest]]:
        plan = self.plan
        for items in plan.rank_batches(self.rank, self._start_step):
            yield [LoadRequest(plan.epoch, *item) for item in items]


def build_loader(
    dataset: ManifestDataset,
    sampler: PlanBatchSampler,
    *,
    workers: int = 4,
    pin_memory: bool = False,
    prefetch_factor: int = 2,
) -> DataLoader:
    """A DataLoader of LoaderBatches over `sampler`'s plan: set a plan, iterate, set the next epoch's
    plan, iterate again. Workers persist across epochs, so each opens and verifies a shard once."""
    if workers < 0:
        raise ValueError(f"build_loader: workers must be >= 0, got {workers}")
    return DataLoader(
        dataset,
        batch_sampler=sampler,
        collate_fn=collate_samples,
        num_workers=workers,
        pin_memory=pin_memory,
        persistent_workers=workers > 0,
        prefetch_factor=prefetch_factor if workers > 0 else None,
    )
