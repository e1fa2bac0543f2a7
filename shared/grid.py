"""2-D metric grids in the world frame and Fast Marching helpers (scikit-fmm).

Conventions (REP-103 world: x forward, y left, z up, metres)
-------------------------------------------------------------
A :class:`Grid2D` covers the world x/y plane with square cells of ``cell_size`` metres.
Arrays that live on a grid have shape ``(rows, cols) = grid.shape`` and are indexed
``array[row, col]`` with

* ``col`` increasing with world **x**:  ``col = floor((x - origin_x) / cell_size)``
* ``row`` increasing with world **y**:  ``row = floor((y - origin_y) / cell_size)``

``origin = (origin_x, origin_y)`` is the world position of the *outer corner* of cell
``(0, 0)`` (its minimum x and minimum y), so the centre of cell ``(r, c)`` is at
``(origin_x + (c + 0.5) * cell_size, origin_y + (r + 0.5) * cell_size)``.

Because rows grow with +y, ``matplotlib.pyplot.imshow(array, origin="lower",
extent=grid.extent())`` draws the array in world coordinates (x right, y up).

"Continuous cell coordinates" ``(r, c)`` (float) are used by path extraction: integer values
are cell centres, ``r = (y - origin_y) / cell_size - 0.5``.

Fast Marching
-------------
:func:`geodesic_distance` solves the eikonal equation with scikit-fmm (second-order stencil)
over the free cells only (non-free cells are masked, so distances go around obstacles). Values
are in metres (or in seconds / cost units when a ``speed`` field is given), 0 on the goal cells
and ``inf`` where a cell is not free or not connected to any goal cell. The error against the
exact geodesic distance between cell centres is a fraction of a cell in open space (measured 0.33
cell at most; relative error far from the goal below 0.5 %) and grows by about 1.5 cells where the
front wraps around an obstacle corner (Fast Marching's first-order error at a diffraction point).
Paths extracted from the field are closer to the optimum than the field's value (within a cell when
pulled taut).

:func:`extract_path` follows the negative gradient of such a field from a start point down to a
goal cell. Every segment of the returned polyline lies in free cells only (checked exactly with a
cell traversal, not by sampling); where the smooth gradient step would touch a non-free cell it
falls back to a discrete move to the best 8-neighbour (diagonals only when both side cells are
free), which always exists in a Fast Marching field, so extraction terminates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from shared.jit import numba

__all__ = [
    "Grid2D",
    "GridError",
    "GoalNotFreeError",
    "StartNotFreeError",
    "UnreachableError",
    "PathExtractionError",
    "geodesic_distance",
    "extract_path",
    "path_length",
    "segment_is_free",
    "path_is_free",
    "traverse_cells",
    "dilate_disk",
]


# --------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------


class GridError(ValueError):
    """Bad input to a grid function (wrong shape, dtype, non-positive cell size, ...)."""


class GoalNotFreeError(GridError):
    """The goal mask selects no free cell."""


class StartNotFreeError(GridError):
    """The start of a path lies outside the grid or in a non-free cell."""


class UnreachableError(GridError):
    """The start is free but not connected to any goal cell through free cells."""


class PathExtractionError(RuntimeError):
    """Gradient descent did not reach the goal (a field that is not a Fast Marching field)."""


# --------------------------------------------------------------------------------------------
# Grid type
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Grid2D:
    """A regular 2-D grid over the world x/y plane (see the module docstring for conventions).

    Attributes:
        origin: world ``(x, y)`` in metres of the outer corner (min x, min y) of cell ``(0, 0)``.
        cell_size: side of a square cell in metres (> 0).
        shape: ``(rows, cols)``; rows run along world y, cols along world x.
    """

    origin: tuple[float, float]
    cell_size: float
    shape: tuple[int, int]

    def __post_init__(self) -> None:
        if len(self.origin) != 2 or not all(math.isfinite(float(v)) for v in self.origin):
            raise GridError(f"origin must be two finite numbers, got {self.origin!r}")
        if not (math.isfinite(float(self.cell_size)) and float(self.cell_size) > 0):
            raise GridError(f"cell_size must be a positive finite number of metres, got {self.cell_size!r}")
        if len(self.shape) != 2 or any(int(n) != n or int(n) <= 0 for n in self.shape):
            raise GridError(f"shape must be two positive integers (rows, cols), got {self.shape!r}")
        object.__setattr__(self, "origin", (float(self.origin[0]), float(self.origin[1])))
        object.__setattr__(self, "cell_size", float(self.cell_size))
        object.__setattr__(self, "shape", (int(self.shape[0]), int(self.shape[1])))

    # ---- construction ----------------------------------------------------------------------

    @classmethod
    def from_bounds(
        cls, xmin: float, ymin: float, xmax: float, ymax: float, cell_size: float, pad: float = 0.0
    ) -> Grid2D:
        """Smallest grid that covers ``[xmin, xmax] x [ymin, ymax]`` grown by ``pad`` metres on each side.

        The origin is snapped to a multiple of ``cell_size`` so that grids built from different
        bounds with the same cell size share cell boundaries (useful for incremental maps).
        """
        vals = [float(v) for v in (xmin, ymin, xmax, ymax, cell_size, pad)]
        if not all(math.isfinite(v) for v in vals):
            raise GridError(f"bounds, cell_size and pad must be finite, got {vals}")
        if xmax < xmin or ymax < ymin:
            raise GridError(f"empty bounds: x [{xmin}, {xmax}], y [{ymin}, {ymax}]")
        if cell_size <= 0 or pad < 0:
            raise GridError(f"cell_size must be > 0 and pad >= 0, got {cell_size}, {pad}")
        ox = math.floor((xmin - pad) / cell_size) * cell_size
        oy = math.floor((ymin - pad) / cell_size) * cell_size
        cols = max(1, int(math.ceil((xmax + pad - ox) / cell_size - 1e-9)))
        rows = max(1, int(math.ceil((ymax + pad - oy) / cell_size - 1e-9)))
        # a point exactly on the max boundary belongs to a cell of its own
        if ox + cols * cell_size <= xmax + pad:
            cols += 1
        if oy + rows * cell_size <= ymax + pad:
            rows += 1
        return cls((ox, oy), cell_size, (rows, cols))

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly description (``{"origin": [x, y], "cell_size": s, "shape": [rows, cols]}``)."""
        return {"origin": list(self.origin), "cell_size": self.cell_size, "shape": list(self.shape)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Grid2D:
        try:
            return cls(tuple(d["origin"]), float(d["cell_size"]), tuple(d["shape"]))  # type: ignore[arg-type]
        except (KeyError, TypeError) as exc:
            raise GridError(f"not a grid description: {d!r} ({exc})") from exc

    # ---- geometry ----------------------------------------------------------------------------

    @property
    def rows(self) -> int:
        return self.shape[0]

    @property
    def cols(self) -> int:
        return self.shape[1]

    @property
    def size_m(self) -> tuple[float, float]:
        """World extent ``(width along x, height along y)`` in metres."""
        return (self.cols * self.cell_size, self.rows * self.cell_size)

    def extent(self) -> tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)`` for ``imshow(..., origin="lower", extent=...)``."""
        ox, oy = self.origin
        return (ox, ox + self.cols * self.cell_size, oy, oy + self.rows * self.cell_size)

    def world_to_cell(self, xy: Any) -> tuple[np.ndarray, np.ndarray]:
        """World points ``xy[..., 2]`` (x, y metres; extra trailing z is ignored) -> ``(rows, cols)``
        integer index arrays of the containing cells. Indices may lie outside the grid; check
        with :meth:`contains`."""
        p = np.asarray(xy, dtype=np.float64)
        if p.shape[-1] < 2:
            raise GridError(f"points must have at least 2 coordinates in the last axis, got shape {p.shape}")
        c = np.floor((p[..., 0] - self.origin[0]) / self.cell_size).astype(np.int64)
        r = np.floor((p[..., 1] - self.origin[1]) / self.cell_size).astype(np.int64)
        return r, c

    def world_to_continuous(self, xy: Any) -> np.ndarray:
        """World points ``xy[..., 2]`` -> continuous cell coordinates ``[..., 2]`` as ``(r, c)``
        (integers are cell centres)."""
        p = np.asarray(xy, dtype=np.float64)
        if p.shape[-1] < 2:
            raise GridError(f"points must have at least 2 coordinates in the last axis, got shape {p.shape}")
        c = (p[..., 0] - self.origin[0]) / self.cell_size - 0.5
        r = (p[..., 1] - self.origin[1]) / self.cell_size - 0.5
        return np.stack([r, c], axis=-1)

    def continuous_to_world(self, rc: Any) -> np.ndarray:
        """Continuous cell coordinates ``rc[..., 2]`` as ``(r, c)`` -> world ``[..., 2]`` (x, y)."""
        q = np.asarray(rc, dtype=np.float64)
        x = self.origin[0] + (q[..., 1] + 0.5) * self.cell_size
        y = self.origin[1] + (q[..., 0] + 0.5) * self.cell_size
        return np.stack([x, y], axis=-1)

    def cell_to_world(self, rows: Any, cols: Any) -> np.ndarray:
        """Cell indices -> world ``[..., 2]`` (x, y) of the cell centres."""
        r = np.asarray(rows, dtype=np.float64)
        c = np.asarray(cols, dtype=np.float64)
        return np.stack(
            [self.origin[0] + (c + 0.5) * self.cell_size, self.origin[1] + (r + 0.5) * self.cell_size], axis=-1
        )

    def contains(self, rows: Any, cols: Any) -> np.ndarray:
        """Boolean mask: which ``(rows, cols)`` indices lie inside the grid."""
        r = np.asarray(rows)
        c = np.asarray(cols)
        return (r >= 0) & (r < self.rows) & (c >= 0) & (c < self.cols)

    def contains_world(self, xy: Any) -> np.ndarray:
        r, c = self.world_to_cell(xy)
        return self.contains(r, c)

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World ``(X, Y)`` arrays of shape ``grid.shape`` with every cell centre."""
        xs = self.origin[0] + (np.arange(self.cols) + 0.5) * self.cell_size
        ys = self.origin[1] + (np.arange(self.rows) + 0.5) * self.cell_size
        X, Y = np.meshgrid(xs, ys)
        return X, Y

    def lookup(self, field: np.ndarray, xy: Any, outside: float = np.nan) -> np.ndarray:
        """Value of ``field[rows, cols]`` at the cells containing world points ``xy[..., 2]``;
        ``outside`` where a point is off the grid."""
        self.check_array(field, "field")
        r, c = self.world_to_cell(xy)
        inside = self.contains(r, c)
        out = np.full(r.shape, outside, dtype=np.result_type(field.dtype, np.asarray(outside).dtype))
        out[inside] = field[r[inside], c[inside]]
        return out

    def disk_mask(self, centre_xy: Any, radius_m: float) -> np.ndarray:
        """Cells whose centre lies within ``radius_m`` of a world point (always includes the
        containing cell when that lies on the grid)."""
        cx, cy = float(centre_xy[0]), float(centre_xy[1])
        rad = float(radius_m)
        m = np.zeros(self.shape, dtype=bool)
        cs = self.cell_size
        c0 = max(0, int(math.floor((cx - rad - self.origin[0]) / cs)))
        c1 = min(self.cols - 1, int(math.floor((cx + rad - self.origin[0]) / cs)))
        r0 = max(0, int(math.floor((cy - rad - self.origin[1]) / cs)))
        r1 = min(self.rows - 1, int(math.floor((cy + rad - self.origin[1]) / cs)))
        if c0 <= c1 and r0 <= r1:
            xs = self.origin[0] + (np.arange(c0, c1 + 1) + 0.5) * cs
            ys = self.origin[1] + (np.arange(r0, r1 + 1) + 0.5) * cs
            m[r0 : r1 + 1, c0 : c1 + 1] = (ys[:, None] - cy) ** 2 + (xs[None, :] - cx) ** 2 <= rad**2 + 1e-9 * cs**2
        r, c = self.world_to_cell(np.array([cx, cy]))
        if self.contains(r, c):
            m[int(r), int(c)] = True
        return m

    def check_array(self, a: np.ndarray, name: str = "array") -> None:
        if not isinstance(a, np.ndarray) or a.shape != self.shape:
            got = getattr(a, "shape", type(a).__name__)
            raise GridError(f"{name} must be an array of the grid's shape {self.shape}, got {got}")


