"""ModelNet40 objects as two-view registration samples (`--source modelnet`, the modelnet40 preset), as the
pairwise object benchmarks (RPM-Net, PRNet, ...) make them:

- layout: `CLASS/train|test/NAME.off` (the official ModelNet40 tree) or a flat folder of `CLASS_NNNN.off`;
  every object is one sequence, named by its file (ModelNet's names carry the class: `bed_0001`);
- the official `test` split is kept out of training: its objects' samples get split "val" (held_out);
  a flat folder says no split, so its objects are training objects;
- per object, `recording.object_points` points are drawn on the mesh surface (area-weighted triangles,
  uniform barycentric coordinates), then centred on their mean and scaled into the unit sphere (max norm 1);
- the object has two frames, its two partial views, drawn independently: a random half-space crop keeping
  KEEP_FRACTION (70 %) of the points (the plane normal uniform on the sphere, the plane at the 30 % quantile
  of the points along it), then a random rotation R (uniform on SO(3)). The view's points are R^T p, its
  pose world-from-view [R | 0], so world = the normalised object and relative poses are exact.
Every draw comes from rap_model.seeding with the run seed, the dataset and the object's name.
With the preset's keyframe thresholds 0 and n_min = n_max = 2, each object gives one 2-view sample.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from rap_model.seeding import rng

from ..errors import CurationError
from ..frames import Frame
from .base import PosedFrames
from .registry import SourceOption, SourceType, register

KEEP_FRACTION = 0.7
VIEWS = 2
SPLITS = ("train", "test")


def read_off(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float64 vertices and (F, 3) int64 triangles of an OFF file. Accepts ModelNet's known header
    defect (counts on the `OFF` line: `OFF1234 5678 0`); faces of more than 3 vertices are fanned."""
    if not path.is_file():
        raise CurationError(f"{path}: mesh not found")
    tokens = path.read_text(errors="replace").split()
    if not tokens or not tokens[0].startswith("OFF"):
        raise CurationError(f"{path}: not an OFF mesh (no OFF header)")
    rest = tokens[1:] if tokens[0] == "OFF" else [tokens[0][3:], *tokens[1:]]
    try:
        n_vertices, n_faces = int(rest[0]), int(rest[1])
        values = rest[3:]
        vertices = np.array(values[: 3 * n_vertices], dtype=np.float64).reshape(n_vertices, 3)
        faces_tokens = np.array(values[3 * n_vertices:], dtype=np.int64)
    except (ValueError, IndexError):
        raise CurationError(f"{path}: malformed OFF (counts, vertices or faces are not numbers / too few)") from None
    faces, position = [], 0
    for number in range(n_faces):
        if position >= len(faces_tokens):
            raise CurationError(f"{path}: {number} of {n_faces} faces present")
        k = int(faces_tokens[position])
        ids = faces_tokens[position + 1: position + 1 + k]
        if k < 3 or len(ids) != k:
            raise CurationError(f"{path}: face {number} has {k} vertices")
        faces.extend([ids[0], ids[j], ids[j + 1]] for j in range(1, k - 1))
        position += 1 + k
    faces = np.array(faces, dtype=np.int64).reshape(-1, 3)
    if not len(faces):
        raise CurationError(f"{path}: no faces")
    if faces.min() < 0 or faces.max() >= n_vertices:
        raise CurationError(f"{path}: a face refers to a vertex outside 0..{n_vertices - 1}")
    if not np.isfinite(vertices).all():
        raise CurationError(f"{path}: non-finite vertex coordinates")
    return vertices, faces


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int, generator: np.random.Generator) -> np.ndarray:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if not areas.sum() > 0:
        raise ValueError("the mesh has no surface area")
    chosen = generator.choice(len(faces), size=count, p=areas / areas.sum())
    u, v = generator.random((2, count))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return a[chosen] + u[:, None] * (b - a)[chosen] + v[:, None] * (c - a)[chosen]


def half_space_crop(points: np.ndarray, generator: np.random.Generator, keep: float = KEEP_FRACTION) -> np.ndarray:
    """Indices of the points on the kept side of a random plane (a share `keep` of them)."""
    normal = generator.normal(size=3)
    normal /= np.linalg.norm(normal)
    along = points @ normal
    return np.flatnonzero(along >= np.quantile(along, 1.0 - keep))


