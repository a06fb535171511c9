"""Time-stamped world-from-sensor poses: sorted samples, SE(3) interpolation, and a trajectory that answers
only within its samples (no extrapolation) for the sources that drop scans outside it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

COVER_TOLERANCE = 1e-6  # s


def increasing_samples(times: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose samples sorted by time, of equal times the last: what interpolate_pose needs."""
    times, poses = np.asarray(times, dtype=np.float64), np.asarray(poses, dtype=np.float64)
    order = np.argsort(times, kind="stable")
    times, poses = times[order], poses[order]
    last = np.append(times[1:] != times[:-1], True)
    return times[last], poses[last]


def interpolate_pose(times: np.ndarray, poses: np.ndarray, t) -> np.ndarray:
    """World-from-sensor pose(s) at time(s) t: SLERP of the rotation and linear translation between
    the neighbouring known poses, continued from the first/last segment outside the known times.

    times: (M,) strictly increasing; poses: (M, 4, 4). Returns (4, 4) for a scalar t, else (T, 4, 4).
    """
    times = np.asarray(times, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or times.shape != (len(poses),) or len(poses) == 0:
        raise ValueError(f"interpolate_pose: need times (M,) and poses (M, 4, 4), got {times.shape} and {poses.shape}")
    if np.any(np.diff(times) <= 0):
        raise ValueError("interpolate_pose: times must be strictly increasing")
    query = np.atleast_1d(np.asarray(t, dtype=np.float64))
    out = np.tile(np.eye(4), (len(query), 1, 1))
    if len(poses) == 1:
        # One known pose: no motion can be inferred, the sensor is taken as still.
        out[:, :3, :] = poses[0, :3, :]
        return out[0] if np.ndim(t) == 0 else out

    segment = np.clip(np.searchsorted(times, query, side="right") - 1, 0, len(times) - 2)
    t0, t1 = times[segment], times[segment + 1]
    alpha = (query - t0) / (t1 - t0)  # outside [0, 1] where extrapolating

    start = Rotation.from_matrix(poses[segment, :3, :3])
    end = Rotation.from_matrix(poses[segment + 1, :3, :3])
    step = (start.inv() * end).as_rotvec()
    rotation = start * Rotation.from_rotvec(alpha[:, None] * step)
    translation = poses[segment, :3, 3] + alpha[:, None] * (poses[segment + 1, :3, 3] - poses[segment, :3, 3])

    out[:, :3, :3] = rotation.as_matrix()
    out[:, :3, 3] = translation
    return out[0] if np.ndim(t) == 0 else out


@dataclass
class Trajectory:
    times: np.ndarray  # (N,) float64 [s]; sorted, of equal times the last kept, when made
    poses: np.ndarray  # (N, 4, 4) world-from-sensor
    origin: dict  # where it came from, for the sample metadata

    def __post_init__(self):
        self.times, self.poses = increasing_samples(self.times, self.poses)

    def covers(self, times: np.ndarray) -> np.ndarray:
        # A sample written at a scan's stamp (a text file, another clock conversion) may differ from it
        # in the last bits: such a scan is covered, not dropped.
        return (times >= self.times[0] - COVER_TOLERANCE) & (times <= self.times[-1] + COVER_TOLERANCE)

    def at(self, times: np.ndarray) -> np.ndarray:
        return interpolate_pose(self.times, self.poses, np.asarray(times, dtype=np.float64))

    def clock_mismatch(self, where: str, times: np.ndarray) -> str:
        """The error for scans none of which lies within the trajectory."""
        return (f"{where}: no scan lies within the trajectory ({self.origin['from']}: {self.times[0]:.3f} .. "
                f"{self.times[-1]:.3f} s; scans {times[0]:.3f} .. {times[-1]:.3f} s: another clock?)")