# --------------------------------------------------------------------------------------------
# Fast Marching distance
# --------------------------------------------------------------------------------------------


def _as_bool_grid(a: Any, name: str) -> np.ndarray:
    arr = np.asarray(a)
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise GridError(f"{name} must be a 2-D array, got shape {arr.shape}")
    if arr.dtype != np.bool_:
        raise GridError(f"{name} must be a boolean array, got dtype {arr.dtype}")
    return arr


def geodesic_distance(
    free: np.ndarray,
    goal_mask: np.ndarray,
    cell_size_m: float,
    speed: np.ndarray | None = None,
    narrow_m: float = 0.0,
) -> np.ndarray:
    """Fast Marching distance (or travel time) from the goal cells over the free cells.

    Args:
        free: bool ``[H, W]``, True where the robot may be.
        goal_mask: bool ``[H, W]``, the goal cells (only those that are free count).
        cell_size_m: cell side in metres.
        speed: optional float ``[H, W]`` > 0 on free cells; then the result is the travel time
            ``integral ds / speed`` (seconds if speed is in m/s). Cells with speed <= 0 are treated
            as not free.
        narrow_m: if > 0, stop marching beyond this distance/time from the goal (cells farther
            away are ``inf``); 0 marches the whole reachable region.

    Returns:
        float64 ``[H, W]``: 0 on free goal cells, the geodesic distance (metres) or travel time
        elsewhere, ``inf`` on non-free cells and cells not connected to a goal.

    Raises:
        GridError: bad shapes / dtypes / cell size.
        GoalNotFreeError: no goal cell is free.
    """
    import skfmm  # local import: scikit-fmm is only needed here

    free = _as_bool_grid(free, "free")
    goal_mask = _as_bool_grid(goal_mask, "goal_mask")
    if goal_mask.shape != free.shape:
        raise GridError(f"goal_mask shape {goal_mask.shape} differs from free shape {free.shape}")
    cs = float(cell_size_m)
    if not (math.isfinite(cs) and cs > 0):
        raise GridError(f"cell_size_m must be a positive finite number, got {cell_size_m!r}")
    walk = free.copy()
    if speed is not None:
        speed = np.asarray(speed, dtype=np.float64)
        if speed.shape != free.shape:
            raise GridError(f"speed shape {speed.shape} differs from free shape {free.shape}")
        if not np.all(np.isfinite(speed[free])):
            raise GridError("speed must be finite on free cells")
        walk &= speed > 0
    goal = goal_mask & walk
    if not goal.any():
        raise GoalNotFreeError("the goal mask selects no free cell")
    out = np.full(free.shape, np.inf, dtype=np.float64)
    out[goal] = 0.0
    ring = np.zeros_like(goal)
    ring[1:, :] |= goal[:-1, :]
    ring[:-1, :] |= goal[1:, :]
    ring[:, 1:] |= goal[:, :-1]
    ring[:, :-1] |= goal[:, 1:]
    if not (ring & walk & ~goal).any():  # goal cells have no free neighbour: nothing to march
        return out
    # Zero level set half way between goal cells and their neighbours; the distance of a cell
    # centre to the goal cell centres is then (FMM distance to the level set) + half a cell.
    phi = np.ma.MaskedArray(np.where(goal, -1.0, 1.0), mask=~walk)
    kwargs: dict[str, Any] = {"dx": cs, "order": 2}
    if narrow_m and narrow_m > 0:
        kwargs["narrow"] = float(narrow_m)
    try:
        if speed is None:
            d = skfmm.distance(phi, **kwargs)
            offset = 0.5 * cs
        else:
            sp = np.where(walk, speed, 1.0)
            d = skfmm.travel_time(phi, sp, **kwargs)
            # half a cell at the goal cells' own speed (the front starts half a cell away)
            offset = None
    except ValueError as exc:  # skfmm raises ValueError for e.g. a goal with no zero contour
        raise GridError(f"scikit-fmm failed: {exc}") from exc
    dd = np.ma.filled(np.ma.asarray(d, dtype=np.float64), np.inf)
    if offset is None:
        # travel time of the first half cell, approximated with the speed at each reached cell
        sp_safe = np.where(walk, speed, 1.0)  # type: ignore[arg-type]
        dd = dd + 0.5 * cs / sp_safe
    else:
        dd = dd + offset
    reached = walk & ~goal & np.isfinite(dd) & (dd > 0)
    out[reached] = dd[reached]
    return out


