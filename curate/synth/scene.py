"""The procedural world of a synthetic sequence: its terrain, the loop road and the drive along it
(Trajectory: a world-from-sensor pose for any time), and the scene's triangle meshes (Scene).

The scene: ground with gentle relief, buildings along the road, poles, trees, parked cars and boxes,
built around a closed, wobbly loop road; Scene.raycaster() gives the open3d RaycastingScene that
lidar.render_scan casts the LiDAR's rays into.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

# Reflectivity per object class, for a KITTI-like intensity channel in [0, 1].
REFLECTIVITY = {"ground": 0.3, "building": 0.45, "pole": 0.7, "tree": 0.2, "car": 0.6, "clutter": 0.5}

ROAD_CLEARANCE = 6.0  # m from the road centre line to any building footprint
ARC_TABLE_SIZE = 8192  # samples of the loop's arc-length table


@dataclass(frozen=True)
class Terrain:
    """Ground height as a sum of long-wavelength sinusoids (gentle relief, slopes of a few degrees)."""

    amplitudes: np.ndarray  # (K,) m
    wavevectors: np.ndarray  # (K, 2) rad/m
    phases: np.ndarray  # (K,)

    @classmethod
    def random(cls, rng: np.random.Generator, waves: int = 4) -> Terrain:
        wavelength = rng.uniform(70.0, 180.0, waves)
        heading = rng.uniform(0.0, np.pi, waves)
        wavevectors = (2 * np.pi / wavelength)[:, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
        return cls(rng.uniform(0.1, 0.35, waves), wavevectors, rng.uniform(0.0, 2 * np.pi, waves))

    def height(self, xy: np.ndarray) -> np.ndarray:
        return np.sin(xy @ self.wavevectors.T + self.phases) @ self.amplitudes

    def gradient(self, xy: np.ndarray) -> np.ndarray:
        return (np.cos(xy @ self.wavevectors.T + self.phases) * self.amplitudes) @ self.wavevectors


@dataclass(frozen=True)
class Trajectory:
    """A drive along a closed loop road r(theta) = R (1 + a2 cos(2 theta + p2) + a3 cos(3 theta + p3)),
    clockwise or counter-clockwise, with a smoothly varying speed; heading follows the road, pitch and
    roll follow the terrain. Poses are defined for any time, so each column can be cast from its own."""

    radius: float
    harmonics: tuple[float, float, float, float]  # a2, p2, a3, p3
    direction: float  # +1 counter-clockwise, -1 clockwise (mirrored in y)
    start: float  # arc length at time 0 [m]
    speed_mean: float
    speed_amplitude: float
    speed_period: float
    speed_phase: float
    mount_height: float
    terrain: Terrain

    @classmethod
    def random(cls, rng: np.random.Generator, terrain: Terrain, mount_height: float) -> Trajectory:
        return cls(
            radius=float(rng.uniform(20.0, 28.0)),
            harmonics=(
                float(rng.uniform(0.04, 0.12)),
                float(rng.uniform(0, 2 * np.pi)),
                float(rng.uniform(0.0, 0.05)),
                float(rng.uniform(0, 2 * np.pi)),
            ),
            direction=float(rng.choice([-1.0, 1.0])),
            start=float(rng.uniform(0.0, 100.0)),
            speed_mean=float(rng.uniform(6.5, 8.0)),
            speed_amplitude=float(rng.uniform(1.0, 1.5)),
            speed_period=float(rng.uniform(8.0, 15.0)),
            speed_phase=float(rng.uniform(0, 2 * np.pi)),
            mount_height=mount_height,
            terrain=terrain,
        )

    def _curve(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Road points and tangents (unnormalized) of the counter-clockwise loop at angle theta."""
        a2, p2, a3, p3 = self.harmonics
        r = self.radius * (1 + a2 * np.cos(2 * theta + p2) + a3 * np.cos(3 * theta + p3))
        dr = self.radius * (-2 * a2 * np.sin(2 * theta + p2) - 3 * a3 * np.sin(3 * theta + p3))
        c, s = np.cos(theta), np.sin(theta)
        return np.stack([r * c, r * s], -1), np.stack([dr * c - r * s, dr * s + r * c], -1)

    @cached_property
    def _arc_table(self) -> tuple[np.ndarray, np.ndarray]:
        """Arc length at ARC_TABLE_SIZE + 1 angles of one lap (to map arc length to angle)."""
        theta = np.linspace(0.0, 2 * np.pi, ARC_TABLE_SIZE + 1)
        speed = np.linalg.norm(self._curve(theta)[1], axis=-1)
        arc = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(theta))])
        return arc, theta

    @property
    def loop_length(self) -> float:
        return float(self._arc_table[0][-1])

    def arc_length(self, times: np.ndarray) -> np.ndarray:
        w = 2 * np.pi / self.speed_period
        swing = self.speed_amplitude / w * (np.cos(w * times + self.speed_phase) - np.cos(self.speed_phase))
        return self.start + self.speed_mean * times - swing

    def road(self, arc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Road centre points (N, 2) and unit tangents (N, 2) in driving direction at arc lengths."""
        table_arc, table_theta = self._arc_table
        length = table_arc[-1]
        laps, within = np.divmod(arc, length)
        theta = 2 * np.pi * laps + np.interp(within, table_arc, table_theta)
        xy, tangent = self._curve(theta)
        mirror = np.array([1.0, self.direction])
        xy, tangent = xy * mirror, tangent * mirror
        return xy, tangent / np.linalg.norm(tangent, axis=-1, keepdims=True)

    def poses(self, times: np.ndarray) -> np.ndarray:
        """(N, 4, 4) world-from-sensor at the given times."""
        xy, forward = self.road(self.arc_length(np.asarray(times, dtype=np.float64)))
        yaw = np.arctan2(forward[:, 1], forward[:, 0])
        left = np.stack([-forward[:, 1], forward[:, 0]], -1)
        grad = self.terrain.gradient(xy)
        pitch = -np.arctan(np.sum(grad * forward, -1))  # nose up when climbing
        roll = np.arctan(np.sum(grad * left, -1))  # left side up when the ground rises to the left
        poses = np.tile(np.eye(4), (len(xy), 1, 1))
        poses[:, :3, :3] = _rot_z(yaw) @ _rot_y(pitch) @ _rot_x(roll)
        poses[:, :2, 3] = xy
        poses[:, 2, 3] = self.terrain.height(xy) + self.mount_height
        return poses


def _rot_x(a: np.ndarray) -> np.ndarray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def _rot_y(a: np.ndarray) -> np.ndarray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def _rot_z(a: np.ndarray) -> np.ndarray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


# ---------------------------------------------------------------------------------------------- meshes

_BOX_CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (0.0, 1.0)])
_BOX_TRIANGLES = np.array(
    [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
     [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
)  # fmt: skip


def box(base_centre: np.ndarray, size: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """A box standing on base_centre (the centre of its bottom face), rotated by yaw about z."""
    vertices = _BOX_CORNERS * size
    vertices = vertices @ _rot_z(np.array(yaw)).T + base_centre
    return vertices, _BOX_TRIANGLES


def cylinder(base_centre: np.ndarray, radius: float, height: float, segments: int = 10):
    angle = 2 * np.pi * np.arange(segments) / segments
    ring = np.stack([radius * np.cos(angle), radius * np.sin(angle), np.zeros(segments)], -1)
    vertices = np.concatenate([ring, ring + [0, 0, height], [[0, 0, 0], [0, 0, height]]]) + base_centre
    i = np.arange(segments)
    j = (i + 1) % segments
    bottom, top = 2 * segments, 2 * segments + 1
    triangles = np.concatenate(
        [
            np.stack([i, j, j + segments], -1),
            np.stack([i, j + segments, i + segments], -1),
            np.stack([np.full(segments, bottom), j, i], -1),
            np.stack([np.full(segments, top), i + segments, j + segments], -1),
        ]
    )
    return vertices, triangles


def _unit_sphere() -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh.create_icosahedron(1.0).subdivide_midpoint(1)
    vertices = np.asarray(mesh.vertices)
    return vertices / np.linalg.norm(vertices, axis=1, keepdims=True), np.asarray(mesh.triangles)


def blob(centre: np.ndarray, radius: float, rng: np.random.Generator, sphere) -> tuple[np.ndarray, np.ndarray]:
    """A lumpy sphere (a tree crown)."""
    vertices, triangles = sphere
    lumps = rng.uniform(0.8, 1.2, len(vertices))[:, None]
    return vertices * lumps * radius * np.array([1.0, 1.0, 0.8]) + centre, triangles


def _merge(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    vertices = np.concatenate([v for v, _ in parts])
    triangles = np.concatenate([t + o for (_, t), o in zip(parts, offsets)])
    return vertices, triangles


@dataclass
class Scene:
    meshes: dict[str, tuple[np.ndarray, np.ndarray]]  # class -> (vertices (V, 3), triangles (T, 3))
    counts: dict[str, int]  # objects per class

    def raycaster(self):
        """An open3d RaycastingScene and the reflectivity per geometry id."""
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        reflectivity = []
        for name, (vertices, triangles) in self.meshes.items():
            scene.add_triangles(
                o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32))
            )
            reflectivity.append(REFLECTIVITY[name])
        return scene, np.array(reflectivity, dtype=np.float32)


def _distance_to(points: np.ndarray, road: np.ndarray) -> np.ndarray:
    """Distance of each (M, 2) point to the nearest of the (N, 2) road samples."""
    return np.sqrt(((points[:, None, :] - road[None, :, :]) ** 2).sum(-1)).min(axis=1)


def _along_road(rng, trajectory, spacing, lateral_range):
    """Positions beside the road every ~spacing m, on a random side, with the road's heading."""
    arc = np.arange(0.0, trajectory.loop_length, spacing) + rng.uniform(0, spacing)
    xy, tangent = trajectory.road(arc)
    side = rng.choice([-1.0, 1.0], len(arc))
    lateral = side * rng.uniform(*lateral_range, len(arc))
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], -1)
    return xy + lateral[:, None] * normal, np.arctan2(tangent[:, 1], tangent[:, 0])


