"""Acceptance rates of Algorithm 2 (curate.stages.search) per proposal and F rule, with the KITTI presets,
and the search's seconds per attempt at fixed F.

    python -m bench.search [--keyframes 2000] [--targets 40] [--seed 0] [--band 40] [--timing-frames 8 60 600]

A drive on a closed loop of --keyframes keyframes 0.5 m apart (KITTI's keyframe spacing), each keyframe
seeing a 40 m wide band of ground around it (voxel keys at the preset's v_overlap, world frame). For the
KITTI scan and submap presets and each combination of proposal ("local", "uniform") and F rule ("gaussian",
"uniform"), prints the accepted samples over the targets, the accepted share of all attempts, the rejection
reasons, and the mean F of the accepted views. Synthetic geometry: the rates compare the rules, they are not
KITTI's own.

Then, for the KITTI submap preset with F fixed at each --timing-frames value (local proposal), the
milliseconds per attempt of the search as the pipeline runs it (stages.sequence_search: keys from
IntervalKeys, asked for only once an attempt's centres pass) against the same search asking for every
view's keys as it places it (the search before `centre`), in one run; both give the same samples.
Run against an older tree, whose search_samples has no `centre`, it prints the second column alone:
`PYTHONPATH=OLD python -c "import runpy; runpy.run_path('bench/search.py', run_name='__main__')" ARGS`.
"""

from __future__ import annotations

import argparse
import inspect
import time
from dataclasses import replace
from functools import lru_cache

import numpy as np

from curate.config import build_config
from curate.stages.interval_keys import IntervalKeys
from curate.stages.overlap import union_keys, voxel_keys
from curate.stages.search import ViewGeometry, search_samples


def loop_drive(n_keyframes: int, spacing: float, voxel: float, band: float = 40.0):
    """Keyframe positions on a circle, a geometry(start, length) of the union of their ground bands
    (`band` metres wide) and the keyframe_keys(i) it unites."""
    radius = n_keyframes * spacing / (2 * np.pi)
    angles = np.arange(n_keyframes) * spacing / radius
    positions = np.stack([radius * np.cos(angles), radius * np.sin(angles), np.zeros(n_keyframes)], axis=1)
    side = np.arange(-band / 2, band / 2, voxel / 2)
    offsets = np.stack(np.meshgrid(side, side), -1).reshape(-1, 2)

    @lru_cache(maxsize=None)
    def keyframe_keys(i: int) -> np.ndarray:
        ground = np.c_[positions[i, :2] + offsets, np.zeros(len(offsets))]
        return voxel_keys(ground, voxel)

    @lru_cache(maxsize=None)
    def geometry(start: int, length: int) -> ViewGeometry:
        keys = union_keys([keyframe_keys(i) for i in range(start, start + length)])
        return ViewGeometry(keys, positions[start:start + length].mean(axis=0))

    return positions, geometry, keyframe_keys


def attempt_timing(n_keyframes: int, frames: list[int], targets: int, seed: int, band: float) -> None:
    """ms per attempt at fixed F: keys only for attempts whose centres pass, against keys for every view placed."""
    config = build_config("kitti", "submap")
    voxel = config.search.overlap_voxel(config.features.voxel_size)
    positions, _, keyframe_keys = loop_drive(n_keyframes, 0.5, voxel, band)
    for i in range(n_keyframes):
        keyframe_keys(i)  # the store's keys are read before the search in both
    print(f"\nKITTI submap preset, local proposal, {n_keyframes} keyframes, {band:g} m ground band, "
          f"{len(keyframe_keys(0))} keys per keyframe")
    print("| F | attempts | attempts needing keys | ms per attempt | keys for every view placed [ms] | ratio |")
    print("|---|---|---|---|---|---|")
    for count in frames:
        cfg = replace(config.search, f_min=count, f_max=count)
        runs = {}
        has_centre = "centre" in inspect.signature(search_samples).parameters
        for lazy in (True, False) if has_centre else (False,):
            interval_keys = IntervalKeys(n_keyframes, keyframe_keys)  # a fresh block cache for each, as a run has
            asked = []

            def centre(start: int, length: int) -> np.ndarray:
                return positions[start:start + length].mean(axis=0)

            def geometry(start: int, length: int) -> ViewGeometry:
                asked.append(start)
                return ViewGeometry(interval_keys.union(start, length), centre(start, length))

            t0 = time.perf_counter()
            result = search_samples(n_keyframes, geometry, cfg, np.random.default_rng(seed), positions, target=targets,
                                    proposal="local", **({"centre": centre} if lazy else {}))
            runs[lazy] = (time.perf_counter() - t0, result, len(asked))
        eager_s, eager, eager_asked = runs[False]
        lazy_s, result, asked = runs.get(True, (float("nan"), eager, eager_asked))
        assert [s.intervals for s in result.samples] == [s.intervals for s in eager.samples]
        needing = len(result.samples) + result.rejections.get("disconnected", 0)
        print(f"| {count} | {result.attempts} | {needing} ({asked} views) | {1e3 * lazy_s / result.attempts:.2f} "
              f"| {1e3 * eager_s / result.attempts:.2f} | {eager_s / lazy_s:.1f}x |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--keyframes", type=int, default=2000)
    p.add_argument("--targets", type=int, default=40, help="target samples per run")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--band", type=float, default=40.0, help="metres of ground each keyframe sees (square side)")
    p.add_argument("--timing-frames", type=int, nargs="*", default=[8, 60, 600], help="F of the timing table")
    p.add_argument("--timing-targets", type=int, default=20)
    args = p.parse_args()
    print(f"{'kind':7} {'proposal':8} {'F':8} {'accepted':>9} {'per attempt':>11} {'mean F':>7}  rejections")
    for kind in ("scan", "submap"):
        config = build_config("kitti", kind)
        positions, geometry, _ = loop_drive(args.keyframes, 0.5, config.search.overlap_voxel(config.features.voxel_size),
                                            args.band)
        for proposal in ("local", "uniform"):
            for frames in ("gaussian", "uniform"):
                if kind == "scan" and frames == "uniform":
                    continue  # F = 1: the rule does not apply
                cfg = replace(config.search, frames=frames)
                result = search_samples(args.keyframes, geometry, cfg, np.random.default_rng(args.seed), positions,
                                        target=args.targets, proposal=proposal)
                lengths = [n for s in result.samples for _, n in s.intervals]
                print(f"{kind:7} {proposal:8} {frames:8} {len(result.samples):4}/{result.targets:<4} "
                      f"{len(result.samples) / max(result.attempts, 1):11.3f} "
                      f"{np.mean(lengths) if lengths else float('nan'):7.1f}  {dict(sorted(result.rejections.items()))}")
    if args.timing_frames:
        attempt_timing(args.keyframes, args.timing_frames, args.timing_targets, args.seed, args.band)


if __name__ == "__main__":
    main()
