"""Pairwise transforms to one pose per fragment, with a check that the pairs agree.

A pair (i, j, T) says T maps fragment j's points into fragment i's frame (3DMatch's gt.log block `i j`,
NSS's edge source i -> target j): world_from_j = world_from_i @ T. The poses are resolved along a
breadth-first spanning tree of the largest connected set of fragments (ties: the one holding the lowest
fragment number), rooted at its lowest-numbered fragment (pose identity: the world is that fragment's frame).
Every pair, tree or not, is then checked against the resolved poses: the largest entry of
inv(world_from_i) @ world_from_j - T above `tolerance` is a one-line error naming the pair's place in its file.
Fragments outside that set have no pose relative to it and are returned as unreached.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from ..errors import CurationError


@dataclass(frozen=True)
class Pair:
    i: int
    j: int
    transform: np.ndarray  # (4, 4): fragment j's frame -> fragment i's frame
    where: str  # "file:line" (or the edge's place) for errors


def resolve_poses(fragments: list[int], pairs: list[Pair], tolerance: float) -> tuple[dict[int, np.ndarray], list[int]]:
    """(fragment -> world_from_fragment for the resolved set, the fragments left unreached)."""
    known = set(fragments)
    neighbours: dict[int, list[tuple[int, np.ndarray]]] = {f: [] for f in fragments}
    for pair in pairs:
        for end in (pair.i, pair.j):
            if end not in known:
                raise CurationError(f"{pair.where}: pair {pair.i} {pair.j} names fragment {end}, which has no cloud")
        if pair.i == pair.j:
            raise CurationError(f"{pair.where}: pair {pair.i} {pair.j} relates a fragment to itself")
        neighbours[pair.i].append((pair.j, pair.transform))
        neighbours[pair.j].append((pair.i, np.linalg.inv(pair.transform)))
    components, seen = [], set()
    for start in sorted(fragments):
        if start in seen:
            continue
        poses = {start: np.eye(4)}
        queue = deque([start])
        while queue:
            a = queue.popleft()
            for b, a_from_b in neighbours[a]:
                if b not in poses:
                    poses[b] = poses[a] @ a_from_b
                    queue.append(b)
        seen.update(poses)
        components.append(poses)
    poses = max(components, key=len)  # the first (lowest start) among the largest
    for pair in pairs:
        if pair.i in poses:
            error = np.abs(np.linalg.inv(poses[pair.i]) @ poses[pair.j] - pair.transform).max()
            if not error <= tolerance:
                raise CurationError(f"{pair.where}: pair {pair.i} {pair.j} disagrees with the poses the other pairs give "
                                    f"by {error:.3g} (> recording.pair_tolerance {tolerance:g})")
    return poses, sorted(known - set(poses))
