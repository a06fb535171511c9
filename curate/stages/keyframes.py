"""Keyframe selection from poses and times alone (the points of a frame are never read for it).

A frame becomes a keyframe once the sensor moved at least `min_distance` or turned at least
`min_rotation_deg` since the last keyframe, and at least `min_time` passed and `min_frames` frames
followed since it. Frame 0 is always a keyframe. Measuring against the last keyframe (not the previous frame) lets slow motion add up.
"""

from __future__ import annotations

import numpy as np

from ..config import KeyframeConfig
from ..errors import CurationError


def rotation_angle_deg(r_a: np.ndarray, r_b: np.ndarray) -> float:
    """Angle of the rotation between two rotation matrices [degrees]."""
    cos = (np.trace(r_a.T @ r_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def select_keyframes(poses: np.ndarray, times: np.ndarray | None, cfg: KeyframeConfig) -> np.ndarray:
    """Indices (int64, ascending, starting with 0) of the keyframes of a sequence of M frames.

    poses: (M, 4, 4) world-from-sensor; times: (M,) seconds, or None where the recording has none
    (then min_time must be 0).
    """
    poses = np.asarray(poses, dtype=np.float64)
    if times is None:
        if cfg.min_time > 0:
            raise CurationError(f"keyframes.min_time is {cfg.min_time} s but the recording has no frame times: "
                                f"give them (a folder of scans: --times FILE, a times.txt beside the scans, or "
                                f"scans named by their timestamps) or --set keyframes.min_time=0")
        times = np.zeros(len(poses))
    times = np.asarray(times, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"keyframes: poses must have shape (M, 4, 4), got {poses.shape}")
    if times.shape != (len(poses),):
        raise ValueError(f"keyframes: times must have shape ({len(poses)},), got {times.shape}")
    if len(poses) == 0:
        raise ValueError("keyframes: the sequence has no frames")
    if not (np.isfinite(poses).all() and np.isfinite(times).all()):
        raise ValueError("keyframes: poses and times must be finite")

    keyframes = [0]
    last = 0
    for i in range(1, len(poses)):
        if times[i] - times[last] < cfg.min_time or i - last < cfg.min_frames:
            continue
        moved = np.linalg.norm(poses[i, :3, 3] - poses[last, :3, 3]) >= cfg.min_distance
        if moved or rotation_angle_deg(poses[last, :3, :3], poses[i, :3, :3]) >= cfg.min_rotation_deg:
            keyframes.append(i)
            last = i
    return np.asarray(keyframes, dtype=np.int64)
