"""LiDAR odometry with kiss-icp, for recordings without accurate poses (as the paper does).

Every scan is registered in time order (this is the one pass that deserializes every cloud). With
per-point time kiss-icp deskews each scan into the sensor frame at its latest point time (see
curate.stages.deskew), so each estimated pose is stamped with that time; without it, with the header stamp.
The trajectory starts at the identity.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np
from tqdm import tqdm

from ..trajectory import Trajectory


def kiss_icp_config(max_range: float, min_range: float, deskew: bool, threads: int):
    from kiss_icp.config import KISSConfig

    config = KISSConfig()
    config.data.max_range = float(max_range)
    config.data.min_range = float(min_range)
    config.data.deskew = deskew
    # kiss-icp's own default (kiss_icp.config.parser.load_config): max_range / 100.
    config.mapping.voxel_size = float(max_range) / 100.0
    config.registration.max_num_threads = threads
    return config


def kiss_icp_trajectory(scans: Iterable[tuple[float, np.ndarray, np.ndarray | None]], total: int, *,
                        max_range: float, min_range: float, threads: int = 1, progress: bool = True) -> Trajectory:
    """scans: (header stamp [s], points (P, 3), absolute point times (P,) or None) in time order."""
    import kiss_icp
    from kiss_icp.kiss_icp import KissICP

    odometry = None
    times, poses = [], []
    deskewed = False
    for stamp, points, point_time in tqdm(scans, total=total, desc="kiss-icp odometry", unit="scan",
                                          disable=not progress, leave=False):
        if odometry is None:
            deskewed = point_time is not None
            odometry = KissICP(kiss_icp_config(max_range, min_range, deskewed, threads))
        if point_time is not None and len(point_time):
            stamp_used = float(point_time.max())
            relative = point_time - point_time.min()  # kiss-icp normalizes by min/max; epoch seconds lose bits
        else:
            stamp_used, relative = stamp, np.zeros(0)
        odometry.register_frame(np.asarray(points, dtype=np.float64), relative)
        times.append(stamp_used)
        poses.append(odometry.last_pose.copy())
    origin = {"from": "kiss-icp", "version": kiss_icp.__version__, "deskew": deskewed, "max_range": max_range,
              "min_range": min_range, "voxel_size": max_range / 100.0, "scans": len(times)}
    return Trajectory(np.asarray(times), np.stack(poses), origin)
