"""Patch geometry of MiniSpinNet: the exact first-K ball query, patch assembly and alignment, and the
spherical voxelization that turns a patch into rotation-normalised samples per cell.

Everything here reproduces the reference (BUFFER) semantics, which relies on CUDA-only neighbour
kernels, with exact float32 distance tests: a point belongs to a ball when its float32 squared
distance, summed as dx*dx + dy*dy + dz*dz, is strictly below the float32 square of the radius.
"""

from __future__ import annotations

import itertools

import numpy as np
import torch

PATCH_POINTS = 512
RADIAL_BINS, ELEVATION_BINS, AZIMUTH_BINS = 3, 7, 20
NUM_CELLS = RADIAL_BINS * ELEVATION_BINS * AZIMUTH_BINS
CELL_SAMPLES = 10
CELL_RADIUS = 0.8 / RADIAL_BINS  # in units of the patch radius

CONVENTIONS = ("buffer", "rap")
ALIGNMENTS = ("z", "pca")


def _squared_distance(dx, dy, dz):
    # The reference kernels' summation order; numpy and torch evaluate each product and sum in
    # float32 without contraction, so CPU and CUDA give the same bits.
    return dx * dx + dy * dy + dz * dz


class FirstKBallQuery:
    """For each query, the first k points (in index order) strictly inside a ball of radius r.

    A float64 kd-tree proposes candidates in a slightly larger ball; the float32 test then decides
    exactly, and the kd-tree's index-sorted lists keep the order. Queries are processed in batches
    whose candidate count stays below `max_candidates`, so memory is bounded for any radius.
    """

    # Relative enlargement of the candidate ball: the float32 d^2 differs from the exact value by a
    # few units in the last place (~1e-7 relative), so 1e-4 can never lose a point.
    CANDIDATE_SLACK = 1e-4

    def __init__(self, points: np.ndarray, max_candidates: int = 1 << 22, workers: int = 1):
        from scipy.spatial import cKDTree

        self.points = np.ascontiguousarray(points, dtype=np.float32)
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise ValueError(f"ball query points must have shape (P, 3), got {self.points.shape}")
        self.max_candidates = int(max_candidates)
        self.workers = int(workers)
        self._tree = cKDTree(self.points.astype(np.float64))

    def __call__(self, queries: np.ndarray, radius: float, k: int) -> np.ndarray:
        """(Q, k) int64 point indices, ascending per row, -1 where fewer than k points are inside."""
        queries = np.ascontiguousarray(queries, dtype=np.float32)
        out = np.full((len(queries), k), -1, dtype=np.int64)
        if len(queries) == 0 or len(self.points) == 0:
            return out
        r2 = np.float32(radius) * np.float32(radius)
        search_radius = float(radius) * (1.0 + self.CANDIDATE_SLACK)
        queries64 = queries.astype(np.float64)
        counts = self._tree.query_ball_point(queries64, search_radius, return_length=True, workers=self.workers)
        for lo, hi in self._batches(np.asarray(counts, dtype=np.int64)):
            lists = self._tree.query_ball_point(queries64[lo:hi], search_radius, return_sorted=True, workers=self.workers)
            n = counts[lo:hi]
            candidates = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64, count=int(n.sum()))
            rows = np.repeat(np.arange(hi - lo), n)
            d = self.points[candidates] - queries[lo:hi][rows]
            inside = _squared_distance(d[:, 0], d[:, 1], d[:, 2]) < r2
            candidates, rows = candidates[inside], rows[inside]
            per_row = np.bincount(rows, minlength=hi - lo)
            rank = np.arange(len(rows)) - np.repeat(np.cumsum(per_row) - per_row, per_row)
            keep = rank < k
            out[lo + rows[keep], rank[keep]] = candidates[keep]
        return out

    def _batches(self, counts: np.ndarray):
        # Contiguous query ranges with at most max_candidates candidates (at least one query each).
        ends = np.cumsum(counts)
        lo = 0
        while lo < len(counts):
            base = ends[lo - 1] if lo else 0
            hi = int(np.searchsorted(ends, base + self.max_candidates, side="right"))
            hi = max(hi, lo + 1)
            yield lo, hi
            lo = hi


def assemble_patches(points: torch.Tensor, keypoints: torch.Tensor, neighbours: torch.Tensor, convention: str) -> torch.Tensor:
    """(B, 512, 3) patch coordinates from neighbour indices (B, k) into `points` (-1 = unfilled).

    Unfilled slots take the keypoint. "buffer" (k = 511) appends the keypoint as the last slot, the
    patch centre; "rap" (k = 512) leaves the last slot to the 512th neighbour when the ball is full.
    """
    found = neighbours >= 0
    coords = points[neighbours.clamp(min=0)]
    coords = torch.where(found[..., None], coords, keypoints[:, None, :])
    if convention == "buffer":
        coords = torch.cat([coords, keypoints[:, None, :]], dim=1)
    return coords


