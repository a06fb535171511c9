"""A tf buffer for a whole recording: /tf_static edges (constant) and /tf edges (time series).

Each tf edge is parent-from-child (geometry_msgs/TransformStamped: header.frame_id = parent,
child_frame_id = child). A frame has one parent; `lookup(target, source, t)` composes the edges from
`source` up to the deepest common ancestor and down to `target`, interpolating each dynamic edge at t
(SLERP of the rotation, linear translation, as tf2 does) and refusing times outside the span of an
edge's samples (tf2 does not extrapolate either).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...errors import CurationError
from ..poses_io import quaternion_to_matrix
from ..trajectory import increasing_samples, interpolate_pose
from .container import ns_to_seconds


def rigid_matrix(position, quaternion) -> np.ndarray:
    """A 4x4 matrix from message fields with .x .y .z (a Vector3 or Point) and .x .y .z .w (a Quaternion)."""
    out = np.eye(4)
    q = quaternion
    out[:3, :3] = quaternion_to_matrix(np.array([q.x, q.y, q.z, q.w], dtype=np.float64))
    out[:3, 3] = (position.x, position.y, position.z)
    return out


def transform_matrix(transform) -> np.ndarray:
    """geometry_msgs/Transform as a 4x4 matrix."""
    return rigid_matrix(transform.translation, transform.rotation)


def pose_matrix(pose) -> np.ndarray:
    """geometry_msgs/Pose as a 4x4 matrix."""
    return rigid_matrix(pose.position, pose.orientation)


@dataclass
class Edge:
    parent: str
    static: bool
    times: list = field(default_factory=list)  # ns
    matrices: list = field(default_factory=list)
    _sorted: tuple | None = None

    def samples(self) -> tuple[np.ndarray, np.ndarray]:
        """(times [s] strictly increasing, (N, 4, 4)); of equal stamps the last received wins."""
        if self._sorted is None:
            self._sorted = increasing_samples(ns_to_seconds(self.times), np.asarray(self.matrices))
        return self._sorted


class TransformBuffer:
    def __init__(self):
        self.edges: dict[str, Edge] = {}  # child -> edge

    def add(self, message, static: bool, stamp_ns: int | None = None) -> None:
        """Every TransformStamped of a tf2_msgs/TFMessage."""
        for t in message.transforms:
            parent, child = t.header.frame_id.lstrip("/"), t.child_frame_id.lstrip("/")
            edge = self.edges.get(child)
            if edge is None:
                edge = self.edges[child] = Edge(parent, static)
            elif edge.parent != parent:
                raise CurationError(f"tf: frame {child!r} has two parents, {edge.parent!r} and {parent!r}")
            elif edge.static != static:
                raise CurationError(f"tf: edge {parent!r} -> {child!r} is published on both /tf and /tf_static")
            stamp = t.header.stamp.sec * 1_000_000_000 + t.header.stamp.nanosec if stamp_ns is None else stamp_ns
            edge.times.append(stamp)
            edge.matrices.append(transform_matrix(t.transform))
            edge._sorted = None

    @property
    def frames(self) -> set[str]:
        return set(self.edges) | {e.parent for e in self.edges.values()}

    def _ancestors(self, frame: str) -> list[str]:
        path = [frame]
        while path[-1] in self.edges:
            path.append(self.edges[path[-1]].parent)
            if len(path) > len(self.edges) + 1:
                raise CurationError(f"tf: the parents of {frame!r} form a cycle ({' -> '.join(path[:6])} ...)")
        return path

    def root(self, frame: str) -> str:
        return self._ancestors(frame)[-1]

    def chain(self, target: str, source: str) -> tuple[list[str], list[str]]:
        """(frames from source up to the common ancestor, frames from target up to it), each inclusive."""
        known = self.frames
        for name, frame in (("source", source), ("target", target)):
            if frame not in known:
                raise CurationError(f"tf: no frame {frame!r} in /tf or /tf_static (frames: {', '.join(sorted(known)) or 'none'})")
        up, down = self._ancestors(source), self._ancestors(target)
        common = next((f for f in up if f in down), None)
        if common is None:
            raise CurationError(
                f"tf: no chain from {target!r} to {source!r}: {source!r} ends at {up[-1]!r} "
                f"({' -> '.join(up)}), {target!r} at {down[-1]!r} ({' -> '.join(down)})"
            )
        return up[: up.index(common) + 1], down[: down.index(common) + 1]

    def _dynamic(self, target: str, source: str) -> list[Edge]:
        up, down = self.chain(target, source)
        return [self.edges[f] for f in up[:-1] + down[:-1] if not self.edges[f].static]

    def coverage(self, target: str, source: str) -> tuple[float, float]:
        """[first, last] time [s] at which every dynamic edge of the chain has samples around it."""
        spans = [e.samples()[0][[0, -1]] for e in self._dynamic(target, source)]
        if not spans:
            return -np.inf, np.inf
        return max(s[0] for s in spans), min(s[1] for s in spans)

    def sample_times(self, target: str, source: str) -> np.ndarray:
        """The dynamic edges' sample times [s] within the coverage (where the chain changes)."""
        lo, hi = self.coverage(target, source)
        times = np.unique(np.concatenate([e.samples()[0] for e in self._dynamic(target, source)] or [np.zeros(0)]))
        return times[(times >= lo) & (times <= hi)]

    def lookup(self, target: str, source: str, times: np.ndarray) -> np.ndarray:
        """(T, 4, 4) target-from-source at `times` [s]; every time must lie within coverage()."""
        times = np.atleast_1d(np.asarray(times, dtype=np.float64))
        lo, hi = self.coverage(target, source)
        if len(times) and (times.min() < lo or times.max() > hi):
            raise CurationError(f"tf: {target!r} <- {source!r} is known from {lo:.6f} to {hi:.6f} s; "
                                f"asked for {times.min():.6f} .. {times.max():.6f} s")
        up, down = self.chain(target, source)

        def to_ancestor(path: list[str]) -> np.ndarray:
            out = np.tile(np.eye(4), (len(times), 1, 1))
            for frame in path[:-1]:  # child to parent, composed on the left
                edge = self.edges[frame]
                edge_times, matrices = edge.samples()
                step = np.broadcast_to(matrices[-1], out.shape) if edge.static else interpolate_pose(edge_times, matrices, times)
                out = step @ out
            return out

        return np.linalg.solve(to_ancestor(down), to_ancestor(up))
