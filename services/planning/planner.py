"""Fast Marching path planning on a bird's-eye occupancy grid.

:func:`plan` takes plain arrays on a :class:`shared.grid.Grid2D`: ``occupied`` (raw obstacles) and
``traversable`` (observed free, outside the inflated obstacles), a start ``(x, y)`` and a goal
``(x, y, z)`` in the world frame (REP-103, metres), and returns a :class:`Plan` or raises
:class:`PlanningFailure` with a machine-readable ``code`` and a human reason. It never returns a path
through a wall.

How it works:

1. One Fast Marching solve *from the start* over the traversable cells: plain distance, or travel
   time with a speed that drops near obstacles (``min_speed`` at the inflated boundary, full speed
   ``slow_zone`` metres further), so paths keep clear of walls where there is room.
2. The goal cell:
   * a *point* goal: its own cell, or the nearest traversable reachable cell within
     ``goal_snap_radius`` when it lies in an inflated zone;
   * an *object* goal (the target lies in or on an object): among the traversable reachable cells
     within ``success_radius`` of the target (horizontal distance; of the object's footprint box when
     its ``target_extent`` is known, ``goal_from_extent``), those with a line of sight to it
     (a 2-D ray from the cell to the target meets no occupied cell before it reaches the object's own
     cells, i.e. occupied cells within ``object_extent`` of the target connected to it); the one
     reached first from the start wins, and the robot faces the target at the end (``final_yaw``).
     An optional 3-D ``visibility`` test (the occupancy map's heights / Gaussians) must pass too: in
     2-D, an object against a thin wall merges with the wall and would seem visible from behind it.
     With no cell in sight, the nearest cell within the radius is used and ``sees_target`` is False.
     With no reachable cell within the radius at all, the reachable cells nearest to the target
     within ``fallback_radius`` are the candidates (the robot stops as near as it gets).
3. Gradient descent down the start's field from the goal cell (``shared.grid.extract_path``),
   reversed: every segment lies in traversable cells.

The robot's own footprint at the start is treated as traversable even if it lies in the inflated
zone (the robot is physically there; otherwise a robot brushing a wall could never leave), but
never an occupied cell.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from scipy import ndimage

from services.planning.config import PlannerConfig
from shared.grid import (
    GoalNotFreeError,
    Grid2D,
    GridError,
    extract_path,
    geodesic_distance,
    path_length,
    segment_is_free,
)
from shared.jit import numba

__all__ = ["Plan", "PlanningFailure", "plan", "speed_field", "line_of_sight", "first_visible", "FAILURE_CODES"]

#: Codes of :class:`PlanningFailure` (``code`` attribute).
FAILURE_CODES = (
    "bad_request",  # malformed input (non-finite numbers, wrong shapes)
    "map_empty",  # no traversable cell at all
    "start_outside_map",
    "start_in_obstacle",
    "goal_outside_map",
    "goal_in_obstacle",  # a point goal inside an (inflated) obstacle with no free cell nearby
    "goal_unknown",  # a point goal in unobserved space
    "unreachable",  # no free connection between start and goal
    "no_viewpoint",  # object goal: no traversable cell within the success radius
)


class PlanningFailure(Exception):
    """No path: ``code`` (one of :data:`FAILURE_CODES`) and ``reason`` say why."""

    def __init__(self, code: str, reason: str):
        if code not in FAILURE_CODES:
            raise ValueError(f"unknown planning failure code {code!r}")
        super().__init__(f"{code}: {reason}")
        self.code = code
        self.reason = reason

    @property
    def unreachable(self) -> bool:
        return self.code not in ("bad_request",)


@dataclass
class Plan:
    """A planned path in the world frame.

    Attributes:
        waypoints: ``[N, 2]`` world x, y (m), from the start to the goal cell.
        length_m: path length.
        goal_xy: where the path ends (the chosen viewpoint for object goals).
        target_xyz: the requested goal.
        final_yaw: heading to face the target at the end (object goals), else None.
        sees_target: object goals: whether the end cell has a line of sight to the target.
        cost: the Fast Marching value (distance m, or travel time) at the goal.
        planning_ms: wall time of :func:`plan`.
    """

    waypoints: np.ndarray
    length_m: float
    goal_xy: np.ndarray
    target_xyz: np.ndarray
    final_yaw: float | None
    sees_target: bool
    cost: float
    planning_ms: float
    info: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "reachable": True,
            "waypoints": [[float(x), float(y)] for x, y in self.waypoints],
            "length_m": float(self.length_m),
            "goal_xy": [float(v) for v in self.goal_xy],
            "target": [float(v) for v in self.target_xyz],
            "final_yaw_rad": None if self.final_yaw is None else float(self.final_yaw),
            "sees_target": bool(self.sees_target),
            "cost": float(self.cost),
            "planning_ms": float(self.planning_ms),
        }


def speed_field(occupied: np.ndarray, cell_size: float, inflation_radius: float, config: PlannerConfig) -> np.ndarray:
    """Relative speed in (0, 1] per cell: ``min_speed`` at the inflated boundary, rising linearly to
    1 over ``slow_zone`` metres."""
    if not occupied.any() or config.slow_zone <= 0:
        return np.ones(occupied.shape)
    d = ndimage.distance_transform_edt(~occupied) * cell_size
    ramp = np.clip((d - inflation_radius) / config.slow_zone, 0.0, 1.0)
    return config.min_speed + (1.0 - config.min_speed) * ramp


@numba.njit(cache=True)
def _los_mask(blocking, target_mask, cells, tr, tc):
    H, W = blocking.shape
    out = np.zeros(cells.shape[0], dtype=np.bool_)
    for k in range(cells.shape[0]):
        r = cells[k, 0]
        c = cells[k, 1]
        n = int(math.ceil(max(abs(tr - r), abs(tc - c)) * 3.0)) + 1
        ok = True
        for s in range(1, n + 1):
            t = s / n
            rr = int(math.floor(r + t * (tr - r) + 0.5))
            cc = int(math.floor(c + t * (tc - c) + 0.5))
            if rr < 0 or rr >= H or cc < 0 or cc >= W:
                ok = False
                break
            if target_mask[rr, cc]:
                break
            if blocking[rr, cc]:
                ok = False
                break
        out[k] = ok
    return out


def line_of_sight(blocking: np.ndarray, target_mask: np.ndarray, cells: np.ndarray, target_rc: Any) -> np.ndarray:
    """For each cell ``[M, 2]`` (integer r, c): does a straight 2-D ray from its centre towards
    ``target_rc`` (continuous cell coordinates) reach a ``target_mask`` cell (or the target) before
    any other ``blocking`` cell? bool ``[M]``."""
    cells = np.ascontiguousarray(np.asarray(cells, dtype=np.int64).reshape(-1, 2))
    return _los_mask(blocking, target_mask, cells, float(target_rc[0]), float(target_rc[1]))


#: A 3-D visibility test: ``visible(viewpoint_xy[2]) -> bool`` (does a camera standing there see the
#: target?), e.g. :meth:`services.planning.occupancy.OccupancyMap.visibility`.
Visibility = Callable[[np.ndarray], bool]


def first_visible(blocking: np.ndarray, target_mask: np.ndarray, cells: np.ndarray, costs: np.ndarray,
                  target_rc: Any, grid: Grid2D | None = None, visibility: Visibility | None = None,
                  max_checks: int = 300) -> int:
    """Index of the cheapest cell (by ``costs``) with a 2-D line of sight to the target that also
    passes ``visibility`` (given the cell centre in world x, y; needs ``grid``); -1 if none (at most
    ``max_checks`` calls of ``visibility``)."""
    cells = np.ascontiguousarray(np.asarray(cells, dtype=np.int64).reshape(-1, 2))
    los = line_of_sight(blocking, target_mask, cells, target_rc)
    order = np.argsort(costs, kind="stable")
    checks = 0
    for k in order:
        if not los[k]:
            continue
        if visibility is None:
            return int(k)
        if grid is None:
            raise ValueError("a visibility test needs the grid")
        if visibility(grid.cell_to_world(int(cells[k, 0]), int(cells[k, 1]))):
            return int(k)
        checks += 1
        if checks >= max_checks:
            break
    return -1


def _object_cells(occupied: np.ndarray, grid: Grid2D, target_xy: np.ndarray, extent: float,
                  target_extent: Any = None, radius: float = 0.5) -> np.ndarray:
    """The object itself on the grid, for the 2-D line of sight: with a known extent, the occupied
    cells whose centre lies in its footprint (grown by a quarter cell); otherwise, when an occupied
    cell lies within ``radius`` of the target, the occupied cells within ``extent`` of the target
    8-connected to the nearest one."""
    if target_extent is not None:
        half = 0.5 * np.abs(np.asarray(target_extent, dtype=np.float64).reshape(-1)[:2]) + 0.25 * grid.cell_size
        X, Y = grid.cell_centres()
        box = (np.abs(X - target_xy[0]) <= half[0]) & (np.abs(Y - target_xy[1]) <= half[1])
        return box & occupied
    near = grid.disk_mask(target_xy, extent) & occupied
    if not near.any():
        return near
    lab, _ = ndimage.label(near, structure=np.ones((3, 3), bool))
    X, Y = grid.cell_centres()
    d2 = (X - target_xy[0]) ** 2 + (Y - target_xy[1]) ** 2
    d2 = np.where(near, d2, np.inf)
    i = np.unravel_index(int(np.argmin(d2)), d2.shape)
    if d2[i] > (radius + grid.cell_size) ** 2:
        return np.zeros_like(near)  # the target is not on an obstacle
    return lab == lab[i]


def _finite(v: Any, n: int, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise PlanningFailure("bad_request", f"{what} must be {n} finite numbers, got {v!r}")
    return a


def plan(
    grid: Grid2D,
    occupied: np.ndarray,
    traversable: np.ndarray,
    start_xy: Any,
    goal_xyz: Any,
    goal_is_object: bool = True,
    config: PlannerConfig | None = None,
    inflation_radius: float = 0.22,
    robot_radius: float = 0.17,
    success_radius: float | None = None,
    unknown: np.ndarray | None = None,
    speed: np.ndarray | None = None,
    visibility: Visibility | None = None,
    target_extent: Any = None,
) -> Plan:
    """Plan a collision-free path (see the module docstring).

    Args:
        grid: the grid of the arrays.
        occupied: bool ``[rows, cols]`` raw obstacles (for line of sight and the speed field).
        traversable: bool ``[rows, cols]`` cells the robot's centre may occupy.
        start_xy: world ``(x, y)``.
        goal_xyz: world ``(x, y[, z])``.
        goal_is_object: plan to a viewpoint within the success radius that sees the target.
        config: :class:`PlannerConfig`.
        inflation_radius: the radius obstacles were inflated by (for the speed field).
        robot_radius: the start footprint that is always traversable.
        success_radius: overrides ``config.success_radius``.
        unknown: optional bool ``[rows, cols]`` unobserved cells (only to name the failure).
        speed: optional precomputed :func:`speed_field` of ``occupied`` (it only changes with the map;
            computed here when missing and ``config.travel_time``).
        visibility: optional 3-D test for object goals (``visible(viewpoint_xy) -> bool``), applied
            after the 2-D line of sight: on a 2-D grid an object standing against a thin wall merges
            with it, so only heights tell whether the wall hides it.
        target_extent: optional size (x, y, z metres) of the object's box around the target (e.g. the
            localized region's extent): its footprint is the object for the 2-D line of sight.

    Raises:
        PlanningFailure: with a code from :data:`FAILURE_CODES`.
    """
    t0 = time.perf_counter()
    cfg = config or PlannerConfig()
    for name, a in (("occupied", occupied), ("traversable", traversable)):
        if not isinstance(a, np.ndarray) or a.shape != grid.shape or a.dtype != np.bool_:
            raise PlanningFailure("bad_request", f"{name} must be a bool array of shape {grid.shape}")
    start = _finite(start_xy, 2, "start")
    g = np.asarray(goal_xyz, dtype=np.float64).reshape(-1)
    if g.shape not in ((2,), (3,)) or not np.all(np.isfinite(g)):
        raise PlanningFailure("bad_request", f"goal must be 2 or 3 finite numbers, got {goal_xyz!r}")
    goal = np.array([g[0], g[1], g[2] if len(g) == 3 else 0.0])
    radius = float(cfg.success_radius if success_radius is None else success_radius)
    if not (radius > 0):
        raise PlanningFailure("bad_request", f"success radius must be > 0, got {radius}")
    cs = grid.cell_size
    if not traversable.any():
        raise PlanningFailure("map_empty", "the map has no traversable cell")

    sr, sc = (int(v) for v in grid.world_to_cell(start))
    if not grid.contains(sr, sc):
        raise PlanningFailure("start_outside_map", f"start ({start[0]:.2f}, {start[1]:.2f}) lies outside the map "
                                                   f"{_extent_text(grid)}")
    if occupied[sr, sc]:
        raise PlanningFailure("start_in_obstacle", f"start ({start[0]:.2f}, {start[1]:.2f}) lies in an obstacle")
    trav = traversable.copy()
    trav |= grid.disk_mask(start, robot_radius) & ~occupied

    if not cfg.travel_time:
        speed = None
    elif speed is None:
        speed = speed_field(occupied, cs, inflation_radius, cfg)
    elif speed.shape != grid.shape:
        raise PlanningFailure("bad_request", f"speed must have the grid's shape {grid.shape}")
    start_mask = np.zeros(grid.shape, dtype=bool)
    start_mask[sr, sc] = True
    try:
        field_ = geodesic_distance(trav, start_mask, cs, speed=speed)
    except (GoalNotFreeError, GridError) as exc:  # pragma: no cover - start cell is set traversable above
        raise PlanningFailure("start_in_obstacle", str(exc)) from exc
    reach = np.isfinite(field_)

    gr, gc = (int(v) for v in grid.world_to_cell(goal[:2]))
    goal_inside = bool(grid.contains(gr, gc))
    final_yaw: float | None = None
    sees = True
    info: dict[str, Any] = {}
    if not goal_is_object:
        if not goal_inside:
            raise PlanningFailure("goal_outside_map", f"goal ({goal[0]:.2f}, {goal[1]:.2f}) lies outside the map "
                                                      f"{_extent_text(grid)}")
        if reach[gr, gc]:
            end = (gr, gc)
        else:
            near = grid.disk_mask(goal[:2], cfg.goal_snap_radius) & reach
            where = f"goal ({goal[0]:.2f}, {goal[1]:.2f})"
            if near.any():
                X, Y = grid.cell_centres()
                d2 = np.where(near, (X - goal[0]) ** 2 + (Y - goal[1]) ** 2, np.inf)
                end = tuple(int(v) for v in np.unravel_index(int(np.argmin(d2)), d2.shape))
                info["snapped_m"] = float(math.sqrt(d2[end]))
            elif occupied[gr, gc] or (not traversable[gr, gc] and _near(occupied, grid, goal[:2], inflation_radius)):
                raise PlanningFailure("goal_in_obstacle", f"{where} lies in or too close to an obstacle, and no "
                                                          f"reachable free cell is within {cfg.goal_snap_radius:.2f} m")
            elif unknown is not None and unknown[gr, gc]:
                raise PlanningFailure("goal_unknown", f"{where} lies in unobserved space")
            else:
                raise PlanningFailure("unreachable", f"{where} is not connected to the start through free space")
    else:
        disk, of_what = _goal_region(grid, goal[:2], radius, target_extent if cfg.goal_from_extent else None,
                                     cfg.max_goal_half_extent)
        cand = disk & reach
        if not cand.any() and cfg.fallback_radius > radius:
            # no reachable cell within the success radius (the target sits deep in a large object, or a
            # little off it): stop as near as the robot gets, within fallback_radius
            big, _ = _goal_region(grid, goal[:2], cfg.fallback_radius,
                                  target_extent if cfg.goal_from_extent else None, cfg.max_goal_half_extent)
            big &= reach
            if big.any():
                d = _distance_to_region(grid, goal[:2], target_extent if cfg.goal_from_extent else None,
                                        cfg.max_goal_half_extent)
                dmin = float(d[big].min())
                cand = big & (d <= dmin + 0.3)
                info["relaxed_to_m"] = dmin
        if not cand.any():
            if (disk & trav).any():
                raise PlanningFailure("unreachable", f"free cells within {radius:.2f} m of {of_what} "
                                                     f"({goal[0]:.2f}, {goal[1]:.2f}) are not connected to the start")
            raise PlanningFailure("no_viewpoint", f"no free cell within {radius:.2f} m of {of_what} "
                                                  f"({goal[0]:.2f}, {goal[1]:.2f})")
        obj = _object_cells(occupied, grid, goal[:2], cfg.object_extent, target_extent, cfg.object_radius)
        cells = np.argwhere(cand)
        target_rc = grid.world_to_continuous(goal[:2])
        costs = field_[cells[:, 0], cells[:, 1]]
        k = first_visible(occupied, obj, cells, costs, target_rc, grid=grid, visibility=visibility)
        if k < 0:
            k = int(np.argmin(costs))
            sees = False
        end = (int(cells[k, 0]), int(cells[k, 1]))
        ex, ey = grid.cell_to_world(*end)
        final_yaw = math.atan2(goal[1] - ey, goal[0] - ex)
        info["candidates"] = int(len(cells))

    end_rc = (float(end[0]), float(end[1]))
    if end == (sr, sc):
        rc_path = np.array([end_rc])
    else:
        rc_path = extract_path(field_, end_rc, goal_mask=start_mask, step_cells=cfg.step_cells,
                               simplify_tol_cells=0.25 if cfg.travel_time else math.inf)[::-1]
    xy = grid.continuous_to_world(rc_path)
    # exact start (same cell as the first path point), exact point goal if it is the end cell
    xy = np.concatenate([start[None], xy], axis=0)
    if not goal_is_object and end == (gr, gc):
        xy = np.concatenate([xy, goal[None, :2]], axis=0)
    xy = _shortcut_ends(trav, grid, _dedupe(xy))
    # the path must not leave the traversable cells (plus the start footprint): check exactly
    if not _polyline_free(trav, grid, xy):  # pragma: no cover - extract_path guarantees it
        raise PlanningFailure("unreachable", "internal: extracted path left free space")
    ms = (time.perf_counter() - t0) * 1000.0
    return Plan(
        waypoints=xy,
        length_m=path_length(xy),
        goal_xy=xy[-1].copy(),
        target_xyz=goal,
        final_yaw=final_yaw,
        sees_target=sees,
        cost=float(field_[end]),
        planning_ms=ms,
        info=info,
    )


def _goal_region(grid: Grid2D, target_xy: np.ndarray, radius: float, target_extent: Any,
                 max_half: float) -> tuple[np.ndarray, str]:
    """Where the robot may stop for an object goal: the cells within ``radius`` of the target point,
    or, with the object's size known, of its footprint box (half sizes capped at ``max_half``): a
    couch's centre can lie more than 1 m from any free cell, its front never does (the benchmark's
    success counts from the object's view points, which lie around its surface)."""
    if target_extent is None:
        return grid.disk_mask(target_xy, radius), "the target"
    return _distance_to_region(grid, target_xy, target_extent, max_half) <= radius, "the target object's box"


