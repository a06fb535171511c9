"""The one interface every recording is read through.

A source knows its frames' times and poses without reading any point (keyframe selection needs only
those), and reads the points of one frame on request, so frames that are not keyframes are never read.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass
class Frame:
    index: int  # position in the sequence (0-based)
    time: float  # frame timestamp [s]; NaN where the recording has no frame times
    pose: np.ndarray  # (4, 4) float64, world-from-sensor at the frame time (end of sweep after deskew)
    points: np.ndarray  # (P, 3) float32 in the sensor frame
    point_time: np.ndarray | None = None  # (P,) float64 absolute time [s] of each point, when recorded


@runtime_checkable
class FrameSource(Protocol):
    """A sequence of LiDAR/depth frames with known poses."""

    dataset: str  # preset name, e.g. "kitti"
    sequence: str  # e.g. "00"
    deskewed: bool  # True when the scans are already motion-compensated (KITTI odometry)

    def __len__(self) -> int: ...

    @property
    def times(self) -> np.ndarray | None:
        """(M,) float64 frame timestamps [s]; None for a recording without them (a folder of scans):
        keyframes then need keyframes.min_time = 0, and nothing can be deskewed."""
        ...

    @property
    def poses(self) -> np.ndarray:
        """(M, 4, 4) float64 world-from-sensor poses."""
        ...

    @property
    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """(T,) times and (T, 4, 4) poses of the densest known trajectory (for deskewing); at least the frames'."""
        ...

    def read(self, index: int) -> Frame:
        """The points of frame `index`; raises FrameError for a bad frame."""
        ...

    def describe(self) -> dict:
        """What produced this source (root path, files, pose origin) for the sample metadata."""
        ...
