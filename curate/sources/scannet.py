"""ScanNet scenes as the official SensReader exports them (`reader.py --export_depth_images --export_poses
--export_intrinsics`):

    SCENE/depth/N.png                      16-bit PNG, depth [mm], 640x480
    SCENE/pose/N.txt                       4x4 camera-to-world (ScanNet's world is z-up: recording.up z)
    SCENE/intrinsic/intrinsic_depth.txt    4x4, the upper-left 3x3 is K of the depth camera

ROOT is one scene (scene0000_00) or a folder of them. Frames are ordered by N. Some ScanNet poses are
invalid (`-inf` rows where tracking was lost): those frames are skipped and counted in
describe()["dropped"]["non_finite_pose"].
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from ..errors import CurationError
from .depth import (DEPTH_OPTIONS, DepthFrameSource, camera_options, check_poses, prepare_recording,
                    sequence_folder, sequence_folders)
from .registry import SourceType, register
from .threedmatch_rgbd import matrix_intrinsics, read_matrix

DEPTH_SCALE = 1000.0
WHAT = "a ScanNet export (depth/ and pose/ folders)"


def is_scannet_scene(folder: Path) -> bool:
    return (folder / "depth").is_dir() and (folder / "pose").is_dir()


def open_scannet(spec) -> DepthFrameSource:
    folder = sequence_folder(spec.root, spec.sequence, is_scannet_scene, WHAT)
    files = sorted((p for p in (folder / "depth").glob("*.png") if p.stem.isdigit()), key=lambda p: int(p.stem))
    if not files:
        raise CurationError(f"{folder / 'depth'}: no N.png depth images")
    pose_files = [folder / "pose" / f"{p.stem}.txt" for p in files]
    poses = np.stack([read_matrix(p, (4, 4), f"pose of frame {p.stem}") for p in pose_files])
    finite = np.isfinite(poses).all(axis=(1, 2))
    skipped = int((~finite).sum())
    if skipped == len(files):
        raise CurationError(f"{folder / 'pose'}: every pose is non-finite")
    if skipped:
        print(f"curate: warning: {folder}: {skipped} of {len(files)} frames skipped (non-finite pose)", file=sys.stderr)
    files = [f for f, keep in zip(files, finite) if keep]
    pose_files = [f for f, keep in zip(pose_files, finite) if keep]
    poses = poses[finite]
    check_poses(poses, [str(p) for p in pose_files])
    k_file = folder / "intrinsic" / "intrinsic_depth.txt"
    intrinsics, intrinsics_file = matrix_intrinsics(spec, k_file, (4, 4), "depth intrinsics",
                                                    "intrinsic/intrinsic_depth.txt not found")
    return DepthFrameSource(
        dataset=spec.dataset, sequence=spec.sequence, layout="scannet", root=folder, depth_files=files,
        camera_poses=poses, times=None, intrinsics=intrinsics,
        **camera_options(spec, DEPTH_SCALE),
        extra={"poses_dir": str((folder / "pose").resolve()), "poses_format": "pose/N.txt (4x4)",
               "intrinsics_file": intrinsics_file,
               "pose_convention": "camera-to-world"},
        dropped={"non_finite_pose": skipped})


register(SourceType(
    name="scannet",
    summary="ScanNet SensReader exports: depth/N.png (mm), pose/N.txt, intrinsic/intrinsic_depth.txt",
    sequences=lambda root: list(sequence_folders(root, is_scannet_scene, WHAT)),
    open=open_scannet,
    prepare=prepare_recording,
    options=DEPTH_OPTIONS,
))
