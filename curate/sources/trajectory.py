"""A time-stamped world-from-sensor trajectory that answers only within its samples (no extrapolation)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..deskew import increasing_samples, interpolate_pose

COVER_TOLERANCE = 1e-6  # s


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