# --------------------------------------------------------------------------------------------
# Exact cell traversal (Amanatides & Woo), in continuous cell coordinates
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, inline="always")
def _first_crossing(cell: int, start: float, d: float) -> tuple[float, float]:
    """Along one axis of a segment from ``start`` moving ``d`` (cells per unit t): the t of its first
    cell border after ``cell`` and the t between borders (both 1e30 when it does not move)."""
    if d == 0.0:
        return 1e30, 1e30
    return ((cell + 1 - start) / d) if d > 0 else ((cell - start) / d), abs(1.0 / d)


@numba.njit(cache=True)
def _segment_free(free: np.ndarray, r0: float, c0: float, r1: float, c1: float) -> bool:
    """True when every cell the segment (r0, c0) -> (r1, c1) touches is inside and free.

    Coordinates are continuous cell coordinates (integers = cell centres); a cell ``(i, j)``
    covers ``[i - 0.5, i + 0.5) x [j - 0.5, j + 0.5)``. Passing exactly through a cell corner
    counts the two side cells as touched (conservative).
    """
    H, W = free.shape
    # shift so that cell i covers [i, i+1)
    y0 = r0 + 0.5
    x0 = c0 + 0.5
    y1 = r1 + 0.5
    x1 = c1 + 0.5
    i = int(math.floor(y0))
    j = int(math.floor(x0))
    i_end = int(math.floor(y1))
    j_end = int(math.floor(x1))
    if i < 0 or i >= H or j < 0 or j >= W or not free[i, j]:
        return False
    dy = y1 - y0
    dx = x1 - x0
    step_i = 1 if dy > 0 else -1
    step_j = 1 if dx > 0 else -1
    t_max_i, t_delta_i = _first_crossing(i, y0, dy)
    t_max_j, t_delta_j = _first_crossing(j, x0, dx)
    n_max = abs(i_end - i) + abs(j_end - j) + 2
    for _ in range(n_max):
        if i == i_end and j == j_end:
            return True
        if t_max_i > 1.0 and t_max_j > 1.0:
            return True
        if abs(t_max_i - t_max_j) < 1e-12:
            # through a corner: both side cells count as touched
            ii = i + step_i
            jj = j + step_j
            if ii < 0 or ii >= H or jj < 0 or jj >= W:
                return False
            if not free[ii, j] or not free[i, jj]:
                return False
            i = ii
            j = jj
            t_max_i += t_delta_i
            t_max_j += t_delta_j
        elif t_max_i < t_max_j:
            i += step_i
            t_max_i += t_delta_i
        else:
            j += step_j
            t_max_j += t_delta_j
        if i < 0 or i >= H or j < 0 or j >= W or not free[i, j]:
            return False
    return i == i_end and j == j_end


