"""Bird's-eye occupancy from a Gaussian map and from observations.

Three cell states on a :class:`shared.grid.Grid2D` (default 5 cm): ``UNKNOWN`` (0), ``FREE`` (1),
``OCCUPIED`` (2). They come from two kinds of evidence, kept apart so that *unknown* exists:

**Obstacles** (what blocks the robot), inside the robot's height band
``[floor + obstacle_min_height, floor + robot_height]``:

* *Gaussians* (:meth:`OccupancyMap.set_gaussians`): each Gaussian contributes to the cells under its
  footprint the opacity a vertical ray through the cell centre would collect from it,
  ``alpha_i * P_i(band) * exp(-m^2 / 2)``, where ``m`` is the Mahalanobis distance (under the
  Gaussian's 2-D marginal covariance) from its centre to the nearest point of the cell, so a thin
  Gaussian counts in every cell its footprint touches, and ``P_i(band)`` is the share of its vertical
  marginal inside the band. (For a vertical ray, the minimum over height of the 3-D Mahalanobis
  distance is the 2-D marginal one, so this is the alpha 3DGS compositing would give that ray.)
  That is opacity- and size-aware: a large faint floater spreads a little opacity over many cells, a
  small opaque splat a lot over a few. A cell is occupied when its column's accumulated opacity
  ``1 - prod(1 - alpha)`` reaches ``gaussian_alpha_threshold`` (0.5). Floor Gaussians fall below the
  band and do not count.
* *Depth hits* (:meth:`OccupancyMap.integrate_depth`): back-projected depth pixels whose height lies in
  the band (``depth_hit_threshold`` hits), or far below the floor (a drop: ``cliff_depth``). They are
  the obstacles while exploring, before a Gaussian map exists; once there are Gaussians they count
  only with ``depth_obstacles="always"`` (default ``"auto"``: obstacles come from the Gaussians).

**Free space** comes only from observations, never from "not occupied": a cell is *observed free*
when a camera ray ended on the floor in it, or crossed it less than ``free_ray_max_height`` above the
floor without stopping there (the camera sits near the top of the band, so the rays above that one
crossed the column as well and an obstacle anywhere in the band would have stopped one of them), or
the robot itself stood there (:meth:`OccupancyMap.mark_robot`). Cells without such evidence stay
unknown. The rays come from depth frames with their poses (live frames while exploring, the map's
keyframes otherwise).

**Floor height** is estimated, not assumed: the lowest strong mode of a height histogram, of flat
Gaussians weighted by opacity and footprint area (:func:`estimate_floor_from_gaussians`), or of all
depth hits so far (:func:`estimate_floor_height`), below the lowest camera seen. Every depth hit is
kept in a per-cell height histogram (``height_bin``), so a later, better floor estimate re-classifies
earlier hits without re-reading any frame.

**Incremental**: the grid grows (keeping its cell alignment) when data leaves it; each depth frame is
integrated once; Gaussians can be replaced (:meth:`set_gaussians`, a re-optimised map) or appended
(:meth:`add_gaussians`, a growing one). Derived layers are cached until the evidence changes.

**Inflation**: occupied cells grown by ``robot_radius + inflation_margin``; the planner only drives
on free, non-inflated cells (:meth:`OccupancyMap.traversable`), and on the *driven corridor*.

**Driven corridor** (:meth:`OccupancyMap.add_robot_path`): where the robot's centre has already been
(the camera centres of a map's keyframes, in order) is proof that the robot fits there, whatever the
map says: Gaussian footprints are a few centimetres wider than the surfaces they come from, so a
doorway the robot drove through can come out narrower than the robot plus its margin and the
inflation closes it (the rooms behind it become unreachable). Consecutive positions at most
``path_max_gap`` apart are joined by straight segments unless a segment crosses an occupied cell;
the cells within ``path_radius`` of the segments are traversable unless occupied, and the robot's
footprint along them (as for :meth:`OccupancyMap.mark_robot`) is free.

The world is REP-103 (z up), so the floor is a horizontal plane ``z = floor_z``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.planning.config import OccupancyConfig
from shared.floor import FloorError, estimate_floor_from_gaussians, estimate_floor_height, lowest_strong_mode  # noqa: F401
from shared.grid import Grid2D, dilate_disk
from shared.jit import numba
from shared.messages import CELL_FREE, CELL_OCCUPIED, CELL_UNKNOWN, OccupancyGrid

__all__ = [
    "UNKNOWN",
    "FREE",
    "OCCUPIED",
    "OccupancyError",
    "OccupancyMap",
    "OccupancyLayers",
    "estimate_floor_height",
    "estimate_floor_from_gaussians",
    "gaussian_covariances",
    "depth_to_world_points",
]

UNKNOWN = np.uint8(0)
FREE = np.uint8(1)
OCCUPIED = np.uint8(2)


class OccupancyError(FloorError):
    """Bad input to the occupancy map (shapes, non-finite values) or no data to estimate from (the
    floor estimate's own error, :class:`shared.floor.FloorError`, is its base)."""


def gaussian_covariances(scales: np.ndarray, quats_xyzw: np.ndarray | None = None) -> np.ndarray:
    """World covariances ``[N, 3, 3]`` from standard deviations ``scales[N, 3]`` (metres, along the
    local axes) and unit rotations ``quats_xyzw[N, 4]`` (x y z w); without rotations the local axes
    are the world axes."""
    s = np.asarray(scales, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 3:
        raise OccupancyError(f"scales must be [N, 3], got {s.shape}")
    if quats_xyzw is None:
        C = np.zeros((len(s), 3, 3))
        C[:, [0, 1, 2], [0, 1, 2]] = s**2
        return C
    from shared.geometry import quat_xyzw_to_rotmat

    q = np.asarray(quats_xyzw, dtype=np.float64)
    if q.shape != (len(s), 4):
        raise OccupancyError(f"quats_xyzw must be [N, 4] like scales, got {q.shape}")
    n = np.linalg.norm(q, axis=1, keepdims=True)
    if np.any(~np.isfinite(n)) or np.any(n < 1e-12):
        raise OccupancyError("quaternions must be finite and non-zero")
    R = quat_xyzw_to_rotmat(q / n)
    M = R * s[:, None, :]
    return M @ np.swapaxes(M, 1, 2)


def depth_to_world_points(
    depth: np.ndarray, K: np.ndarray, world_from_camera: np.ndarray, stride: int = 1, max_range: float = np.inf
) -> np.ndarray:
    """World points ``[M, 3]`` of the valid pixels (every ``stride``-th in each direction) of a
    z-depth image (metres, optical camera with intrinsics ``K``), at most ``max_range`` from the
    camera."""
    from shared.geometry import backproject_depth, transform_points

    d = np.asarray(depth, dtype=np.float32)
    if d.ndim != 2:
        raise OccupancyError(f"depth must be HxW, got shape {d.shape}")
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(world_from_camera, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise OccupancyError("K must be a finite 3x3 matrix")
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise OccupancyError("world_from_camera must be a finite 4x4 matrix")
    sub = d[::stride, ::stride]
    Ks = K.copy()
    Ks[0, 0] /= stride
    Ks[1, 1] /= stride
    Ks[0, 2] /= stride
    Ks[1, 2] /= stride
    pc = backproject_depth(sub, Ks).reshape(-1, 3)
    ok = np.all(np.isfinite(pc), axis=1)
    pc = pc[ok]
    if np.isfinite(max_range):
        pc = pc[np.linalg.norm(pc, axis=1) <= max_range]
    return transform_points(T, pc)


# --------------------------------------------------------------------------------------------
# numba kernels
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _cast_rays(cam, pts, ox, oy, cs, min_cross, hist, zlo, bin_h):
    H, W = min_cross.shape
    NB = hist.shape[2]
    half = 0.5 * cs
    for k in range(pts.shape[0]):
        px = pts[k, 0]
        py = pts[k, 1]
        pz = pts[k, 2]
        dx = px - cam[0]
        dy = py - cam[1]
        dz = pz - cam[2]
        hc = int(math.floor((px - ox) / cs))
        hr = int(math.floor((py - oy) / cs))
        horiz = math.sqrt(dx * dx + dy * dy)
        n = int(horiz / half) + 1
        for s in range(n):
            t = s / n
            x = cam[0] + t * dx
            y = cam[1] + t * dy
            c = int(math.floor((x - ox) / cs))
            r = int(math.floor((y - oy) / cs))
            if (r == hr and c == hc) or r < 0 or r >= H or c < 0 or c >= W:
                continue
            # the lowest height of the ray inside this sample's half-cell stretch
            z = cam[2] + t * dz
            z2 = cam[2] + min(1.0, (s + 1) / n) * dz
            zm = min(z, z2)
            if zm < min_cross[r, c]:
                min_cross[r, c] = zm
        if 0 <= hr < H and 0 <= hc < W:
            b = int(math.floor((pz - zlo) / bin_h))
            if b < 0:
                b = 0
            elif b >= NB:
                b = NB - 1
            if hist[hr, hc, b] < 65535:
                hist[hr, hc, b] += 1


@numba.njit(cache=True)
def _splat_columns(means, cxx, cxy, cyy, sz, alpha, band_lo, band_hi, ox, oy, cs, ext, smooth2, max_sigma, logT):
    H, W = logT.shape
    half = 0.5 * cs
    inv_sqrt2 = 1.0 / math.sqrt(2.0)
    for i in range(means.shape[0]):
        s = max(sz[i], 1e-4)
        pb = 0.5 * (math.erf((band_hi - means[i, 2]) / s * inv_sqrt2) - math.erf((band_lo - means[i, 2]) / s * inv_sqrt2))
        a = alpha[i] * pb
        if a < 1e-3:
            continue
        if cxx[i] > max_sigma * max_sigma or cyy[i] > max_sigma * max_sigma or s > max_sigma:
            continue
        xx = cxx[i] + smooth2
        yy = cyy[i] + smooth2
        xy = cxy[i]
        det = xx * yy - xy * xy
        if det <= 1e-16:
            continue
        rx = ext * math.sqrt(xx) + half
        ry = ext * math.sqrt(yy) + half
        mx = means[i, 0]
        my = means[i, 1]
        c0 = max(0, int(math.floor((mx - rx - ox) / cs)))
        c1 = min(W - 1, int(math.floor((mx + rx - ox) / cs)))
        r0 = max(0, int(math.floor((my - ry - oy) / cs)))
        r1 = min(H - 1, int(math.floor((my + ry - oy) / cs)))
        e2 = ext * ext
        for r in range(r0, r1 + 1):
            yc = oy + (r + 0.5) * cs - my
            # offset to the nearest point of the cell (per axis), so that a Gaussian counts in
            # every cell its footprint touches and in no other
            yc = math.copysign(max(abs(yc) - half, 0.0), yc)
            for c in range(c0, c1 + 1):
                xc = ox + (c + 0.5) * cs - mx
                xc = math.copysign(max(abs(xc) - half, 0.0), xc)
                m2 = (yy * xc * xc - 2.0 * xy * xc * yc + xx * yc * yc) / det
                if m2 > e2:
                    continue
                ai = a * math.exp(-0.5 * m2)
                if ai > 0.999:
                    ai = 0.999
                logT[r, c] += math.log(1.0 - ai)


# --------------------------------------------------------------------------------------------
# The map
# --------------------------------------------------------------------------------------------


@dataclass
class OccupancyLayers:
    """Derived layers of an :class:`OccupancyMap` (all ``[rows, cols]`` on ``grid``)."""

    grid: Grid2D
    floor_z: float
    state: np.ndarray  # uint8 UNKNOWN / FREE / OCCUPIED
    occupied: np.ndarray  # bool
    free: np.ndarray  # bool, observed free and not occupied
    inflated: np.ndarray  # bool, within robot radius + margin of an occupied cell
    version: int
    driven: np.ndarray | None = None  # bool, the driven corridor (traversable unless occupied)
    _speed: Any = None

    @property
    def unknown(self) -> np.ndarray:
        return self.state == UNKNOWN

    def traversable(self, unknown_is_traversable: bool = False) -> np.ndarray:
        base = self.free | (self.unknown if unknown_is_traversable else False)
        trav = base & ~self.inflated
        if self.driven is not None:
            trav |= self.driven & ~self.occupied
        return trav

    def covering(self, xy: Any, margin: float = 1.0) -> "OccupancyLayers":
        """These layers on a grid grown (cell-aligned) to contain the world points ``xy [N, 2]`` with
        ``margin`` metres around them; the new cells are unknown. ``self`` when they already lie
        inside. (An episode can start, or a target lie, where the exploration never looked.)"""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        g = self.grid
        x0, x1, y0, y1 = g.extent()
        if len(p) == 0 or (np.all(p[:, 0] >= x0 + 2 * g.cell_size) and np.all(p[:, 0] < x1 - 2 * g.cell_size)
                           and np.all(p[:, 1] >= y0 + 2 * g.cell_size) and np.all(p[:, 1] < y1 - 2 * g.cell_size)):
            return self
        cs = g.cell_size
        dc = max(0, int(math.ceil((x0 - (p[:, 0].min() - margin)) / cs)))
        dr = max(0, int(math.ceil((y0 - (p[:, 1].min() - margin)) / cs)))
        ec = max(0, int(math.ceil((p[:, 0].max() + margin - x1) / cs)))
        er = max(0, int(math.ceil((p[:, 1].max() + margin - y1) / cs)))
        H, W = g.shape
        grid = Grid2D((g.origin[0] - dc * cs, g.origin[1] - dr * cs), cs, (H + dr + er, W + dc + ec))

        def pad(a: np.ndarray | None, fill: Any) -> np.ndarray | None:
            if a is None:
                return None
            out = np.full(grid.shape, fill, dtype=a.dtype)
            out[dr : dr + H, dc : dc + W] = a
            return out

        return OccupancyLayers(grid, self.floor_z, pad(self.state, UNKNOWN), pad(self.occupied, False),
                               pad(self.free, False), pad(self.inflated, False), self.version,
                               pad(self.driven, False))

    def message(self, map_id: str, stamp_ns: int) -> OccupancyGrid:
        """These layers as an :class:`~shared.messages.OccupancyGrid` (ROS cell values: unknown -1, free 0,
        occupied 100; obstacles as observed, not inflated)."""
        cells = np.full(self.grid.shape, CELL_UNKNOWN, dtype=np.int8)
        cells[self.state == FREE] = CELL_FREE
        cells[self.state == OCCUPIED] = CELL_OCCUPIED
        return OccupancyGrid(stamp_ns=stamp_ns, map_id=map_id, resolution_m=self.grid.cell_size,
                             origin_xy=list(self.grid.origin), version=self.version, cells=cells,
                             floor_z=self.floor_z if math.isfinite(self.floor_z) else None)

    def speed(self, planner: Any, inflation_radius: float) -> np.ndarray:
        """The planner's speed field for these layers (cached per planner settings)."""
        from services.planning.planner import speed_field

        key = (planner.slow_zone, planner.min_speed, float(inflation_radius))
        if self._speed is None or self._speed[0] != key:
            self._speed = (key, speed_field(self.occupied, self.grid.cell_size, inflation_radius, planner))
        return self._speed[1]


class OccupancyMap:
    """An incrementally updated bird's-eye occupancy map (see the module docstring).

    Args:
        config: :class:`OccupancyConfig`.
        floor_z: a known floor height; ``None`` (default) estimates it from the data.
        grid: an initial grid (it still grows when data leaves it).
    """

    def __init__(self, config: OccupancyConfig | None = None, floor_z: float | None = None, grid: Grid2D | None = None):
        self.config = config or OccupancyConfig()
        self._fixed_floor = None if floor_z is None else float(floor_z)
        self.grid: Grid2D | None = None
        self._min_cross: np.ndarray | None = None
        self._hist: np.ndarray | None = None
        self._visited: np.ndarray | None = None
        self._logT: np.ndarray | None = None
        self._zlo: float | None = None  # height of the bottom of hist bin 0
        self._nbins = 0
        # floor evidence from depth: absolute height histogram (1 cm bins over [-20, 20] m)
        self._zh_bins = 4000
        self._zh_lo = -20.0
        self._zhist = np.zeros(self._zh_bins)
        self._min_cam_z = np.inf
        self._floor_depth: float | None = None
        self._floor_gauss: float | None = None
        self._floor_used_for_gauss: float | None = None
        # Gaussians (world covariance components, for re-splatting when the floor moves)
        self._g_means = np.zeros((0, 3))
        self._g_cov = np.zeros((0, 3))  # cxx, cxy, cyy
        self._g_sz = np.zeros((0,))
        self._g_alpha = np.zeros((0,))
        self._g_cov3 = np.zeros((0, 6))  # xx xy xz yy yz zz (line-of-sight tests)
        self._kdtree: Any = None
        # the driven corridor: robot centre positions in order, and whether each joins the previous one
        self._path_xy = np.zeros((0, 2))
        self._path_link = np.zeros((0,), dtype=bool)
        self.num_frames = 0
        self.version = 0
        self._cache: OccupancyLayers | None = None
        if grid is not None:
            self._allocate(grid)

    # ---------------------------------------------------------------------------- floor
    @property
    def floor_z(self) -> float | None:
        """Current floor height estimate (m), ``None`` before any evidence."""
        if self._fixed_floor is not None:
            return self._fixed_floor
        if self._floor_gauss is not None:
            return self._floor_gauss
        return self._floor_depth

    def _estimate_floor_from_gaussians(self) -> None:
        """The floor height from the Gaussians' full covariances (None when no floor mode is found)."""
        full_C = np.zeros((len(self._g_means), 3, 3))
        full_C[:, 0, 0], full_C[:, 0, 1], full_C[:, 1, 1] = self._g_cov.T
        full_C[:, 1, 0] = full_C[:, 0, 1]
        full_C[:, 2, 2] = self._g_sz**2
        try:
            self._floor_gauss = estimate_floor_from_gaussians(self._g_means, full_C, self._g_alpha, self._below())
        except FloorError:
            self._floor_gauss = None

    def _below(self) -> float | None:
        return None if not np.isfinite(self._min_cam_z) else self._min_cam_z - 0.3

    def _update_depth_floor(self) -> None:
        centres = self._zh_lo + (np.arange(self._zh_bins) + 0.5) * 0.01
        below = self._below()
        h = self._zhist.copy()
        if below is not None:
            h[centres >= below] = 0
        f = lowest_strong_mode(centres, h, 0.3, 1.5)
        if f is not None:
            self._floor_depth = f

    # ---------------------------------------------------------------------------- grid
    def _allocate(self, grid: Grid2D) -> None:
        H, W = grid.shape
        self._min_cross = np.full((H, W), np.inf, dtype=np.float32)
        self._visited = np.zeros((H, W), dtype=bool)
        self._logT = np.zeros((H, W), dtype=np.float32)
        if self._nbins:
            self._hist = np.zeros((H, W, self._nbins), dtype=np.uint16)
        self.grid = grid

    def _init_hist(self, lo: float, hi: float) -> None:
        """Allocate the per-cell height histogram over absolute heights ``[lo, hi]`` (fixed for the
        map's life: every later floor estimate is read against it)."""
        cfg = self.config
        self._zlo = float(lo)
        self._nbins = int(math.ceil((hi - lo) / cfg.height_bin)) + 1
        if self.grid is not None:
            self._hist = np.zeros(self.grid.shape + (self._nbins,), dtype=np.uint16)

    def ensure_bounds(self, xmin: float, ymin: float, xmax: float, ymax: float) -> bool:
        """Grow the grid (cell-aligned, by ``pad``) so that it covers the box; True if it grew."""
        cs = self.config.cell_size
        if self.grid is None:
            self._allocate(Grid2D.from_bounds(xmin, ymin, xmax, ymax, cs, pad=self.config.pad))
            return True
        x0, x1, y0, y1 = self.grid.extent()
        if xmin >= x0 and ymin >= y0 and xmax < x1 and ymax < y1:
            return False
        new = Grid2D.from_bounds(min(xmin, x0), min(ymin, y0), max(xmax, x1 - 1e-9), max(ymax, y1 - 1e-9), cs,
                                 pad=self.config.pad)
        dc = int(round((self.grid.origin[0] - new.origin[0]) / cs))
        dr = int(round((self.grid.origin[1] - new.origin[1]) / cs))
        H, W = self.grid.shape
        old = (self._min_cross, self._visited, self._logT, self._hist)
        self._allocate(new)
        self._min_cross[dr : dr + H, dc : dc + W] = old[0]
        self._visited[dr : dr + H, dc : dc + W] = old[1]
        self._logT[dr : dr + H, dc : dc + W] = old[2]
        if old[3] is not None:
            self._hist[dr : dr + H, dc : dc + W] = old[3]
        self._touch()
        return True

    def _touch(self) -> None:
        self.version += 1
        self._cache = None

    # ---------------------------------------------------------------------------- depth frames
    def integrate_depth(self, depth: np.ndarray, K: np.ndarray, world_from_camera: np.ndarray) -> int:
        """Integrate one z-depth frame (metres, 0/NaN invalid) seen by an optical camera with
        intrinsics ``K`` at ``world_from_camera``. Returns the number of rays cast."""
        cfg = self.config
        d = np.asarray(depth)
        if d.ndim != 2:
            raise OccupancyError(f"depth must be HxW, got shape {d.shape}")
        stride = max(1, int(math.ceil(math.sqrt(d.size / cfg.max_rays_per_frame))))
        pts = depth_to_world_points(d, K, world_from_camera, stride=stride, max_range=cfg.max_range)
        cam = np.asarray(world_from_camera, dtype=np.float64)[:3, 3].copy()
        return self.integrate_points(cam, pts)

    def integrate_points(self, camera_xyz: np.ndarray, points_xyz: np.ndarray) -> int:
        """Integrate rays from one camera centre ``[3]`` to surface points ``[M, 3]`` (world)."""
        cam = np.asarray(camera_xyz, dtype=np.float64).reshape(3)
        pts = np.ascontiguousarray(np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3))
        if not np.all(np.isfinite(cam)):
            raise OccupancyError("camera position must be finite")
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        self._min_cam_z = min(self._min_cam_z, float(cam[2]))
        self.num_frames += 1
        if len(pts) == 0:
            self._touch()
            return 0
        # floor evidence
        idx = np.clip(((pts[:, 2] - self._zh_lo) / 0.01).astype(np.int64), 0, self._zh_bins - 1)
        self._zhist += np.bincount(idx, minlength=self._zh_bins)
        self._update_depth_floor()
        if self._zlo is None:
            # heights from 2.5 m below the first camera (floors lower than that are not expected)
            # to 1 m above it (the robot's band ends near the camera)
            self._init_hist(cam[2] - 2.5, cam[2] + 1.0)
        lo = np.minimum(pts[:, :2].min(0), cam[:2])
        hi = np.maximum(pts[:, :2].max(0), cam[:2])
        self.ensure_bounds(lo[0], lo[1], hi[0], hi[1])
        if self._hist is None:
            self._hist = np.zeros(self.grid.shape + (self._nbins,), dtype=np.uint16)
        g = self.grid
        _cast_rays(cam, pts, g.origin[0], g.origin[1], g.cell_size, self._min_cross, self._hist, float(self._zlo),
                   float(self.config.height_bin))
        if self._logT is not None and len(self._g_means) and self._floor_used_for_gauss != self.floor_z:
            self._resplat()
        self._touch()
        return len(pts)

    def mark_robot(self, x: float, y: float) -> None:
        """The robot stands at world ``(x, y)``: the cells of its footprint are free."""
        cfg = self.config
        r = max(cfg.robot_radius - cfg.cell_size, 0.5 * cfg.cell_size)
        self.ensure_bounds(x - r, y - r, x + r, y + r)
        m = self.grid.disk_mask((x, y), r)
        if not (m & ~self._visited).any():
            return
        self._visited |= m
        self._touch()

    def add_robot_path(self, xy: Any, continues: bool = True) -> None:
        """The robot's centre was at these world positions ``[N, 2]``, in this order (e.g. a map's
        keyframe camera centres): see *Driven corridor* in the module docstring. ``continues``: the
        first position follows the last one added before (the same drive)."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if not np.all(np.isfinite(p)):
            raise OccupancyError("robot path positions must be finite")
        if len(p) == 0:
            return
        r = self.config.robot_radius
        self.ensure_bounds(float(p[:, 0].min()) - r, float(p[:, 1].min()) - r, float(p[:, 0].max()) + r,
                           float(p[:, 1].max()) + r)
        link = np.ones(len(p), dtype=bool)
        link[0] = bool(continues) and len(self._path_xy) > 0
        self._path_xy = np.concatenate([self._path_xy, p])
        self._path_link = np.concatenate([self._path_link, link])
        self._touch()

    def _path_cells(self, occupied: np.ndarray) -> np.ndarray:
        """bool ``[rows, cols]``: the cells of the robot path's positions and of its segments (joined
        when at most ``path_max_gap`` apart and crossing no ``occupied`` cell)."""
        g = self.grid
        H, W = g.shape
        out = np.zeros((H, W), dtype=bool)
        p = self._path_xy
        r, c = g.world_to_cell(p)
        inside = g.contains(r, c)
        out[r[inside], c[inside]] = True
        if len(p) < 2:
            return out
        d = np.linalg.norm(np.diff(p, axis=0), axis=1)
        step = 0.25 * g.cell_size
        for k in np.nonzero(self._path_link[1:] & (d <= self.config.path_max_gap) & (d > 0))[0]:
            n = int(math.ceil(d[k] / step)) + 1
            t = np.linspace(0.0, 1.0, n)[:, None]
            rr, cc = g.world_to_cell(p[k] + t * (p[k + 1] - p[k]))
            if not g.contains(rr, cc).all() or occupied[rr, cc].any():
                continue
            out[rr, cc] = True
        return out

    # ---------------------------------------------------------------------------- Gaussians
    def set_gaussians(
        self,
        means: np.ndarray,
        scales: np.ndarray,
        opacities: np.ndarray,
        quats_xyzw: np.ndarray | None = None,
        camera_positions: np.ndarray | None = None,
    ) -> None:
        """Replace the Gaussian obstacle layer.

        Args:
            means: ``[N, 3]`` world centres (m).
            scales: ``[N, 3]`` standard deviations along the local axes (m, activated, not log).
            opacities: ``[N]`` activated opacities in [0, 1].
            quats_xyzw: optional ``[N, 4]`` rotations (x y z w); local axes = world axes without.
            camera_positions: optional ``[K, 3]`` camera centres (keyframes): the floor is searched
                below the lowest one.
        """
        self._g_means = np.zeros((0, 3))
        self._g_cov = np.zeros((0, 3))
        self._g_sz = np.zeros((0,))
        self._g_alpha = np.zeros((0,))
        self._g_cov3 = np.zeros((0, 6))
        if self._logT is not None:
            self._logT[:] = 0.0
        self.add_gaussians(means, scales, opacities, quats_xyzw, camera_positions, _reestimate=True)

    def add_gaussians(
        self,
        means: np.ndarray,
        scales: np.ndarray,
        opacities: np.ndarray,
        quats_xyzw: np.ndarray | None = None,
        camera_positions: np.ndarray | None = None,
        _reestimate: bool = False,
    ) -> None:
        """Append Gaussians to the obstacle layer (a growing map); arguments as :meth:`set_gaussians`."""
        m = np.asarray(means, dtype=np.float64)
        if m.ndim != 2 or m.shape[1] != 3:
            raise OccupancyError(f"means must be [N, 3], got {m.shape}")
        a = np.asarray(opacities, dtype=np.float64).reshape(-1)
        if a.shape[0] != m.shape[0]:
            raise OccupancyError(f"opacities must be [N] with N = {m.shape[0]}, got {a.shape}")
        s = np.asarray(scales, dtype=np.float64)
        if s.shape != m.shape:
            raise OccupancyError(f"scales must be [N, 3] like means, got {s.shape}")
        if not (np.all(np.isfinite(m)) and np.all(np.isfinite(s)) and np.all(np.isfinite(a))):
            raise OccupancyError("Gaussian means, scales and opacities must be finite")
        if np.any(s < 0) or np.any((a < 0) | (a > 1)):
            raise OccupancyError("scales must be >= 0 and opacities in [0, 1]")
        if camera_positions is not None:
            cp = np.asarray(camera_positions, dtype=np.float64).reshape(-1, 3)
            if len(cp):
                self._min_cam_z = min(self._min_cam_z, float(cp[:, 2].min()))
        C = gaussian_covariances(s, quats_xyzw)
        keep = a >= self.config.gaussian_min_opacity
        m, C, a = m[keep], C[keep], a[keep]
        self._g_means = np.concatenate([self._g_means, m])
        self._g_cov = np.concatenate([self._g_cov, np.stack([C[:, 0, 0], C[:, 0, 1], C[:, 1, 1]], 1)])
        self._g_sz = np.concatenate([self._g_sz, np.sqrt(np.clip(C[:, 2, 2], 0, None))])
        self._g_alpha = np.concatenate([self._g_alpha, a])
        self._g_cov3 = np.concatenate([self._g_cov3, C[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]])
        self._kdtree = None
        if len(self._g_means) == 0:
            self._touch()
            return
        old_floor = self.floor_z
        if _reestimate or self._floor_gauss is None or len(m) > 0.1 * len(self._g_means):
            self._estimate_floor_from_gaussians()
        if self.floor_z is None:
            raise OccupancyError("cannot estimate the floor height: no Gaussian lies below the cameras")
        if self._zlo is None:
            self._init_hist(self.floor_z - 0.5, self.floor_z + self.config.robot_height + 0.5)
        lo, hi = self._g_means[:, :2].min(0), self._g_means[:, :2].max(0)
        self.ensure_bounds(lo[0], lo[1], hi[0], hi[1])
        if self._hist is None:
            self._hist = np.zeros(self.grid.shape + (self._nbins,), dtype=np.uint16)
        if self.floor_z != old_floor or self._floor_used_for_gauss != self.floor_z or _reestimate:
            self._resplat()
        else:
            n_new = len(m)
            self._splat(slice(len(self._g_means) - n_new, len(self._g_means)))
        self._touch()

    def _splat(self, sl: slice) -> None:
        cfg = self.config
        f = self.floor_z
        g = self.grid
        cov = self._g_cov[sl]
        _splat_columns(
            np.ascontiguousarray(self._g_means[sl]), np.ascontiguousarray(cov[:, 0]), np.ascontiguousarray(cov[:, 1]),
            np.ascontiguousarray(cov[:, 2]), np.ascontiguousarray(self._g_sz[sl]), np.ascontiguousarray(self._g_alpha[sl]),
            f + cfg.obstacle_min_height, f + cfg.robot_height, g.origin[0], g.origin[1], g.cell_size,
            cfg.gaussian_extent_sigmas, 1e-8, cfg.gaussian_max_sigma, self._logT,
        )
        self._floor_used_for_gauss = f

    def _resplat(self) -> None:
        self._logT[:] = 0.0
        self._splat(slice(0, len(self._g_means)))

    @property
    def num_gaussians(self) -> int:
        return int(len(self._g_means))

    # ---------------------------------------------------------------------------- derived layers
    def layers(self) -> OccupancyLayers:
        """The current free / occupied / unknown / inflated layers (cached until the next update)."""
        if self._cache is not None:
            return self._cache
        if self.grid is None:
            raise OccupancyError("the occupancy map has no data yet")
        cfg = self.config
        f = self.floor_z
        H, W = self.grid.shape
        occupied = np.zeros((H, W), dtype=bool)
        observed = self._visited.copy()
        if f is not None and self._hist is not None and self._zlo is not None:
            centres = self._zlo + (np.arange(self._nbins) + 0.5) * cfg.height_bin
            rel = centres - f
            band = (rel >= cfg.obstacle_min_height) & (rel <= cfg.robot_height)
            band[-1] = False  # the top bin collects everything above the histogram
            floor = np.abs(rel) <= max(cfg.floor_tolerance, 0.5 * cfg.height_bin)
            cliff = rel < -cfg.cliff_depth
            h = self._hist
            floor_hits = h[:, :, floor].sum(axis=2) if floor.any() else np.zeros((H, W))
            observed |= floor_hits > 0
            observed |= self._min_cross <= f + cfg.free_ray_max_height
            if cfg.depth_obstacles == "always" or (cfg.depth_obstacles == "auto" and self.num_gaussians == 0):
                band_hits = h[:, :, band].sum(axis=2, dtype=np.int64)
                cliff_hits = h[:, :, cliff].sum(axis=2, dtype=np.int64) if cliff.any() else 0
                occupied |= band_hits >= cfg.depth_hit_threshold
                occupied |= (cliff_hits >= cfg.depth_hit_threshold) & (floor_hits == 0)
        if self.num_gaussians:
            alpha = 1.0 - np.exp(self._logT.astype(np.float64))
            occupied |= alpha >= cfg.gaussian_alpha_threshold
        driven = None
        if len(self._path_xy):
            path = self._path_cells(occupied)
            foot = dilate_disk(path, max(cfg.robot_radius - cfg.cell_size, 0.5 * cfg.cell_size), cfg.cell_size)
            observed |= foot
            occupied &= ~foot
            driven = dilate_disk(path, cfg.path_radius, cfg.cell_size)
        occupied &= ~self._visited
        free = observed & ~occupied
        state = np.zeros((H, W), dtype=np.uint8)
        state[free] = FREE
        state[occupied] = OCCUPIED
        inflated = dilate_disk(occupied, cfg.inflation_radius, cfg.cell_size)
        self._cache = OccupancyLayers(self.grid, float(f) if f is not None else float("nan"), state, occupied, free,
                                      inflated, self.version, driven)
        return self._cache

    def column_opacity(self) -> np.ndarray:
        """Accumulated band opacity of the Gaussians over each cell ``[rows, cols]`` in [0, 1]."""
        if self._logT is None:
            raise OccupancyError("the occupancy map has no data yet")
        return 1.0 - np.exp(self._logT.astype(np.float64))

    # ---------------------------------------------------------------------------- 3-D visibility
    def line_of_sight(self, eye_xyz: Any, target_xyz: Any, target_extent: Any = None,
                      target_radius: float = 0.35) -> bool:
        """Does a camera at ``eye_xyz`` see the object at ``target_xyz`` (world)?

        The object is the axis-aligned box of size ``target_extent`` (x, y, z metres) centred on the
        target, or a ball of ``target_radius`` without one. The segment from the eye to where it
        enters the object must cross no depth-hit voxel (``depth_hit_threshold`` hits in a cell's
        height bin, when depth marks obstacles) and collect less than ``gaussian_alpha_threshold``
        opacity from the Gaussians outside the object (each one's alpha at its closest approach to the
        segment, as 3DGS ray tracing evaluates it; Gaussians centred more than 0.5 m from the segment
        are not looked at).
        """
        cfg = self.config
        o = np.asarray(eye_xyz, dtype=np.float64).reshape(3)
        t = np.asarray(target_xyz, dtype=np.float64).reshape(3)
        v = t - o
        L = float(np.linalg.norm(v))
        if L < 1e-9:
            return True
        u = v / L
        if target_extent is not None:
            half = 0.5 * np.abs(np.asarray(target_extent, dtype=np.float64).reshape(3))
            lo, hi = t - half, t + half
            if np.all(o >= lo) and np.all(o <= hi):
                return True
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (lo - o) / u, (hi - o) / u
            tn = np.where(np.abs(u) < 1e-12, -np.inf, np.minimum(t1, t2))
            L2 = float(np.clip(np.max(tn), 0.0, L))

            def inside(p: np.ndarray, grow: float = 0.0) -> np.ndarray:
                return np.all((p >= lo - grow - 1e-6) & (p <= hi + grow + 1e-6), axis=-1)
        else:
            L2 = max(L - target_radius, 0.0)

            def inside(p: np.ndarray, grow: float = 0.0) -> np.ndarray:
                return np.linalg.norm(p - t, axis=-1) <= target_radius + grow + 1e-6
        if L2 <= 0:
            return True
        f = self.floor_z
        use_depth = cfg.depth_obstacles == "always" or (cfg.depth_obstacles == "auto" and self.num_gaussians == 0)
        if use_depth and self._hist is not None and self._zlo is not None and self.grid is not None:
            n = int(L2 / (0.5 * cfg.cell_size)) + 1
            pts = o[None] + np.linspace(0.0, L2, n)[:, None] * u[None]
            r, c = self.grid.world_to_cell(pts)
            b = np.floor((pts[:, 2] - self._zlo) / cfg.height_bin).astype(np.int64)
            ok = self.grid.contains(r, c) & (b >= 0) & (b < self._nbins - 1)
            ok &= ~inside(pts, max(cfg.cell_size, cfg.height_bin))  # the voxels of the object's own surface
            if f is not None:
                ok &= pts[:, 2] >= f + cfg.obstacle_min_height
            if ok.any() and (self._hist[r[ok], c[ok], b[ok]] >= cfg.depth_hit_threshold).any():
                return False
        if self.num_gaussians:
            from scipy.spatial import cKDTree

            if self._kdtree is None:
                self._kdtree = cKDTree(self._g_means)
            step = 0.2
            n = int(L2 / step) + 2
            pts = o[None] + np.linspace(0.0, L2, n)[:, None] * u[None]
            idx = sorted({i for lst in self._kdtree.query_ball_point(pts, r=0.5) for i in lst})
            if idx:
                idx = np.asarray(idx)
                idx = idx[~inside(self._g_means[idx], 0.02)]
            if len(idx):
                mu = self._g_means[idx] - o[None]
                c6 = self._g_cov3[idx]
                C = np.empty((len(idx), 3, 3))
                C[:, 0, 0], C[:, 0, 1], C[:, 0, 2], C[:, 1, 1], C[:, 1, 2], C[:, 2, 2] = c6.T
                C[:, 1, 0], C[:, 2, 0], C[:, 2, 1] = C[:, 0, 1], C[:, 0, 2], C[:, 1, 2]
                C += np.eye(3)[None] * 1e-8
                P = np.linalg.inv(C)
                Pu = P @ u
                uPu = Pu @ u
                uPm = np.einsum("nj,nj->n", Pu, mu)
                ts = np.clip(uPm / uPu, 0.0, L2)
                dvec = mu - ts[:, None] * u[None]
                m2 = np.einsum("ni,nij,nj->n", dvec, P, dvec)
                a = np.clip(self._g_alpha[idx] * np.exp(-0.5 * m2), 0.0, 0.999)
                if 1.0 - np.exp(np.log1p(-a).sum()) >= cfg.gaussian_alpha_threshold:
                    return False
        return True

    def visibility(self, target_xyz: Any, camera_height: float, target_extent: Any = None,
                   target_radius: float = 0.35):
        """``visible(viewpoint_xy) -> bool`` for the planner: a camera ``camera_height`` above the
        estimated floor at the viewpoint sees the object (:meth:`line_of_sight`)."""
        f = self.floor_z if self.floor_z is not None else 0.0
        target = np.asarray(target_xyz, dtype=np.float64).reshape(3)

        def visible(xy: np.ndarray) -> bool:
            return self.line_of_sight((float(xy[0]), float(xy[1]), f + camera_height), target, target_extent,
                                      target_radius)

        return visible

    # ---------------------------------------------------------------------------- persistence
    def state_dict(self) -> dict[str, Any]:
        """Arrays and scalars that :meth:`from_state_dict` restores (for caching as an artifact)."""
        if self.grid is None:
            raise OccupancyError("the occupancy map has no data yet")
        return {
            "grid": np.array(self.grid.origin + (self.grid.cell_size,) + tuple(float(v) for v in self.grid.shape)),
            "min_cross": self._min_cross,
            "hist": self._hist if self._hist is not None else np.zeros((0,), np.uint16),
            "visited": self._visited,
            "zhist": self._zhist,
            "scalars": np.array([
                np.nan if self._zlo is None else self._zlo,
                self._min_cam_z,
                np.nan if self._fixed_floor is None else self._fixed_floor,
                float(self.num_frames),
            ]),
            "g_means": self._g_means,
            "g_cov": self._g_cov,
            "g_sz": self._g_sz,
            "g_alpha": self._g_alpha,
            "g_cov3": self._g_cov3,
            "path_xy": self._path_xy,
            "path_link": self._path_link,
        }

    @classmethod
    def from_state_dict(cls, d: dict[str, np.ndarray], config: OccupancyConfig | None = None) -> OccupancyMap:
        g = d["grid"]
        grid = Grid2D((float(g[0]), float(g[1])), float(g[2]), (int(g[3]), int(g[4])))
        zlo, min_cam_z, fixed, nframes = (float(v) for v in d["scalars"])
        om = cls(config, floor_z=None if math.isnan(fixed) else fixed)
        if not math.isnan(zlo):
            om._zlo = zlo
            om._nbins = int(d["hist"].shape[2]) if d["hist"].ndim == 3 else 0
        om._allocate(grid)
        om._min_cross[:] = d["min_cross"]
        om._visited[:] = d["visited"]
        if d["hist"].ndim == 3:
            om._hist = d["hist"].copy()
        om._zhist = d["zhist"].astype(np.float64).copy()
        om._min_cam_z = min_cam_z
        om.num_frames = int(nframes)
        if "path_xy" in d:
            om._path_xy = np.asarray(d["path_xy"], dtype=np.float64).reshape(-1, 2).copy()
            om._path_link = np.asarray(d["path_link"], dtype=bool).reshape(-1).copy()
        om._update_depth_floor()
        if len(d["g_means"]):
            om._g_means, om._g_cov, om._g_sz, om._g_alpha, om._g_cov3 = (
                d[k].astype(np.float64) for k in ("g_means", "g_cov", "g_sz", "g_alpha", "g_cov3"))
            om._estimate_floor_from_gaussians()
            if om.floor_z is not None:
                om._resplat()
        om._touch()
        return om
