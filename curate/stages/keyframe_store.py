"""Per-keyframe products, computed once per keyframe and kept on disk for the sample stage.

Every sample reads only the keyframes it needs from here, so memory is bounded by the frames of one
sample, not by the length of the sequence. Each record is written under a temporary name and renamed,
so a killed run leaves only whole records behind.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rap_model.atomic_io import atomic_write


@dataclass
class KeyframeRecord:
    frame: int
    pose: np.ndarray  # (4, 4) world-from-sensor
    points: np.ndarray  # (P, 3) float32 deskewed, voxelized at v_d, sensor frame
    keys: np.ndarray  # sorted unique int64 overlap-voxel keys, world frame
    centre: np.ndarray  # (3,) world-frame centroid of `points`


@dataclass
class ScanFeatures:
    keypoints: np.ndarray  # (K, 3) float32, sensor frame
    features: np.ndarray  # (K, D) float32


def write_arrays(path: Path, **arrays) -> None:
    """One `.npz` record, written atomically (a killed run leaves whole records only)."""
    with atomic_write(path) as f:
        np.savez(f, **arrays)


def remove_records(directory: Path, pattern: str) -> None:
    """Delete a folder's records matching `pattern`, then the folder if nothing else is left in it."""
    for path in directory.glob(pattern):
        path.unlink()
    try:
        directory.rmdir()
    except OSError:
        pass


class KeyframeStore:
    """A folder of `.npz` records, one per keyframe (and one per scan view's features)."""

    def __init__(self, directory: Path, keys_cache_size: int = 4096):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        # The search touches overlap keys of nearby keyframes again and again; keep a bounded LRU.
        self._keys: OrderedDict[int, tuple[np.ndarray, np.ndarray, int]] = OrderedDict()
        self._keys_cache_size = keys_cache_size

    def _path(self, frame: int, what: str) -> Path:
        return self.directory / f"{what}-{frame:06d}.npz"

    def has(self, frame: int, what: str = "frame") -> bool:
        return self._path(frame, what).exists()

    def put_frame(self, record: KeyframeRecord) -> None:
        write_arrays(
            self._path(record.frame, "frame"),
            pose=record.pose,
            points=record.points,
            keys=record.keys,
            centre=record.centre,
        )

    def put_scan_features(self, frame: int, feats: ScanFeatures) -> None:
        write_arrays(self._path(frame, "scan"), keypoints=feats.keypoints, features=feats.features)

    def frame(self, frame: int) -> KeyframeRecord:
        with np.load(self._path(frame, "frame")) as z:
            return KeyframeRecord(frame, z["pose"], z["points"], z["keys"], z["centre"])

    def scan_features(self, frame: int) -> ScanFeatures:
        with np.load(self._path(frame, "scan")) as z:
            return ScanFeatures(z["keypoints"], z["features"])

    def overlap_keys(self, frame: int) -> tuple[np.ndarray, np.ndarray, int]:
        """(keys, centre, number of points) of a keyframe, through the LRU."""
        hit = self._keys.get(frame)
        if hit is not None:
            self._keys.move_to_end(frame)
            return hit
        with np.load(self._path(frame, "frame")) as z:
            hit = (z["keys"], z["centre"], len(z["points"]))
        self._keys[frame] = hit
        if len(self._keys) > self._keys_cache_size:
            self._keys.popitem(last=False)
        return hit

    def remove(self) -> None:
        remove_records(self.directory, "*.npz")