def traverse_cells(r0: float, c0: float, r1: float, c1: float, shape: tuple[int, int]) -> list[tuple[int, int]]:
    """All cells (inside ``shape``) that the segment between two continuous cell coordinates
    touches, in order (pure Python; for tests and visualisation)."""
    H, W = shape
    cells: list[tuple[int, int]] = []
    y0, x0, y1, x1 = r0 + 0.5, c0 + 0.5, r1 + 0.5, c1 + 0.5
    i, j = int(math.floor(y0)), int(math.floor(x0))
    i_end, j_end = int(math.floor(y1)), int(math.floor(x1))
    dy, dx = y1 - y0, x1 - x0
    si = 1 if dy > 0 else -1
    sj = 1 if dx > 0 else -1
    tmi = ((i + 1 - y0) / dy if dy > 0 else (i - y0) / dy) if dy != 0 else math.inf
    tmj = ((j + 1 - x0) / dx if dx > 0 else (j - x0) / dx) if dx != 0 else math.inf
    tdi = abs(1 / dy) if dy != 0 else math.inf
    tdj = abs(1 / dx) if dx != 0 else math.inf

    def add(a: int, b: int) -> None:
        if 0 <= a < H and 0 <= b < W:
            cells.append((a, b))

    add(i, j)
    for _ in range(abs(i_end - i) + abs(j_end - j) + 2):
        if (i == i_end and j == j_end) or (tmi > 1 and tmj > 1):
            break
        if abs(tmi - tmj) < 1e-12:
            add(i + si, j)
            add(i, j + sj)
            i, j = i + si, j + sj
            tmi += tdi
            tmj += tdj
        elif tmi < tmj:
            i += si
            tmi += tdi
        else:
            j += sj
            tmj += tdj
        add(i, j)
    return cells