def _distance_to_region(grid: Grid2D, target_xy: np.ndarray, target_extent: Any, max_half: float) -> np.ndarray:
    """Horizontal distance (m) of every cell centre to the target point, or to its footprint box."""
    X, Y = grid.cell_centres()
    if target_extent is None:
        return np.hypot(X - target_xy[0], Y - target_xy[1])
    e = np.abs(np.asarray(target_extent, dtype=np.float64).reshape(-1))
    if e.size < 2 or not np.all(np.isfinite(e[:2])):
        raise PlanningFailure("bad_request", f"target extent must hold finite x, y sizes, got {target_extent!r}")
    half = np.minimum(0.5 * e[:2], max_half)
    dx = np.maximum(np.abs(X - target_xy[0]) - half[0], 0.0)
    dy = np.maximum(np.abs(Y - target_xy[1]) - half[1], 0.0)
    return np.hypot(dx, dy)


def _shortcut_ends(free: np.ndarray, grid: Grid2D, xy: np.ndarray) -> np.ndarray:
    """Drop the cell-centre points right after the exact start and before the exact goal when the
    straight segment around them is free (they are sub-cell detours)."""
    for _ in range(2):
        if len(xy) > 2 and _polyline_free(free, grid, xy[[0, 2]]):
            xy = np.delete(xy, 1, axis=0)
    for _ in range(2):
        if len(xy) > 2 and _polyline_free(free, grid, xy[[-3, -1]]):
            xy = np.delete(xy, len(xy) - 2, axis=0)
    return xy


def _near(mask: np.ndarray, grid: Grid2D, xy: np.ndarray, radius: float) -> bool:
    return bool((grid.disk_mask(xy, radius) & mask).any())


def _dedupe(xy: np.ndarray) -> np.ndarray:
    keep = np.ones(len(xy), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-9
    return xy[keep]


def _polyline_free(free: np.ndarray, grid: Grid2D, xy: np.ndarray) -> bool:
    rc = grid.world_to_continuous(xy)
    if len(rc) == 1:
        return segment_is_free(free, rc[0], rc[0])
    return all(segment_is_free(free, a, b) for a, b in zip(rc[:-1], rc[1:]))


def _extent_text(grid: Grid2D) -> str:
    x0, x1, y0, y1 = grid.extent()
    return f"(x {x0:.2f}..{x1:.2f}, y {y0:.2f}..{y1:.2f})"
