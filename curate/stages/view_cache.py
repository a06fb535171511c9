"""Keypoints and descriptors of submap views, described once per sequence and shared by its samples.

The search draws the same keyframe interval into several samples (and a resumed run builds samples
again); a view's keypoints and descriptors depend only on its keyframes, its reference frame and the
feature config, and its descriptor seed is a function of its keyframes (tasks.view_seed), so they are
kept on disk under a content address and read back instead of computed again. The folder itself is
named by the config parts that change a view (OutputFolder.view_cache), and lives in OUT/state so
that a resumed run finds it. Each entry is written atomically: a killed run leaves whole entries.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from .keyframe_store import ScanFeatures, remove_records, write_arrays


def view_address(frames: list[int], reference: int) -> str:
    """The content address of a view within its cache folder."""
    text = json.dumps({"frames": [int(f) for f in frames], "reference": int(reference)})
    return hashlib.sha256(text.encode()).hexdigest()[:32]


class ViewCache:
    """A folder of `.npz` entries (keypoints, features), one per view."""

    def __init__(self, directory: str | Path):
        self.directory = Path(directory)

    def _path(self, address: str) -> Path:
        return self.directory / f"view-{address}.npz"

    def get(self, address: str) -> ScanFeatures | None:
        path = self._path(address)
        if not path.exists():
            return None
        with np.load(path) as z:
            return ScanFeatures(z["keypoints"], z["features"])

    def put(self, address: str, feats: ScanFeatures) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        write_arrays(self._path(address), keypoints=feats.keypoints, features=feats.features)

    def remove(self) -> None:
        remove_records(self.directory, "view-*.npz")