def modelnet_objects(root: str | Path) -> dict[str, tuple[Path, str | None, str]]:
    """Object name -> (mesh file, split or None, class)."""
    root = Path(root)
    if not root.is_dir():
        raise CurationError(f"{root}: not a folder")
    objects: dict[str, tuple[Path, str | None, str]] = {}

    def add(path: Path, split: str | None, cls: str) -> None:
        if path.stem in objects:
            raise CurationError(f"{path}: a second object named {path.stem!r} (also {objects[path.stem][0]})")
        objects[path.stem] = (path, split, cls)

    for path in sorted(root.glob("*/*/*.off")):
        if path.parent.name in SPLITS:
            add(path, path.parent.name, path.parent.parent.name)
    for path in sorted(root.glob("*.off")):
        match = re.fullmatch(r"(.+)_\d+", path.stem)
        add(path, None, match.group(1) if match else path.stem)
    if not objects:
        raise CurationError(f"{root}: no .off meshes (ModelNet40: CLASS/train|test/NAME.off, or a folder of CLASS_NNNN.off)")
    return objects


class ModelNetObject(PosedFrames):
    """One object: two partial views (frames 0 and 1) of its normalised surface sample."""

    deskewed = True

    def __init__(self, root: str | Path, sequence: str, *, dataset: str = "modelnet40", seed: int = 0,
                 points: int = 10000):
        self.dataset, self.sequence, self.root = dataset, sequence, Path(root)
        objects = modelnet_objects(self.root)
        if sequence not in objects:
            raise CurationError(f"{self.root}: no object {sequence!r}")
        self.mesh_file, self.split, self.object_class = objects[sequence]
        self.held_out = self.split == "test"  # its samples are validation samples, never training ones
        vertices, faces = read_off(self.mesh_file)
        try:
            surface = sample_surface(vertices, faces, points, rng(seed, dataset, sequence, "surface"))
        except ValueError as e:
            raise CurationError(f"{self.mesh_file}: {e}") from None
        self.centre = surface.mean(axis=0)
        self.scale = float(np.linalg.norm(surface - self.centre, axis=1).max())
        if not self.scale > 0:
            raise CurationError(f"{self.mesh_file}: the mesh is degenerate (all surface points alike)")
        surface = (surface - self.centre) / self.scale
        self._views, poses = [], np.tile(np.eye(4), (VIEWS, 1, 1))
        for view in range(VIEWS):
            generator = rng(seed, dataset, sequence, "view", view)
            kept = half_space_crop(surface, generator)
            rotation = Rotation.random(random_state=generator).as_matrix()
            poses[view, :3, :3] = rotation
            self._views.append((surface[kept] @ rotation).astype(np.float32))  # R^T p, row-wise
        self._poses, self._times = poses, None
        self._poses.setflags(write=False)
        self.points_per_object = points

    def frame_name(self, index: int) -> str:
        return f"{self.mesh_file.name}#view{index}"

    def read(self, index: int) -> Frame:
        self._check_index(index)
        return Frame(index=index, time=float("nan"), pose=self._poses[index].copy(), points=self._views[index].copy())

    def describe(self) -> dict:
        return {
            "dataset": self.dataset,
            "sequence": self.sequence,
            "layout": "modelnet",
            "root": str(self.root.resolve()),
            "frames": VIEWS,
            "mesh_file": str(self.mesh_file.resolve()),
            "class": self.object_class,
            "split": self.split if self.split is not None else "none (flat folder: training)",
            "held_out": self.held_out,
            "surface_points": self.points_per_object,
            "normalisation": {"centre": self.centre.tolist(), "scale": self.scale,
                              "rule": "(p - centre) / scale: mean-centred, max norm 1"},
            "views": {"crop": f"random half-space keeping {KEEP_FRACTION:.0%}", "rotation": "uniform SO(3), in the pose"},
            "dropped": {},
            "deskewed": True,
        }


def _prepare(spec, context):
    from dataclasses import replace

    return replace(spec, recording=context.config.recording, seed=context.config.seed)


def _open(spec) -> ModelNetObject:
    recording = spec.recording
    points = recording.object_points if recording is not None else 10000
    return ModelNetObject(spec.root, spec.sequence, dataset=spec.dataset, seed=spec.seed, points=points)


register(SourceType(
    name="modelnet",
    summary="ModelNet40 .off meshes (CLASS/train|test/NAME.off or CLASS_NNNN.off): two partial views per object",
    sequences=lambda root: list(modelnet_objects(root)),
    open=_open,
    prepare=_prepare,
    options=(SourceOption("--object-points", "object_points", "modelnet: points sampled on each mesh surface",
                          type=int),),
))
