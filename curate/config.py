"""Typed curation config: defaults < dataset preset (manifests/datasets.yaml) < YAML file < CLI flags."""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

import yaml

from rap_model.config_io import ConfigError, apply_overrides, build, deep_merge, errors_as, read_yaml_mapping
from rap_model.features import KeypointConfig

from .errors import CurateConfigError, CurationError

Kind = Literal["scan", "submap"]
# The registered source types (curate.sources): LiDAR recordings, then depth cameras and objects.
SourceName = Literal["kitti", "folder", "rosbag", "mcap", "tum", "redwood", "3dmatch-rgbd", "scannet", "modelnet",
                     "fragments", "scannetpp"]
UpRule = Literal["auto", "floor", "x", "y", "z", "-x", "-y", "-z"]  # curate.sources.depth
PoseSource = Literal["auto", "tf", "topic", "file", "kiss-icp"]  # see curate.sources.bags.poses
TimeUnit = Literal["auto", "s", "ms", "us", "ns"]
DeskewMode = Literal["auto", "on", "off"]
Proposal = Literal["local", "uniform"]
FramesRule = Literal["gaussian", "uniform"]  # how F_j (keyframes per submap view) is drawn
DescriptorFrame = Literal["gravity", "view"]  # curate.stages.features.describe_view
PatchConvention = Literal["rap", "buffer"]  # rap_model.features.minispinnet_geometry.neighbours_per_patch
KINDS: tuple[str, ...] = get_args(Kind)
SOURCE_NAMES: tuple[str, ...] = get_args(SourceName)
UP_RULES: tuple[str, ...] = get_args(UpRule)
POSE_SOURCES: tuple[str, ...] = get_args(PoseSource)
TIME_UNITS: tuple[str, ...] = get_args(TimeUnit)
# Keypoint bounds [k_min, k_max] per sample kind, from RAP's public code: its training-data feature script
# (dataset_process/extract_sample_features.py: 300, 10000) for scans, its demo (demo.py: 200, 20000, the
# bounds it uses on whole clouds) for the larger submaps. A preset row's k_min / k_max win.
KEYPOINT_BOUNDS = {"scan": (300, 10000), "submap": (200, 20000)}
# The keys of a preset's `recording:` mapping that are config defaults; the others document the dataset.
PRESET_RECORDING_KEYS = ("source", "topic", "lidar_frame", "base_frame", "pose_topic", "up", "max_depth", "depth_scale")


@dataclass
class KeyframeConfig:
    """A frame becomes a keyframe once the sensor moved min_distance or turned min_rotation_deg since
    the last keyframe, and at least min_time passed and min_frames frames followed it (frames of a
    stationary sensor are redundant). Defaults: RAP's filter_keyframes_by_motion; indoor presets their own."""

    min_time: float = 0.0
    min_distance: float = 0.5
    min_rotation_deg: float = 5.0
    min_frames: int = 1  # frames from one keyframe to the next, at least (RAP's min_frame_interval)


@dataclass
class SearchConfig:
    """Algorithm 2's parameters, defaults as RAP's public code samples (dataset_process/utils/submap_utils.py,
    dataset_utils.py); the preset rows set the paper's per-dataset values."""

    beta: float = 0.1  # target samples per keyframe (presets: paper_samples / paper_clouds, see manifests/datasets.yaml)
    t_max: int = 50  # attempts per number of views
    # On t_max failures with N views, try N - 1, N - 2, ..., n_min views (t_max attempts each).
    fallback: bool = True
    n_min: int = 2
    n_max: int = 8
    f_min: int = 1
    f_max: int = 1
    # F_j: "gaussian" = the reference's truncated Gaussian (mean f_min + f_mean * (f_max - f_min), std
    # f_std * (f_max - f_min), rounded, redrawn until inside [f_min, f_max]); "uniform" = U{f_min, f_max}.
    frames: FramesRule = "gaussian"
    f_mean: float = 0.2
    f_std: float = 0.35
    d_min: float = 0.0  # metres between any two view centres, at least
    d_max: float = 100.0  # metres between any two view centres, at most
    eps_overlap: float = 0.01  # voxel IoU for an edge of the overlap graph, at least
    eps_overlap_max: float = 0.8  # voxel IoU for an edge, at most (near-duplicate views make no edge)
    v_overlap: float | None = None  # overlap voxel [m]; None means 8 * v_d (2 m at the outdoor v_d = 0.25 m)
    # The IoU is computed on a seeded random subsample of at most this many points per keyframe; None: all.
    overlap_points: int | None = 20000
    # "local" draws the views near the first one (Algorithm 2's checks unchanged); "uniform" is the
    # literal algorithm, which on a long sequence almost never places N views within d_max.
    proposal: Proposal = "local"

    def overlap_voxel(self, v_d: float) -> float:
        return self.v_overlap if self.v_overlap is not None else 8.0 * v_d


