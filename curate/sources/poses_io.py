"""Pose and time files: reading (with format detection) and writing.

Formats, detected from the number of values per line (blank lines and `#` comments are skipped):
- "kitti":     12 values, a row-major 3x4 matrix [R | t] per line (KITTI odometry poses/XX.txt);
- "tum":        8 values, `time x y z qx qy qz qw` per line (TUM RGB-D); the file also gives frame times;
- "matrix16":  16 values, a row-major 4x4 matrix per line;
- "matrix4x4":  4 values, a 4x4 matrix spread over 4 consecutive lines;
- "npy":       a `.npy` array of shape (M, 4, 4), (M, 3, 4), (M, 16) or (M, 12) (read without pickle).
Every pose is world-from-sensor. Files are read with their own one-line errors (ValueError naming the
file and line); the sources turn them into CurationError.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT_BY_COUNT = {12: "kitti", 8: "tum", 16: "matrix16", 4: "matrix4x4"}
ROTATION_TOLERANCE = 1e-2  # |R^T R - I| and |det R - 1|; KITTI's 6-digit text is ~1e-6 off


@dataclass
class PoseFile:
    path: Path
    format: str  # one of FORMAT_BY_COUNT's values
    poses: np.ndarray  # (M, 4, 4) float64 world-from-sensor
    times: np.ndarray | None  # (M,) float64 [s], for "tum" only


def _numeric_lines(path: Path) -> list[tuple[int, list[float]]]:
    """(line number, values) of every non-blank, non-comment line."""
    try:
        text = path.read_text()
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror})") from None
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        try:
            rows.append((number, [float(v) for v in stripped.replace(",", " ").split()]))
        except ValueError:
            raise ValueError(f"{path}:{number}: not a line of numbers: {stripped[:60]!r}") from None
    return rows


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (qx, qy, qz, qw), any norm > 0, to (..., 3, 3) rotation matrices."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices to (..., 4) unit quaternions (qx, qy, qz, qw) with qw >= 0."""
    r = np.asarray(r, dtype=np.float64)
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = (np.moveaxis(row, -1, 0) for row in np.moveaxis(r, -2, 0))
    trace = r00 + r11 + r22
    # Shepperd's method: from the largest of 4x^2, 4y^2, 4z^2, 4w^2, to avoid cancellation. Row i holds
    # 4 q_i q_j (j = x, y, z, w) for that choice.
    squares = np.stack([1 + 2 * r00 - trace, 1 + 2 * r11 - trace, 1 + 2 * r22 - trace, 1 + trace], -1)
    rows = np.stack(
        [
            np.stack([squares[..., 0], r01 + r10, r02 + r20, r21 - r12], -1),
            np.stack([r01 + r10, squares[..., 1], r12 + r21, r02 - r20], -1),
            np.stack([r02 + r20, r12 + r21, squares[..., 2], r10 - r01], -1),
            np.stack([r21 - r12, r02 - r20, r10 - r01, squares[..., 3]], -1),
        ],
        -2,
    )
    best = np.argmax(squares, axis=-1)[..., None, None]
    row = np.take_along_axis(rows, best, -2)[..., 0, :]
    q = row / np.linalg.norm(row, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def _check_rigid(poses: np.ndarray, where: list[str]) -> None:
    """where[i]: the file (and line) of pose i, for the error."""
    bottom = np.abs(poses[:, 3, :] - [0.0, 0.0, 0.0, 1.0]).max(axis=1)
    if (bottom > 1e-9).any():
        bad = int(np.argmax(bottom > 1e-9))
        raise ValueError(f"{where[bad]}: pose {bad} does not end in the row 0 0 0 1")
    r = poses[:, :3, :3]
    orthogonality = np.abs(np.swapaxes(r, 1, 2) @ r - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero((orthogonality > ROTATION_TOLERANCE) | (np.abs(np.linalg.det(r) - 1) > ROTATION_TOLERANCE))
    if bad.size:
        raise ValueError(f"{where[bad[0]]}: pose {bad[0]} has no rotation matrix (R^T R != I or det R != 1)")


def _read_npy_poses(path: Path) -> PoseFile:
    try:
        values = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable .npy array ({e})") from None
    if values.ndim == 2 and values.shape[1] in (12, 16):
        values = values.reshape(len(values), -1, 4)
    if values.ndim != 3 or values.shape[1:] not in ((4, 4), (3, 4)) or not np.issubdtype(values.dtype, np.number):
        raise ValueError(f"{path}: array of shape {values.shape} ({values.dtype}); expected poses of shape "
                         f"(M, 4, 4), (M, 3, 4), (M, 16) or (M, 12)")
    if len(values) == 0:
        raise ValueError(f"{path}: no poses")
    values = values.astype(np.float64)
    finite = np.isfinite(values).all(axis=(1, 2))
    if not finite.all():
        raise ValueError(f"{path}: pose {int(np.argmin(finite))} has a non-finite value")
    poses = np.tile(np.eye(4), (len(values), 1, 1))
    poses[:, : values.shape[1], :] = values
    _check_rigid(poses, [str(path)] * len(poses))
    return PoseFile(path=path, format="npy", poses=poses, times=None)


def read_poses(path: str | Path) -> PoseFile:
    """Read a poses file in any of the formats above; the format is detected and reported."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        return _read_npy_poses(path)
    rows = _numeric_lines(path)
    if not rows:
        raise ValueError(f"{path}: no poses")
    count = len(rows[0][1])
    if count not in FORMAT_BY_COUNT:
        raise ValueError(
            f"{path}:{rows[0][0]}: {count} values per line; expected 12 (KITTI 3x4), 8 (TUM), 16 or 4 (4x4 matrix)"
        )
    for number, values in rows:
        if len(values) != count:
            raise ValueError(f"{path}:{number}: {len(values)} values, the file's first pose line has {count}")
    fmt = FORMAT_BY_COUNT[count]
    values = np.array([v for _, v in rows], dtype=np.float64)
    lines = [n for n, _ in rows]
    if not np.isfinite(values).all():
        bad = int(np.flatnonzero(~np.isfinite(values).all(axis=1))[0])
        raise ValueError(f"{path}:{lines[bad]}: non-finite value")
    times = None
    if fmt == "kitti":
        poses = np.tile(np.eye(4), (len(values), 1, 1))
        poses[:, :3, :] = values.reshape(-1, 3, 4)
    elif fmt == "matrix16":
        poses = values.reshape(-1, 4, 4)
    elif fmt == "matrix4x4":
        if len(values) % 4:
            raise ValueError(f"{path}: {len(values)} lines of 4 values is not a whole number of 4x4 matrices")
        poses = values.reshape(-1, 4, 4)
        lines = lines[::4]
    else:  # tum
        times = values[:, 0].copy()
        check_increasing(times, path, lines)
        norms = np.linalg.norm(values[:, 4:8], axis=1)
        if (norms < 1e-6).any():
            raise ValueError(f"{path}:{lines[int(np.argmax(norms < 1e-6))]}: zero quaternion")
        poses = np.tile(np.eye(4), (len(values), 1, 1))
        poses[:, :3, :3] = quaternion_to_matrix(values[:, 4:8])
        poses[:, :3, 3] = values[:, 1:4]
    _check_rigid(poses, [f"{path}:{n}" for n in lines])
    return PoseFile(path=path, format=fmt, poses=poses, times=times)


def read_times(path: str | Path) -> np.ndarray:
    """Frame times [s], one number per line (KITTI times.txt), strictly increasing."""
    path = Path(path)
    rows = _numeric_lines(path)
    for number, values in rows:
        if len(values) != 1:
            raise ValueError(f"{path}:{number}: {len(values)} values; a times file has one number per line")
    times = np.array([v[0] for _, v in rows], dtype=np.float64)
    if not np.isfinite(times).all():
        raise ValueError(f"{path}:{rows[int(np.argmax(~np.isfinite(times)))][0]}: non-finite time")
    check_increasing(times, path, [n for n, _ in rows])
    return times


def check_increasing(times: np.ndarray, path: Path, lines: list[int]) -> None:
    steps = np.diff(times)
    if (steps <= 0).any():
        bad = int(np.argmax(steps <= 0)) + 1
        raise ValueError(f"{path}:{lines[bad]}: time {times[bad]!r} does not increase")


def write_kitti_poses(path: str | Path, poses: np.ndarray) -> None:
    rows = np.asarray(poses, dtype=np.float64)[:, :3, :].reshape(-1, 12)
    Path(path).write_text("".join(" ".join(f"{v:.12e}" for v in row) + "\n" for row in rows))


def write_tum_poses(path: str | Path, times: np.ndarray, poses: np.ndarray) -> None:
    poses = np.asarray(poses, dtype=np.float64)
    q = matrix_to_quaternion(poses[:, :3, :3])
    lines = [
        f"{t:.9f} " + " ".join(f"{v:.12f}" for v in (*p[:3, 3], *qi)) + "\n" for t, p, qi in zip(times, poses, q)
    ]
    Path(path).write_text("# time x y z qx qy qz qw\n" + "".join(lines))


def write_times(path: str | Path, times: np.ndarray) -> None:
    Path(path).write_text("".join(f"{t:.9f}\n" for t in times))
