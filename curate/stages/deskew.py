"""Motion undistortion of one keyframe from its per-point times and the known trajectory.

The correction is kiss-icp's (cpp/kiss_icp/core/Preprocessing.cpp; tests/test_deskew.py checks this
module against its Preprocessor): with s = (t - t_min) / (t_max - t_min) over the sweep's point times,
a point p becomes exp((s - 1) log(M)) p, where M is the sensor motion over the sweep expressed in the
sweep-start frame, M = inv(T(t_min)) T(t_max) for world-from-sensor poses T. The output is therefore in
the sensor frame at t_max. Here M comes from the trajectory (SE(3) interpolation between its samples),
and the result is moved into the sensor frame at the frame's own time, whose pose the frame carries.

It is evaluated here in numpy (deskew_points: every point's motion turns about the same axis, so
per point only four scalar coefficients are needed), where kiss-icp's binding builds an SE(3)
exponential per point; the results agree to float32 precision at a fraction of the time (bench/recordings.py).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..config import DeskewConfig
from ..errors import FrameError
from ..frames import Frame
from ..sources.trajectory import interpolate_pose


def wants_deskew(cfg: DeskewConfig, source_deskewed: bool, frame: Frame) -> bool:
    """Whether `frame` is to be deskewed: "auto" where it has per-point time and the source is not
    motion-compensated already; "on" always (a frame without point time then fails); "off" never."""
    if cfg.mode == "off":
        return False
    if cfg.mode == "on":
        return True
    return not source_deskewed and frame.point_time is not None


def range_mask(points: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    """(P,) bool: points with min_range < |p| < max_range (kiss-icp's strict crop, which also drops
    the (0, 0, 0) returns some drivers write for missing measurements)."""
    points = np.asarray(points)
    ranges = np.sqrt(np.einsum("ij,ij->i", points, points))
    return (ranges > min_range) & (ranges < max_range)


def skew(v: np.ndarray) -> np.ndarray:
    """(3, 3) cross-product matrix of a 3-vector."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def se3_log(transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(omega, u): the twist of a rigid transform, exp([omega, u]) = transform (u before V)."""
    omega = Rotation.from_matrix(transform[:3, :3]).as_rotvec()
    theta = np.linalg.norm(omega)
    k = skew(omega)
    if theta < 1e-9:
        v_inverse = np.eye(3) - 0.5 * k
    else:
        v_inverse = np.eye(3) - 0.5 * k + (1.0 - theta * np.sin(theta) / (2.0 * (1.0 - np.cos(theta)))) / theta**2 * k @ k
    return omega, v_inverse @ transform[:3, 3]


def deskew_points(
    points: np.ndarray,
    point_time: np.ndarray,
    frame_pose: np.ndarray,
    times: np.ndarray,
    poses: np.ndarray,
) -> np.ndarray:
    """(P, 3) float32: each point moved from the sensor frame at its own time into the sensor frame
    whose world-from-sensor pose is `frame_pose`, one output row per input row, in order.

    points: (P, 3) finite; point_time: (P,) absolute seconds; times/poses: the trajectory. The motion
    is computed in float64, the per-point products in float32 (the points' own precision, ~2x faster).

    With (omega, u) = log(M), every point's correction exp(s [omega, u]) turns about one axis, so with
    K = skew(omega) and theta = |omega| it is (Rodrigues, and V(s) s u for the translation)
        p + a K p + b K^2 p + s u + b K u + d K^2 u,
        a = sin(s theta) / theta, b = (1 - cos(s theta)) / theta^2, d = (s theta - sin(s theta)) / theta^3,
    and the move into the frame-time sensor frame (F = inv(frame_pose) T(t_max)) folds into the same
    three matrices: one (P, 3) x (3, 9) product for all points, and per point only a, b, s, d.
    """
    points = np.asarray(points, dtype=np.float32)
    point_time = np.asarray(point_time, dtype=np.float64)
    t_min, t_max = float(point_time.min()), float(point_time.max())
    sweep_start, sweep_end = interpolate_pose(times, poses, np.array([t_min, t_max]))
    to_frame = np.linalg.solve(np.asarray(frame_pose, dtype=np.float64), sweep_end)
    rotation, translation = to_frame[:3, :3], to_frame[:3, 3].astype(np.float32)
    if t_max == t_min:
        return points @ rotation.T.astype(np.float32) + translation
    motion = np.eye(4)
    motion[:3, :3] = sweep_start[:3, :3].T @ sweep_end[:3, :3]
    motion[:3, 3] = sweep_start[:3, :3].T @ (sweep_end[:3, 3] - sweep_start[:3, 3])
    omega, u = se3_log(motion)
    theta = float(np.linalg.norm(omega))  # a Python float keeps the per-point arrays float32
    k = skew(omega)
    # Relative times: seconds since the epoch lose precision in the normalization.
    scale = ((point_time - t_min) / (t_max - t_min) - 1.0).astype(np.float32)
    if theta < 1e-9:  # the coefficients' Taylor terms
        a, b, d = scale, 0.5 * scale**2, scale**3 / 6.0
    else:
        x = scale * theta
        sin = np.sin(x)
        a, b, d = sin / theta, (1.0 - np.cos(x)) / theta**2, (x - sin) / theta**3
    f, fk, fkk = (m.T.astype(np.float32) for m in (rotation, rotation @ k, rotation @ k @ k))
    out = points @ f
    term = points @ fk
    term *= a[:, None]
    out += term
    np.matmul(points, fkk, out=term)
    term *= b[:, None]
    out += term
    shift = np.stack([rotation @ u, rotation @ k @ u, rotation @ k @ k @ u]).astype(np.float32)
    out += np.stack([scale, b, d], axis=1) @ shift
    out += translation
    return out


def deskew_frame(frame: Frame, times: np.ndarray, poses: np.ndarray, cfg: DeskewConfig) -> Frame:
    """The frame with its points undistorted into the sensor frame at frame.time (pose frame.pose),
    cropped to cfg.min_range < |p| < cfg.max_range (order kept), and point_time dropped."""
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
    deskewed = deskew_points(points, point_time, frame.pose, times, poses)
    return crop_frame(Frame(index=frame.index, time=frame.time, pose=frame.pose, points=deskewed, point_time=None), cfg)


def crop_frame(frame: Frame, cfg: DeskewConfig) -> Frame:
    """The frame keeping only its points with cfg.min_range < |p| < cfg.max_range (order kept).

    Every frame is cropped, deskewed or not: a sensor's range limit is a property of the data, not of
    the motion correction (deskew_frame crops after undistorting, when the points are in the frame's
    sensor frame)."""
    points = np.asarray(frame.points)
    kept = range_mask(points, cfg.min_range, cfg.max_range)
    if kept.all():
        return frame
    point_time = None if frame.point_time is None else np.asarray(frame.point_time)[kept]
    return Frame(index=frame.index, time=frame.time, pose=frame.pose, points=points[kept], point_time=point_time)
