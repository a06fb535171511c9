"""What every source shares: frames whose times and poses are known before any point is read."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FrameError
from .cloud_io import Cloud, read_cloud


class PosedFrames:
    """Frame i has time `_times[i]` (None: the recording has no frame times) and pose `_poses[i]`; the
    trajectory is the frames' own poses."""

    sequence: str
    _times: np.ndarray | None
    _poses: np.ndarray

    def __len__(self) -> int:
        return len(self._poses)

    @property
    def times(self) -> np.ndarray | None:
        return self._times

    @property
    def poses(self) -> np.ndarray:
        return self._poses

    @property
    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        return self._times, self._poses

    def _check_index(self, index: int) -> None:
        if not 0 <= index < len(self):
            raise IndexError(f"sequence {self.sequence}: frame {index} out of range 0..{len(self) - 1}")


class ScanFileSource(PosedFrames):
    """Frames are `scan_files[i]`, one cloud file per frame."""

    scan_files: list[Path]

    def frame_name(self, index: int) -> str:
        """The frame's own name in the recording (its scan file's), for the samples' meta.json."""
        return self.scan_files[index].name

    def _read_scan(self, index: int) -> Cloud:
        """The cloud of frame `index`; a bad file becomes a FrameError naming the sequence and frame."""
        self._check_index(index)
        try:
            return read_cloud(self.scan_files[index])
        except ValueError as e:
            raise FrameError(f"sequence {self.sequence} frame {index}: {e}", self.sequence, index) from None
