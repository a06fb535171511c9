"""Submap views from cached blocks of keyframes, so that a view of F keyframes is not voxelized from its
F keyframes' points again for every view (F = 600 for KITTI's submaps).

Blocks are aligned power-of-two runs of frame indices ([j 2^k, (j + 1) 2^k)) holding the keyframes of
the view that fall in them: a view's keyframes are a run of the sequence's keyframe list, so a block
lying inside a view holds the same keyframes in every view that contains it. A block's VoxelSums are
the merge of its two halves', computed once and kept in an LRU bounded in bytes, keyed by the exact
keyframes they hold. A view is the merge of at most 2 log2(frame span) blocks, and because the sums
are integers (stages.views) it equals accumulate_view over its keyframes to the last bit.
"""

from __future__ import annotations

from bisect import bisect_left
from collections import OrderedDict
from collections.abc import Callable, Sequence

import numpy as np

from .interval_keys import blocks_of
from .views import VoxelSums, keyframe_voxel_sums, merge_voxel_sums, view_points


class ViewBlocks:
    def __init__(self, keyframe: Callable[[int], tuple[np.ndarray, np.ndarray]], voxel_size: float,
                 cache_bytes: int = 256 << 20):
        """keyframe(frame) -> ((P, 3) sensor-frame points, (4, 4) world-from-sensor pose)."""
        if voxel_size <= 0:
            raise ValueError(f"view blocks: voxel_size must be positive, got {voxel_size}")
        if cache_bytes < 0:
            raise ValueError(f"view blocks: cache_bytes must be non-negative, got {cache_bytes}")
        self._keyframe = keyframe
        self.voxel_size = float(voxel_size)
        self._blocks: OrderedDict[tuple[int, ...], VoxelSums] = OrderedDict()
        self._cache_bytes = cache_bytes
        self._held = 0  # bytes in self._blocks

    def view(self, frames: Sequence[int], world_from_view: np.ndarray) -> np.ndarray:
        """(V, 3) float32: accumulate_view of the keyframes `frames` (ascending frame indices) in the
        frame whose world-from-frame pose is given."""
        frames = [int(f) for f in frames]
        if not frames or frames[0] < 0 or any(b <= a for a, b in zip(frames, frames[1:])):
            raise ValueError(f"view blocks: a view's frames must be ascending non-negative indices, got {frames[:8]}")
        parts = [self._block(members) for members in _members_by_block(frames)]
        return view_points(merge_voxel_sums(parts), world_from_view, self.voxel_size)

    def _block(self, members: tuple[int, ...]) -> VoxelSums:
        if len(members) == 1:
            return keyframe_voxel_sums(*self._keyframe(members[0]), self.voxel_size)
        hit = self._blocks.get(members)
        if hit is not None:
            self._blocks.move_to_end(members)
            return hit
        # The block's halves: its members below and above the first frame index that starts a half.
        split = _half_start(members[0], members[-1])
        cut = bisect_left(members, split)
        sums = merge_voxel_sums([self._block(members[:cut]), self._block(members[cut:])])
        self._blocks[members] = sums
        self._held += sums.nbytes
        while self._held > self._cache_bytes:
            self._held -= self._blocks.popitem(last=False)[1].nbytes
        return sums


def _members_by_block(frames: list[int]) -> list[tuple[int, ...]]:
    """The view's frames grouped by the aligned blocks that tile [first, last + 1) (empty ones left out)."""
    groups = []
    for level, index in blocks_of(frames[0], frames[-1] + 1):
        lo, hi = index << level, (index + 1) << level
        members = tuple(frames[bisect_left(frames, lo):bisect_left(frames, hi)])
        if members:
            groups.append(members)
    return groups


def _half_start(first: int, last: int) -> int:
    """The start of the upper half of the smallest aligned block holding frames first < last."""
    level = (first ^ last).bit_length()  # the smallest aligned block [j 2^level, (j + 1) 2^level) holding both
    return (last >> (level - 1)) << (level - 1)