def segment_is_free(free: np.ndarray, p0_rc: Any, p1_rc: Any) -> bool:
    """True when the segment between two continuous cell coordinates ``(r, c)`` touches only
    free cells inside the grid."""
    free = _as_bool_grid(free, "free")
    return bool(_segment_free(free, float(p0_rc[0]), float(p0_rc[1]), float(p1_rc[0]), float(p1_rc[1])))


def path_is_free(free: np.ndarray, path_rc: np.ndarray) -> bool:
    """True when every segment of a polyline ``[N, 2]`` (continuous cell coordinates) is free."""
    free = _as_bool_grid(free, "free")
    p = np.asarray(path_rc, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) == 0:
        raise GridError(f"path must be [N, 2] with N >= 1, got shape {p.shape}")
    if len(p) == 1:
        return bool(_segment_free(free, p[0, 0], p[0, 1], p[0, 0], p[0, 1]))
    return bool(_path_free(free, p))


@numba.njit(cache=True)
def _path_free(free: np.ndarray, p: np.ndarray) -> bool:
    for k in range(len(p) - 1):
        if not _segment_free(free, p[k, 0], p[k, 1], p[k + 1, 0], p[k + 1, 1]):
            return False
    return True


# --------------------------------------------------------------------------------------------
# Gradient-descent path extraction
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, inline="always")
def _difference(after: float, v: float, before: float) -> float:
    """The derivative at a cell of value ``v`` from its neighbours' values (inf: none there): central
    where both are finite, one-sided where one is, 0 where none is."""
    if np.isfinite(after) and np.isfinite(before):
        return 0.5 * (after - before)
    if np.isfinite(after):
        return after - v
    if np.isfinite(before):
        return v - before
    return 0.0


