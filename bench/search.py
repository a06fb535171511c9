"""Acceptance rates of Algorithm 2 (curate.stages.search) per proposal and F rule, with the KITTI presets.

    python -m bench.search [--keyframes 2000] [--targets 40] [--seed 0]

A drive on a closed loop of --keyframes keyframes 0.5 m apart (KITTI's keyframe spacing), each keyframe
seeing a 40 m wide band of ground around it (voxel keys at the preset's v_overlap, world frame). For the
KITTI scan and submap presets and each combination of proposal ("local", "uniform") and F rule ("gaussian",
"uniform"), prints the accepted samples over the targets, the accepted share of all attempts, the rejection
reasons, and the mean F of the accepted views. Synthetic geometry: the rates compare the rules, they are not
KITTI's own.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from functools import lru_cache

import numpy as np

from curate.config import build_config
from curate.stages.overlap import union_keys, voxel_keys
from curate.stages.search import ViewGeometry, search_samples


def loop_drive(n_keyframes: int, spacing: float, voxel: float):
    """Keyframe positions on a circle and a geometry(start, length) of the union of their ground bands."""
    radius = n_keyframes * spacing / (2 * np.pi)
    angles = np.arange(n_keyframes) * spacing / radius
    positions = np.stack([radius * np.cos(angles), radius * np.sin(angles), np.zeros(n_keyframes)], axis=1)
    offsets = np.stack(np.meshgrid(np.arange(-20, 20, voxel / 2), np.arange(-20, 20, voxel / 2)), -1).reshape(-1, 2)

    @lru_cache(maxsize=None)
    def keyframe_keys(i: int) -> np.ndarray:
        ground = np.c_[positions[i, :2] + offsets, np.zeros(len(offsets))]
        return voxel_keys(ground, voxel)

    @lru_cache(maxsize=None)
    def geometry(start: int, length: int) -> ViewGeometry:
        keys = union_keys([keyframe_keys(i) for i in range(start, start + length)])
        return ViewGeometry(keys, positions[start:start + length].mean(axis=0))

    return positions, geometry


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--keyframes", type=int, default=2000)
    p.add_argument("--targets", type=int, default=40, help="target samples per run")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    print(f"{'kind':7} {'proposal':8} {'F':8} {'accepted':>9} {'per attempt':>11} {'mean F':>7}  rejections")
    for kind in ("scan", "submap"):
        config = build_config("kitti", kind)
        positions, geometry = loop_drive(args.keyframes, 0.5, config.search.overlap_voxel(config.features.voxel_size))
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


if __name__ == "__main__":
    main()
