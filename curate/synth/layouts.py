"""write_synthetic: the synthetic recording in the KITTI layout, or distorted in the folder layout.

Layouts written under OUT:
- KITTI (distorted=False): sequences/SEQ/velodyne/NNNNNN.bin (float32 x y z intensity),
  sequences/SEQ/calib.txt (realistic Tr), sequences/SEQ/times.txt, poses/SEQ.txt with camera-0 poses
  Tr @ L_k @ inv(Tr), so that inv(Tr) @ P @ Tr gives back the LiDAR poses L_k.
- Folder (distorted=True): sequences/SEQ/scans/NNNNNN.ply (binary; x y z intensity t, float32),
  sequences/SEQ/poses.txt (TUM: t x y z qx qy qz qw of the LiDAR), sequences/SEQ/truth/NNNNNN.npy.
- OUT/synthetic.json: layout, seed, parameters, conventions, version, per-sequence statistics; written
  last, so a recording without it is incomplete.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from rap_model.seeding import rng

from .. import __version__
from ..errors import CurationError
from ..sources.cloud_io import write_kitti_bin, write_ply
from ..sources.kitti import camera_poses_from_lidar
from ..sources.poses_io import write_kitti_poses, write_times, write_tum_poses
from ..sources.synthetic import SYNTHETIC_SUMMARY
from .lidar import LidarModel, frame_times, render_scan, synthetic_sequence

SYNTH_VERSION = 1

# Velodyne-to-camera-0 of the written calib.txt: KITTI's axis convention (camera z = LiDAR x,
# camera x = -LiDAR y, camera y = -LiDAR z) with a KITTI-like lever arm.
CALIB_TR = np.array(
    [
        [0.0, -1.0, 0.0, -0.012],
        [0.0, 0.0, -1.0, -0.054],
        [1.0, 0.0, 0.0, -0.292],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
# Camera projections written for completeness of the layout (KITTI sequence 00's values).
CALIB_P = {
    "P0": "7.188560e+02 0.0 6.071928e+02 0.0 0.0 7.188560e+02 1.852157e+02 0.0 0.0 0.0 1.0 0.0",
    "P1": "7.188560e+02 0.0 6.071928e+02 -3.861448e+02 0.0 7.188560e+02 1.852157e+02 0.0 0.0 0.0 1.0 0.0",
    "P2": "7.188560e+02 0.0 6.071928e+02 4.538225e+01 0.0 7.188560e+02 1.852157e+02 -1.130887e-01 "
    "0.0 0.0 1.0 3.779761e-03",
    "P3": "7.188560e+02 0.0 6.071928e+02 -3.372877e+02 0.0 7.188560e+02 1.852157e+02 2.369057e+00 "
    "0.0 0.0 1.0 4.915215e-03",
}


def _write_sequence(out: Path, sequence: str, frames: int, seed: int, lidar: LidarModel, distorted: bool) -> dict:
    trajectory, scene = synthetic_sequence(seed, sequence, lidar)
    raycaster, reflectivity = scene.raycaster()
    directions = lidar.directions()
    times = frame_times(frames, lidar)
    poses = trajectory.poses(times)
    sequence_dir = out / "sequences" / sequence
    scans = sequence_dir / ("scans" if distorted else "velodyne")
    scans.mkdir(parents=True)
    if distorted:
        (sequence_dir / "truth").mkdir()
    counts = []
    for k, t in enumerate(times):
        noise = rng(seed, sequence, 3, k)
        scan = render_scan(raycaster, reflectivity, lidar, trajectory, float(t), distorted, noise, directions)
        counts.append(len(scan.points))
        if distorted:
            write_ply(
                scans / f"{k:06d}.ply",
                {"x": scan.points[:, 0], "y": scan.points[:, 1], "z": scan.points[:, 2],
                 "intensity": scan.intensity, "t": scan.time_offset},
            )  # fmt: skip
            np.save(sequence_dir / "truth" / f"{k:06d}.npy", scan.truth)
        else:
            write_kitti_bin(scans / f"{k:06d}.bin", scan.points, scan.intensity)
    if distorted:
        write_tum_poses(sequence_dir / "poses.txt", times, poses)
    else:
        write_times(sequence_dir / "times.txt", times)
        tr = " ".join(f"{v:.12e}" for v in CALIB_TR[:3].ravel())
        lines = [f"{key}: {value}" for key, value in CALIB_P.items()] + [f"Tr: {tr}"]
        (sequence_dir / "calib.txt").write_text("\n".join(lines) + "\n")
        (out / "poses").mkdir(exist_ok=True)
        write_kitti_poses(out / "poses" / f"{sequence}.txt", camera_poses_from_lidar(poses, CALIB_TR))
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return {
        "points_per_scan": {"mean": float(np.mean(counts)), "min": int(min(counts)), "max": int(max(counts))},
        "path_length_m": float(steps.sum()),
        "loop_length_m": trajectory.loop_length,
        "objects": scene.counts,
    }


def write_synthetic(
    out: str | Path,
    frames: int = 200,
    seed: int = 0,
    *,
    sequences: tuple[str, ...] = ("00", "01"),
    distorted: bool = False,
    lidar: LidarModel = LidarModel(),
) -> dict:
    """Write the synthetic recording to `out` (see the module docstring); returns the summary."""
    out = Path(out)
    if frames < 1:
        raise CurationError(f"synth: frames must be at least 1 (got {frames})")
    if lidar.columns < 2 or lidar.beams < 1:
        raise CurationError("synth: the LiDAR needs at least 2 columns and 1 beam")
    if len(set(sequences)) != len(sequences) or not sequences:
        raise CurationError(f"synth: sequence names must be distinct and non-empty ({sequences})")
    existing = [out / SYNTHETIC_SUMMARY, out / "poses"] + [out / "sequences" / s for s in sequences]
    taken = [str(p) for p in existing if p.exists()]
    if taken:
        raise CurationError(f"{out}: already holds a recording ({', '.join(taken)}); choose an empty --out")
    out.mkdir(parents=True, exist_ok=True)
    statistics = {s: _write_sequence(out, s, frames, seed, lidar, distorted) for s in sequences}
    summary = {
        "generator": "curate.synth",
        "synth_version": SYNTH_VERSION,
        "software_version": __version__,
        "layout": "folder" if distorted else "kitti",
        "distorted": distorted,
        "seed": seed,
        "frames": frames,
        "sequences": list(sequences),
        "lidar": asdict(lidar),
        "calib_tr": CALIB_TR[:3].ravel().tolist(),
        "conventions": {
            "frame_time": "t_k = (k + 1) / rate_hz, the END of sweep k; the frame pose is the pose at t_k",
            "sweep": "column c fired at t_k - T + c T / (columns - 1), T = 1 / rate_hz: [t_k - T, t_k]",
            "point_time": "field t = firing time - t_k in [-T, 0] (folder layout only)",
            "truth": "truth/NNNNNN.npy: each point in the sensor frame at t_k, same order (folder layout)",
            "poses": "KITTI layout: camera-0 poses, LiDAR = inv(Tr) P Tr; folder layout: TUM LiDAR poses",
        },
        "statistics": statistics,
    }
    (out / SYNTHETIC_SUMMARY).write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    return summary
