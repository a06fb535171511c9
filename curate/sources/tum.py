"""TUM RGB-D layout (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats):

    SEQ/depth.txt        `stamp path` per line (`#` comments), path relative to SEQ (depth/<stamp>.png)
    SEQ/depth/*.png      16-bit PNG, depth [m] = value / 5000
    SEQ/groundtruth.txt  TUM poses `t tx ty tz qx qy qz qw` of the colour camera's optical centre, camera-to-world

ROOT is one sequence folder or a folder of them. Intrinsics: the TUM page's values by the sequence name
(freiburg1 / fr1, freiburg2 / fr2, freiburg3 / fr3; TUM's depth images are registered to the colour camera,
whose intrinsics these are; fr3's are the factory ones), or --intrinsics. Poses are interpolated at each
depth stamp (SLERP + linear, curate.sources.trajectory); depth frames outside the ground truth's time span are
dropped (no extrapolation) and counted in describe()["dropped"].
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np

from ..errors import CurationError
from .depth import (DEPTH_OPTIONS, DepthFrameSource, Intrinsics, camera_options, check_poses,
                    configured_intrinsics, prepare_recording, sequence_folder, sequence_folders)
from .poses_io import check_increasing, read_poses
from .registry import SourceType, register
from .trajectory import Trajectory

DEPTH_SCALE = 5000.0
# https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats#intrinsic_camera_calibration_of_the_kinect
TUM_INTRINSICS = {
    "freiburg1": Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480),
    "freiburg2": Intrinsics(520.9, 521.0, 325.1, 249.7, 640, 480),
    "freiburg3": Intrinsics(535.4, 539.2, 320.1, 247.6, 640, 480),
}


def tum_intrinsics(name: str) -> Intrinsics | None:
    match = re.search(r"(?:freiburg|fr)([123])(?![0-9])", name.lower())
    return TUM_INTRINSICS[f"freiburg{match.group(1)}"] if match else None


def is_tum_sequence(folder: Path) -> bool:
    return (folder / "depth.txt").is_file()


def tum_sequences(root: str | Path) -> list[str]:
    return list(sequence_folders(root, is_tum_sequence, "a TUM RGB-D sequence (no depth.txt)"))


def read_depth_list(path: Path) -> tuple[np.ndarray, list[Path]]:
    """(stamps, files) of a TUM depth.txt / rgb.txt."""
    stamps, files, lines = [], [], []
    try:
        text = path.read_text()
    except OSError as e:
        raise CurationError(f"{path}: cannot read ({e.strerror})") from None
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        parts = stripped.split()
        if len(parts) != 2:
            raise CurationError(f"{path}:{number}: expected `stamp path`, got {stripped[:60]!r}")
        try:
            stamps.append(float(parts[0]))
        except ValueError:
            raise CurationError(f"{path}:{number}: stamp {parts[0]!r} is not a number") from None
        files.append(path.parent / parts[1])
        lines.append(number)
    if not files:
        raise CurationError(f"{path}: no depth frames listed")
    stamps = np.array(stamps)
    try:
        check_increasing(stamps, path, lines)
    except ValueError as e:
        raise CurationError(str(e)) from None
    for index, file in enumerate(files):
        if not file.is_file():
            raise CurationError(f"{file}: depth image of frame {index} ({path}:{lines[index]}) not found")
    return stamps, files


def open_tum(spec) -> DepthFrameSource:
    folder = sequence_folder(spec.root, spec.sequence, is_tum_sequence, "a TUM RGB-D sequence (no depth.txt)")
    stamps, files = read_depth_list(folder / "depth.txt")
    poses_file = Path(spec.poses) if spec.poses is not None else folder / "groundtruth.txt"
    if not poses_file.is_file():
        raise CurationError(f"{poses_file}: ground-truth poses not found (pass --poses FILE)")
    try:
        pose_file = read_poses(poses_file)
    except ValueError as e:
        raise CurationError(str(e)) from None
    if pose_file.format != "tum":
        raise CurationError(f"{poses_file}: {pose_file.format} poses; the TUM layout needs `t tx ty tz qx qy qz qw` lines")
    check_poses(pose_file.poses, [f"{poses_file}" for _ in pose_file.poses])
    trajectory = Trajectory(pose_file.times, pose_file.poses, {"from": f"TUM poses {poses_file}"})
    covered = trajectory.covers(stamps)
    if not covered.any():
        raise CurationError(trajectory.clock_mismatch(str(folder / "depth.txt"), stamps))
    dropped = int((~covered).sum())
    if dropped:
        print(f"curate: warning: {folder}: {dropped} of {len(files)} depth frames dropped (outside the ground "
              f"truth of {poses_file})", file=sys.stderr)
    files = [f for f, keep in zip(files, covered) if keep]
    intrinsics = configured_intrinsics(spec, tum_intrinsics(folder.resolve().name), str(folder),
                                       "the name says neither freiburg1, freiburg2 nor freiburg3")
    return DepthFrameSource(
        dataset=spec.dataset, sequence=spec.sequence, layout="tum", root=folder, depth_files=files,
        camera_poses=trajectory.at(stamps[covered]), times=stamps[covered], intrinsics=intrinsics,
        **camera_options(spec, DEPTH_SCALE),
        extra={"depth_list": str((folder / "depth.txt").resolve()), "poses_file": str(poses_file.resolve()),
               "poses_format": "tum", "pose_convention": "camera-to-world, interpolated at the depth stamps"},
        dropped={"outside_trajectory": dropped})


register(SourceType(
    name="tum",
    summary="TUM RGB-D sequences: depth.txt, depth/*.png (/5000), groundtruth.txt (TUM poses, interpolated)",
    sequences=tum_sequences,
    open=open_tum,
    prepare=prepare_recording,
    options=DEPTH_OPTIONS,
))
