"""Depth cameras: depth images to clouds, gravity, and the FrameSource every RGB-D layout shares.
(Over 350 lines: the depth readers, back-projection, the gravity rules and the shared source that the
four RGB-D layouts subclass; gravity could become its own module when a second user appears.)

- Back-projection (pinhole, no distortion): pixel (u, v) with raw value d > 0 becomes
  z = d / depth_scale [m], x = (u - cx) z / fx, y = (v - cy) z / fy, in the camera frame (x right,
  y down, z forward). d = 0 (no depth) and d = 65535 (7-Scenes' invalid value) are dropped, and so is
  z > max_depth where a maximum is set.
  Vectorised: the per-pixel ray factors are computed once per image size (BackProjector).
- Depth images: 16-bit PNG (open3d) and binary PGM (P5, maxval > 255: 16-bit big-endian; a strict reader
  here, open3d reads no PGM). One-line errors name the file: missing, unreadable, not 16-bit, or of
  another size than the intrinsics say.
- Gravity: a depth camera's world is arbitrary (often the first camera frame, y down). The up rule
  (`recording.up`) names the world's up direction: a known axis ("x", "y", "z", "-x", "-y", "-z") or
  "auto", the mean of the cameras' -y axes in the world (up for a hand-held or robot-mounted camera,
  whose image rows run downwards), or "floor": auto refined by the floor, the plane (normal within 30 degrees of
  auto's up) with the most points on it and almost none below it, fitted to the points of up to 8 frames
  (deterministic RANSAC, then least squares; where no such plane exists, auto's up is kept and the record
  says so). auto is as level as the camera was held on average; floor corrects a camera that looks down.
  One rotation R_up (the smallest turning that direction onto +z) is
  applied to every pose, world <- R_up @ world: points stay in each camera's frame, relative poses stay
  exact, and R_up is recorded in describe()["gravity"] (so in every sample's meta.json `source`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import UP_RULES
from ..errors import CurationError, FrameError
from ..frames import Frame
from .base import PosedFrames

UP_AXES = {
    "x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0),
    "-x": (-1.0, 0.0, 0.0), "-y": (0.0, -1.0, 0.0), "-z": (0.0, 0.0, -1.0),
}
FLOOR_FRAMES = 8  # frames (evenly spaced) whose points the floor is fitted to
FLOOR_POINTS = 30000  # points of those frames used
FLOOR_MAX_TILT_DEG = 30.0  # a floor candidate's normal lies within this of the auto up
FLOOR_INLIER = 0.03  # m
FLOOR_BELOW = 0.02  # a floor has at most this share of the points below it (a table top has the floor below)
FLOOR_MIN_SHARE = 0.05  # and at least this share on it
DEPTH_SUFFIXES = (".png", ".pgm")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics [px]; width and height where known (else the first depth image's)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int | None = None
    height: int | None = None

    def check(self, where: str) -> None:
        values = np.array([self.fx, self.fy, self.cx, self.cy])
        if not np.isfinite(values).all() or self.fx <= 0 or self.fy <= 0:
            raise CurationError(f"{where}: intrinsics fx {self.fx} fy {self.fy} cx {self.cx} cy {self.cy}: "
                                f"need finite values and fx, fy > 0")

    def sized(self, width: int, height: int) -> "Intrinsics":
        return Intrinsics(self.fx, self.fy, self.cx, self.cy, int(width), int(height))

    def as_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}


def intrinsics_from_values(values, where: str) -> Intrinsics:
    """`--intrinsics fx fy cx cy` (recording.intrinsics)."""
    if values is None or len(values) != 4:
        raise CurationError(f"{where}: intrinsics need 4 values fx fy cx cy, got {values!r}")
    intrinsics = Intrinsics(*(float(v) for v in values))
    intrinsics.check(where)
    return intrinsics


class BackProjector:
    """Depth images of one size and intrinsics to (P, 3) float32 camera-frame points."""

    def __init__(self, intrinsics: Intrinsics, depth_scale: float, max_depth: float | None = None):
        if intrinsics.width is None or intrinsics.height is None:
            raise ValueError("BackProjector: intrinsics need width and height")
        if not depth_scale > 0:
            raise ValueError(f"BackProjector: depth_scale must be positive, got {depth_scale}")
        self.intrinsics = intrinsics
        self.depth_scale = float(depth_scale)
        self.max_depth = max_depth
        w, h = intrinsics.width, intrinsics.height
        self._x = np.tile(((np.arange(w, dtype=np.float32) - intrinsics.cx) / intrinsics.fx), h)
        self._y = np.repeat(((np.arange(h, dtype=np.float32) - intrinsics.cy) / intrinsics.fy), w)
        # Kept raw values d: 1 <= d <= limit, tested in one pass on the raw integers as (d - 1) < limit (uint16
        # arithmetic: d = 0 wraps to 65535), limit <= 65534 so that 65535 is dropped too.
        limit = 65534 if max_depth is None else min(65534, int(np.floor(max_depth * self.depth_scale)))
        self._limit = np.uint16(max(limit, 0))

    def __call__(self, depth: np.ndarray) -> np.ndarray:
        h, w = self.intrinsics.height, self.intrinsics.width
        if depth.shape != (h, w):
            raise ValueError(f"depth image of {depth.shape[1]}x{depth.shape[0]} px, the intrinsics are for {w}x{h}")
        if depth.dtype != np.uint16:
            raise ValueError(f"depth image of {depth.dtype}, expected 16-bit raw values (uint16)")
        raw = depth.reshape(-1)
        keep = (raw - np.uint16(1)) < self._limit
        z = raw[keep].astype(np.float32) / np.float32(self.depth_scale)  # division: 3000 / 1000 is exactly 3
        points = np.empty((len(z), 3), np.float32)
        np.multiply(self._x[keep], z, out=points[:, 0])
        np.multiply(self._y[keep], z, out=points[:, 1])
        points[:, 2] = z
        return points


def back_project(depth: np.ndarray, intrinsics: Intrinsics, depth_scale: float,
                 max_depth: float | None = None) -> np.ndarray:
    """One depth image (H, W) to (P, 3) float32 points in the camera frame (see the module docstring)."""
    h, w = depth.shape
    return BackProjector(intrinsics.sized(w, h) if intrinsics.width is None else intrinsics, depth_scale, max_depth)(depth)


# -- depth image files ------------------------------------------------------------------------------------------


def _pgm_header(data: bytes, path: Path) -> tuple[int, int, int, int]:
    """(width, height, maxval, offset of the pixels) of a binary PGM."""
    if data[:2] != b"P5":
        raise CurationError(f"{path}: not a binary PGM (no P5 signature)")
    fields, position = [], 2
    token = re.compile(rb"(?:\s|#[^\n]*\n)*(\d+)")
    for _ in range(3):
        match = token.match(data, position)
        if match is None:
            raise CurationError(f"{path}: truncated or malformed PGM header")
        fields.append(int(match.group(1)))
        position = match.end()
    if position >= len(data) or data[position:position + 1] not in (b" ", b"\t", b"\n", b"\r"):
        raise CurationError(f"{path}: malformed PGM header (no whitespace after maxval)")
    width, height, maxval = fields
    return width, height, maxval, position + 1


def read_pgm16(path: Path) -> np.ndarray:
    data = path.read_bytes()
    width, height, maxval, offset = _pgm_header(data, path)
    if not 255 < maxval <= 65535:
        raise CurationError(f"{path}: PGM with maxval {maxval} is not a 16-bit depth image")
    if len(data) - offset < 2 * width * height:
        raise CurationError(f"{path}: PGM of {width}x{height} px has {len(data) - offset} bytes of pixels, "
                            f"needs {2 * width * height}")
    return np.frombuffer(data, ">u2", width * height, offset).reshape(height, width).astype(np.uint16)


def write_pgm16(path: str | Path, depth: np.ndarray) -> None:
    depth = np.asarray(depth, np.uint16)
    h, w = depth.shape
    Path(path).write_bytes(f"P5\n{w} {h}\n65535\n".encode() + depth.astype(">u2").tobytes())


def write_png16(path: str | Path, depth: np.ndarray) -> None:
    import open3d as o3d

    if not o3d.io.write_image(str(path), o3d.geometry.Image(np.ascontiguousarray(depth, np.uint16))):
        raise CurationError(f"{path}: cannot write the depth PNG")


def read_depth(path: str | Path) -> np.ndarray:
    """A depth image as (H, W) uint16 raw values; CurationError naming the file where it is not one."""
    path = Path(path)
    if not path.is_file():
        raise CurationError(f"{path}: depth image not found")
    suffix = path.suffix.lower()
    if suffix == ".pgm":
        return read_pgm16(path)
    if suffix != ".png":
        raise CurationError(f"{path}: depth images must be 16-bit .png or .pgm")
    with path.open("rb") as f:
        head = f.read(26)
    if head[:8] != b"\x89PNG\r\n\x1a\n":
        raise CurationError(f"{path}: not a PNG file")
    bit_depth, colour = head[24], head[25]
    if bit_depth != 16 or colour != 0:
        raise CurationError(f"{path}: not a 16-bit single-channel depth PNG (bit depth {bit_depth}, colour type {colour})")
    import open3d as o3d

    image = np.asarray(o3d.io.read_image(str(path)))
    if image.dtype != np.uint16 or image.ndim != 2:
        raise CurationError(f"{path}: cannot read the depth PNG")
    return image


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of a depth image from its header, without decoding it."""
    path = Path(path)
    if not path.is_file():
        raise CurationError(f"{path}: depth image not found")
    with path.open("rb") as f:
        head = f.read(64)
    if head[:8] == b"\x89PNG\r\n\x1a\n":
        return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    if head[:2] == b"P5":
        width, height, _, _ = _pgm_header(head, path)
        return width, height
    raise CurationError(f"{path}: not a PNG or binary PGM depth image")


