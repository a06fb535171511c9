"""Redwood / Open3D RGB-D folders (Open3D's RGBD samples, the Redwood indoor scenes, Augmented ICL-NUIM):

    SEQ/depth/NNNNN.png     16-bit PNG, depth [m] = value / 1000
    SEQ/*.log               trajectory: per frame a line of three ints (`i i i+1`), then a 4x4 camera-to-world
                            matrix in row order (Open3D's FileLOG reader stores its inverse as the extrinsic);
                            trajectory.log where there are several, or --poses FILE
    SEQ/camera_*.json       Open3D PinholeCameraIntrinsic json (width, height, intrinsic_matrix column-major),
                            or --intrinsics

ROOT is one such folder or a folder of them. Depth frames are the PNGs in name order, one pose block each.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import CurationError
from .depth import (DEPTH_OPTIONS, DepthFrameSource, Intrinsics, camera_options, check_poses,
                    configured_intrinsics, prepare_recording, recording_value, sequence_folder,
                    sequence_folders)
from .registry import SourceType, register

DEPTH_SCALE = 1000.0
WHAT = "a Redwood RGB-D folder (depth/*.png and a .log trajectory)"


def is_redwood_sequence(folder: Path) -> bool:
    return (folder / "depth").is_dir() and any(folder.glob("*.log"))


def redwood_sequences(root: str | Path) -> list[str]:
    return list(sequence_folders(root, is_redwood_sequence, WHAT))


def read_log(path: Path) -> tuple[np.ndarray, list[str]]:
    """(M, 4, 4) matrices of a Redwood .log and, per matrix, where it is ("file:line") for errors."""
    _, poses, where = read_log_blocks(path)
    return poses, where


def read_log_blocks(path: Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(M, 3) int headers, (M, 4, 4) matrices and "file:line" per block of a .log (Redwood trajectories and
    3DMatch's gt.log share the format: a line of three integers, then the 4x4 matrix in row order)."""
    try:
        lines = [(n, line.split()) for n, line in enumerate(path.read_text().splitlines(), start=1) if line.strip()]
    except OSError as e:
        raise CurationError(f"{path}: cannot read ({e.strerror})") from None
    if len(lines) % 5:
        raise CurationError(f"{path}: {len(lines)} non-empty lines is not a whole number of 5-line pose blocks "
                            f"(a line of 3 ints, then 4 rows of the 4x4 matrix)")
    poses, where = np.zeros((len(lines) // 5, 4, 4)), []
    headers = np.zeros((len(lines) // 5, 3), np.int64)
    for block in range(len(lines) // 5):
        number, header = lines[5 * block]
        if len(header) != 3 or not all(v.lstrip("-").isdigit() for v in header):
            raise CurationError(f"{path}:{number}: expected the block header of three integers, got {' '.join(header)!r}")
        headers[block] = [int(v) for v in header]
        for row in range(4):
            n, values = lines[5 * block + 1 + row]
            if len(values) != 4:
                raise CurationError(f"{path}:{n}: {len(values)} values in a matrix row, expected 4")
            try:
                poses[block, row] = [float(v) for v in values]
            except ValueError:
                raise CurationError(f"{path}:{n}: not a row of numbers") from None
        where.append(f"{path}:{number}")
    return headers, poses, where


def read_o3d_intrinsics(path: Path) -> Intrinsics:
    """An Open3D PinholeCameraIntrinsic json (intrinsic_matrix column-major)."""
    try:
        data = json.loads(path.read_text())
        k = np.array(data["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T
        width, height = int(data["width"]), int(data["height"])
    except OSError as e:
        raise CurationError(f"{path}: cannot read ({e.strerror})") from None
    except (ValueError, KeyError, TypeError) as e:
        raise CurationError(f"{path}: not an Open3D camera intrinsic json (width, height, 9-value intrinsic_matrix): "
                            f"{type(e).__name__} {e}") from None
    intrinsics = Intrinsics(k[0, 0], k[1, 1], k[0, 2], k[1, 2], width, height)
    intrinsics.check(str(path))
    return intrinsics


def open_redwood(spec) -> DepthFrameSource:
    folder = sequence_folder(spec.root, spec.sequence, is_redwood_sequence, WHAT)
    files = sorted((folder / "depth").glob("*.png"))
    if not files:
        raise CurationError(f"{folder / 'depth'}: no depth PNGs")
    if spec.poses is not None:
        log = Path(spec.poses)
    else:
        logs = sorted(folder.glob("*.log"))
        log = folder / "trajectory.log" if (folder / "trajectory.log").is_file() else logs[0]
        if len(logs) > 1 and log.name != "trajectory.log":
            raise CurationError(f"{folder}: several .log files ({', '.join(p.name for p in logs)}); name one with --poses")
    if not log.is_file():
        raise CurationError(f"{log}: trajectory not found")
    poses, where = read_log(log)
    if len(poses) != len(files):
        raise CurationError(f"{log}: {len(poses)} poses for {len(files)} depth frames in {folder / 'depth'}")
    check_poses(poses, where)
    cameras = sorted(folder.glob("camera*.json"))
    default = read_o3d_intrinsics(cameras[0]) if cameras and recording_value(spec, "intrinsics") is None else None
    intrinsics = configured_intrinsics(spec, default, str(folder), "no camera_*.json beside depth/")
    return DepthFrameSource(
        dataset=spec.dataset, sequence=spec.sequence, layout="redwood", root=folder, depth_files=files,
        camera_poses=poses, times=None, intrinsics=intrinsics,
        **camera_options(spec, DEPTH_SCALE),
        extra={"poses_file": str(log.resolve()), "poses_format": "redwood-log",
               "intrinsics_file": str(cameras[0].resolve()) if default is not None else "recording.intrinsics",
               "pose_convention": "camera-to-world"})


register(SourceType(
    name="redwood",
    summary="Redwood / Open3D RGB-D folders: depth/NNNNN.png (mm), a .log trajectory, camera_*.json intrinsics",
    sequences=redwood_sequences,
    open=open_redwood,
    prepare=prepare_recording,
    options=DEPTH_OPTIONS,
))