def build_scene(trajectory: Trajectory, max_range: float, rng: np.random.Generator) -> Scene:
    terrain = trajectory.terrain
    road_xy, _ = trajectory.road(np.linspace(0.0, trajectory.loop_length, 1500, endpoint=False))
    extent = float(np.abs(road_xy).max() + max_range + 10.0)

    def ground_z(xy):
        return terrain.height(np.atleast_2d(xy))

    # Ground: a 2 m grid with a little roughness.
    ticks = np.arange(-extent, extent + 1e-9, 2.0)
    gx, gy = np.meshgrid(ticks, ticks, indexing="ij")
    grid_xy = np.stack([gx.ravel(), gy.ravel()], -1)
    ground_vertices = np.column_stack([grid_xy, ground_z(grid_xy) + rng.normal(0.0, 0.02, len(grid_xy))])
    n = len(ticks)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    ground_triangles = np.concatenate([np.stack([a, a + n, a + n + 1], -1), np.stack([a, a + n + 1, a + 1], -1)])
    meshes = {"ground": (ground_vertices, ground_triangles)}
    counts = {}

    def on_ground(xy):
        xy = np.atleast_2d(xy)
        return np.column_stack([xy, ground_z(xy) - 0.3])  # sunk a little so slopes leave no gaps

    # Buildings: facades parallel to the nearest road stretch, clear of the road, not piled on each other.
    candidates = rng.uniform(-extent + 15.0, extent - 15.0, (700, 2))
    sizes = np.column_stack([rng.uniform(6, 22, 700), rng.uniform(6, 18, 700), rng.uniform(4, 22, 700)])
    half_diagonal = 0.5 * np.hypot(sizes[:, 0], sizes[:, 1])
    distance = _distance_to(candidates, road_xy)
    keep = (distance - half_diagonal >= ROAD_CLEARANCE) & (distance <= max_range)
    buildings, placed, radii = [], [], []
    for k in np.flatnonzero(keep):
        if placed:
            gaps = np.linalg.norm(np.array(placed) - candidates[k], axis=1) - 1.1 * (np.array(radii) + half_diagonal[k])
            if (gaps < 0).any():
                continue
        nearest = int(np.argmin(np.linalg.norm(road_xy - candidates[k], axis=1)))
        step = road_xy[(nearest + 1) % len(road_xy)] - road_xy[nearest]
        yaw = np.arctan2(step[1], step[0]) + rng.normal(0.0, 0.05)
        buildings.append(box(on_ground(candidates[k])[0], sizes[k], yaw))
        placed.append(candidates[k])
        radii.append(half_diagonal[k])
    meshes["building"] = _merge(buildings)
    counts["building"] = len(buildings)

    # Poles (street lights with an arm) beside the road.
    xy, yaw = _along_road(rng, trajectory, 12.0, (4.5, 6.0))
    ok = _distance_to(xy, road_xy) >= 4.0
    poles = []
    for p, heading in zip(on_ground(xy[ok]), yaw[ok]):
        height = rng.uniform(5.0, 8.0)
        poles.append(cylinder(p, rng.uniform(0.12, 0.2), height))
        poles.append(box(p + [0, 0, height - 0.3], np.array([0.15, 1.5, 0.15]), heading))
    meshes["pole"] = _merge(poles)
    counts["pole"] = int(ok.sum())

    # Trees: trunks with lumpy crowns, beside the road and scattered.
    xy_road, _ = _along_road(rng, trajectory, 12.0, (6.0, 10.0))
    xy = np.concatenate([xy_road, rng.uniform(-extent + 10.0, extent - 10.0, (120, 2))])
    ok = _distance_to(xy, road_xy) >= 5.0
    sphere = _unit_sphere()
    trees = []
    for p in on_ground(xy[ok]):
        trunk = rng.uniform(1.5, 3.0)
        crown = rng.uniform(1.5, 3.0)
        trees.append(cylinder(p, rng.uniform(0.15, 0.3), trunk + 0.3, segments=8))
        trees.append(blob(p + [0, 0, 0.3 + trunk + 0.6 * crown], crown, rng, sphere))
    meshes["tree"] = _merge(trees)
    counts["tree"] = int(ok.sum())

    # Parked cars: a body and a cabin, parallel to the road.
    xy, yaw = _along_road(rng, trajectory, 7.0, (3.0, 3.6))
    ok = (_distance_to(xy, road_xy) >= 2.9) & (rng.uniform(size=len(xy)) < 0.6)
    cars = []
    for p, heading in zip(on_ground(xy[ok]), yaw[ok]):
        length, width = rng.uniform(4.0, 4.8), rng.uniform(1.7, 1.9)
        body = rng.uniform(0.9, 1.1)
        cars.append(box(p + [0, 0, 0.3], np.array([length, width, body]), heading))
        cars.append(box(p + [0, 0, 0.3 + body], np.array([0.5 * length, 0.9 * width, 0.5]), heading))
    meshes["car"] = _merge(cars)
    counts["car"] = int(ok.sum())

    # Clutter: boxes of all sizes off the road.
    xy, yaw = _along_road(rng, trajectory, 5.0, (4.0, 12.0))
    ok = _distance_to(xy, road_xy) >= 3.5
    clutter = [
        box(p, rng.uniform(0.4, 1.5, 3), heading + rng.uniform(-0.5, 0.5))
        for p, heading in zip(on_ground(xy[ok]) + [0, 0, 0.3], yaw[ok])
    ]
    meshes["clutter"] = _merge(clutter)
    counts["clutter"] = int(ok.sum())
    return Scene(meshes=meshes, counts=counts)
