"""Submap voxel-key unions (the submap search's dominant cost at KITTI's F_max = 600) against np.unique,
the overlap matrix (sparse indicator product) against pair-by-pair intersections, and a submap view's
keys per proposal from IntervalKeys' cached blocks against uniting its F keyframes (--sequence keyframes,
--proposals random views of each F, after one pass that fills the block cache), and a submap view's points
(the sample stage's accumulation) from ViewBlocks' cached blocks against voxelizing its F keyframes, as
open3d's voxel_down_sample did before the world-anchored grid, and as accumulate_view does from scratch
(--points per keyframe on a drive 0.5 m per keyframe, --accumulate-sequence keyframes).

    python -m bench.overlap [--keys 30000] [--step 3000] [--keyframes 10 100 600] [--views 8 16 48] [--repeat 3]
                            [--points 10000] [--accumulate-sequence 900]

Each keyframe's keys are the sorted unique keys of a window that slides by --step keys per keyframe
(consecutive keyframes share most voxels, as on a drive). Prints, per submap length, the time of
curate.stages.overlap.union_keys and of np.unique over the same concatenation (best of --repeat), and the ratio.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from curate.stages.interval_keys import IntervalKeys
from curate.stages.overlap import overlap_matrix, overlap_ratio, union_keys
from curate.stages.view_blocks import ViewBlocks
from curate.stages.views import accumulate_view


def keyframe_keys(count: int, keys: int, step: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [np.unique(rng.integers(i * step, i * step + 2 * keys, size=keys)).astype(np.int64) for i in range(count)]


def best_of(repeat: int, fn) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--keys", type=int, default=30000, help="voxel keys per keyframe")
    p.add_argument("--step", type=int, default=3000, help="new keys per keyframe")
    p.add_argument("--keyframes", type=int, nargs="+", default=[10, 100, 600])
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--views", type=int, nargs="+", default=[8, 16, 48], help="views of an overlap matrix")
    p.add_argument("--sequence", type=int, default=1200, help="keyframes of the sequence for the per-proposal table")
    p.add_argument("--proposals", type=int, default=20)
    p.add_argument("--points", type=int, default=10000, help="points per keyframe for the accumulation table")
    p.add_argument("--accumulate-sequence", type=int, default=900, help="keyframes of the accumulation table's drive")
    p.add_argument("--accumulate-views", type=int, default=4, help="views of each F timed in the accumulation table")
    args = p.parse_args()
    print("| keyframes | input keys | union keys | union_keys [s] | np.unique [s] | ratio |")
    print("|---|---|---|---|---|---|")
    for count in args.keyframes:
        parts = keyframe_keys(count, args.keys, args.step)
        ours = best_of(args.repeat, lambda: union_keys(parts))
        baseline = best_of(args.repeat, lambda: np.unique(np.concatenate(parts)))
        union = union_keys(parts)
        assert np.array_equal(union, np.unique(np.concatenate(parts)))
        print(f"| {count} | {sum(map(len, parts)):,} | {len(union):,} | {ours:.3f} | {baseline:.3f} | {baseline / ours:.1f}x |")

    print("\n| views | keys per view | overlap_matrix [ms] | pairwise overlap_ratio [ms] | ratio |")
    print("|---|---|---|---|---|")
    for count in args.views:
        parts = keyframe_keys(count, args.keys, args.step)
        ours = best_of(args.repeat, lambda: overlap_matrix(parts))
        baseline = best_of(args.repeat, lambda: pairwise_matrix(parts))
        assert np.array_equal(overlap_matrix(parts), pairwise_matrix(parts))
        print(f"| {count} | {args.keys:,} | {1e3 * ours:.1f} | {1e3 * baseline:.1f} | {baseline / ours:.1f}x |")

    print(f"\n| F | view keys per proposal, IntervalKeys [ms] | uniting F keyframes [ms] | ratio |")
    print("|---|---|---|---|")
    sequence = keyframe_keys(args.sequence, args.keys, args.step)
    intervals = IntervalKeys(len(sequence), lambda i: sequence[i])
    rng = np.random.default_rng(1)
    for count in args.keyframes:
        starts = rng.integers(0, len(sequence) - count + 1, size=args.proposals)
        for start in starts:  # the blocks a run of proposals has built by then
            intervals.union(int(start), count)
        ours = best_of(args.repeat, lambda: [intervals.union(int(s), count) for s in starts]) / len(starts)
        baseline = best_of(args.repeat, lambda: [union_keys(sequence[s:s + count]) for s in starts]) / len(starts)
        print(f"| {count} | {1e3 * ours:.2f} | {1e3 * baseline:.2f} | {baseline / ours:.1f}x |")

    print(f"\n| F | view points | ViewBlocks per view [s] | accumulate_view from scratch [s] "
          f"| open3d voxel_down_sample (before) [s] | before / ViewBlocks |")
    print("|---|---|---|---|---|---|")
    clouds, poses = drive_clouds(args.accumulate_sequence, args.points)
    blocks = ViewBlocks(lambda f: (clouds[f], poses[f]), voxel_size=0.25)
    for count in args.keyframes:
        starts = rng.integers(0, len(clouds) - count + 1, size=args.accumulate_views)
        views = [list(range(s, s + count)) for s in starts]
        for view in views:  # the blocks a run of views has built by then
            blocks.view(view, poses[view[count // 2]])
        ours = best_of(args.repeat, lambda: [blocks.view(v, poses[v[count // 2]]) for v in views]) / len(views)
        scratch = best_of(args.repeat, lambda: [accumulate_view([clouds[f] for f in v], [poses[f] for f in v], count // 2, 0.25)
                                      for v in views]) / len(views)
        before = best_of(args.repeat, lambda: [open3d_accumulation([clouds[f] for f in v], [poses[f] for f in v], count // 2, 0.25)
                                     for v in views]) / len(views)
        assert np.array_equal(blocks.view(views[0], poses[views[0][count // 2]]),
                              accumulate_view([clouds[f] for f in views[0]], [poses[f] for f in views[0]], count // 2, 0.25))
        size = len(blocks.view(views[0], poses[views[0][count // 2]]))
        print(f"| {count} | {size:,} | {ours:.3f} | {scratch:.3f} | {before:.3f} | {before / ours:.1f}x |")


def drive_clouds(count: int, points: int, seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Keyframes 0.5 m apart along x, each seeing `points` points of a street (ground and two facades,
    on a 5 cm lattice so that neighbouring keyframes see the same surfaces) within 40 m, in its sensor frame."""
    rng = np.random.default_rng(seed)
    clouds, poses = [], []
    for i in range(count):
        x = 0.5 * i
        along = rng.uniform(x - 40, x + 40, points)
        surface = rng.integers(0, 3, points)  # ground, left facade, right facade
        across = np.where(surface == 0, rng.uniform(-10, 10, points), np.where(surface == 1, -10.0, 10.0))
        height = np.where(surface == 0, 0.0, rng.uniform(0, 8, points))
        world = np.round(np.stack([along, across, height], axis=1) / 0.05) * 0.05
        pose = np.eye(4)
        pose[:3, 3] = [x, 0.0, 1.7]
        clouds.append((world - pose[:3, 3]).astype(np.float32))
        poses.append(pose)
    return clouds, poses


def open3d_accumulation(points_list, poses, reference, voxel_size) -> np.ndarray:
    """A submap view as accumulate_view made it before the world-anchored grid: the keyframes in the
    reference frame, voxelized by open3d (grid at the cloud's bounds)."""
    import open3d as o3d

    world_from_reference = np.asarray(poses[reference], dtype=np.float64)
    chunks = []
    for points, pose in zip(points_list, poses):
        reference_from_sensor = np.linalg.solve(world_from_reference, np.asarray(pose, dtype=np.float64))
        chunks.append(points.astype(np.float64) @ reference_from_sensor[:3, :3].T + reference_from_sensor[:3, 3])
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(chunks)))
    return np.asarray(cloud.voxel_down_sample(voxel_size).points, dtype=np.float32)


def pairwise_matrix(parts: list[np.ndarray]) -> np.ndarray:
    """The overlap matrix pair by pair (the former overlap_matrix)."""
    n = len(parts)
    matrix = np.eye(n)
    for a in range(n):
        for b in range(a + 1, n):
            matrix[a, b] = matrix[b, a] = overlap_ratio(parts[a], parts[b])
    return matrix


if __name__ == "__main__":
    main()