@numba.njit(cache=True)
def _cell_gradient(D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-cell gradient (d/dr, d/dc) from finite neighbours: central differences where both
    neighbours are finite, one-sided otherwise, 0 where none is."""
    H, W = D.shape
    gr = np.zeros((H, W))
    gc = np.zeros((H, W))
    for i in range(H):
        for j in range(W):
            v = D[i, j]
            if not np.isfinite(v):
                continue
            gr[i, j] = _difference(D[i + 1, j] if i + 1 < H else np.inf, v, D[i - 1, j] if i - 1 >= 0 else np.inf)
            gc[i, j] = _difference(D[i, j + 1] if j + 1 < W else np.inf, v, D[i, j - 1] if j - 1 >= 0 else np.inf)
    return gr, gc


@numba.njit(cache=True)
def _interp_gradient(D: np.ndarray, gr: np.ndarray, gc: np.ndarray, r: float, c: float) -> tuple[float, float]:
    """Bilinear interpolation of the cell gradient over the finite cells around (r, c)."""
    H, W = D.shape
    i0 = int(math.floor(r))
    j0 = int(math.floor(c))
    fr = r - i0
    fc = c - j0
    sr = 0.0
    sc = 0.0
    sw = 0.0
    for di in range(2):
        for dj in range(2):
            i = i0 + di
            j = j0 + dj
            if i < 0 or i >= H or j < 0 or j >= W or not np.isfinite(D[i, j]):
                continue
            w = (fr if di == 1 else 1.0 - fr) * (fc if dj == 1 else 1.0 - fc)
            sr += w * gr[i, j]
            sc += w * gc[i, j]
            sw += w
    if sw <= 1e-9:
        return 0.0, 0.0
    return sr / sw, sc / sw


@numba.njit(cache=True)
def _grow(a: np.ndarray) -> np.ndarray:
    b = np.empty((2 * len(a), 2))
    b[: len(a)] = a
    return b


@numba.njit(cache=True)
def _descend(
    D: np.ndarray, goal: np.ndarray, r: float, c: float, step: float, max_iter: int
) -> tuple[np.ndarray, int]:
    """Returns (path[N, 2], status): status 0 reached, 1 stuck, 2 iteration limit."""
    H, W = D.shape
    free = np.isfinite(D)
    gr, gc = _cell_gradient(D)
    out = np.empty((max(64, 4 * (H + W)), 2))
    n = 0
    out[n, 0] = r
    out[n, 1] = c
    n += 1
    ci = int(math.floor(r + 0.5))
    cj = int(math.floor(c + 0.5))
    best = D[ci, cj]
    stall = 0
    for _ in range(max_iter):
        ci = int(math.floor(r + 0.5))
        cj = int(math.floor(c + 0.5))
        if goal[ci, cj]:
            return out[:n], 0
        moved = False
        if stall < 3:
            g0, g1 = _interp_gradient(D, gr, gc, r, c)
            gn = math.sqrt(g0 * g0 + g1 * g1)
            if gn > 1e-12:
                nr = r - step * g0 / gn
                nc = c - step * g1 / gn
                if _segment_free(free, r, c, nr, nc):
                    r = nr
                    c = nc
                    moved = True
                    ni = int(math.floor(r + 0.5))
                    nj = int(math.floor(c + 0.5))
                    if D[ni, nj] < best - 1e-12:
                        best = D[ni, nj]
                        stall = 0
                    else:
                        stall += 1
        if not moved:
            # discrete move to the best 8-neighbour with a lower value than the current cell
            bv = D[ci, cj]
            bi = -1
            bj = -1
            for di in range(-1, 2):
                for dj in range(-1, 2):
                    if di == 0 and dj == 0:
                        continue
                    i = ci + di
                    j = cj + dj
                    if i < 0 or i >= H or j < 0 or j >= W or not free[i, j]:
                        continue
                    if di != 0 and dj != 0 and (not free[ci + di, cj] or not free[ci, cj + dj]):
                        continue
                    if D[i, j] < bv:
                        bv = D[i, j]
                        bi = i
                        bj = j
            if bi < 0:
                return out[:n], 1
            if not _segment_free(free, r, c, float(bi), float(bj)):
                # cannot happen for a point inside its cell (convexity); be safe: snap first
                if n + 1 >= len(out):
                    out = _grow(out)
                out[n, 0] = ci
                out[n, 1] = cj
                n += 1
            r = float(bi)
            c = float(bj)
            best = min(best, bv)
            stall = 0
        if n + 1 >= len(out):
            out = _grow(out)
        out[n, 0] = r
        out[n, 1] = c
        n += 1
    return out[:n], 2


def extract_path(
    distance: np.ndarray,
    start_rc: Any,
    goal_mask: np.ndarray | None = None,
    step_cells: float = 0.5,
    simplify: bool = True,
    simplify_tol_cells: float = 0.25,
) -> np.ndarray:
    """Gradient-descent path from ``start_rc`` down a Fast Marching field to a goal cell.

    Args:
        distance: float ``[H, W]`` from :func:`geodesic_distance` (``inf`` = not free / unreachable).
        start_rc: continuous cell coordinates ``(r, c)`` of the start (e.g. from
            ``grid.world_to_continuous(xy)``).
        goal_mask: bool ``[H, W]`` of goal cells; default: the cells where ``distance == 0``.
        step_cells: gradient step length in cells (0 < step <= 0.5).
        simplify: drop intermediate points while the straight segment stays free and deviates
            from the descended polyline by at most ``simplify_tol_cells`` (keeps the shape, fewer
            points).
        simplify_tol_cells: deviation allowed by ``simplify``; ``math.inf`` pulls the string taut
            (shortest free polyline along the descended one; right for plain distance fields, it
            ignores a travel-time field's preference for fast cells).

    Returns:
        float64 ``[N, 2]`` continuous cell coordinates from the start to the centre of the goal
        cell reached (convert with ``grid.continuous_to_world``). Every segment touches only cells
        with finite distance.

    Raises:
        StartNotFreeError: the start is off the grid or on a cell with infinite distance that is
            also not free (non-finite distance means: not free or unreachable; the caller decides;
            here the start cell must have a finite value), see :class:`UnreachableError`.
        UnreachableError: the start cell has infinite distance.
        PathExtractionError: descent got stuck (the field is not a Fast Marching field).
    """
    D = np.asarray(distance, dtype=np.float64)
    if D.ndim != 2:
        raise GridError(f"distance must be 2-D, got shape {D.shape}")
    if np.any(np.isnan(D)):
        raise GridError("distance contains NaN (use inf for blocked cells)")
    if goal_mask is None:
        goal = D == 0.0
    else:
        goal = _as_bool_grid(goal_mask, "goal_mask")
        if goal.shape != D.shape:
            raise GridError(f"goal_mask shape {goal.shape} differs from distance shape {D.shape}")
        goal = goal & np.isfinite(D)
    if not goal.any():
        raise GoalNotFreeError("no goal cell (distance == 0) in the field")
    if not (0 < step_cells <= 0.5):
        raise GridError(f"step_cells must be in (0, 0.5], got {step_cells}")
    r, c = float(start_rc[0]), float(start_rc[1])
    if not (math.isfinite(r) and math.isfinite(c)):
        raise StartNotFreeError(f"start {start_rc!r} is not finite")
    H, W = D.shape
    ci, cj = int(math.floor(r + 0.5)), int(math.floor(c + 0.5))
    if not (0 <= ci < H and 0 <= cj < W):
        raise StartNotFreeError(f"start (r={r:.2f}, c={c:.2f}) is outside the grid {D.shape}")
    if not np.isfinite(D[ci, cj]):
        raise UnreachableError(f"start cell ({ci}, {cj}) is not free or not connected to the goal")
    max_iter = int(8 * (H + W) / step_cells + 4 * np.isfinite(D).sum())
    path, status = _descend(D, goal, r, c, float(step_cells), max_iter)
    if status != 0:
        why = "no lower neighbour" if status == 1 else "iteration limit"
        raise PathExtractionError(f"gradient descent did not reach the goal ({why}) from ({r:.2f}, {c:.2f})")
    gi, gj = int(math.floor(path[-1, 0] + 0.5)), int(math.floor(path[-1, 1] + 0.5))
    end = np.array([[gi, gj]], dtype=np.float64)
    if np.any(path[-1] != end[0]):
        path = np.concatenate([path, end], axis=0)
    if simplify and len(path) > 2:
        path = _simplify(np.isfinite(D), path, float(simplify_tol_cells))
    return path


@numba.njit(cache=True)
def _simplify(free: np.ndarray, p: np.ndarray, tol: float) -> np.ndarray:
    """Greedy polyline simplification: from each kept point jump to the farthest later point whose
    chord is free and stays within ``tol`` cells of all skipped points."""
    n = len(p)
    keep = np.zeros(n, dtype=np.bool_)
    keep[0] = True
    keep[n - 1] = True
    a = 0
    while a < n - 1:
        b = a + 1
        k = a + 2
        while k < n:
            # chord a -> k
            dr = p[k, 0] - p[a, 0]
            dc = p[k, 1] - p[a, 1]
            L = math.sqrt(dr * dr + dc * dc)
            ok = True
            for m in range(a + 1, k):
                if L > 1e-12:
                    dist = abs(dr * (p[m, 1] - p[a, 1]) - dc * (p[m, 0] - p[a, 0])) / L
                else:
                    dist = math.sqrt((p[m, 0] - p[a, 0]) ** 2 + (p[m, 1] - p[a, 1]) ** 2)
                if dist > tol:
                    ok = False
                    break
            if ok and _segment_free(free, p[a, 0], p[a, 1], p[k, 0], p[k, 1]):
                b = k
                k += 1
            else:
                break
        keep[b] = True
        a = b
    return p[keep]


def path_length(path: np.ndarray, cell_size_m: float = 1.0) -> float:
    """Length of a polyline ``[N, 2]`` (in its own units times ``cell_size_m``)."""
    p = np.asarray(path, dtype=np.float64)
    if p.ndim != 2 or len(p) < 1:
        raise GridError(f"path must be [N, D], got shape {p.shape}")
    if len(p) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum() * cell_size_m)


# --------------------------------------------------------------------------------------------
# Morphology
# --------------------------------------------------------------------------------------------


def dilate_disk(mask: np.ndarray, radius_m: float, cell_size_m: float) -> np.ndarray:
    """Cells within ``radius_m`` (centre to centre) of any True cell of ``mask``
    (e.g. obstacles inflated by the robot radius). Exact Euclidean distance transform."""
    from scipy import ndimage

    m = _as_bool_grid(mask, "mask")
    if radius_m < 0 or cell_size_m <= 0:
        raise GridError(f"radius_m must be >= 0 and cell_size_m > 0, got {radius_m}, {cell_size_m}")
    if not m.any():
        return m.copy()
    if radius_m == 0:
        return m.copy()
    dist = ndimage.distance_transform_edt(~m) * float(cell_size_m)
    return dist <= float(radius_m) + 1e-9
