"""Which files make up each recording under a `--root`, and the sequence name of each.

- "rosbag": ROOT is a ROS1 `.bag` file, a ROS2 bag folder (it holds metadata.yaml), or a folder of
  those. ROS1 bags split by `rosbag record --split` (NAME_0.bag, NAME_1.bag, ...) are one recording
  named NAME, their parts in split order (the reader merges their messages in time order).
- "mcap": ROOT is a bare `.mcap` file or a folder of them; each file is one recording.
The sequence name is the recording's name with dots replaced (sample keys are dot-free).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from ...errors import CurationError

RECORDING_SOURCES = ("rosbag", "mcap")  # the source types this module finds recordings for
SPLIT_SUFFIX = re.compile(r"^(?P<name>.+)_(?P<part>\d+)$")


@dataclass(frozen=True)
class RecordingFiles:
    name: str  # sequence name
    container: str  # "rosbag1" | "rosbag2" | "mcap"
    paths: tuple[Path, ...]  # rosbag1: the bag parts in split order; rosbag2: the folder; mcap: the file

    def describe(self) -> dict:
        return {"container": self.container, "paths": [str(p.resolve()) for p in self.paths]}


def is_ros2_bag(path: Path) -> bool:
    return path.is_dir() and (path / "metadata.yaml").is_file()


def _sequence_name(name: str) -> str:
    return name.replace(".", "-")


def _ros1_recordings(bags: list[Path]) -> list[RecordingFiles]:
    groups: dict[str, list[tuple[int, Path]]] = {}
    for bag in bags:
        match = SPLIT_SUFFIX.match(bag.stem)
        name, part = (match["name"], int(match["part"])) if match else (bag.stem, -1)
        groups.setdefault(name, []).append((part, bag))
    recordings = []
    for name, parts in groups.items():
        if len(parts) > 1 and any(part < 0 for part, _ in parts):
            # NAME.bag beside NAME_0.bag: not one split recording; keep each file on its own.
            recordings += [RecordingFiles(_sequence_name(bag.stem), "rosbag1", (bag,)) for _, bag in parts]
        else:
            ordered = tuple(bag for _, bag in sorted(parts))
            recordings.append(RecordingFiles(_sequence_name(name), "rosbag1", ordered))
    return recordings


def find_recordings(source_type: str, root: str | Path) -> dict[str, RecordingFiles]:
    """Sequence name -> recording, for every recording of `source_type` at `root` (see the module docstring)."""
    root = Path(root)
    if source_type not in RECORDING_SOURCES:
        raise CurationError(f"unknown recording source type {source_type!r}; expected one of {', '.join(RECORDING_SOURCES)}")
    if not root.exists():
        raise CurationError(f"{root}: no such file or folder")
    if source_type == "mcap":
        files = [root] if root.is_file() else sorted(root.glob("*.mcap"))
        if root.is_file() and root.suffix != ".mcap":
            raise CurationError(f"{root}: not an .mcap file")
        recordings = [RecordingFiles(_sequence_name(f.stem), "mcap", (f,)) for f in files]
    elif root.is_file():
        if root.suffix != ".bag":
            raise CurationError(f"{root}: not a ROS1 .bag file (ROS2 bags are folders with metadata.yaml; "
                                f"bare .mcap files are read with --dataset mcap)")
        recordings = [RecordingFiles(_sequence_name(root.stem), "rosbag1", (root,))]
    elif is_ros2_bag(root):
        recordings = [RecordingFiles(_sequence_name(root.name), "rosbag2", (root,))]
    else:
        recordings = _ros1_recordings(sorted(root.glob("*.bag")))
        recordings += [RecordingFiles(_sequence_name(d.name), "rosbag2", (d,))
                       for d in sorted(root.iterdir()) if is_ros2_bag(d)]
    if not recordings:
        what = ".mcap files" if source_type == "mcap" else "ROS1 .bag files or ROS2 bag folders (with metadata.yaml)"
        raise CurationError(f"{root}: no {what}")
    by_name: dict[str, RecordingFiles] = {}
    for recording in recordings:
        if recording.name in by_name:
            raise CurationError(f"{root}: two recordings are named {recording.name!r} "
                                f"({by_name[recording.name].paths[0].name}, {recording.paths[0].name}); rename one")
        by_name[recording.name] = recording
    return dict(sorted(by_name.items()))
