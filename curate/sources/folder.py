"""A generic recording: a folder of scans plus a poses file.

Layout: `--root` is one sequence folder, or a folder of them. A sequence folder holds cloud files
(.bin, .pcd, .ply or .npy; one format per sequence) directly or in a `scans/` subfolder; ROOT itself is
one sequence (named after it) when it holds clouds that way, else each subfolder that does is one.
Scans are ordered by their timestamps where the file names are timestamps (below), else in natural
name order (2.pcd before 10.pcd).

Poses (world-from-sensor of the LiDAR at the frame time; no extrapolation is applied): `poses=FILE`,
else SEQ/poses.txt; any format of curate.sources.poses_io (KITTI 3x4 rows, 4x4 matrices as text or
.npy, TUM), detected and reported by describe().
- KITTI and 4x4 give one pose per scan, in order: the counts must agree.
- TUM is a trajectory with its own clock: it is interpolated at the scans' times (SLERP + linear; scans
  outside its span are dropped, warned about and counted in describe()["dropped"]). Where the scans'
  times are unknown, a TUM file with one line per scan gives them.

Frame times are optional: keyframe selection and the sample search need poses only. They come from
`times=FILE` (one number per line), else SEQ/times.txt, else the file names when every name is a
timestamp (decimal seconds like `1317384506.123.pcd`, or an integer of 10+ digits in s, ms, us or ns
since the epoch like MulRAN's `1566535764867414542.bin`; shorter integers are frame numbers), else a
TUM file as above. Without them a recording cannot be deskewed (scans carrying per-point time are
refused unless deskewing is off) and `keyframes.min_time` must be 0.

Per-point time comes from the first present field of point_time.TIME_FIELDS (t, time, timestamp,
time_stamp, offset_time), read raw, and is turned into absolute seconds per frame by
point_time.absolute_point_times (unit "auto"; its docstring has the full rule), with P the sweep period
(median frame interval; 0.1 s for a single frame):
- unit: the one of s, ms, us, ns whose span of the frame's values is closest to P; a span too small to
  tell (all points alike) takes the field's natural unit, s for floats and ns for integers;
- relative: when every |value| <= 1.5 P in that unit, the values are offsets from the frame time. This
  fits drivers whose offsets start at the frame stamp (Ouster, Livox: [0, P]) and those that count back
  from it (Velodyne: [-P, 0]);
- absolute: else, when every value lies within [frame_time - 1.5 P, frame_time + 1.5 P];
- otherwise the frame is rejected (FrameError).
Relative is tried first, so absolute per-point times are only recognized for frame times more than
1.5 P after the clock's zero (true of any epoch-stamped recording).
The frame time is the timestamp of the frame's pose: deskewing moves points into the sensor frame at that
time, whichever end of the sweep it is.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np

from ..errors import CurationError, FrameError
from ..frames import Frame
from .base import ScanFileSource
from .cloud_io import CLOUD_SUFFIXES
from .point_time import POINT_TIME_WINDOW, TIME_FIELDS, TIME_UNITS, absolute_point_times
from .poses_io import read_poses, read_times
from .registry import SourceType, register
from .trajectory import Trajectory

DEFAULT_SWEEP_PERIOD = 0.1  # s, for a single-frame sequence or one without frame times
TIMES_HINT = "give --times FILE, put a times.txt beside the scans, or name the scans by their timestamps"
EPOCH_SECONDS = (1e8, 1e10)  # 1973 .. 2286: an integer name scaled into this range is a timestamp


def natural_key(path: Path) -> list:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


def name_timestamp(path: Path) -> float | None:
    """The time [s] a file name states (see the module docstring), or None."""
    stem = path.stem
    if re.fullmatch(r"\d+\.\d+", stem):
        return float(stem)
    if re.fullmatch(r"\d{10,}", stem):
        for exponent in (0, 3, 6, 9):
            seconds = int(stem) / 10**exponent
            if EPOCH_SECONDS[0] <= seconds < EPOCH_SECONDS[1]:
                return seconds
    return None


def scans_dir(sequence_dir: Path) -> Path:
    scans = sequence_dir / "scans"
    return scans if scans.is_dir() else sequence_dir


def cloud_files(directory: Path) -> list[Path]:
    clouds = [p for p in directory.iterdir() if p.suffix.lower() in CLOUD_SUFFIXES and p.is_file()]
    stamps = [name_timestamp(p) for p in clouds]
    if clouds and None not in stamps:
        return [p for _, p in sorted(zip(stamps, clouds), key=lambda pair: pair[0])]
    return sorted(clouds, key=natural_key)


def sequence_folders(root: str | Path) -> dict[str, Path]:
    """Sequence name -> folder: ROOT itself when it holds clouds, else its subfolders that do."""
    root = Path(root)
    if not root.is_dir():
        raise CurationError(f"{root}: not a folder")
    if cloud_files(scans_dir(root)):
        return {root.resolve().name: root}
    folders = {p.name: p for p in sorted(root.iterdir()) if p.is_dir() and cloud_files(scans_dir(p))}
    if not folders:
        raise CurationError(f"{root}: no cloud files ({', '.join(CLOUD_SUFFIXES)}) in it, in its scans/ or in "
                            f"any subfolder (or its scans/)")
    return folders


def folder_sequences(root: str | Path) -> list[str]:
    return list(sequence_folders(root))


class FolderSource(ScanFileSource):
    """One folder sequence as a FrameSource (see the module docstring for layout and rules).

    point_time=False leaves per-point time unread (deskewing is off), so a recording without frame
    times may still carry it."""

    deskewed = False  # unknown for a generic folder; deskewing needs per-point time anyway

    def __init__(
        self,
        root: str | Path,
        sequence: str,
        *,
        dataset: str = "folder",
        poses: str | Path | None = None,
        times: str | Path | None = None,
        point_time: bool = True,
    ):
        self.dataset = dataset
        self.sequence = sequence
        self.root = Path(root)
        self.read_point_time = point_time
        folders = sequence_folders(self.root)
        if sequence not in folders:
            raise CurationError(f"{self.root}: no sequence folder {sequence!r} "
                                f"(available: {', '.join(folders) or 'none'})")
        self.sequence_dir = folders[sequence]
        self.scans_dir = scans_dir(self.sequence_dir)
        self.scan_files = cloud_files(self.scans_dir)
        if not self.scan_files:
            raise CurationError(f"{self.scans_dir}: no cloud files ({', '.join(CLOUD_SUFFIXES)})")
        suffixes = sorted({p.suffix.lower() for p in self.scan_files})
        if len(suffixes) > 1:
            raise CurationError(f"{self.scans_dir}: mixed cloud formats ({', '.join(suffixes)}); keep one per folder")
        self.scan_format = suffixes[0][1:]
        self.poses_file = Path(poses) if poses is not None else self.sequence_dir / "poses.txt"
        self.dropped = {"outside_trajectory": 0}
        self._pose_trajectory: Trajectory | None = None
        scan_times, self.times_source = self._scan_times(times)
        self.poses_format, self._poses, self._times = self._match_poses(scan_times)
        self._poses.setflags(write=False)
        if self._times is not None:
            self._times.setflags(write=False)
        steps = np.diff(self._times) if self._times is not None else []
        self.sweep_period = float(np.median(steps)) if len(steps) else DEFAULT_SWEEP_PERIOD

    def _scan_times(self, times: str | Path | None) -> tuple[np.ndarray | None, str]:
        """The scans' own times and where they came from (None, "none" when unknown)."""
        path = Path(times) if times is not None else self.sequence_dir / "times.txt"
        if times is not None or path.is_file():
            try:
                values = read_times(path)
            except ValueError as e:
                raise CurationError(str(e)) from None
            if len(values) != len(self.scan_files):
                raise CurationError(f"{path}: {len(values)} times for {len(self.scan_files)} scans")
            return values, str(path.resolve())
        stamps = [name_timestamp(p) for p in self.scan_files]
        if None in stamps:
            return None, "none"
        values = np.array(stamps, dtype=np.float64)
        if (np.diff(values) <= 0).any():
            bad = int(np.argmax(np.diff(values) <= 0)) + 1
            raise CurationError(f"{self.scan_files[bad]}: two scans are named by the same timestamp")
        return values, "file names"

    def _match_poses(self, scan_times: np.ndarray | None) -> tuple[str, np.ndarray, np.ndarray | None]:
        """(format, one pose per kept scan, the kept scans' times); drops scans a TUM trajectory misses."""
        if not self.poses_file.is_file():
            raise CurationError(f"{self.poses_file}: poses file not found (pass poses=FILE / --poses)")
        try:
            pose_file = read_poses(self.poses_file)
        except ValueError as e:
            raise CurationError(str(e)) from None
        count, scans = len(pose_file.poses), len(self.scan_files)
        if pose_file.times is None or scan_times is None:
            if count != scans:
                how = "one per scan" if pose_file.times is None else f"one per scan, as the scans' times are unknown: {TIMES_HINT}"
                raise CurationError(f"{self.poses_file}: {count} poses ({pose_file.format}, {how}) for {scans} scans")
            if pose_file.times is not None:
                self.times_source = f"TUM poses {self.poses_file.resolve()}"
                scan_times = pose_file.times
            return pose_file.format, pose_file.poses, scan_times
        trajectory = Trajectory(pose_file.times, pose_file.poses, {"from": f"TUM poses {self.poses_file}"})
        covered = trajectory.covers(scan_times)
        if not covered.any():
            raise CurationError(trajectory.clock_mismatch(str(self.scans_dir), scan_times))
        self.dropped["outside_trajectory"] = int((~covered).sum())
        if not covered.all():
            print(f"curate: warning: {self.scans_dir}: {int((~covered).sum())} of {scans} scans dropped "
                  f"(outside the trajectory of {self.poses_file})", file=sys.stderr)
            self.scan_files = [p for p, keep in zip(self.scan_files, covered) if keep]
        self._pose_trajectory = trajectory
        return pose_file.format, trajectory.at(scan_times[covered]), scan_times[covered]

    @property
    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """The TUM file's samples where it has them (denser than the scans, for deskewing)."""
        if self._pose_trajectory is not None:
            return self._pose_trajectory.times, self._pose_trajectory.poses
        return self._times, self._poses

    def read(self, index: int) -> Frame:
        cloud = self._read_scan(index)
        frame_time = float(self._times[index]) if self._times is not None else float("nan")
        point_time = None
        if cloud.point_time is not None and self.read_point_time:
            if self._times is None:
                raise CurationError(f"{self.scan_files[index]}: the scans carry per-point time (field "
                                    f"{cloud.time_field!r}) but have no frame times to deskew with: {TIMES_HINT}; "
                                    f"or --set deskew.mode=off")
            try:
                point_time, _ = absolute_point_times(cloud.point_time, frame_time, self.sweep_period)
            except ValueError as e:
                raise FrameError(f"sequence {self.sequence} frame {index}: {self.scan_files[index]}: field "
                                 f"{cloud.time_field!r}: {e}", self.sequence, index) from None
        return Frame(index=index, time=frame_time, pose=self._poses[index].copy(), points=cloud.points,
                     point_time=point_time)

    def describe(self) -> dict:
        return {
            "dataset": self.dataset,
            "sequence": self.sequence,
            "layout": "folder",
            "root": str(self.root.resolve()),
            "frames": len(self),
            "scans_dir": str(self.scans_dir.resolve()),
            "scan_format": self.scan_format,
            "poses_file": str(self.poses_file.resolve()),
            "poses_format": self.poses_format,
            "times_source": self.times_source,
            "sweep_period": self.sweep_period,
            "dropped": dict(self.dropped),
            "point_time_fields": list(TIME_FIELDS),
            "point_time_units": list(TIME_UNITS),
            "point_time_rule": (f"unit auto (span closest to the sweep period); offsets from the frame time if all "
                                f"|t| <= {POINT_TIME_WINDOW} sweep periods, else absolute"),
            "deskewed": self.deskewed,
        }


register(SourceType(
    name="folder",
    summary="a folder of .pcd/.ply/.bin/.npy scans (or a folder of such folders) plus a KITTI, 4x4 or TUM poses file",
    sequences=folder_sequences,
    open=lambda spec: FolderSource(spec.root, spec.sequence, dataset=spec.dataset, poses=spec.poses, times=spec.times,
                                   point_time=spec.point_time),
))
