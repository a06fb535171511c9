"""IntervalKeys: a run of keyframes' voxel keys from cached power-of-two blocks equals their plain union."""

import numpy as np
import pytest

from curate.stages.interval_keys import IntervalKeys, blocks_of
from curate.stages.overlap import union_keys


def drive(n: int, keys: int = 300, step: int = 40, seed: int = 0) -> list[np.ndarray]:
    r = np.random.default_rng(seed)
    return [np.unique(r.integers(i * step, i * step + 3 * keys, size=keys)).astype(np.int64) for i in range(n)]


@pytest.mark.parametrize("start,stop", [(0, 1), (3, 4), (0, 16), (5, 600), (1, 1000), (7, 8), (511, 513)])
def test_blocks_tile_the_interval_in_order(start, stop):
    blocks = blocks_of(start, stop)
    covered = [p for level, index in blocks for p in range(index << level, (index + 1) << level)]
    assert covered == list(range(start, stop))
    assert len(blocks) <= 2 * max(1, int(np.log2(stop - start)) + 1)


def test_union_equals_the_keyframes_union():
    keyframes = drive(700)
    intervals = IntervalKeys(len(keyframes), lambda i: keyframes[i])
    r = np.random.default_rng(1)
    for _ in range(40):
        length = int(r.integers(1, 601))
        start = int(r.integers(0, len(keyframes) - length + 1))
        np.testing.assert_array_equal(intervals.union(start, length), union_keys(keyframes[start:start + length]))


def test_a_proposal_does_not_reload_its_keyframes():
    keyframes = drive(640)
    loads = []
    intervals = IntervalKeys(len(keyframes), lambda i: loads.append(i) or keyframes[i])
    intervals.union(20, 600)
    first = len(loads)
    intervals.union(20, 600)
    intervals.union(21, 598)
    # The first union builds the blocks once; the next ones load only unaligned ends' keyframes.
    assert first <= 640 and len(loads) - first <= 2 * 10


def test_the_block_cache_is_bounded():
    keyframes = drive(256, keys=20)
    intervals = IntervalKeys(len(keyframes), lambda i: keyframes[i], cache_bytes=20_000)
    for start in range(0, 200, 7):
        np.testing.assert_array_equal(intervals.union(start, 50), union_keys(keyframes[start:start + 50]))
    assert 0 < sum(b.nbytes for b in intervals._blocks.values()) == intervals._held <= 20_000


def test_bad_intervals_are_refused():
    intervals = IntervalKeys(10, lambda i: np.zeros(0, np.int64))
    for start, length in [(0, 0), (-1, 3), (8, 3)]:
        with pytest.raises(ValueError, match="not a run"):
            intervals.union(start, length)
    with pytest.raises(ValueError, match="cache_bytes"):
        IntervalKeys(10, lambda i: np.zeros(0, np.int64), cache_bytes=-1)