# -- gravity ----------------------------------------------------------------------------------------------------


def rotation_onto_z(up: np.ndarray) -> np.ndarray:
    """The smallest rotation R with R @ up = +z (up: a unit vector)."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(up, z)
    s, c = np.linalg.norm(axis), float(up @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * kx @ kx


def up_direction(rule: str, camera_poses: np.ndarray) -> np.ndarray:
    """The world's up direction under an up rule (module docstring)."""
    if rule == "auto":
        mean = -camera_poses[:, :3, 1].mean(axis=0)
        if np.linalg.norm(mean) < 1e-6:
            raise CurationError("recording.up auto: the cameras' -y axes cancel out; name the up axis (recording.up)")
        return mean / np.linalg.norm(mean)
    if rule not in UP_AXES:
        raise CurationError(f"recording.up {rule!r}: expected one of {', '.join(UP_RULES)}")
    return np.array(UP_AXES[rule])


def floor_normal(world: np.ndarray, approx_up: np.ndarray) -> tuple[np.ndarray | None, dict]:
    """The floor's unit normal (towards approx_up) in world points (P, 3), or None; and what was found."""
    generator = np.random.default_rng(0)  # the same in every process: the workers agree on the rotation
    if len(world) > FLOOR_POINTS:
        world = world[generator.choice(len(world), FLOOR_POINTS, replace=False)]
    cos_tilt = np.cos(np.radians(FLOOR_MAX_TILT_DEG))
    best = None
    for _ in range(400):
        a, b, c = world[generator.choice(len(world), 3, replace=False)]
        normal = np.cross(b - a, c - a)
        norm = np.linalg.norm(normal)
        if norm < 1e-9:
            continue
        normal = normal / norm
        if normal @ approx_up < 0:
            normal = -normal
        if normal @ approx_up < cos_tilt:
            continue
        height = (world - a) @ normal
        on = np.abs(height) < FLOOR_INLIER
        if on.mean() < FLOOR_MIN_SHARE or (height < -FLOOR_INLIER).mean() > FLOOR_BELOW:
            continue
        if best is None or on.sum() > best.sum():
            best = on
    if best is None:
        return None, {"found": False, "points": int(len(world))}
    inliers = world[best]
    centred = inliers - inliers.mean(axis=0)
    normal = np.linalg.svd(centred, full_matrices=False)[2][-1]
    normal = normal if normal @ approx_up > 0 else -normal
    angle = float(np.degrees(np.arccos(np.clip(normal @ approx_up, -1.0, 1.0))))
    return normal, {"found": True, "points": int(len(world)), "floor_points": int(best.sum()),
                    "angle_from_auto_deg": round(angle, 3)}


