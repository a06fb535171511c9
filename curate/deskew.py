"""Motion undistortion of one keyframe from its per-point times and the known trajectory.

kiss-icp's Preprocessor does the per-point correction. Its convention (read from
cpp/kiss_icp/core/Preprocessing.cpp and pinned by tests/test_deskew.py): with s = (t - t_min) /
(t_max - t_min) over the timestamps it is given, a point p becomes exp((s - 1) log(M)) p, where M is
the sensor motion over the sweep expressed in the sweep-start frame, M = inv(T(t_min)) T(t_max) for
world-from-sensor poses T. The output is therefore in the sensor frame at t_max. Here M comes from
the trajectory (SE(3) interpolation between the neighbouring frame poses), and the result is moved
into the sensor frame at the frame's own time, whose pose the frame carries.

Two hazards of the binding are handled here rather than left to crash a worker: it aborts the whole
process (Sophus assertion) when the rotation of M is not orthonormal to ~1e-10, or when all
timestamps are equal (0/0 in the normalization).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .config import DeskewConfig
from .errors import FrameError
from .frames import Frame


def wants_deskew(cfg: DeskewConfig, source_deskewed: bool, frame: Frame) -> bool:
    """Whether `frame` is to be deskewed: "auto" where it has per-point time and the source is not
    motion-compensated already; "on" always (a frame without point time then fails); "off" never."""
    if cfg.mode == "off":
        return False
    if cfg.mode == "on":
        return True
    return not source_deskewed and frame.point_time is not None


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


def range_mask(points: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    """(P,) bool: points with min_range < |p| < max_range (kiss-icp's strict crop, which also drops
    the (0, 0, 0) returns some drivers write for missing measurements)."""
    ranges = np.linalg.norm(np.asarray(points, dtype=np.float64), axis=1)
    return (ranges > min_range) & (ranges < max_range)


def deskew_points(
    points: np.ndarray,
    point_time: np.ndarray,
    frame_pose: np.ndarray,
    times: np.ndarray,
    poses: np.ndarray,
    threads: int = 1,
) -> np.ndarray:
    """(P, 3) float64: each point moved from the sensor frame at its own time into the sensor frame
    whose world-from-sensor pose is `frame_pose`, one output row per input row, in order.

    points: (P, 3) finite; point_time: (P,) absolute seconds; times/poses: the trajectory.
    """
    from kiss_icp.preprocess import Preprocessor

    points = np.ascontiguousarray(points, dtype=np.float64)
    point_time = np.asarray(point_time, dtype=np.float64)
    t_min, t_max = float(point_time.min()), float(point_time.max())
    if t_max == t_min:
        sweep_end = interpolate_pose(times, poses, t_max)
        deskewed_end = points
    else:
        sweep_start, sweep_end = interpolate_pose(times, poses, np.array([t_min, t_max]))
        motion = np.eye(4)
        # Rebuilt from a quaternion so its rotation is orthonormal to machine precision (see above).
        motion[:3, :3] = (
            Rotation.from_matrix(sweep_start[:3, :3]).inv() * Rotation.from_matrix(sweep_end[:3, :3])
        ).as_matrix()
        motion[:3, 3] = sweep_start[:3, :3].T @ (sweep_end[:3, 3] - sweep_start[:3, 3])
        # The crop is disabled here (every finite point passes) so rows map one-to-one; range_mask
        # crops afterwards, in the frame-time sensor frame.
        preprocessor = Preprocessor(
            max_range=np.inf, min_range=-1.0, deskew=True, max_num_threads=threads
        )
        # Relative times: the binding normalizes by min/max, and seconds since the epoch lose precision.
        deskewed_end = preprocessor.preprocess(points, point_time - t_min, motion)
    to_frame = np.linalg.solve(np.asarray(frame_pose, dtype=np.float64), sweep_end)
    return deskewed_end @ to_frame[:3, :3].T + to_frame[:3, 3]


def deskew_frame(
    frame: Frame, times: np.ndarray, poses: np.ndarray, cfg: DeskewConfig, threads: int = 1
) -> Frame:
    """The frame with its points undistorted into the sensor frame at frame.time (pose frame.pose),
    cropped to cfg.min_range < |p| < cfg.max_range (order kept), and point_time dropped.

    threads: kiss-icp's TBB pool size (its max_num_threads). TBB fixes it process-wide at the first
    Preprocessor built (later values are ignored), so a worker process should always pass the same.
    """
    where = f"frame {frame.index}"
    if frame.point_time is None:
        raise FrameError(f"{where}: deskewing needs per-point times and the frame has none", frame=frame.index)
    points = np.asarray(frame.points)
    point_time = np.asarray(frame.point_time)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise FrameError(f"{where}: points must be a non-empty (P, 3) array, got {points.shape}", frame=frame.index)
    if point_time.shape != (len(points),):
        raise FrameError(
            f"{where}: point_time has shape {point_time.shape}, expected ({len(points)},)", frame=frame.index
        )
    if not (np.isfinite(points).all() and np.isfinite(point_time).all()):
        raise FrameError(f"{where}: non-finite points or point times", frame=frame.index)
    deskewed = deskew_points(points, point_time, frame.pose, times, poses, threads)
    kept = range_mask(deskewed, cfg.min_range, cfg.max_range)
    return Frame(
        index=frame.index,
        time=frame.time,
        pose=frame.pose,
        points=deskewed[kept].astype(np.float32),
        point_time=None,
    )
