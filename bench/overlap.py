"""Submap voxel-key unions (the submap search's dominant cost at KITTI's F_max = 600) against np.unique,
the overlap matrix (sparse indicator product) against pair-by-pair intersections, and a submap view's
keys per proposal from IntervalKeys' cached blocks against uniting its F keyframes (--sequence keyframes,
--proposals random views of each F, after one pass that fills the block cache).

    python -m bench.overlap [--keys 30000] [--step 3000] [--keyframes 10 100 600] [--views 8 16 48] [--repeat 3]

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