@dataclass
class DeskewConfig:
    # "auto": on where the source has per-point time and is not deskewed already.
    mode: DeskewMode = "auto"
    # The range crop min_range < |p| < max_range [m] of every frame, deskewed or not (after deskewing).
    min_range: float = 0.0
    max_range: float = 1000.0


@dataclass
class RecordingConfig:
    """How a recording is read. Presets give a dataset's usual values (manifests/datasets.yaml `recording:`)."""

    source: SourceName | None = None  # the source type that reads the recording; None: the dataset's name decides
    topic: str | None = None  # PointCloud2 topic; None: the recording's only one
    poses: PoseSource = "auto"
    base_frame: str | None = None  # tf: the fixed frame; None: the root of the LiDAR frame's tree
    lidar_frame: str | None = None  # None: the clouds' header.frame_id
    pose_topic: str | None = None  # nav_msgs/Odometry or geometry_msgs/PoseStamped
    pose_frame: str | None = None  # the frame the pose topic's poses are of; None: Odometry's child, else the LiDAR
    point_time_unit: TimeUnit = "auto"
    point_time_field: str | None = None  # None: the first of t, time, timestamp, time_stamp, offset_time
    odometry_max_range: float = 100.0  # poses "kiss-icp": kiss-icp's max_range (its voxel is max_range / 100)
    min_points: int = 10  # a scan with fewer points is a bad frame (refused, or skipped with --on-error skip)
    max_coordinate: float = 1e5  # metres from the scan's origin; a scan with a point beyond it is a bad frame
    # Depth cameras (curate.sources.depth): None takes the layout's own value.
    intrinsics: list[float] | None = None  # fx fy cx cy [px]
    depth_scale: float | None = None  # raw depth value / depth_scale = metres
    max_depth: float | None = None  # metres; farther depth is dropped (None: none dropped)
    up: UpRule = "auto"  # the world's up: auto (mean of the cameras' -y axes) | floor (auto refined by the floor) | x | y | z | -x | -y | -z
    object_points: int = 10000  # modelnet: points sampled on each mesh's surface
    pair_tolerance: float = 1e-4  # fragments: largest matrix entry by which a pairwise transform may miss the poses


@dataclass
class DescriptorConfig:
    """The local descriptor, by default as RAP's feature extraction computes it: MiniSpinNet with the
    packaged 3DMatch weights, 512-point patches ("rap" convention), cylinder axis along gravity."""

    name: str = "minispinnet"  # minispinnet | fpfh (quick runs; not what the released models take)
    weights: str | None = None  # MiniSpinNet weights file; None: the packaged ones; "random": untrained (ablations)
    convention: PatchConvention = "rap"  # MiniSpinNet: 512 neighbours (RAP) or 511 + the keypoint (BUFFER)
    # "gravity": the view is rotated by its pose's rotation before it is described (translation untouched),
    # so the patches' cylinder axis is the world's up as in RAP's extraction; "view": its own frame.
    frame: DescriptorFrame = "gravity"
    options: dict = field(default_factory=dict)  # further keyword options of the descriptor (e.g. chunk_size)

    def build(self):
        from rap_model.features import build_descriptor

        options = dict(self.options)
        if self.name == "minispinnet":
            options.setdefault("convention", self.convention)
            if self.weights is not None:
                options["weights"] = None if self.weights == "random" else self.weights
        elif self.weights is not None:
            raise CurationError(f"descriptor {self.name} takes no weights (--descriptor-weights {self.weights})")
        try:
            return build_descriptor(self.name, **options)
        except ImportError as e:  # torch / safetensors are the [model] extra
            raise CurationError(f"descriptor {self.name} needs {e.name or 'torch'} (pip install 'rap-train[model]'), "
                                f"or pass --descriptor fpfh") from None
        except (ValueError, OSError, KeyError, RuntimeError) as e:  # a missing, unreadable or mismatching weights file
            detail = (str(e).splitlines() or [type(e).__name__])[0]
            raise CurationError(f"descriptor {self.name}" + (f" (--descriptor-weights {self.weights})" if self.weights
                                                            else "") + f": {detail}") from None