def gravity_align(rule: str, camera_poses: np.ndarray, floor_points=None) -> tuple[np.ndarray, dict]:
    """(R_up @ poses, the record of it for describe()). floor_points(): world points for the "floor" rule."""
    up = up_direction("auto" if rule == "floor" else rule, camera_poses)
    floor = None
    if rule == "floor":
        normal, floor = floor_normal(floor_points(), up)
        if normal is not None:
            up = normal
    r_up = np.eye(4)
    r_up[:3, :3] = rotation_onto_z(up)
    record = {"up_rule": rule, "up_in_source_world": up.round(9).tolist(), "rotation": r_up.round(12).tolist(),
              "applied": "world_from_camera <- rotation @ world_from_camera (points stay in each camera's frame)"}
    if floor is not None:
        record["floor"] = floor
    return r_up @ camera_poses, record


# -- the shared FrameSource -------------------------------------------------------------------------------------


def check_poses(poses: np.ndarray, where: list[str]) -> None:
    """Finite rigid camera-to-world poses; where[i] names pose i's file and line/frame for the error."""
    finite = np.isfinite(poses).all(axis=(1, 2))
    if not finite.all():
        bad = int(np.argmin(finite))
        raise CurationError(f"{where[bad]}: pose of frame {bad} is not finite")
    r = poses[:, :3, :3]
    error = np.abs(np.swapaxes(r, 1, 2) @ r - np.eye(3)).max(axis=(1, 2))
    bad_rot = np.flatnonzero((error > 1e-2) | (np.abs(np.linalg.det(r) - 1) > 1e-2)
                             | (np.abs(poses[:, 3] - [0, 0, 0, 1]).max(axis=1) > 1e-6))
    if bad_rot.size:
        raise CurationError(f"{where[bad_rot[0]]}: pose of frame {bad_rot[0]} is not a rigid transform")


