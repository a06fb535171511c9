"""3DMatch / 7-Scenes RGB-D layout (`--source 3dmatch-rgbd`; 3DMatch's RGB-D scenes are 7-Scenes, SUN3D,
Analysis-by-Synthesis, BundleFusion and RGB-D Scenes v2 sequences in this one layout):

    SCENE/camera-intrinsics.txt          3x3 K (7-Scenes: none in the download; give --intrinsics 585 585 320 240)
    SCENE/seq-XX/frame-NNNNNN.depth.png  16-bit PNG, depth [mm] (7-Scenes: 65535 = invalid, dropped)
    SCENE/seq-XX/frame-NNNNNN.pose.txt   4x4 camera-to-world

ROOT is one scene (its seq-XX/ folders are the sequences, named `SCENE-seq-XX`; a scene without them is one
sequence of its own frames) or a folder of scenes. Frames are ordered by their number.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import CurationError
from .depth import (DEPTH_OPTIONS, DepthFrameSource, Intrinsics, camera_options, check_poses,
                    configured_intrinsics, prepare_recording, recording_value)
from .registry import SourceType, register

DEPTH_SCALE = 1000.0
FRAME = re.compile(r"frame-(\d+)\.depth\.png")


def _has_frames(folder: Path) -> bool:
    return any(folder.glob("frame-*.depth.png"))


def _scene_sequences(scene: Path) -> dict[str, Path]:
    seqs = {f"{scene.resolve().name}-{p.name}": p for p in sorted(scene.iterdir()) if p.is_dir() and _has_frames(p)}
    if _has_frames(scene):
        seqs[scene.resolve().name] = scene
    return seqs


def threedmatch_folders(root: str | Path) -> dict[str, tuple[Path, Path]]:
    """Sequence name -> (scene folder, frames folder)."""
    root = Path(root)
    if not root.is_dir():
        raise CurationError(f"{root}: not a folder")
    scenes = [root] if _scene_sequences(root) else [p for p in sorted(root.iterdir()) if p.is_dir()]
    out = {name: (scene, frames) for scene in scenes for name, frames in _scene_sequences(scene).items()}
    if not out:
        raise CurationError(f"{root}: no frame-NNNNNN.depth.png in it, its seq-XX/ folders or its scenes' (3DMatch layout)")
    return out


def matrix_intrinsics(spec, path: Path, shape: tuple[int, int], what: str, hint: str) -> tuple[Intrinsics, str]:
    """--intrinsics, else fx fy cx cy of the K matrix in `path` (3x3 or 4x4); and where they came from."""
    default = None
    if recording_value(spec, "intrinsics") is None and path.is_file():
        k = read_matrix(path, shape, what)
        default = Intrinsics(k[0, 0], k[1, 1], k[0, 2], k[1, 2])
    source = str(path.resolve()) if default is not None else "recording.intrinsics"
    return configured_intrinsics(spec, default, str(path), hint), source


def read_matrix(path: Path, shape: tuple[int, int], what: str) -> np.ndarray:
    if not path.is_file():
        raise CurationError(f"{path}: {what} not found")
    try:
        values = np.array([[float(v) for v in line.split()] for line in path.read_text().splitlines() if line.strip()])
    except ValueError:
        raise CurationError(f"{path}: {what} is not rows of numbers") from None
    if values.shape != shape:
        raise CurationError(f"{path}: {what} has shape {values.shape}, expected {shape[0]}x{shape[1]}")
    return values


def open_3dmatch_rgbd(spec) -> DepthFrameSource:
    folders = threedmatch_folders(spec.root)
    if spec.sequence not in folders:
        raise CurationError(f"{spec.root}: no sequence {spec.sequence!r} (available: {', '.join(folders)})")
    scene, frames = folders[spec.sequence]
    files = sorted((p for p in frames.glob("frame-*.depth.png") if FRAME.fullmatch(p.name)),
                   key=lambda p: int(FRAME.fullmatch(p.name).group(1)))
    pose_files = [p.with_name(p.name.replace(".depth.png", ".pose.txt")) for p in files]
    poses = np.stack([read_matrix(p, (4, 4), f"pose of frame {i}") for i, p in enumerate(pose_files)])
    check_poses(poses, [str(p) for p in pose_files])
    k_file = scene / "camera-intrinsics.txt"
    intrinsics, intrinsics_file = matrix_intrinsics(spec, k_file, (3, 3), "camera intrinsics",
                                                    "camera-intrinsics.txt not found")
    return DepthFrameSource(
        dataset=spec.dataset, sequence=spec.sequence, layout="3dmatch-rgbd", root=scene, depth_files=files,
        camera_poses=poses, times=None, intrinsics=intrinsics,
        **camera_options(spec, DEPTH_SCALE),
        extra={"frames_dir": str(frames.resolve()), "poses_format": "frame-NNNNNN.pose.txt (4x4)",
               "intrinsics_file": intrinsics_file,
               "pose_convention": "camera-to-world"})


register(SourceType(
    name="3dmatch-rgbd",
    summary="3DMatch / 7-Scenes RGB-D scenes: camera-intrinsics.txt, seq-XX/frame-NNNNNN.depth.png (mm) + .pose.txt",
    sequences=lambda root: list(threedmatch_folders(root)),
    open=open_3dmatch_rgbd,
    prepare=prepare_recording,
    options=DEPTH_OPTIONS,
))
