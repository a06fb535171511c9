"""Fused point-cloud fragments with one pose each (`--source fragments`): every fragment is one frame.

3DMatch fragment sets (the geometric registration benchmark and its training fragments), one scene folder each:

    SCENE/cloud_bin_N.ply        a fragment (50 depth frames TSDF-fused), in metres, in its first camera's frame
    SCENE/cloud_bin_N.info.txt   a line `scene seq-XX first_frame last_frame`, then that camera's 4x4
                                 camera-to-world pose (as andyzeng/3dmatch-toolbox's fragment script writes it)
    SCENE/gt.log                 or, without info files: pairwise transforms in blocks of a line `i j n`
                                 (n: the scene's fragment count) and the 4x4 mapping fragment j into fragment i's frame

Poses come from the info files where every fragment has one, else from gt.log (or --poses FILE), resolved to
one pose per fragment with a check that the pairs agree (curate.sources.pose_graph; fragments no pair connects
to the others are dropped and counted). ROOT is one scene or a folder of them; fragments are ordered by N.

NSS (Nothing Stands Still, Sun et al. 2023), read as its toolkit defines it (GradientSpaces/nss-challenge,
nss_challenge/evaluate_registration.py): a JSON list of pose graphs, one per building scene (`BldgX_SceneN`,
the sequences), each with `nodes` (`id`, `name` = the fragment's .ply file, `tsfm` = its 4x4 pose in the
scene's global frame) and optional `edges` (`source`, `target`, `tsfm` = inv(pose_source) @ pose_target),
which are checked against the node poses. ROOT holds the graph files (ROOT/*.json: the toolkit's
annotation files, e.g. the original split's) and the fragments (ROOT/pointclouds/ or ROOT itself).

Gravity (recording.up, curate.sources.depth): 3DMatch's fragment frames are camera frames, so auto (the mean
of the fragments' -y axes) applies; NSS's global frame is z-up (preset up: z).
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np

from ..config import RecordingConfig
from ..errors import CurationError
from ..frames import Frame
from .base import ScanFileSource
from .depth import check_poses, gravity_align, prepare_recording, recording_value
from .pose_graph import Pair, resolve_poses
from .redwood import read_log_blocks
from .registry import SourceOption, SourceType, register

FRAGMENT = re.compile(r"cloud_bin_(\d+)\.ply")
FLOOR_FRAGMENTS = 8  # fragments (evenly spaced) whose points the "floor" up rule fits the floor to


def _fragment_files(folder: Path) -> dict[int, Path]:
    files = {}
    for path in folder.glob("cloud_bin_*.ply"):
        match = FRAGMENT.fullmatch(path.name)
        if match:
            files[int(match.group(1))] = path
    return dict(sorted(files.items()))


def _nss_graphs(root: Path) -> dict[str, tuple[dict, Path]]:
    """Scene name -> (its pose graph, the file it is in), of the graph files ROOT/*.json."""
    graphs: dict[str, tuple[dict, Path]] = {}
    for path in sorted(root.glob("*.json")):
        try:
            data = json.loads(path.read_text())
        except OSError as e:
            raise CurationError(f"{path}: cannot read ({e.strerror})") from None
        except ValueError as e:
            raise CurationError(f"{path}: not JSON ({e})") from None
        if not isinstance(data, list) or not all(isinstance(g, dict) and "name" in g and "nodes" in g for g in data):
            raise CurationError(f"{path}: not an NSS pose-graph file (a list of {{name, nodes, edges}} scenes)")
        for graph in data:
            if graph["name"] in graphs:
                raise CurationError(f"{path}: scene {graph['name']!r} also in {graphs[graph['name']][1]}")
            graphs[str(graph["name"])] = (graph, path)
    return graphs


def fragment_sequences(root: str | Path) -> dict[str, tuple[str, Path]]:
    """Sequence name -> (layout "3dmatch" | "nss", its scene folder or graph file)."""
    root = Path(root)
    if not root.is_dir():
        raise CurationError(f"{root}: not a folder")
    if _fragment_files(root):
        return {root.resolve().name: ("3dmatch", root)}
    out = {p.name: ("3dmatch", p) for p in sorted(root.iterdir()) if p.is_dir() and _fragment_files(p)}
    if not out:
        out = {name: ("nss", path) for name, (_, path) in _nss_graphs(root).items()}
    if not out:
        raise CurationError(f"{root}: no fragments: neither cloud_bin_N.ply in it or its subfolders (3DMatch) nor "
                            f"*.json pose graphs (NSS)")
    return out


def _read_matrix_rows(path: Path, rows: list[str], first_line: int) -> np.ndarray:
    try:
        matrix = np.array([[float(v) for v in row.split()] for row in rows])
    except ValueError:
        raise CurationError(f"{path}:{first_line}: not rows of numbers") from None
    if matrix.shape != (4, 4):
        raise CurationError(f"{path}:{first_line}: expected 4 rows of 4 numbers, got shape {matrix.shape}")
    return matrix


def read_info(path: Path) -> np.ndarray:
    """The camera-to-world 4x4 of a 3DMatch cloud_bin_N.info.txt (its first line names scene and frames)."""
    try:
        lines = [line for line in path.read_text().splitlines() if line.strip()]
    except OSError as e:
        raise CurationError(f"{path}: cannot read ({e.strerror})") from None
    if len(lines) != 5:
        raise CurationError(f"{path}: {len(lines)} non-empty lines, expected 5 (scene seq first last, then a 4x4 pose)")
    return _read_matrix_rows(path, lines[1:], 2)


def _threedmatch_poses(folder: Path, files: dict[int, Path], spec, tolerance: float) -> tuple[dict, dict, dict]:
    """(fragment -> pose, the poses' provenance, dropped counts)."""
    infos = {n: p.with_name(f"cloud_bin_{n}.info.txt") for n, p in files.items()}
    present = [n for n, info in infos.items() if info.is_file()]
    log = Path(spec.poses) if spec.poses is not None else folder / "gt.log"
    if present and (len(present) == len(files) or not log.is_file()):
        missing = [n for n in files if n not in present]
        if missing:
            raise CurationError(f"{infos[missing[0]]}: not found (the scene's other fragments have info files; "
                                f"{len(missing)} missing)")
        poses = {n: read_info(infos[n]) for n in files}
        check_poses(np.array(list(poses.values())), [str(infos[n]) for n in files])
        return poses, {"poses_format": "3dmatch-info", "poses_file": str((folder / "cloud_bin_N.info.txt").resolve())}, {}
    if not log.is_file():
        raise CurationError(f"{log}: no fragment poses (neither cloud_bin_N.info.txt beside the fragments nor gt.log)")
    headers, transforms, where = read_log_blocks(log)
    check_poses(transforms, where)
    pairs = [Pair(int(i), int(j), transforms[k], where[k]) for k, (i, j, _) in enumerate(headers)]
    poses, unreached = resolve_poses(list(files), pairs, tolerance)
    dropped = {"not_connected_by_pairs": len(unreached)} if unreached else {}
    if unreached:
        print(f"curate: warning: {log}: fragments {', '.join(map(str, unreached))} are connected to the others by no "
              f"pair: dropped", file=sys.stderr)
    return poses, {"poses_format": "3dmatch-gt.log", "poses_file": str(log.resolve()), "pairs": len(pairs)}, dropped


def _nss_poses(root: Path, graph: dict, path: Path, tolerance: float) -> tuple[dict, dict[int, Path], dict]:
    """(node id -> pose, node id -> fragment file, provenance) of one NSS scene graph."""
    folder = root / "pointclouds" if (root / "pointclouds").is_dir() else root
    poses, files = {}, {}
    for k, node in enumerate(graph["nodes"]):
        where = f"{path}: scene {graph['name']} node {k}"
        try:
            node_id, name = int(node["id"]), str(node["name"])
            pose = np.array(node["tsfm"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as e:
            raise CurationError(f"{where}: needs id, name and a 4x4 tsfm ({type(e).__name__} {e})") from None
        if pose.shape != (4, 4):
            raise CurationError(f"{where}: tsfm of shape {pose.shape}, expected 4x4")
        if node_id in poses:
            raise CurationError(f"{where}: node id {node_id} given twice")
        if not (folder / name).is_file():
            raise CurationError(f"{folder / name}: fragment of {where} not found")
        check_poses(pose[None], [where])
        poses[node_id], files[node_id] = pose, folder / name
    ids = sorted(poses)
    for k, edge in enumerate(graph.get("edges") or []):
        where = f"{path}: scene {graph['name']} edge {k}"
        try:
            s, t, transform = int(edge["source"]), int(edge["target"]), np.array(edge["tsfm"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as e:
            raise CurationError(f"{where}: needs source, target and a 4x4 tsfm ({type(e).__name__} {e})") from None
        if s not in poses or t not in poses or transform.shape != (4, 4):
            raise CurationError(f"{where}: source {s} / target {t} not among the nodes, or tsfm not 4x4")
        error = np.abs(np.linalg.inv(poses[s]) @ poses[t] - transform).max()
        if not error <= tolerance:
            raise CurationError(f"{where}: edge {s} -> {t} disagrees with its nodes' poses by {error:.3g} "
                                f"(> recording.pair_tolerance {tolerance:g})")
    return {i: poses[i] for i in ids}, {i: files[i] for i in ids}, {
        "poses_format": "nss-pose-graph", "poses_file": str(path.resolve()), "edges": len(graph.get("edges") or [])}


class FragmentSource(ScanFileSource):
    """The fragments of one scene, each a frame with its resolved pose, gravity-aligned (module docstring)."""

    deskewed = True  # fused fragments: nothing to deskew

    def __init__(self, spec):
        self.dataset, self.sequence = spec.dataset, spec.sequence
        sequences = fragment_sequences(spec.root)
        if spec.sequence not in sequences:
            raise CurationError(f"{spec.root}: no scene {spec.sequence!r} (available: {', '.join(sequences)})")
        self.layout, place = sequences[spec.sequence]
        tolerance = float(recording_value(spec, "pair_tolerance", RecordingConfig.pair_tolerance))
        self.dropped: dict = {}
        if self.layout == "3dmatch":
            self.root = place
            files = _fragment_files(place)
            poses, self.provenance, self.dropped = _threedmatch_poses(place, files, spec, tolerance)
        else:
            self.root = Path(spec.root)
            graph = _nss_graphs(self.root)[spec.sequence][0]
            poses, files, self.provenance = _nss_poses(self.root, graph, place, tolerance)
        self.fragment_ids = sorted(poses)
        if not self.fragment_ids:
            raise CurationError(f"{place}: scene {spec.sequence} has no fragments")
        self.scan_files = [files[n] for n in self.fragment_ids]
        world_from_fragment = np.array([poses[n] for n in self.fragment_ids])
        self._poses, self.gravity = gravity_align(recording_value(spec, "up", "auto"), world_from_fragment,
                                                  lambda: self._floor_points(world_from_fragment))
        self._poses.setflags(write=False)
        self._times = None

    def _floor_points(self, world_from_fragment: np.ndarray) -> np.ndarray:
        frames = np.unique(np.linspace(0, len(self) - 1, min(FLOOR_FRAGMENTS, len(self))).astype(int))
        parts = [self._read_scan(int(i)).points[::7].astype(np.float64) @ world_from_fragment[i, :3, :3].T
                 + world_from_fragment[i, :3, 3] for i in frames]
        return np.concatenate(parts)

    def __len__(self) -> int:
        return len(self.scan_files)

    def read(self, index: int) -> Frame:
        cloud = self._read_scan(index)
        return Frame(index=index, time=float("nan"), pose=self._poses[index].copy(), points=cloud.points)

    def describe(self) -> dict:
        return {
            "dataset": self.dataset,
            "sequence": self.sequence,
            "layout": f"fragments-{self.layout}",
            "root": str(self.root.resolve()),
            "frames": len(self),
            "fragment_ids": self.fragment_ids,
            **self.provenance,
            "pose_convention": "fragment-to-world",
            "gravity": self.gravity,
            "dropped": dict(self.dropped),
            "deskewed": self.deskewed,
        }


register(SourceType(
    name="fragments",
    summary="fused fragments with poses: 3DMatch cloud_bin_N.ply + .info.txt or gt.log; NSS pose-graph JSON + .ply",
    sequences=lambda root: list(fragment_sequences(root)),
    open=FragmentSource,
    prepare=prepare_recording,
    options=(SourceOption("--pair-tolerance", "pair_tolerance", "fragments: largest entry by which a pairwise "
                          "transform may differ from the resolved poses (--up above applies to fragments too)",
                          type=float),),
))
