"""The registry of recording readers: a new recording format is one module that registers a SourceType,
plus a preset in manifests/datasets.yaml.

A SourceType says, for its name (the `--source` / `recording.source` value):
- `sequences(root)`: the sequence names under a `--root`;
- `open(spec)`: the FrameSource of one sequence (in any process: workers re-open sources, never unpickle them);
- `prepare(spec, context)`: work done once per sequence in the main process before any worker opens it
  (a robot recording's index pass); returns the spec the workers open;
- `options`: its command-line options, each setting a `recording.*` config key (`curate --help` lists them).
The pipeline and the CLI only ever go through this interface.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ..errors import CurationError
from ..frames import FrameSource


@dataclass(frozen=True)
class SourceSpec:
    """How any process opens one sequence of a recording (small and picklable)."""

    dataset: str  # the dataset name recorded in the samples and their keys (the preset's, or --name)
    source_type: str  # the registered reader (curate.sources.source_type_of)
    root: str
    sequence: str
    poses: str | None = None  # a poses file given with --poses
    times: str | None = None  # a frame-times file given with --times
    point_time: bool = True  # False when deskewing is off: per-point time is not read
    recording: object | None = None  # curate.config.RecordingConfig, for the readers that use it
    index: str | None = None  # set by a prepare step: the saved index the workers open
    seed: int = 0  # the run seed, set by a prepare step for readers that draw (modelnet's views)

    def open(self) -> FrameSource:
        return source_type(self.source_type).open(self)


@dataclass(frozen=True)
class PrepareContext:
    state_dir: Path  # OUT/state: where a prepare step keeps what it made (and finds it on a re-run)
    config: object  # curate.config.CurateConfig of the sequence's first kind
    threads: int  # threads it may use
    progress: bool


@dataclass(frozen=True)
class SourceOption:
    """A command-line option of a source type: `flag` sets config key `recording.<key>`."""

    flag: str
    key: str
    help: str
    choices: tuple[str, ...] | None = None
    nargs: int | None = None  # several values (e.g. --intrinsics fx fy cx cy)
    type: Callable | None = None  # converts each value (e.g. float)
    metavar: str | tuple[str, ...] | None = None  # how --help names the value(s)


@dataclass(frozen=True)
class SourceType:
    name: str
    summary: str  # one line for `curate --help`
    sequences: Callable[[Path], list[str]]
    open: Callable[[SourceSpec], FrameSource]
    prepare: Callable[[SourceSpec, PrepareContext], SourceSpec] | None = None
    options: tuple[SourceOption, ...] = field(default=())


SOURCE_TYPES: dict[str, SourceType] = {}


def register(source: SourceType) -> SourceType:
    if source.name in SOURCE_TYPES:
        raise RuntimeError(f"source type {source.name!r} registered twice")
    SOURCE_TYPES[source.name] = source
    return source


def source_type(name: str) -> SourceType:
    if name not in SOURCE_TYPES:
        raise CurationError(f"unknown source {name!r}; known: {', '.join(SOURCE_TYPES)}")
    return SOURCE_TYPES[name]
