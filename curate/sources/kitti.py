"""KITTI odometry layout: ROOT/sequences/XX/{velodyne/NNNNNN.bin, calib.txt, times.txt}, ROOT/poses/XX.txt.

ROOT is KITTI's `dataset/` folder. Ground-truth poses are camera-0 poses; the LiDAR pose of frame i is
inv(Tr) @ P_i @ Tr with Tr (calib.txt) the velodyne-to-camera-0 transform, as in kiss-icp's KITTI
loader. Scans are motion-compensated already (`deskewed = True`) and carry no per-point time. Scans are
used as recorded (kiss-icp's loader additionally applies its vertical-angle `_correct_kitti_scan`; the
ground truth refers to the raw scans, so we do not).

Everything but the points is read and checked when the source opens: scan numbering, calib, times and
poses (counts must match the scans); `read(i)` reads one scan with np.fromfile.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import CurationError
from ..frames import Frame
from .base import ScanFileSource
from .poses_io import read_poses, read_times
from .registry import SourceType, register


def kitti_sequences(root: str | Path) -> list[str]:
    """Names of ROOT/sequences/* folders that hold a velodyne/ folder."""
    sequences_dir = Path(root) / "sequences"
    if not sequences_dir.is_dir():
        raise CurationError(f"{sequences_dir}: not found (KITTI layout expected: ROOT/sequences/XX/velodyne/*.bin)")
    return sorted(p.name for p in sequences_dir.iterdir() if (p / "velodyne").is_dir())


def read_calib_tr(path: Path) -> np.ndarray:
    """The (4, 4) velodyne-to-camera-0 transform `Tr` of a KITTI calib.txt."""
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise CurationError(f"{path}: cannot read calibration ({e.strerror})") from None
    for number, line in enumerate(lines, start=1):
        key, _, rest = line.partition(":")
        if key.strip() != "Tr":
            continue
        try:
            values = [float(v) for v in rest.split()]
        except ValueError:
            raise CurationError(f"{path}:{number}: Tr has a non-numeric value") from None
        if len(values) != 12:
            raise CurationError(f"{path}:{number}: Tr has {len(values)} values, expected 12 (3x4 row-major)")
        tr = np.eye(4)
        tr[:3, :] = np.reshape(values, (3, 4))
        if not np.isfinite(tr).all() or abs(np.linalg.det(tr[:3, :3]) - 1.0) > 1e-2:
            raise CurationError(f"{path}:{number}: Tr is not a rigid transform")
        return tr
    raise CurationError(f"{path}: no 'Tr:' line (velodyne-to-camera calibration)")


def lidar_poses_from_camera(camera_poses: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """KITTI camera-0 poses to LiDAR poses: inv(Tr) @ P @ Tr."""
    return np.linalg.inv(tr) @ camera_poses @ tr


def camera_poses_from_lidar(lidar_poses: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """The inverse of lidar_poses_from_camera (what KITTI's poses/XX.txt holds): Tr @ L @ inv(Tr)."""
    return tr @ lidar_poses @ np.linalg.inv(tr)


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


class KittiSource(ScanFileSource):
    """One KITTI odometry sequence as a FrameSource.

    poses: a KITTI-format (3x4 rows, camera 0) poses file replacing ROOT/poses/XX.txt (e.g. for
    sequences 11-21, which have no ground truth); times: replaces sequences/XX/times.txt.
    """

    deskewed = True

    def __init__(
        self,
        root: str | Path,
        sequence: str,
        *,
        dataset: str = "kitti",
        poses: str | Path | None = None,
        times: str | Path | None = None,
    ):
        self.dataset = dataset
        self.sequence = sequence
        self.root = Path(root)
        available = kitti_sequences(self.root)
        if sequence not in available:
            raise CurationError(
                f"{self.root / 'sequences'}: no sequence {sequence!r} (available: {', '.join(available) or 'none'})"
            )
        self.sequence_dir = self.root / "sequences" / sequence
        self.scan_files = self._scan_files()
        self.calib_file = self.sequence_dir / "calib.txt"
        self.tr = read_calib_tr(self.calib_file)
        self.times_file = Path(times) if times is not None else self.sequence_dir / "times.txt"
        self._times = _read_only(self._load_times())
        self.poses_file = Path(poses) if poses is not None else self.root / "poses" / f"{sequence}.txt"
        self._poses = _read_only(self._load_poses(user_given=poses is not None))

    def _scan_files(self) -> list[Path]:
        velodyne = self.sequence_dir / "velodyne"
        files = sorted(velodyne.glob("*.bin"))
        if not files:
            raise CurationError(f"{velodyne}: no .bin scans")
        for position, path in enumerate(files):
            if not path.stem.isdigit() or int(path.stem) != position:
                raise CurationError(
                    f"{path}: scan at position {position}; KITTI scans must be numbered 000000.. without gaps"
                )
        return files

    def _load_times(self) -> np.ndarray:
        if not self.times_file.is_file():
            raise CurationError(f"{self.times_file}: frame times file not found")
        try:
            times = read_times(self.times_file)
        except ValueError as e:
            raise CurationError(str(e)) from None
        if len(times) != len(self.scan_files):
            raise CurationError(f"{self.times_file}: {len(times)} times for {len(self.scan_files)} scans")
        return times

    def _load_poses(self, user_given: bool) -> np.ndarray:
        if not self.poses_file.is_file():
            hint = "" if user_given else "; sequences without ground truth need poses=FILE (--poses)"
            raise CurationError(f"{self.poses_file}: poses file not found{hint}")
        try:
            pose_file = read_poses(self.poses_file)
        except ValueError as e:
            raise CurationError(str(e)) from None
        if pose_file.format != "kitti":
            raise CurationError(f"{self.poses_file}: {pose_file.format} poses; KITTI needs 3x4 rows (12 per line)")
        if len(pose_file.poses) != len(self.scan_files):
            raise CurationError(
                f"{self.poses_file}: {len(pose_file.poses)} pose lines for {len(self.scan_files)} scans"
            )
        return lidar_poses_from_camera(pose_file.poses, self.tr)

    def read(self, index: int) -> Frame:
        cloud = self._read_scan(index)
        return Frame(index=index, time=float(self._times[index]), pose=self._poses[index].copy(),
                     points=cloud.points, point_time=None)

    def describe(self) -> dict:
        return {
            "dataset": self.dataset,
            "sequence": self.sequence,
            "layout": "kitti",
            "root": str(self.root.resolve()),
            "frames": len(self),
            "calib_file": str(self.calib_file.resolve()),
            "times_file": str(self.times_file.resolve()),
            "poses_file": str(self.poses_file.resolve()),
            "poses_format": "kitti",
            "pose_convention": "inv(Tr) @ P @ Tr (camera-0 poses to LiDAR)",
            "deskewed": self.deskewed,
        }


register(SourceType(
    name="kitti",
    summary="KITTI odometry layout: ROOT/sequences/XX/velodyne/*.bin, calib.txt, times.txt; ROOT/poses/XX.txt",
    sequences=kitti_sequences,
    open=lambda spec: KittiSource(spec.root, spec.sequence, dataset=spec.dataset, poses=spec.poses, times=spec.times),
))