def neighbours_per_patch(convention: str) -> int:
    if convention not in CONVENTIONS:
        raise ValueError(f"unknown MiniSpinNet patch convention {convention!r}; expected one of {CONVENTIONS}")
    return PATCH_POINTS - 1 if convention == "buffer" else PATCH_POINTS


def normalise_patches(patches: torch.Tensor, radius: float, align: str) -> torch.Tensor:
    """Patch points relative to the last slot, in the cylinder frame, divided by the radius.

    "z": the cylinder axis is the view's z axis (the outdoor default). "pca": the axis is the
    patch's smallest principal direction, flipped to face the sensor at the view's origin.
    """
    centre = patches[:, -1, :]
    delta = patches - centre[:, None, :]
    if align == "pca":
        axis = _normal_towards_sensor(delta, centre)
        delta = delta @ _rotation_to_z(axis).transpose(1, 2)
    elif align != "z":
        raise ValueError(f"unknown MiniSpinNet alignment {align!r}; expected one of {ALIGNMENTS}")
    return delta / torch.tensor(radius, dtype=torch.float32, device=patches.device)


def _normal_towards_sensor(delta: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    # Second moments about the centre (not the mean), as the reference computes them.
    _, vectors = torch.linalg.eigh(delta.transpose(1, 2) @ delta)
    axis = vectors[:, :, 0]
    away = (axis * centre).sum(dim=1) > 0
    return torch.where(away[:, None], -axis, axis)


def _rotation_to_z(axis: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) smallest rotations taking the unit vectors `axis` to +z (Rodrigues)."""
    x, y, z = axis.unbind(dim=1)
    zero = torch.zeros_like(x)
    # Cross product axis x e_z = (y, -x, 0) as a skew matrix K; R = I + K + K^2 / (1 + cos).
    skew = torch.stack(
        [torch.stack([zero, zero, -x], 1), torch.stack([zero, zero, -y], 1), torch.stack([x, y, zero], 1)], dim=1
    )
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device).expand_as(skew)
    opposite = z < -1 + 1e-6
    denom = torch.where(opposite, torch.ones_like(z), 1 + z)
    rotation = eye + skew + skew @ skew / denom[:, None, None]
    # An axis pointing down: half a turn about x (the Rodrigues formula is singular there).
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=axis.dtype, device=axis.device)).expand_as(skew)
    return torch.where(opposite[:, None, None], flip, rotation)


def cell_centres() -> np.ndarray:
    """(420, 3) float64 cell centres of the unit ball, ordered (radius, elevation, azimuth)."""
    polar = np.linspace(0, np.pi, ELEVATION_BINS, endpoint=False) + np.pi / ELEVATION_BINS / 2
    azimuth = np.linspace(0, 2 * np.pi, AZIMUTH_BINS, endpoint=False) + np.pi / AZIMUTH_BINS
    polar, azimuth = np.meshgrid(polar, azimuth, indexing="ij")
    unit = np.stack(
        [np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], axis=-1
    ).reshape(1, -1, 3)
    shells = (np.arange(RADIAL_BINS) / RADIAL_BINS + 1 / (2 * RADIAL_BINS)).reshape(-1, 1, 1)
    return (shells * unit).reshape(-1, 3)


class SphericalVoxelizer:
    """Groups normalised patch points into the 420 cells: (B, 512, 3) -> (3, B, 10, 420).

    The output is coordinate-major, samples before cells, so that the point MLP is one matrix
    product and its max over samples runs over an outer dimension (both far faster on CPU).

    Each cell takes the first 10 patch points (in patch order) within CELL_RADIUS of its centre;
    unfilled slots and the slot holding patch point 0 are zero (as in the reference). Points of
    azimuth column j are rotated by -j * 18 degrees about z, which makes a rotation of the patch by
    18 degrees a circular shift of the columns.

    Testing all 512 x 420 pairs would dominate the descriptor's cost, so a lookup grid over the
    ball lists for each grid voxel the cells whose ball reaches it; only those pairs are tested,
    with the exact float32 distance. Patch slots past `counts` (the keypoint filling an unfilled
    ball, zero after centring) are skipped: they come last in patch order and equal an empty slot.
    """

    GRID_VOXELS = 32  # per axis

    def __init__(self, device: torch.device):
        self.device = device
        self.cell_r2 = torch.tensor(np.float32(CELL_RADIUS) * np.float32(CELL_RADIUS), device=device)
        self._build_lookup(cell_centres())

    def _build_lookup(self, centres: np.ndarray) -> None:
        g = self.GRID_VOXELS
        self.grid_low = float(-(np.abs(centres).max() + CELL_RADIUS))
        self.grid_step = -2 * self.grid_low / g
        edges = self.grid_low + self.grid_step * np.arange(g + 1)
        # Squared distance from each cell centre to each voxel slab, per axis: (cells, 3, g).
        gap = np.maximum(np.maximum(edges[None, None, :-1] - centres[:, :, None], centres[:, :, None] - edges[None, None, 1:]), 0) ** 2
        # The margin absorbs float32 rounding of the voxel assignment and of the exact test.
        reach2 = (CELL_RADIUS + 1e-4) ** 2
        reaches = np.stack(
            [(gx[:, None, None] + gy[None, :, None] + gz[None, None, :] < reach2).ravel() for gx, gy, gz in gap]
        )  # (cells, voxels)
        voxel, cell = np.nonzero(reaches.T)  # voxel-major, cells ascending
        counts = np.bincount(voxel, minlength=g**3 + 1)  # the extra last voxel: outside the grid
        self.voxel_count = torch.from_numpy(counts).to(self.device)
        self.voxel_start = torch.from_numpy(np.cumsum(counts) - counts).to(self.device)
        self.entry_cell = torch.from_numpy(cell.astype(np.int32)).to(self.device)
        # Per table entry also the cell's centre and its column's rotation (by -j * 18 degrees),
        # which saves an indirection per pair.
        self.entry_centre = tuple(torch.from_numpy(centres[cell].T.astype(np.float32)).to(self.device))  # x, y, z
        angle = -(cell % AZIMUTH_BINS) * 2 * np.pi / AZIMUTH_BINS
        self.entry_cos = torch.from_numpy(np.cos(angle).astype(np.float32)).to(self.device)
        self.entry_sin = torch.from_numpy(np.sin(angle).astype(np.float32)).to(self.device)

    def _voxel_of(self, xyz: torch.Tensor) -> torch.Tensor:
        """Lookup voxel of each point of xyz (3, M); points outside the grid get the empty voxel."""
        g = self.GRID_VOXELS
        ijk = torch.floor((xyz - self.grid_low) / self.grid_step).long()
        outside = ((ijk < 0) | (ijk >= g)).any(dim=0)
        return ((ijk[0] * g + ijk[1]) * g + ijk[2]).masked_fill_(outside, g**3)

    def __call__(self, patches: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
        """patches (B, n, 3) normalised; counts (B,): slots before it are neighbours, after it filler."""
        b, n, _ = patches.shape
        dev = self.device
        slot = torch.arange(n, device=dev)
        point = torch.nonzero((slot[None, :] < counts[:, None]).reshape(-1)).squeeze(1)  # (patch, slot) order
        xyz = patches.reshape(-1, 3).index_select(0, point).T.contiguous()  # (3, points)
        x, y, z = xyz

        # Candidate (point, table entry) pairs: the table entries of each point's voxel.
        voxel = self._voxel_of(xyz)
        per_point = self.voxel_count.index_select(0, voxel)
        pair = torch.repeat_interleave(per_point)  # index into `point`
        shift = self.voxel_start.index_select(0, voxel) - (torch.cumsum(per_point, 0) - per_point)
        entry = torch.arange(len(pair), device=dev).add_(shift.index_select(0, pair))
        d = [coord.index_select(0, pair).sub_(centre.index_select(0, entry)) for coord, centre in zip((x, y, z), self.entry_centre)]
        hit = torch.nonzero(_squared_distance(*d) < self.cell_r2).squeeze(1)
        pair, entry = pair.index_select(0, hit), entry.index_select(0, hit)

        # First CELL_SAMPLES per (patch, cell) in patch order: pairs are in patch order already, a
        # stable sort by (patch, cell) groups them without disturbing it.
        patch = torch.div(point, n, rounding_mode="floor").to(torch.int32)
        group = (patch * NUM_CELLS).index_select(0, pair).add_(self.entry_cell.index_select(0, entry))
        group, order = torch.sort(group, stable=True)
        per_group = torch.bincount(group, minlength=b * NUM_CELLS).to(torch.int32)
        group_start = torch.cumsum(per_group, 0, dtype=torch.int32).sub_(per_group)
        rank = torch.arange(len(group), device=dev, dtype=torch.int32).sub_(group_start.index_select(0, group))
        kept = torch.nonzero(rank < CELL_SAMPLES).squeeze(1)
        rank, kept = rank.index_select(0, kept), order.index_select(0, kept)
        pair, entry = pair.index_select(0, kept), entry.index_select(0, kept)

        # Write the kept points, rotated by their column's angle, into zeroed slots. Patch point 0
        # stays zero like an unfilled slot, as in the reference (which cannot tell the two apart).
        first = point.remainder(n) == 0
        x, y, z = (coord.masked_fill(first, 0).index_select(0, pair) for coord in (x, y, z))
        cos, sin = self.entry_cos.index_select(0, entry), self.entry_sin.index_select(0, entry)
        position = (patch.index_select(0, pair) * CELL_SAMPLES + rank).long().mul_(NUM_CELLS).add_(self.entry_cell.index_select(0, entry))
        out = torch.zeros((3, b * CELL_SAMPLES * NUM_CELLS), dtype=patches.dtype, device=dev)
        out[0, position] = cos * x - sin * y
        out[1, position] = sin * x + cos * y
        out[2, position] = z
        return out.view(3, b, CELL_SAMPLES, NUM_CELLS)
