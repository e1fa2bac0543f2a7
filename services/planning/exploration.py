"""Frontier-based exploration (Yamauchi 1997) on the incremental occupancy map.

*Frontier cells* are observed-free cells with an unknown 4-neighbour. They are grouped into
8-connected clusters; clusters smaller than ``min_frontier_cells`` are ignored. For each cluster:

* *goal*: the traversable cell within ``reach_radius`` of any of its cells that the robot reaches
  first (one Fast Marching solve from the robot over the traversable cells serves all clusters and
  the path to the chosen one);
* *gain*: the unknown area (m^2) within ``gain_radius`` of the cluster (what looking there can reveal);
* *utility*: ``gain - distance_weight * cost`` (cost: travel distance in metres).

The camera cannot see the floor right around the robot (below its field of view), so unknown cells
within ``blind_radius`` of the robot do not block it (it may drive there unless they are inflated
obstacles): while driving they were in view from farther away before the robot got there; at the
start they are unknown, and the first frontier (around that blind disc) takes the robot a little
away and turns it back to look at them. The robot's footprint becomes free wherever it stands.

The cluster with the highest utility wins; goal cells near places where the robot got stuck, or
arrived without uncovering the frontier, are blacklisted (the cluster keeps its other goal cells). :class:`Explorer` turns this into a driving loop: it integrates every depth frame into
the :class:`~services.planning.occupancy.OccupancyMap` (depth back-projection, see that module: this
is how occupancy exists before any Gaussian map), marks the robot's footprint free, looks around once
at the start (and again after every ``look_around_m`` metres driven, when set, with the camera at
``look_around_pitch``), holds the camera at ``camera_pitch`` (so that the floor near the robot is in view),
re-selects a frontier whenever the map changed (keeping the current one unless it vanished or another
is clearly better), follows the path with the :class:`~services.planning.controller.PathFollower`, and
stops when no reachable frontier is left (``explored``) or the step budget is spent (``budget``).

:func:`coverage` compares the map with a ground-truth free-space grid (the simulator's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage

from services.planning.config import ControllerConfig, ExplorationConfig, OccupancyConfig, PlannerConfig
from services.planning.controller import Command, PathFollower
from services.planning.occupancy import FREE, OccupancyLayers, OccupancyMap
from services.planning.planner import speed_field
from shared.grid import Grid2D, extract_path, geodesic_distance

__all__ = ["Frontier", "frontier_mask", "find_frontiers", "Explorer", "ExploreStep", "coverage"]


@dataclass
class Frontier:
    """One frontier cluster and the goal chosen for it."""

    cells: np.ndarray  # [K, 2] (row, col)
    centroid_xy: np.ndarray
    gain_m2: float
    goal_rc: tuple[int, int]
    goal_xy: np.ndarray
    cost_m: float
    utility: float

    @property
    def size(self) -> int:
        return int(len(self.cells))


def frontier_mask(layers: OccupancyLayers, ignore_unknown: np.ndarray | None = None) -> np.ndarray:
    """bool ``[rows, cols]``: observed-free cells with an unknown 4-neighbour (unknown cells in
    ``ignore_unknown`` do not count)."""
    unknown = layers.unknown if ignore_unknown is None else layers.unknown & ~ignore_unknown
    nb = np.zeros_like(unknown)
    nb[1:, :] |= unknown[:-1, :]
    nb[:-1, :] |= unknown[1:, :]
    nb[:, 1:] |= unknown[:, :-1]
    nb[:, :-1] |= unknown[:, 1:]
    return layers.free & nb


def find_frontiers(
    layers: OccupancyLayers,
    robot_xy: Any,
    config: ExplorationConfig | None = None,
    occupancy: OccupancyConfig | None = None,
    planner: PlannerConfig | None = None,
    blacklist: list[np.ndarray] | None = None,
) -> tuple[list[Frontier], np.ndarray, np.ndarray]:
    """Frontier clusters sorted by utility (best first), the robot's cost field and traversable mask.

    Only clusters with a reachable goal are returned."""
    cfg = config or ExplorationConfig()
    oc = occupancy or OccupancyConfig()
    pc = planner or PlannerConfig()
    grid = layers.grid
    cs = grid.cell_size
    rxy = np.asarray(robot_xy, dtype=np.float64)[:2]
    blind = grid.disk_mask(rxy, 1.0 if cfg.blind_radius is None else cfg.blind_radius) & layers.unknown
    fm = frontier_mask(layers)
    trav = layers.traversable() | (blind & ~layers.inflated)
    sr, sc = (int(v) for v in grid.world_to_cell(rxy))
    if not grid.contains(sr, sc):
        return [], np.full(grid.shape, np.inf), trav
    trav = trav | (grid.disk_mask(rxy, oc.robot_radius) & ~layers.occupied)
    trav[sr, sc] = True
    start = np.zeros(grid.shape, dtype=bool)
    start[sr, sc] = True
    speed = speed_field(layers.occupied, cs, oc.inflation_radius, pc) if pc.travel_time else None
    field_ = geodesic_distance(trav, start, cs, speed=speed)
    if not fm.any():
        return [], field_, trav
    lab, n = ndimage.label(fm, structure=np.ones((3, 3), bool))
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    # nearest frontier cell of every cell (its cluster label) and the distance to it
    dist, (ir, ic) = ndimage.distance_transform_edt(~fm, return_indices=True)
    dist_m = dist * cs
    near_lab = lab[ir, ic]
    # goal candidates: reachable cells within reach_radius of a frontier
    cand = np.isfinite(field_) & (dist_m <= cfg.reach_radius)
    # goals near a blacklisted place are skipped, not the whole cluster: a large frontier seen through
    # a doorway keeps its other goals (farther through the door) once the one at the door was reached
    for b in blacklist or []:
        cand &= ~grid.disk_mask(np.asarray(b, dtype=np.float64)[:2], cfg.blacklist_radius)
    # gain: unknown cells within gain_radius of a cluster
    gain_cells = np.bincount(near_lab[layers.unknown & (dist_m <= cfg.gain_radius)], minlength=n + 1)
    out: list[Frontier] = []
    if cand.any():
        cr, cc = np.nonzero(cand)
        cl = near_lab[cr, cc]
        cost = field_[cr, cc]
        order = np.lexsort((cost, cl))
        cl_sorted = cl[order]
        first = np.flatnonzero(np.r_[True, cl_sorted[1:] != cl_sorted[:-1]])
        for j in first:
            k = order[j]
            L = int(cl[k])
            if L == 0 or sizes[L] < cfg.min_frontier_cells or gain_cells[L] * cs * cs < cfg.min_gain_m2:
                continue
            g_rc = (int(cr[k]), int(cc[k]))
            g_xy = grid.cell_to_world(*g_rc)
            cells = np.argwhere(lab == L)
            centroid = grid.cell_to_world(cells[:, 0], cells[:, 1]).mean(axis=0)
            gain = float(gain_cells[L]) * cs * cs
            c_m = float(cost[k])
            out.append(Frontier(cells, centroid, gain, g_rc, g_xy, c_m, gain - cfg.distance_weight * c_m))
    out.sort(key=lambda f: -f.utility)
    return out, field_, trav


@dataclass
class ExploreStep:
    command: Command
    running: bool
    done_reason: str | None = None
    frontier: Frontier | None = None
    path_xy: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)


class Explorer:
    """Frontier exploration driving loop (see the module docstring).

    Call :meth:`step` once per robot step with the robot's pose, its current camera pitch and the
    newest depth frame (if any); send the returned command to the robot.
    """

    def __init__(
        self,
        occupancy_map: OccupancyMap | None = None,
        exploration: ExplorationConfig | None = None,
        controller: ControllerConfig | None = None,
        planner: PlannerConfig | None = None,
    ):
        self.map = occupancy_map or OccupancyMap()
        self.config = exploration or ExplorationConfig()
        self.controller_config = controller or ControllerConfig()
        self.planner_config = planner or PlannerConfig()
        self.follower = PathFollower(self.controller_config)
        self.steps = 0
        self.frontier: Frontier | None = None
        self.path_xy: np.ndarray | None = None
        self.blacklist: list[np.ndarray] = []
        self.done_reason: str | None = None
        self.trail: list[tuple[float, float]] = []
        self._spin_steps = int(math.ceil(2 * math.pi / self.controller_config.max_angular))
        self._spin_left = self._spin_steps if self.config.initial_spin else 0
        self._driven_m = 0.0  # since the last full turn (look_around_m)
        self._looking = False  # the current full turn is a look-around (not the initial one)
        self._planned_version = -1
        self._blind = 1.0
        self._best_dist: float | None = None
        self._progress_step = 0
        self.num_frontiers = 0

    @property
    def running(self) -> bool:
        return self.done_reason is None

    def stop(self, reason: str = "stopped") -> None:
        if self.done_reason is None:
            self.done_reason = reason

    def observe(self, depth: np.ndarray, K: np.ndarray, world_from_camera: np.ndarray) -> None:
        """Integrate a depth frame (z-depth metres, optical camera) into the occupancy map."""
        self.map.integrate_depth(depth, K, world_from_camera)
        if self.config.blind_radius is None:
            self._blind = self._camera_blind_radius(np.asarray(depth).shape, K, world_from_camera)

    def _camera_blind_radius(self, shape: tuple[int, ...], K: np.ndarray, T: np.ndarray) -> float:
        """Horizontal distance at which the camera's lowest ray comes down to the free-evidence
        height (nearer cells cannot be observed free), plus 0.2 m."""
        H = shape[0]
        K = np.asarray(K, dtype=np.float64)
        T = np.asarray(T, dtype=np.float64)
        ray = T[:3, :3] @ np.array([0.0, (H - 1 - K[1, 2]) / K[1, 1], 1.0])  # bottom row, image centre
        down = -ray[2] / max(np.linalg.norm(ray[:2]), 1e-9)  # tan of the depression angle
        f = self.map.floor_z if self.map.floor_z is not None else T[2, 3] - 1.31
        h = T[2, 3] - (f + self.map.config.free_ray_max_height)
        if down <= 1e-3:
            return 3.0
        return float(min(3.0, max(0.0, h / down) + 0.2))

    def _pitch_cmd(self, pitch: float, target: float | None = None) -> float:
        err = (self.config.camera_pitch if target is None else target) - pitch
        lim = self.controller_config.max_angular
        return float(np.clip(err, -lim, lim)) if abs(err) > math.radians(1.0) else 0.0

    def step(self, x: float, y: float, yaw: float, camera_pitch: float = 0.0, depth: np.ndarray | None = None,
             K: np.ndarray | None = None, world_from_camera: np.ndarray | None = None) -> ExploreStep:
        """One exploration step (see the class docstring)."""
        if depth is not None:
            if K is None or world_from_camera is None:
                raise ValueError("a depth frame needs K and world_from_camera")
            self.observe(depth, K, world_from_camera)
        self.map.mark_robot(x, y)
        if self.trail:
            self._driven_m += math.hypot(x - self.trail[-1][0], y - self.trail[-1][1])
        self.trail.append((float(x), float(y)))
        if self.done_reason is not None:
            return ExploreStep(Command(), False, self.done_reason)
        self.steps += 1
        if self.steps > self.config.budget_steps:
            self.done_reason = "budget"
            return ExploreStep(Command(), False, self.done_reason)
        pitch = self._pitch_cmd(camera_pitch)
        if self.config.look_around_m is not None and self._spin_left == 0 and self._driven_m >= self.config.look_around_m:
            self._spin_left, self._driven_m, self._looking = self._spin_steps, 0.0, True
        if self._spin_left > 0:
            self._spin_left -= 1
            if self._looking:  # a look-around turns at its own pitch (the first step tilts and turns at once)
                pitch = self._pitch_cmd(camera_pitch, self.config.look_around_pitch)
                self._looking = self._spin_left > 0
            self._progress_step = self.steps  # turning in place is not being stuck on the way to the goal
            return ExploreStep(Command(angular=self.controller_config.max_angular, pitch=pitch), True)
        layers = self.map.layers()
        xy = np.array([x, y])
        # stuck detection: no progress towards the frontier goal for stuck_steps steps
        if self.frontier is not None:
            d = float(np.linalg.norm(xy - self.frontier.goal_xy))
            if self._best_dist is None or d < self._best_dist - 0.1:
                self._best_dist, self._progress_step = d, self.steps
            elif self.steps - self._progress_step > self.config.stuck_steps:
                self.blacklist.append(self.frontier.goal_xy.copy())
                self.frontier = None
                self.follower.clear()
        reached = self.frontier is not None and np.linalg.norm(xy - self.frontier.goal_xy) < self.controller_config.goal_tolerance * 2
        if self.frontier is None or layers.version != self._planned_version or reached or not self.follower.has_path:
            self._select(layers, xy, reached)
            if self.frontier is None:
                self.done_reason = "explored"
                return ExploreStep(Command(pitch=pitch), False, self.done_reason)
        cmd = self.follower.command(x, y, yaw)
        if cmd.done or cmd.stop:
            # arrived at the frontier goal without uncovering it: look around there
            self.blacklist.append(self.frontier.goal_xy.copy())
            self.frontier = None
            cmd = Command(angular=self.controller_config.max_angular)
        cmd.pitch = pitch
        cmd.stop = False
        return ExploreStep(cmd, True, None, self.frontier, self.path_xy, {"frontiers": self.num_frontiers})

    def _select(self, layers: OccupancyLayers, xy: np.ndarray, reached: bool) -> None:
        cfg = self.config
        if cfg.blind_radius is None:
            cfg = cfg.model_copy(update={"blind_radius": self._blind})
        fr, field_, _ = find_frontiers(layers, xy, cfg, self.map.config, self.planner_config, self.blacklist)
        self.num_frontiers = len(fr)
        self._planned_version = layers.version
        if not fr:
            self.frontier = None
            self.follower.clear()
            return
        best = fr[0]
        if self.frontier is not None and not reached:
            # keep the current frontier if it still exists and the best is not clearly better
            same = [f for f in fr if np.linalg.norm(f.goal_xy - self.frontier.goal_xy) < self.config.reach_radius]
            if same and best.utility < same[0].utility + 0.5 * abs(same[0].utility) + 0.5:
                best = same[0]
        if self.frontier is None or np.linalg.norm(best.goal_xy - self.frontier.goal_xy) > 0.3:
            self._best_dist, self._progress_step = None, self.steps
        self.frontier = best
        grid = layers.grid
        sr, sc = (int(v) for v in grid.world_to_cell(xy))
        start = np.zeros(grid.shape, dtype=bool)
        start[sr, sc] = True
        if best.goal_rc == (sr, sc):
            rc = np.array([[float(sr), float(sc)]])
        else:
            rc = extract_path(field_, (float(best.goal_rc[0]), float(best.goal_rc[1])), goal_mask=start,
                              step_cells=self.planner_config.step_cells)[::-1]
        path = np.concatenate([xy[None], grid.continuous_to_world(rc)], axis=0)
        self.path_xy = path
        # face the frontier's centroid at the end (looks into the unknown)
        d = best.centroid_xy - best.goal_xy
        yaw_end = math.atan2(d[1], d[0]) if np.linalg.norm(d) > 1e-6 else None
        self.follower.set_path(path, yaw_end)

    def image(self, robot: Any = None) -> np.ndarray:
        """Top-down picture of the exploration state (occupancy, frontiers, path, trail)."""
        from services.planning.render import topdown_image

        L = self.map.layers()
        return topdown_image(L.grid, L.state, L.inflated, path_xy=self.path_xy, robot=robot,
                             goal_xy=None if self.frontier is None else self.frontier.goal_xy,
                             frontier=frontier_mask(L), trail_xy=np.array(self.trail) if self.trail else None)


def coverage(layers: OccupancyLayers, gt_grid: Grid2D, gt_free: np.ndarray) -> dict[str, float]:
    """Share of the ground-truth free cells (``gt_free`` on ``gt_grid``, e.g. the simulator's free
    space) whose centre falls on an observed-free cell of the map.

    Returns ``{"fraction", "seen_m2", "total_m2"}``."""
    gt_grid.check_array(gt_free, "gt_free")
    r, c = np.nonzero(gt_free)
    if len(r) == 0:
        raise ValueError("the ground truth has no free cell")
    xy = gt_grid.cell_to_world(r, c)
    st = layers.grid.lookup(layers.state, xy, outside=0)
    seen = st == FREE
    a = gt_grid.cell_size**2
    return {"fraction": float(seen.mean()), "seen_m2": float(seen.sum() * a), "total_m2": float(len(r) * a)}
