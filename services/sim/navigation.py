"""Free space of a scene for a cylinder robot, geodesic distances and coverage routes.

Grids follow :mod:`shared.grid` (``Grid2D``: rows along world +y, cols along world +x, square cells
of ``cell_size`` metres). Distances are geodesic metres from scikit-fmm through
:func:`shared.grid.geodesic_distance` (``inf`` = blocked or unreachable).

How the free space is made (:func:`compute_free_space`):

1. *navigable*: a downward ray from ``floor_z + step`` at each cell centre hits a surface within
   ``step + 5 cm`` below it (there is floor under the robot, stairs/holes excluded);
2. *occupied*: every triangle is clipped to the slab ``floor_z + step <= z <= floor_z + height``
   and its footprint rasterised (filled polygon plus outline, so thin legs mark their cells);
3. *free*: cells whose centre is farther than ``radius + cell_size`` from the centre of any
   occupied or non-navigable cell (exact Euclidean distance transform, :func:`shared.grid.dilate_disk`).
   The extra cell makes the mask conservative for continuous positions: any point of a free cell
   is at least ``radius`` from occupied geometry along the grid axes (``radius - 0.41 cell`` in the
   worst diagonal case), so a robot checked against it never overlaps the scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence

import numpy as np

from shared.grid import (
    Grid2D,
    GridError,
    UnreachableError,
    dilate_disk,
    extract_path,
    geodesic_distance,
    path_length,
    segment_is_free,
)

class SceneGeometry(Protocol):
    """What the free-space computation reads of a scene (:class:`services.sim.scene.Scene` has it); a
    protocol, so that navigation does not import the scene module that imports it."""

    bounds: tuple[np.ndarray, np.ndarray]
    floor_z: float
    vertices: np.ndarray
    triangles: np.ndarray

    def cast_rays(self, origins: np.ndarray, directions: np.ndarray) -> Any: ...


class NavigationError(RuntimeError):
    """No free space / no route where one is needed (the message says why)."""


# --------------------------------------------------------------------------------- free space
@dataclass
class FreeSpace:
    """Where the robot's centre may be.

    Attributes:
        grid: the :class:`shared.grid.Grid2D` of all masks.
        free: bool ``grid.shape``: a robot of ``radius`` anywhere in the cell touches nothing
            (blocked cells inflated by ``radius + cell_size``, see the module docstring).
        navigable: bool: floor under the cell centre.
        occupied: bool: geometry between ``step`` and ``height`` above the floor in the cell.
        radius, height, step: the robot parameters used (metres).
        floor_z: the floor height (metres).
    """

    grid: Grid2D
    free: np.ndarray
    navigable: np.ndarray
    occupied: np.ndarray
    radius: float
    height: float
    step: float
    floor_z: float = 0.0
    _labels: np.ndarray | None = field(default=None, repr=False)
    _clearance: np.ndarray | None = field(default=None, repr=False)

    @property
    def cell_size(self) -> float:
        return self.grid.cell_size

    def is_free(self, xy) -> np.ndarray:
        """bool per world point ``xy[..., 2]``: inside the grid and on a free cell."""
        r, c = self.grid.world_to_cell(np.asarray(xy, np.float64))
        inside = self.grid.contains(r, c)
        out = np.zeros(np.shape(r), bool)
        out[inside] = self.free[r[inside], c[inside]]
        return out

    def labels(self) -> np.ndarray:
        """int32 connected-component label of every free cell (8-connectivity; 0 = not free)."""
        if self._labels is None:
            from scipy import ndimage

            lab, _ = ndimage.label(self.free, structure=np.ones((3, 3), bool))
            self._labels = lab.astype(np.int32)
        return self._labels

    def component_of(self, xy) -> int:
        r, c = self.grid.world_to_cell(np.asarray(xy, np.float64)[:2])
        if not self.grid.contains(r, c):
            return 0
        return int(self.labels()[int(r), int(c)])

    def largest_component(self) -> np.ndarray:
        """bool mask of the largest connected free region."""
        lab = self.labels()
        if lab.max() == 0:
            raise NavigationError("the scene has no free space for the robot")
        counts = np.bincount(lab.ravel())
        counts[0] = 0
        return lab == int(np.argmax(counts))

    def clearance(self) -> np.ndarray:
        """float64 metres from each cell centre to the nearest non-free cell (0 on non-free cells)."""
        if self._clearance is None:
            from scipy import ndimage

            self._clearance = ndimage.distance_transform_edt(self.free) * self.cell_size
        return self._clearance

    def cells_xy(self, mask: np.ndarray) -> np.ndarray:
        """World ``[N, 2]`` centres of the True cells of ``mask``."""
        r, c = np.nonzero(mask)
        return self.grid.cell_to_world(r, c)

    def nearest_free(self, xy, max_dist: float = 1.0) -> np.ndarray | None:
        """The free cell centre nearest to ``xy`` within ``max_dist`` metres, or None."""
        p = np.asarray(xy, np.float64)[:2]
        X, Y = self.grid.cell_centres()
        d2 = (X - p[0]) ** 2 + (Y - p[1]) ** 2
        d2[~self.free] = np.inf
        k = int(np.argmin(d2))
        if not np.isfinite(d2.flat[k]) or d2.flat[k] > max_dist**2:
            return None
        return np.array([X.flat[k], Y.flat[k]])

    def geodesic_from(self, goal_xy: np.ndarray | None = None, goal_mask: np.ndarray | None = None) -> "GeodesicField":
        """Geodesic distance field from world goal points ``[N, 2]`` (snapped to their cells) or a
        goal cell mask."""
        if goal_mask is None:
            if goal_xy is None:
                raise GridError("give goal_xy or goal_mask")
            g = np.asarray(goal_xy, np.float64).reshape(-1, 2)
            r, c = self.grid.world_to_cell(g)
            ok = self.grid.contains(r, c)
            goal_mask = np.zeros(self.grid.shape, bool)
            goal_mask[r[ok], c[ok]] = True
        return GeodesicField(self.grid, geodesic_distance(self.free, goal_mask & self.free, self.cell_size), goal_mask & self.free)

    def segment_free(self, p0, p1) -> bool:
        """True when the straight segment between world points stays on free cells."""
        a = self.grid.world_to_continuous(np.asarray(p0, np.float64)[:2])
        b = self.grid.world_to_continuous(np.asarray(p1, np.float64)[:2])
        r, c = self.grid.world_to_cell(np.asarray(p0, np.float64)[:2])
        if not self.grid.contains(r, c):
            return False
        return segment_is_free(self.free, a, b)

    def image(self) -> np.ndarray:
        """uint8 RGB ``[rows, cols, 3]`` picture (row 0 = max y): free white, occupied black,
        navigable-but-blocked grey, outside dark blue."""
        img = np.zeros(self.grid.shape + (3,), np.uint8)
        img[:] = (20, 20, 60)
        img[self.navigable] = (150, 150, 150)
        img[self.occupied] = (0, 0, 0)
        img[self.free] = (255, 255, 255)
        return np.ascontiguousarray(img[::-1])


@dataclass
class GeodesicField:
    """A geodesic distance field (metres) to a goal set on a grid."""

    grid: Grid2D
    distance: np.ndarray
    goal_mask: np.ndarray

    def at(self, xy) -> float:
        """Geodesic distance from a world point ``(x, y)``: the minimum over the four surrounding
        cell centres of (their distance + the straight distance to them); ``inf`` if none is reachable.
        Exact at cell centres, within a cell of the true value elsewhere."""
        p = np.asarray(xy, np.float64)[:2]
        q = self.grid.world_to_continuous(p)
        r0, c0 = int(math.floor(q[0])), int(math.floor(q[1]))
        best = math.inf
        H, W = self.grid.shape
        for dr in (0, 1):
            for dc in (0, 1):
                r, c = r0 + dr, c0 + dc
                if 0 <= r < H and 0 <= c < W:
                    v = self.distance[r, c]
                    if np.isfinite(v):
                        ctr = self.grid.cell_to_world(r, c)
                        best = min(best, float(v) + float(np.hypot(*(ctr - p))))
        return best

    def path_from(self, xy) -> np.ndarray:
        """World ``[N, 2]`` polyline from ``xy`` to the nearest goal cell along the field (taut)."""
        start = self.grid.world_to_continuous(np.asarray(xy, np.float64)[:2])
        rc = extract_path(self.distance, start, self.goal_mask, simplify=True, simplify_tol_cells=math.inf)
        return self.grid.continuous_to_world(rc)


# --------------------------------------------------------------------------- rasterisation
def rasterize_obstacles(vertices: np.ndarray, triangles: np.ndarray, grid: Grid2D, z_lo: float, z_hi: float) -> np.ndarray:
    """bool ``grid.shape``: cells touched by the footprint of the part of any triangle that lies in
    ``z_lo <= z <= z_hi`` (exact clip to the slab, then filled polygon + outline)."""
    import cv2

    V = np.asarray(vertices, np.float64)
    T = np.asarray(triangles, np.int64)
    mask = np.zeros(grid.shape, np.uint8)
    if len(T) == 0:
        return mask.astype(bool)
    P = V[T]  # [N, 3, 3]
    z = P[:, :, 2]
    keep = (z.max(axis=1) >= z_lo) & (z.min(axis=1) <= z_hi)
    # footprint bounding box must touch the grid
    x0, x1, y0, y1 = grid.extent()
    keep &= (P[:, :, 0].max(1) >= x0) & (P[:, :, 0].min(1) <= x1) & (P[:, :, 1].max(1) >= y0) & (P[:, :, 1].min(1) <= y1)
    P = P[keep]
    if len(P) == 0:
        return mask.astype(bool)
    z = P[:, :, 2]
    cands = [P]
    valid = [(z >= z_lo) & (z <= z_hi)]
    for i, j in ((0, 1), (1, 2), (2, 0)):
        a, b = P[:, i], P[:, j]
        dz = b[:, 2] - a[:, 2]
        for c in (z_lo, z_hi):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (c - a[:, 2]) / dz
            ok = (np.abs(dz) > 1e-12) & (t >= 0) & (t <= 1)
            pt = a + np.where(ok, t, 0.0)[:, None] * (b - a)
            cands.append(pt[:, None, :])
            valid.append(ok[:, None])
    C = np.concatenate(cands, axis=1)[:, :, :2]  # [N, 9, 2]
    M = np.concatenate(valid, axis=1)  # [N, 9]
    # pixel coordinates: cell (r, c) centre at integer (x=c, y=r), as cv2 expects
    px = (C[..., 0] - grid.origin[0]) / grid.cell_size - 0.5
    py = (C[..., 1] - grid.origin[1]) / grid.cell_size - 0.5
    cnt = M.sum(axis=1)
    # angular order around the centroid of the valid points (they are in convex position)
    w = M.astype(np.float64)
    cx = (px * w).sum(1) / np.maximum(cnt, 1)
    cy = (py * w).sum(1) / np.maximum(cnt, 1)
    ang = np.arctan2(py - cy[:, None], px - cx[:, None])
    ang[~M] = np.inf
    order = np.argsort(ang, axis=1)
    SH = 4  # sub-pixel bits for cv2
    scale = float(1 << SH)
    qx = np.take_along_axis(px, order, 1)
    qy = np.take_along_axis(py, order, 1)
    Q = np.round(np.stack([qx, qy], axis=-1) * scale)
    Q = np.clip(Q, -(2**24), 2**24).astype(np.int32)
    for k in np.flatnonzero(cnt > 0):
        pts = Q[k, : cnt[k]]
        if cnt[k] >= 3:
            cv2.fillConvexPoly(mask, pts, 1, lineType=cv2.LINE_8, shift=SH)
        cv2.polylines(mask, [pts], True, 1, thickness=1, lineType=cv2.LINE_8, shift=SH)
    return mask.astype(bool)


def compute_free_space(scene: SceneGeometry, cell_size: float = 0.05, radius: float = 0.17, height: float = 1.41,
                       step: float = 0.10, pad: float = 0.5) -> FreeSpace:
    """Free space of ``scene`` for a cylinder robot (see the module docstring)."""
    if not (cell_size > 0 and radius >= 0 and height > step > 0):
        raise GridError(f"bad robot/grid parameters cell={cell_size} radius={radius} height={height} step={step}")
    lo, hi = scene.bounds
    grid = Grid2D.from_bounds(lo[0], lo[1], hi[0], hi[1], cell_size, pad=pad)
    fz = scene.floor_z
    X, Y = grid.cell_centres()
    n = X.size
    o = np.stack([X.ravel(), Y.ravel(), np.full(n, fz + step)], axis=1)
    d = np.tile([0.0, 0.0, -1.0], (n, 1))
    hit = scene.cast_rays(o, d)
    navigable = ((hit["triangle"] >= 0) & (hit["t_hit"] <= step + 0.05)).reshape(grid.shape)
    occupied = rasterize_obstacles(scene.vertices, scene.triangles, grid, fz + step, fz + height)
    blocked = occupied | ~navigable
    free = ~dilate_disk(blocked, radius + cell_size, cell_size) if radius > 0 else ~blocked
    return FreeSpace(grid, free, navigable, occupied, float(radius), float(height), float(step), fz)


# ------------------------------------------------------------------------------ coverage route
def coverage_waypoints(fs: FreeSpace, spacing: float = 1.2, start_xy=None, min_clearance: float = 0.1) -> np.ndarray:
    """World ``[N, 2]`` waypoints covering the free region that contains ``start_xy`` (default:
    the largest region): one per ``spacing`` x ``spacing`` block, at the block's cell farthest from
    obstacles, ordered greedily by geodesic distance starting at ``start_xy`` (which is waypoint 0)."""
    if spacing <= 0:
        raise GridError("spacing must be positive")
    if start_xy is None:
        region = fs.largest_component()
        clr = np.where(region, fs.clearance(), -1.0)
        k = int(np.argmax(clr))
        start = fs.grid.cell_to_world(*np.unravel_index(k, fs.grid.shape))
    else:
        start = np.asarray(start_xy, np.float64)[:2]
        lab = fs.component_of(start)
        if lab == 0:
            raise NavigationError(f"start {start.tolist()} is not on free space")
        region = fs.labels() == lab
    clr = np.where(region, fs.clearance(), -1.0)
    b = max(1, int(round(spacing / fs.cell_size)))
    H, W = fs.grid.shape
    pts = []
    for r0 in range(0, H, b):
        for c0 in range(0, W, b):
            blk = clr[r0:r0 + b, c0:c0 + b]
            k = int(np.argmax(blk))
            if blk.flat[k] < min_clearance:
                continue
            r, c = np.unravel_index(k, blk.shape)
            pts.append(fs.grid.cell_to_world(r0 + r, c0 + c))
    order = [start]
    left = [np.asarray(p) for p in pts if np.hypot(*(np.asarray(p) - start)) > 0.5 * spacing]
    cur = start
    while left:
        field_ = fs.geodesic_from(goal_xy=cur[None])
        dists = np.array([field_.at(p) for p in left])
        k = int(np.argmin(dists))
        if not np.isfinite(dists[k]):
            break
        cur = left.pop(k)
        order.append(cur)
    return np.asarray(order)


def route_through(fs: FreeSpace, waypoints: Sequence[np.ndarray]) -> list[np.ndarray]:
    """For consecutive waypoints, the free polyline (world ``[M, 2]``) from one to the next."""
    legs = []
    for a, b in zip(waypoints[:-1], waypoints[1:]):
        f = fs.geodesic_from(goal_xy=np.asarray(b)[None])
        try:
            legs.append(f.path_from(a))
        except UnreachableError:
            continue
    return legs


__all__ = [
    "FreeSpace", "GeodesicField", "NavigationError", "compute_free_space", "rasterize_obstacles",
    "coverage_waypoints", "route_through", "path_length",
]
