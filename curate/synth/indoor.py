"""The embedded indoor recording: a procedural room seen by a moving depth camera (`curate synth --indoor`).

The room (its own frame: z up, floor z = 0) is an axis-aligned box W x L x H with furniture: boxes along the
walls (cupboards, shelves, a sofa block) and one table-like box in the middle, each turned about z, and
vertical cylinders (bins, pillars, lamps) along the walls. A hand-held-like camera circles the middle at
about 1.4 m, looking towards it and down, with slow yaw, pitch and roll wobble, so that consecutive frames
overlap and the floor, the walls and the furniture are all seen.

Depth images are ray cast in numpy against those primitives exactly (slabs for the room and the boxes, a
quadratic for the cylinders' sides, a disc test for their tops), all pixels of a frame at once. Sensor
effects, seeded: Kinect-like noise sigma = DEPTH_NOISE * z^2, no return at grazing incidence (cos < GRAZING)
or beyond MAX_RANGE, and holes: randomly dropped pixels and a few dropped discs per frame.

Written in the TUM RGB-D layout (curate.sources.tum) under OUT/SEQ/: depth.txt, depth/STAMP.png (16-bit,
depth [m] * 5000), groundtruth.txt with the true camera-to-world poses (`t tx ty tz qx qy qz qw`, at the
depth stamps, in the world of the first camera's frame like a SLAM system's output: y down, not gravity
aligned), and truth.json: the intrinsics (give them to curate with --intrinsics), world_from_room (the floor
normal of the world is its third column) and the parameters. The images are rendered with the poses as
written (read back from the text), so the written poses are exactly the true ones.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rap_model.atomic_io import write_atomic
from rap_model.seeding import rng

from ..errors import CurationError
from ..sources.depth import Intrinsics, write_png16
from ..sources.poses_io import read_poses, write_tum_poses

INTRINSICS = Intrinsics(262.5, 262.5, 159.5, 119.5, 320, 240)  # a Kinect's field of view at half VGA
DEPTH_SCALE = 5000.0  # TUM's
FRAME_RATE = 10.0  # Hz
DEPTH_NOISE = 0.0015  # sigma [m] per m^2 of depth
GRAZING = 0.1  # no return below this cosine of incidence
MAX_RANGE = 8.0  # m
DROPOUT = 0.02  # share of pixels without a return
HOLES = 3  # dropped discs per frame
START_STAMP = 1_700_000_000.0


def _room(generator: np.random.Generator) -> dict:
    width, length, height = generator.uniform(5.0, 7.0), generator.uniform(4.5, 6.0), generator.uniform(2.5, 3.0)
    boxes, cylinders = [], []
    for _ in range(int(generator.integers(4, 7))):  # along the walls: at most 1 m into the room
        size = generator.uniform([0.4, 0.3, 0.4], [1.2, 0.8, 1.9])
        wall = int(generator.integers(4))
        along = generator.uniform(0.8, (width if wall < 2 else length) - 0.8)
        off = 0.02 + size[1] / 2
        centre = [(along, off), (along, length - off), (off, along), (width - off, along)][wall]
        yaw = (0.0 if wall < 2 else np.pi / 2) + generator.uniform(-0.1, 0.1)
        boxes.append((np.array([*centre, size[2] / 2]), size / 2, yaw))
    table = generator.uniform([0.6, 0.5, 0.7], [0.8, 0.6, 0.8])
    boxes.append((np.array([width / 2, length / 2, table[2] / 2]), table / 2, generator.uniform(0, np.pi)))
    for _ in range(int(generator.integers(2, 4))):
        radius = generator.uniform(0.12, 0.3)
        x, y = generator.uniform([radius + 0.05] * 2, [width - radius - 0.05, 0.7])
        if generator.random() < 0.5:
            y = length - y
        cylinders.append((np.array([x, y]), radius, generator.uniform(0.4, 1.6)))
    return {"size": np.array([width, length, height]), "boxes": boxes, "cylinders": cylinders}


def _camera_poses(room: dict, frames: int, generator: np.random.Generator) -> np.ndarray:
    """(frames, 4, 4) camera-to-room poses (camera x right, y down, z forward)."""
    centre = room["size"] * [0.5, 0.5, 0.0]
    radius = min(room["size"][:2]) / 2 - 1.2
    phase = np.linspace(0.0, 1.0, frames)
    angle = generator.uniform(0, 2 * np.pi) + 1.5 * np.pi * phase
    wobble = generator.uniform(0, 2 * np.pi, 4)
    position = np.stack([centre[0] + radius * np.cos(angle), centre[1] + radius * np.sin(angle),
                         1.4 + 0.1 * np.sin(4 * np.pi * phase + wobble[0])], -1)
    yaw = angle + np.pi + 0.35 * np.sin(3 * np.pi * phase + wobble[1])  # towards the middle, wobbling
    pitch = np.radians(-22.0 + 6.0 * np.sin(5 * np.pi * phase + wobble[2]))
    roll = np.radians(4.0 * np.sin(2 * np.pi * phase + wobble[3]))
    forward = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], -1)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(forward, right)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    right, down = c * right + s * down, c * down - s * right  # roll about the optical axis
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2], poses[:, :3, 3] = right, down, forward, position
    return poses


def _slab(origin: np.ndarray, directions: np.ndarray, low: np.ndarray, high: np.ndarray, inside: bool):
    """Ray parameters and axis of the hit of an axis-aligned box: its exit (inside) or its entry (outside)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (low - origin) / directions, (high - origin) / directions
    near, far = np.minimum(t1, t2), np.maximum(t1, t2)
    if inside:
        axis = np.argmin(far, axis=1)
        return np.take_along_axis(far, axis[:, None], 1)[:, 0], axis
    axis = np.argmax(near, axis=1)
    t_near = np.take_along_axis(near, axis[:, None], 1)[:, 0]
    hit = (t_near > 0) & (t_near <= far.min(axis=1))
    return np.where(hit, t_near, np.inf), axis


