"""Voxel keys of a run of consecutive keyframes (a submap view in the search), without re-uniting its
F keyframes for every proposal.

The keyframe list is covered by aligned power-of-two blocks ([j 2^k, (j + 1) 2^k)); a block's keys are
the union of its two halves', computed once and kept in an LRU bounded in bytes (the blocks of a
600-keyframe view hold millions of keys). An interval [s, s + F) is the
union of at most 2 log2 F blocks, so a proposal merges a few arrays of about the view's own size
instead of loading and merging F keyframes (F = 600 for KITTI's submaps).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable

import numpy as np

from .overlap import merge_sorted_runs, union_keys


class IntervalKeys:
    def __init__(self, n_keyframes: int, keyframe_keys: Callable[[int], np.ndarray], cache_bytes: int = 512 << 20):
        """keyframe_keys(position): sorted unique int64 keys of the keyframe at that list position."""
        if cache_bytes < 0:
            raise ValueError(f"interval keys: cache_bytes must be non-negative, got {cache_bytes}")
        self.n = int(n_keyframes)
        self._keyframe_keys = keyframe_keys
        self._blocks: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self._cache_bytes = cache_bytes
        self._held = 0  # bytes in self._blocks

    def union(self, start: int, length: int) -> np.ndarray:
        """Sorted unique keys of keyframes [start, start + length)."""
        if length < 1 or start < 0 or start + length > self.n:
            raise ValueError(f"interval keys: [{start}, {start + length}) is not a run of the {self.n} keyframes")
        return merge_sorted_runs([self._block(level, index) for level, index in blocks_of(start, start + length)])

    def _block(self, level: int, index: int) -> np.ndarray:
        if level == 0:
            return union_keys([self._keyframe_keys(index)])  # checked: they come from the caller
        hit = self._blocks.get((level, index))
        if hit is not None:
            self._blocks.move_to_end((level, index))
            return hit
        keys = merge_sorted_runs([self._block(level - 1, 2 * index), self._block(level - 1, 2 * index + 1)])
        self._blocks[(level, index)] = keys
        self._held += keys.nbytes
        while self._held > self._cache_bytes:
            self._held -= self._blocks.popitem(last=False)[1].nbytes
        return keys


def blocks_of(start: int, stop: int) -> list[tuple[int, int]]:
    """The fewest aligned blocks (level, index), block = [index 2^level, (index + 1) 2^level), that
    tile [start, stop), in order."""
    blocks = []
    while start < stop:
        level = 0
        # The largest aligned block that starts at `start` and ends by `stop`.
        while start % (2 << level) == 0 and start + (2 << level) <= stop:
            level += 1
        blocks.append((level, start >> level))
        start += 1 << level
    return blocks
