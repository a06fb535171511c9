"""ViewBlocks: a submap view from cached blocks of keyframes equals accumulate_view over its keyframes, bit for bit."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from curate.stages.view_blocks import ViewBlocks, _half_start, _members_by_block
from curate.stages.views import accumulate_view


def drive(n: int, seed: int = 0, spacing: int = 1):
    """Keyframes at frame indices 0, spacing, 2 spacing, ...: each sees a patch of ground and walls around it."""
    r = np.random.default_rng(seed)
    frames = {}
    for i in range(n):
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_euler("z", 3.0 * i, degrees=True).as_matrix()
        pose[:3, 3] = [0.7 * i, 0.1 * i, 0.01 * i]
        frames[i * spacing] = (r.uniform(-6, 6, size=(300, 3)).astype(np.float32), pose)
    return frames


@pytest.mark.parametrize("spacing", [1, 3])
def test_views_from_blocks_equal_accumulation_from_scratch(spacing):
    frames = drive(70, spacing=spacing)
    order = sorted(frames)
    loads = []
    blocks = ViewBlocks(lambda f: loads.append(f) or frames[f], voxel_size=0.4)
    r = np.random.default_rng(1)
    described = 0
    for _ in range(25):
        length = int(r.integers(1, 40))
        start = int(r.integers(0, len(order) - length + 1))
        view = order[start:start + length]
        described += len(view)
        reference = frames[view[len(view) // 2]][1]
        from_scratch = accumulate_view([frames[f][0] for f in view], [frames[f][1] for f in view], len(view) // 2, 0.4)
        from_blocks = blocks.view(view, reference)
        assert from_blocks.dtype == np.float32
        np.testing.assert_array_equal(from_blocks, from_scratch)
    # Later views reuse the blocks: far fewer keyframe loads than the views' keyframes.
    assert len(loads) < 0.5 * described


def test_a_view_reloads_only_its_unaligned_ends():
    frames = drive(80)
    loads = []
    blocks = ViewBlocks(lambda f: loads.append(f) or frames[f], voxel_size=0.4)
    blocks.view(list(range(3, 67)), frames[35][1])
    first = len(loads)
    blocks.view(list(range(3, 67)), frames[35][1])
    blocks.view(list(range(4, 66)), frames[35][1])
    assert first == 64 and len(loads) - first <= 4


def test_the_block_cache_is_bounded_and_stays_exact():
    frames = drive(64)
    blocks = ViewBlocks(lambda f: frames[f], voxel_size=0.4, cache_bytes=200_000)
    for start in range(0, 40, 5):
        view = list(range(start, start + 24))
        expected = accumulate_view([frames[f][0] for f in view], [frames[f][1] for f in view], 12, 0.4)
        np.testing.assert_array_equal(blocks.view(view, frames[view[12]][1]), expected)
    assert 0 < blocks._held == sum(b.nbytes for b in blocks._blocks.values()) <= 200_000


def test_blocks_group_the_frames_and_halves_split_them():
    # [3, 18) is tiled by [3, 4), [4, 8), [8, 16), [16, 18).
    assert _members_by_block([3, 5, 6, 9, 17]) == [(3,), (5, 6), (9,), (17,)]
    assert _members_by_block(list(range(0, 16))) == [tuple(range(16))]
    assert _half_start(0, 15) == 8 and _half_start(8, 11) == 10 and _half_start(4, 5) == 5


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="voxel_size"):
        ViewBlocks(lambda f: None, voxel_size=0.0)
    with pytest.raises(ValueError, match="cache_bytes"):
        ViewBlocks(lambda f: None, voxel_size=0.4, cache_bytes=-1)
    blocks = ViewBlocks(lambda f: None, voxel_size=0.4)
    for frames in ([], [3, 2], [1, 1], [-1, 0]):
        with pytest.raises(ValueError, match="ascending"):
            blocks.view(frames, np.eye(4))


def test_a_worker_does_not_serve_blocks_of_a_store_written_again(tmp_path):
    from curate.stages.keyframe_store import KeyframeRecord, KeyframeStore
    from curate.tasks import _view_blocks

    def write_store(seed):
        store = KeyframeStore(tmp_path / "store")
        for frame, (points, pose) in drive(8, seed=seed).items():
            store.put_frame(KeyframeRecord(frame, pose, points, np.zeros(0, np.int64), np.zeros(3)))
        return store

    first = write_store(0)
    frames = list(range(8))
    reference = first.frame(4).pose
    before = _view_blocks(first, 0.4).view(frames, reference)
    first.remove()
    second = write_store(1)
    after = _view_blocks(second, 0.4).view(frames, reference)
    records = [second.frame(f) for f in frames]
    np.testing.assert_array_equal(after, accumulate_view([r.points for r in records], [r.pose for r in records], 4, 0.4))
    assert not np.array_equal(before, after)