def render_depth(room: dict, pose: np.ndarray, intrinsics: Intrinsics = INTRINSICS) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) true depth z [m] (inf: no surface) and cosine of incidence of one camera-to-room pose."""
    w, h = intrinsics.width, intrinsics.height
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u.ravel() - intrinsics.cx) / intrinsics.fx, (v.ravel() - intrinsics.cy) / intrinsics.fy,
                     np.ones(w * h)], -1)  # camera frame, z = 1: the ray parameter is the depth z
    directions, origin = rays @ pose[:3, :3].T, pose[:3, 3]
    depth, axis = _slab(origin, directions, np.zeros(3), room["size"], inside=True)
    normals = np.zeros_like(directions)
    normals[np.arange(len(axis)), axis] = -np.sign(directions[np.arange(len(axis)), axis])
    for centre, half, yaw in room["boxes"]:
        c, s = np.cos(yaw), np.sin(yaw)
        to_local = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        local_dirs = directions @ to_local.T
        t, box_axis = _slab(to_local @ (origin - centre), local_dirs, -half, half, inside=False)
        closer = t < depth
        local_normal = np.zeros((int(closer.sum()), 3))
        local_normal[np.arange(len(local_normal)), box_axis[closer]] = -np.sign(local_dirs[closer, box_axis[closer]])
        depth[closer], normals[closer] = t[closer], local_normal @ to_local
    for centre, radius, height in room["cylinders"]:
        offset = origin[:2] - centre
        a = (directions[:, :2] ** 2).sum(1)
        b = 2 * directions[:, :2] @ offset
        disc = b * b - 4 * a * (offset @ offset - radius**2)
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (-b - np.sqrt(disc)) / (2 * a)
        z = origin[2] + t * directions[:, 2]
        side = (disc >= 0) & (t > 0) & (z >= 0) & (z <= height) & (t < depth)
        normal = np.zeros((int(side.sum()), 3))
        normal[:, :2] = (offset + t[side, None] * directions[side, :2]) / radius
        depth[side], normals[side] = t[side], normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t_top = (height - origin[2]) / directions[:, 2]
        top_xy = origin[:2] + t_top[:, None] * directions[:, :2]
        top = (t_top > 0) & (((top_xy - centre) ** 2).sum(1) <= radius**2) & (t_top < depth)
        depth[top], normals[top] = t_top[top], [0.0, 0.0, 1.0]
    cosine = np.abs((normals * directions).sum(1)) / np.linalg.norm(directions, axis=1)
    return depth.reshape(h, w), cosine.reshape(h, w)


def sensor_depth(depth: np.ndarray, cosine: np.ndarray, generator: np.random.Generator) -> np.ndarray:
    """The raw 16-bit image a depth camera gives for true depth: noise, no return, holes (module docstring)."""
    h, w = depth.shape
    noisy = depth + generator.normal(size=depth.shape) * DEPTH_NOISE * np.minimum(depth, MAX_RANGE) ** 2
    valid = np.isfinite(depth) & (depth <= MAX_RANGE) & (cosine >= GRAZING) & (generator.random(depth.shape) >= DROPOUT)
    v, u = np.mgrid[0:h, 0:w]
    for _ in range(HOLES):
        cu, cv, r = generator.uniform(0, w), generator.uniform(0, h), generator.uniform(3, 12)
        valid &= (u - cu) ** 2 + (v - cv) ** 2 > r * r
    raw = np.where(valid, np.round(noisy * DEPTH_SCALE), 0)
    return np.clip(raw, 0, 65534).astype(np.uint16)


def write_indoor(out: str | Path, *, frames: int = 60, seed: int = 0, sequence: str = "room") -> dict:
    """The indoor recording OUT/SEQ in the TUM layout (module docstring); returns its summary."""
    if frames < 2:
        raise CurationError(f"synth --indoor: --frames {frames}: need at least 2")
    folder = Path(out) / sequence
    (folder / "depth").mkdir(parents=True, exist_ok=True)
    room = _room(rng(seed, "indoor", sequence, "room"))
    room_from_camera = _camera_poses(room, frames, rng(seed, "indoor", sequence, "camera"))
    world_from_room = np.linalg.inv(room_from_camera[0])  # the world is the first camera's frame, as in SLAM output
    stamps = np.round(START_STAMP + np.arange(frames) / FRAME_RATE, 6)
    write_tum_poses(folder / "groundtruth.txt", stamps, world_from_room @ room_from_camera)
    written = read_poses(folder / "groundtruth.txt").poses  # render what the file says, to its last digit
    noise = rng(seed, "indoor", sequence, "sensor")
    names = []
    for stamp, world_from_camera in zip(stamps, written):
        depth, cosine = render_depth(room, np.linalg.inv(world_from_room) @ world_from_camera)
        names.append(f"depth/{stamp:.6f}.png")
        write_png16(folder / names[-1], sensor_depth(depth, cosine, noise))
    write_atomic(folder / "depth.txt", "# depth maps\n# timestamp filename\n"
                      + "".join(f"{s:.6f} {n}\n" for s, n in zip(stamps, names)))
    summary = {
        "layout": "tum", "sequence": sequence, "frames": frames, "seed": seed, "depth_scale": DEPTH_SCALE,
        "intrinsics": INTRINSICS.as_dict(), "world_from_room": world_from_room.tolist(),
        "room": {"size": room["size"].tolist(), "boxes": len(room["boxes"]), "cylinders": len(room["cylinders"])},
        "sensor": {"noise_sigma_per_m2": DEPTH_NOISE, "grazing_cosine": GRAZING, "max_range": MAX_RANGE,
                   "dropout": DROPOUT, "holes_per_frame": HOLES},
    }
    write_atomic(folder / "truth.json", json.dumps(summary, indent=1))
    return summary
