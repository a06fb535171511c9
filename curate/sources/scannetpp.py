"""ScanNet++ iPhone captures (`--source scannetpp`), in the layout of the ScanNet++ toolkit (scannetpp/scannetpp:
common/scene_release.py names the files, iphone/prepare_iphone_data.py extracts the depth, iphone/arkit_pcl.py
back-projects it):

    SCENE/iphone/depth/frame_NNNNNN.png     16-bit PNG, depth [mm] (LiDAR depth, 256x192), one per video frame
    SCENE/iphone/pose_intrinsic_imu.json    per frame `frame_NNNNNN`: `aligned_pose` (4x4 camera-to-world in the
                                            scene's aligned, z-up frame), `intrinsic` (3x3, of the RGB video),
                                            `timestamp` [s]
    SCENE/iphone/rgb/frame_NNNNNN.jpg       optional: the RGB frames (their width scales the intrinsics)

ROOT is one scene folder or a folder of them (the release's data/). Depth is read at its own resolution, so
each frame's RGB intrinsics are scaled by depth width / RGB width, as arkit_pcl.py does (the RGB width is the
first rgb/ frame's, else the iPhone video's 1920 px). ARKit refines the intrinsics per frame, so every frame
is back-projected with its own (--intrinsics replaces them all). The aligned world is z-up (preset up: z).
Frames are the depth PNGs in number order; a frame missing from the json is an error naming it.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from ..errors import CurationError
from .depth import (DEPTH_OPTIONS, BackProjector, DepthFrameSource, Intrinsics, camera_options, check_poses,
                    image_size, intrinsics_from_values, prepare_recording, recording_value, sequence_folder,
                    sequence_folders)
from .registry import SourceType, register

DEPTH_SCALE = 1000.0
IPHONE_RGB_WIDTH = 1920  # ScanNet++'s iPhone video (1920x1440), when no rgb/ frame is there to measure
FRAME = re.compile(r"frame_(\d+)\.png")
WHAT = "a ScanNet++ scene (iphone/depth/ and iphone/pose_intrinsic_imu.json)"


def is_scannetpp_scene(folder: Path) -> bool:
    return (folder / "iphone" / "depth").is_dir() and (folder / "iphone" / "pose_intrinsic_imu.json").is_file()


def _rgb_width(iphone: Path) -> tuple[int, str]:
    frames = sorted((iphone / "rgb").glob("frame_*.jpg")) if (iphone / "rgb").is_dir() else []
    if not frames:
        return IPHONE_RGB_WIDTH, "ScanNet++ iPhone video width (no rgb/ frame)"
    import open3d as o3d

    image = np.asarray(o3d.io.read_image(str(frames[0])))
    if image.ndim < 2:
        raise CurationError(f"{frames[0]}: cannot read the RGB frame (its width scales the intrinsics)")
    return int(image.shape[1]), str(frames[0].resolve())


class ScanNetPPSource(DepthFrameSource):
    """A ScanNet++ iPhone capture: DepthFrameSource with each frame's own intrinsics."""

    def __init__(self, *, frame_intrinsics: list[Intrinsics], **kwargs):
        self.frame_intrinsics = frame_intrinsics  # before the base class reads frames (the "floor" up rule)
        super().__init__(**kwargs)

    def _points(self, index: int) -> np.ndarray:
        self._project = BackProjector(self.frame_intrinsics[index], self.depth_scale, self.max_depth)
        return super()._points(index)


def open_scannetpp(spec) -> ScanNetPPSource:
    scene = sequence_folder(spec.root, spec.sequence, is_scannetpp_scene, WHAT)
    iphone = scene / "iphone"
    files = sorted((p for p in (iphone / "depth").glob("frame_*.png") if FRAME.fullmatch(p.name)),
                   key=lambda p: int(FRAME.fullmatch(p.name).group(1)))
    if not files:
        raise CurationError(f"{iphone / 'depth'}: no frame_NNNNNN.png depth images (extract them with the toolkit's "
                            f"iphone/prepare_iphone_data.py, extract_depth)")
    json_path = iphone / "pose_intrinsic_imu.json"
    try:
        frames = json.loads(json_path.read_text())
    except (OSError, ValueError) as e:
        raise CurationError(f"{json_path}: not readable JSON ({e})") from None
    width, height = image_size(files[0])
    rgb_width, rgb_from = _rgb_width(iphone)
    scale = width / rgb_width
    poses, times, intrinsics, where = [], [], [], []
    for path in files:
        name = path.stem
        entry = frames.get(name) if isinstance(frames, dict) else None
        if entry is None:
            raise CurationError(f"{json_path}: no entry {name!r} for depth image {path}")
        try:
            pose = np.array(entry["aligned_pose"], dtype=np.float64).reshape(4, 4)
            k = np.array(entry["intrinsic"], dtype=np.float64).reshape(3, 3)
            times.append(float(entry["timestamp"]))
        except (KeyError, TypeError, ValueError) as e:
            raise CurationError(f"{json_path}: {name}: needs aligned_pose (4x4), intrinsic (3x3) and timestamp "
                                f"({type(e).__name__} {e})") from None
        frame_k = Intrinsics(k[0, 0] * scale, k[1, 1] * scale, k[0, 2] * scale, k[1, 2] * scale, width, height)
        frame_k.check(f"{json_path}: {name}")
        poses.append(pose)
        intrinsics.append(frame_k)
        where.append(f"{json_path}: {name}")
    poses = np.array(poses)
    check_poses(poses, where)
    times = np.array(times)
    if not (np.diff(times) > 0).all():
        bad = int(np.argmin(np.diff(times) > 0)) + 1
        raise CurationError(f"{where[bad]}: timestamp {times[bad]} does not increase")
    given = recording_value(spec, "intrinsics")
    if given is not None:  # --intrinsics replaces every frame's
        intrinsics = [intrinsics_from_values(given, "recording.intrinsics").sized(width, height)] * len(files)
    focal = np.array([k.fx for k in intrinsics])
    return ScanNetPPSource(
        dataset=spec.dataset, sequence=spec.sequence, layout="scannetpp-iphone", root=scene, depth_files=files,
        camera_poses=poses, times=times, intrinsics=intrinsics[0], frame_intrinsics=intrinsics,
        **camera_options(spec, DEPTH_SCALE),
        extra={"poses_file": str(json_path.resolve()), "poses_format": "scannetpp pose_intrinsic_imu.json aligned_pose",
               "pose_convention": "camera-to-world (aligned, z-up)",
               "intrinsics_per_frame": {"scale": scale, "rgb_width_from": rgb_from,
                                        "fx_range": [float(focal.min()), float(focal.max())]}})


register(SourceType(
    name="scannetpp",
    summary="ScanNet++ iPhone captures: iphone/depth/frame_N.png (mm) + pose_intrinsic_imu.json (ARKit poses)",
    sequences=lambda root: list(sequence_folders(root, is_scannetpp_scene, WHAT)),
    open=open_scannetpp,
    prepare=prepare_recording,
    options=DEPTH_OPTIONS,
))