class DepthFrameSource(PosedFrames):
    """Frames = depth images with camera-to-world poses, back-projected on read, gravity-aligned poses.

    A layout module finds its files, poses, times and intrinsics and hands them here; `extra` is its part
    of describe(). frame_name(i) is frame i's own name: its depth file relative to the sequence folder.
    """

    deskewed = True  # a depth image is one exposure: nothing to deskew

    def __init__(self, *, dataset: str, sequence: str, layout: str, root: Path, depth_files: list[Path],
                 camera_poses: np.ndarray, times: np.ndarray | None, intrinsics: Intrinsics, depth_scale: float,
                 max_depth: float | None, up: str, extra: dict, dropped: dict | None = None):
        self.dataset, self.sequence, self.layout, self.root = dataset, sequence, layout, Path(root)
        if not depth_files:
            raise CurationError(f"{root}: sequence {sequence}: no depth frames")
        self.depth_files = list(depth_files)
        if len(camera_poses) != len(self.depth_files):
            raise CurationError(f"{root}: sequence {sequence}: {len(camera_poses)} poses for {len(self.depth_files)} "
                                f"depth frames")
        if intrinsics.width is None:
            intrinsics = intrinsics.sized(*image_size(self.depth_files[0]))
        self.intrinsics = intrinsics
        if not (depth_scale > 0):
            raise CurationError(f"recording.depth_scale must be positive, got {depth_scale}")
        if max_depth is not None and not max_depth > 0:
            raise CurationError(f"recording.max_depth must be positive, got {max_depth}")
        self.depth_scale, self.max_depth = float(depth_scale), max_depth
        self._project: BackProjector | None = None
        camera_poses = np.asarray(camera_poses, np.float64)
        self._poses, self.gravity = gravity_align(up, camera_poses, lambda: self._floor_points(camera_poses))
        self._poses.setflags(write=False)
        self._times = None if times is None else np.asarray(times, np.float64)
        self.extra, self.dropped = extra, dict(dropped or {})

    def _floor_points(self, camera_poses: np.ndarray) -> np.ndarray:
        """Points of up to FLOOR_FRAMES evenly spaced frames in the source's world (for the "floor" rule)."""
        frames = np.unique(np.linspace(0, len(self.depth_files) - 1, min(FLOOR_FRAMES, len(self.depth_files))).astype(int))
        parts = []
        for index in frames:
            points = self._points(int(index))[::7].astype(np.float64)
            pose = camera_poses[index]
            parts.append(points @ pose[:3, :3].T + pose[:3, 3])
        world = np.concatenate(parts)
        if len(world) < 3:
            raise CurationError(f"{self.root}: recording.up floor: no depth in frames {frames.tolist()}")
        return world
    def frame_name(self, index: int) -> str:
        path = self.depth_files[index]
        return str(path.relative_to(self.root)) if path.is_relative_to(self.root) else path.name

    def _points(self, index: int) -> np.ndarray:
        """Frame `index` back-projected; a bad depth image is a FrameError naming the sequence, frame and file."""
        path = self.depth_files[index]
        try:
            depth = read_depth(path)
            if self._project is None:
                self._project = BackProjector(self.intrinsics, self.depth_scale, self.max_depth)
            points = self._project(depth)
        except (CurationError, ValueError) as e:
            text = str(e) if str(e).startswith(str(path)) else f"{path}: {e}"
            raise FrameError(f"sequence {self.sequence} frame {index}: {text}", self.sequence, index) from None
        return points

    def read(self, index: int) -> Frame:
        self._check_index(index)
        points = self._points(index)
        if len(points) == 0:
            raise FrameError(f"sequence {self.sequence} frame {index}: {self.depth_files[index]}: no valid depth",
                             self.sequence, index)
        time = float(self._times[index]) if self._times is not None else float("nan")
        return Frame(index=index, time=time, pose=self._poses[index].copy(), points=points, point_time=None)

    def describe(self) -> dict:
        return {
            "dataset": self.dataset,
            "sequence": self.sequence,
            "layout": self.layout,
            "root": str(self.root.resolve()),
            "frames": len(self),
            "intrinsics": self.intrinsics.as_dict(),
            "depth_scale": self.depth_scale,
            "max_depth": self.max_depth,
            "gravity": self.gravity,
            "dropped": dict(self.dropped),
            **self.extra,
            "deskewed": self.deskewed,
        }