@dataclass
class OutputConfig:
    shard_max_samples: int = 200
    shard_max_bytes: int = 512 * 1024 * 1024
    store_dense: bool = False  # also store each view's voxelized dense cloud (for evaluation)


@dataclass
class SplitConfig:
    validation: list[str] = field(default_factory=list)  # sequences kept out of training
    validation_fraction: float = 0.0  # else: this fraction of samples (by key hash) is validation
    # Benchmark test scenes (presets: manifests/benchmark_test_scenes.yaml): a sequence named so, or one of
    # its sub-sequences (`SCENE-seq-01`), is validation whatever the rules above say.
    test_scenes: list[str] = field(default_factory=list)

    def is_test_scene(self, sequence: str) -> bool:
        return any(sequence == scene or sequence.startswith(scene + "-") for scene in self.test_scenes)


@dataclass
class CurateConfig:
    dataset: str = "kitti"
    kind: Kind = "scan"
    seed: int = 0
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    deskew: DeskewConfig = field(default_factory=DeskewConfig)
    search: SearchConfig = field(default_factory=SearchConfig)
    features: KeypointConfig = field(default_factory=KeypointConfig)
    descriptor: DescriptorConfig = field(default_factory=DescriptorConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    split: SplitConfig = field(default_factory=SplitConfig)

    def to_dict(self) -> dict:
        return asdict(self)

    def fingerprint(self) -> str:
        """Hash of everything that changes the samples (so a re-run into the same folder is safe)."""
        blob = json.dumps(self.to_dict(), sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def manifests_dir() -> Path:
    env = os.environ.get("RAP_MANIFESTS")
    return Path(env) if env else Path(__file__).resolve().parents[1] / "manifests"


def load_presets() -> dict:
    path = manifests_dir() / "datasets.yaml"
    try:
        return yaml.safe_load(path.read_text())
    except OSError as e:
        raise CurationError(f"{path}: cannot read the dataset presets ({e.strerror})") from None


def benchmark_test_scenes(dataset: str) -> list[str]:
    """The benchmark test scenes (manifests/benchmark_test_scenes.yaml) held in `dataset`'s recordings."""
    path = manifests_dir() / "benchmark_test_scenes.yaml"
    try:
        lists = yaml.safe_load(path.read_text())
    except OSError as e:
        raise CurationError(f"{path}: cannot read the benchmark test scenes ({e.strerror})") from None
    return [str(scene) for entry in lists.values() if dataset in entry["datasets"] for scene in entry["scenes"]]


def preset_overrides(dataset: str, kind: str) -> dict:
    """The paper's table row for (dataset, kind) as config overrides."""
    presets = load_presets()
    if dataset not in presets:
        raise CurationError(f"unknown dataset {dataset!r}; presets: {', '.join(sorted(presets))}")
    entry = presets[dataset]
    if kind not in entry:
        have = [k for k in KINDS if k in entry]
        raise CurationError(f"dataset {dataset!r} has no {kind!r} preset (has: {', '.join(have)})")
    row = entry[kind]
    search = {k: row[k] for k in ("n_max", "f_max", "eps_overlap", "eps_overlap_max", "d_min", "v_overlap") if row.get(k) is not None}
    search["d_max"] = math.inf if row.get("d_max") is None else row["d_max"]
    beta = preset_beta(row)
    if beta is not None:
        search["beta"] = beta
    features = {"voxel_size": row["v_d"]}
    features["k_min"], features["k_max"] = KEYPOINT_BOUNDS[kind]
    for key in ("alpha_s", "k_min", "k_max"):
        if row.get(key) is not None:
            features[key] = row[key]
    out: dict[str, Any] = {"dataset": dataset, "kind": kind, "search": search, "features": features}
    split = {k: entry[k] for k in ("validation", "validation_fraction") if k in entry}
    test_scenes = benchmark_test_scenes(dataset)
    if test_scenes:
        split["test_scenes"] = test_scenes
    if split:
        out["split"] = split
    if entry.get("keyframes"):  # e.g. the indoor thresholds of the depth-camera presets
        out["keyframes"] = dict(entry["keyframes"])
    if entry.get("deskewed"):
        out["deskew"] = {"mode": "off"}
    recording = {k: v for k, v in (entry.get("recording") or {}).items() if k in PRESET_RECORDING_KEYS}
    if recording:
        out["recording"] = recording
    return out


def preset_beta(row: dict) -> float | None:
    """beta of a preset row: its own `beta`, else paper_samples / paper_clouds. The paper's #Clouds is the
    number of keyframes a dataset's samples were drawn from (KITTI submaps: 16,453, about all frames of
    sequences 00-07), so with beta = #Samples / #Clouds Algorithm 2 aims for the table's #Samples
    (beta * M targets for M keyframes). None (the default, RAP's 0.1) where the row has neither."""
    if row.get("beta") is not None:
        return float(row["beta"])
    if row.get("paper_samples") and row.get("paper_clouds"):
        return round(row["paper_samples"] / row["paper_clouds"], 4)
    return None


def parse_assignments(items: list[str]) -> dict:
    """`a.b=1` strings (from `--set`) as a nested dict; values parsed as YAML scalars.
    A leading `scan.` or `submap.` applies the value to that sample kind only."""
    with errors_as(CurateConfigError):
        return apply_overrides({}, items)


def load_yaml_overrides(path: str | Path, kind: str) -> dict:
    """A config file: nested keys as in CurateConfig; optional `scan:`/`submap:` sections per kind."""
    with errors_as(CurateConfigError):
        return for_kind(read_yaml_mapping(path), kind)


def for_kind(overrides: dict, kind: str) -> dict:
    """Overrides with their `scan:` / `submap:` section (if any) applied for `kind`."""
    common = {k: v for k, v in overrides.items() if k not in KINDS}
    return deep_merge(common, overrides.get(kind) or {})


def build_config(dataset: str, kind: str, *layers: tuple[str, dict]) -> CurateConfig:
    """Defaults, then the preset row, then each (name, overrides) layer in order; a bad key or value
    is reported with the name of the layer that holds it (a CurateConfigError)."""
    if kind not in KINDS:
        raise CurationError(f"unknown sample kind {kind!r}; expected one of {', '.join(KINDS)}")
    values: dict = {}
    for name, overrides in [(f"preset {dataset}/{kind}", preset_overrides(dataset, kind)), *layers]:
        try:
            build(CurateConfig, overrides)
        except ConfigError as e:
            raise CurateConfigError(f"{name}: {e}") from None
        values = deep_merge(values, overrides)
    with errors_as(CurateConfigError):
        config = build(CurateConfig, values)
    validate(config)
    return config


def validate(c: CurateConfig) -> None:
    s = c.search
    checks = [
        (1 <= s.n_min <= s.n_max, f"search.n_min ({s.n_min}) must be in [1, n_max ({s.n_max})]"),
        (1 <= s.f_min <= s.f_max, f"search.f_min ({s.f_min}) must be in [1, f_max ({s.f_max})]"),
        (s.beta > 0, "search.beta must be positive"),
        (s.t_max >= 1, "search.t_max must be at least 1"),
        (0.0 <= s.eps_overlap <= s.eps_overlap_max <= 1.0,
         f"search.eps_overlap ({s.eps_overlap}) and eps_overlap_max ({s.eps_overlap_max}) must satisfy 0 <= eps_overlap <= eps_overlap_max <= 1"),
        (s.d_max > 0, "search.d_max must be positive"),
        (0.0 <= s.d_min <= s.d_max, f"search.d_min ({s.d_min}) must be in [0, d_max ({s.d_max})]"),
        (s.v_overlap is None or s.v_overlap > 0, "search.v_overlap must be positive"),
        (s.overlap_points is None or s.overlap_points >= 1, "search.overlap_points must be at least 1 (or null: all points)"),
        (0.0 <= s.f_mean <= 1.0 and s.f_std > 0, "search.f_mean must be in [0, 1] and search.f_std positive"),
        (c.features.voxel_size > 0, "features.voxel_size must be positive"),
        (c.recording.min_points >= 1, "recording.min_points must be at least 1"),
        (c.keyframes.min_frames >= 1, "keyframes.min_frames must be at least 1"),
        (0.0 <= c.split.validation_fraction < 1.0, "split.validation_fraction must be in [0, 1)"),
        (c.recording.max_coordinate > 0, "recording.max_coordinate must be positive"),
        (c.features.k_min <= c.features.k_max, "features.k_min must not exceed features.k_max"),
        (c.kind != "scan" or s.f_max == 1, f"search.f_max is {s.f_max} but scan samples have one keyframe per view (f_max = 1)"),
        (c.recording.object_points >= 100, "recording.object_points must be at least 100"),
        (c.output.shard_max_samples >= 1, "output.shard_max_samples must be at least 1"),
    ]  # the choice-valued keys (deskew.mode, search.proposal, recording.*) are Literal fields: `build` checks them
    for ok, message in checks:
        if not ok:
            raise CurateConfigError(f"config: {message}")
