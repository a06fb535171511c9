"""The synthetic LiDAR: its model, one revolution ray-cast into a scene, and the seeds of a sequence.

Sensor (LidarModel): `beams` rows between fov_up_deg and fov_down_deg (KITTI HDL-64-like +2..-24.8 deg),
`columns` azimuth steps per revolution, one revolution per frame at rate_hz, returns within
[min_range, max_range], Gaussian range noise, a few random dropouts (the defaults give ~120k points
per scan). Column c looks at azimuth pi - 2 pi c / columns in the sensor frame (x forward, y left,
z up): the sweep starts behind the car and turns clockwise seen from above, like a Velodyne. Points
are stored column by column (time order), beams top to bottom.

Conventions (the deskew stage relies on them):
- Frame k has time t_k = (k + 1) / rate_hz; its pose P_k is world-from-sensor at t_k.
- Its sweep spans [t_k - T, t_k] with T = 1 / rate_hz: column c is fired at
  tau_c = t_k - T + c T / (columns - 1), so the first column is fired at the previous frame's time and
  the last at the frame time (the END of the sweep).
- Without distortion (KITTI layout) every column is cast from P_k: the scans are motion-free, like
  KITTI's. With distortion (folder layout), column c is cast from the true pose at tau_c and its points
  are in that pose's sensor frame; the per-point field `t` holds tau_c - t_k in [-T, 0] (an offset from
  the frame time, which curate.sources.folder turns into absolute seconds), and truth/NNNNNN.npy holds
  each point, same order, in the sensor frame at t_k: truth = inv(P_k) @ P(tau_c) @ p.
- This is kiss-icp's deskew convention: Preprocessor.preprocess(points, t, inv(P_{k-1}) @ P_k) normalizes
  the per-point times to [0, 1] (min-max, here exactly [t_k - T, t_k]) and moves each point by
  exp((s - 1) log(delta)), so its output lands in the sensor frame at the latest time, t_k, with pose P_k.
  It is exact where the motion within the sweep has constant body-frame twist; on this trajectory the
  remaining error is a fraction of a millimetre (median) and a few millimetres at most.

Everything is drawn from generators of the one seeding scheme, rap_model.seeding.rng(seed, sequence
name, purpose[, frame]), so
the same seed gives byte-identical files, a sequence does not depend on which others are written, and
the first N frames of a longer run are the frames of an N-frame run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rap_model.seeding import rng

from .scene import Scene, Terrain, Trajectory, build_scene


@dataclass(frozen=True)
class LidarModel:
    beams: int = 64
    columns: int = 1900
    fov_up_deg: float = 2.0
    fov_down_deg: float = -24.8
    rate_hz: float = 10.0
    min_range: float = 1.0
    max_range: float = 100.0
    range_noise: float = 0.02  # m, standard deviation
    dropout: float = 0.01  # fraction of returns lost at random
    mount_height: float = 1.73  # m above the ground

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    def directions(self) -> np.ndarray:
        """(columns, beams, 3) unit ray directions in the sensor frame."""
        elevation = np.deg2rad(np.linspace(self.fov_up_deg, self.fov_down_deg, self.beams))
        azimuth = np.pi - 2.0 * np.pi * np.arange(self.columns) / self.columns
        cos_e = np.cos(elevation)[None, :]
        return np.stack(
            [
                np.cos(azimuth)[:, None] * cos_e,
                np.sin(azimuth)[:, None] * cos_e,
                np.broadcast_to(np.sin(elevation)[None, :], (self.columns, self.beams)),
            ],
            axis=-1,
        )

    def column_offsets(self) -> np.ndarray:
        """(columns,) firing time of each column minus the frame time, from -period to 0."""
        return self.period * (np.arange(self.columns) / (self.columns - 1) - 1.0)


# ------------------------------------------------------------------------------------------- rendering


@dataclass
class Scan:
    points: np.ndarray  # (P, 3) float32, sensor frame at each column's firing pose
    intensity: np.ndarray  # (P,) float32 in [0, 1]
    time_offset: np.ndarray  # (P,) float32, firing time minus the frame time, in [-period, 0] (0 undistorted)
    truth: np.ndarray  # (P, 3) float32, the points in the sensor frame at the frame time


def render_scan(
    raycaster,
    reflectivity: np.ndarray,
    lidar: LidarModel,
    trajectory: Trajectory,
    frame_time: float,
    distorted: bool,
    rng: np.random.Generator,
    directions: np.ndarray | None = None,
) -> Scan:
    """Cast one revolution; each column from its own pose when `distorted`, else all from the frame's."""
    import open3d as o3d

    directions = lidar.directions() if directions is None else directions
    offsets = lidar.column_offsets()
    frame_pose = trajectory.poses(np.array([frame_time]))[0]
    column_poses = trajectory.poses(frame_time + offsets) if distorted else frame_pose[None]
    world_dirs = directions @ np.swapaxes(column_poses[:, :3, :3], 1, 2)  # (C, B, 3)
    rays = np.empty(world_dirs.shape[:2] + (6,), dtype=np.float32)
    rays[..., :3] = column_poses[:, None, :3, 3]
    rays[..., 3:] = world_dirs
    hits = raycaster.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6)))
    t_hit = hits["t_hit"].numpy()
    # Drawn for every ray before selecting hits: the noise of a ray does not depend on the others.
    noise = rng.normal(0.0, lidar.range_noise, len(t_hit))
    dropout = rng.uniform(size=len(t_hit))
    valid = (t_hit >= lidar.min_range) & (t_hit <= lidar.max_range) & (dropout >= lidar.dropout)
    ranges = np.where(valid, t_hit.astype(np.float64) + noise, 0.0).reshape(world_dirs.shape[:2] + (1,))
    points_grid = ranges * directions  # (C, B, 3) in each column's sensor frame
    points = points_grid.reshape(-1, 3)[valid]
    normals = hits["primitive_normals"].numpy()[valid]
    incidence = np.abs(np.sum(normals * world_dirs.reshape(-1, 3)[valid], axis=-1))
    gain = reflectivity[hits["geometry_ids"].numpy()[valid]]
    intensity = np.clip(gain * (0.4 + 0.6 * incidence) + rng.normal(0.0, 0.02, len(points)), 0.0, 1.0)
    if distorted:
        relative = np.linalg.inv(frame_pose) @ column_poses  # frame-from-column, (C, 4, 4)
        truth_grid = points_grid @ np.swapaxes(relative[:, :3, :3], 1, 2) + relative[:, None, :3, 3]
        truth = truth_grid.reshape(-1, 3)[valid]
        time_offset = np.repeat(offsets, lidar.beams)[valid]
    else:
        truth = points
        time_offset = np.zeros(len(points))
    return Scan(
        points=points.astype(np.float32),
        intensity=intensity.astype(np.float32),
        time_offset=time_offset.astype(np.float32),
        truth=truth.astype(np.float32),
    )


# --------------------------------------------------------------------------------------------- sequences


def frame_times(frames: int, lidar: LidarModel) -> np.ndarray:
    return (np.arange(frames) + 1.0) / lidar.rate_hz


def synthetic_sequence(seed: int, sequence: str, lidar: LidarModel) -> tuple[Trajectory, Scene]:
    """The trajectory and scene of one sequence (independent of the number of frames)."""
    terrain = Terrain.random(rng(seed, sequence, 0))
    trajectory = Trajectory.random(rng(seed, sequence, 1), terrain, lidar.mount_height)
    scene = build_scene(trajectory, lidar.max_range, rng(seed, sequence, 2))
    return trajectory, scene