def sequence_folders(root: str | Path, is_sequence, what: str) -> dict[str, Path]:
    """Sequence name -> folder: ROOT itself where is_sequence(ROOT), else its subfolders that are."""
    root = Path(root)
    if not root.is_dir():
        raise CurationError(f"{root}: not a folder")
    if is_sequence(root):
        return {root.resolve().name: root}
    folders = {p.name: p for p in sorted(root.iterdir()) if p.is_dir() and is_sequence(p)}
    if not folders:
        raise CurationError(f"{root}: neither it nor any subfolder is {what}")
    return folders


def sequence_folder(root: str | Path, sequence: str, is_sequence, what: str) -> Path:
    folders = sequence_folders(root, is_sequence, what)
    if sequence not in folders:
        raise CurationError(f"{root}: no sequence {sequence!r} (available: {', '.join(folders)})")
    return folders[sequence]


def configured_intrinsics(spec, default: Intrinsics | None, where: str, hint: str) -> Intrinsics:
    """--intrinsics (recording.intrinsics), else the layout's own; a one-line error where neither is known."""
    values = recording_value(spec, "intrinsics")
    if values is not None:
        return intrinsics_from_values(values, "recording.intrinsics")
    if default is None:
        raise CurationError(f"{where}: no camera intrinsics ({hint}); give --intrinsics fx fy cx cy")
    default.check(where)
    return default


def camera_options(spec, depth_scale: float) -> dict:
    """The recording.* options every depth layout takes (DepthFrameSource's keywords): the depth scale
    (the layout's own default), max_depth and the up rule."""
    return {"depth_scale": recording_value(spec, "depth_scale", depth_scale),
            "max_depth": recording_value(spec, "max_depth"), "up": recording_value(spec, "up", "auto")}


def recording_value(spec, key: str, default=None):
    """recording.<key> of a spec (None where the spec carries no recording config)."""
    recording = getattr(spec, "recording", None)
    value = getattr(recording, key, None) if recording is not None else None
    return default if value is None else value


def prepare_recording(spec, context):
    """The prepare step of the depth layouts: the workers open the spec with the run's recording config and seed."""
    from dataclasses import replace

    return replace(spec, recording=context.config.recording, seed=context.config.seed)


def depth_options():
    """The command-line options every depth layout shares (one argument group in `curate --help`)."""
    from .registry import SourceOption

    return (
        SourceOption("--intrinsics", "intrinsics", "pinhole intrinsics fx fy cx cy [px] (default: the layout's own)",
                     nargs=4, type=float, metavar=("FX", "FY", "CX", "CY")),
        SourceOption("--depth-scale", "depth_scale", "raw depth value / scale = metres (default: the layout's own)",
                     type=float),
        SourceOption("--max-depth", "max_depth", "drop depth beyond this many metres", type=float),
        SourceOption("--up", "up", "the world's up axis, auto = mean of the cameras' -y axes, or floor = auto refined "
                     "by the fitted floor", choices=UP_RULES),
    )


DEPTH_OPTIONS = depth_options()
