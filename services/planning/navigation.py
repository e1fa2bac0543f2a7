"""The driving loop to a goal: plan, follow, replan, face the target, stop.

:class:`Navigator` is pure logic: each :meth:`Navigator.step` takes the robot's pose and the current
occupancy layers and returns the step's :class:`~services.planning.controller.Command`. It replans

* when there is no plan yet,
* when the occupancy changed (a new ``layers.version``: the map grew or was re-optimised),
* when the robot is more than ``max_deviation`` from the path, or reported a collision,
* at least every ``replan_every`` steps,

and gives up with a reason after ``max_failed_replans`` consecutive planning failures or
``max_steps`` steps. When the observed free space does not connect the robot to the goal (the
episode starts in a corner the exploration never saw, or the target lies in unseen space), it plans
once more through the unknown cells too (``optimistic_fallback``, as frontier planners do: what has
not been seen may be free) and drives that path, replanning as usual; an object goal that cannot be
reached within the success radius even so is driven to the reachable cells nearest to it (within
``fallback_radius``). A collision (the map missed something, or drew a passage a few centimetres
too wide) marks a small obstacle just ahead of the robot for the rest of the drive, so the next
plan goes around it instead of pushing into it until the step budget is spent. At the end of the path it turns to face the target (object goals) and answers
``stop``. The Zenoh node runs this loop against ``robot/<id>/state`` and ``robot/<id>/cmd_vel``;
the same loop drives the simulator in tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np

from services.planning.config import ControllerConfig, NavigationConfig, OccupancyConfig, PlannerConfig
from services.planning.controller import Command, PathFollower
from services.planning.occupancy import OccupancyLayers
from services.planning.planner import Plan, PlanningFailure, plan

__all__ = ["NavStatus", "NavStep", "Navigator"]


class NavStatus(str, Enum):
    idle = "idle"
    driving = "driving"
    arrived = "arrived"
    failed = "failed"


@dataclass
class NavStep:
    command: Command
    status: NavStatus
    reason: str | None = None
    replanned: bool = False
    plan: Plan | None = None
    info: dict[str, Any] = field(default_factory=dict)


class Navigator:
    """Drives to one goal at a time (see the module docstring)."""

    def __init__(
        self,
        planner: PlannerConfig | None = None,
        controller: ControllerConfig | None = None,
        navigation: NavigationConfig | None = None,
        occupancy: OccupancyConfig | None = None,
    ):
        self.planner_config = planner or PlannerConfig()
        self.controller_config = controller or ControllerConfig()
        self.config = navigation or NavigationConfig()
        self.occupancy_config = occupancy or OccupancyConfig()
        self.follower = PathFollower(self.controller_config)
        self.status = NavStatus.idle
        self.reason: str | None = None
        self.plan: Plan | None = None
        self._goal: np.ndarray | None = None
        self._is_object = True
        self._radius: float | None = None
        self._planned_version = -1
        self._since_plan = 0
        self._failures = 0
        self.steps = 0
        self.travelled_m = 0.0
        self._last_xy: np.ndarray | None = None
        #: optional 3-D line-of-sight test for object goals (``OccupancyMap.visibility``), set by the caller
        self.visibility: Any = None
        self.target_extent: Any = None
        self._covered: tuple[Any, OccupancyLayers] | None = None
        self._bumped: tuple[Any, OccupancyLayers] | None = None
        self._bumps: list[tuple[float, float]] = []
        self._last_linear = 0.0

    def set_goal(self, goal_xyz: Any, goal_is_object: bool = True, success_radius: float | None = None,
                 visibility: Any = None, target_extent: Any = None) -> None:
        g = np.asarray(goal_xyz, dtype=np.float64).reshape(-1)
        if g.shape not in ((2,), (3,)) or not np.all(np.isfinite(g)):
            raise ValueError(f"goal must be 2 or 3 finite numbers, got {goal_xyz!r}")
        self._goal = np.array([g[0], g[1], g[2] if len(g) == 3 else 0.0])
        self._is_object = bool(goal_is_object)
        self._radius = success_radius
        self.visibility = visibility
        self.target_extent = target_extent
        self.status = NavStatus.driving
        self.reason = None
        self.plan = None
        self.follower.clear()
        self._planned_version = -1
        self._since_plan = 0
        self._failures = 0
        self.steps = 0
        self.travelled_m = 0.0
        self._last_xy = None
        self._bumps = []
        self._bumped = self._covered = None
        self._last_linear = 0.0

    def cancel(self, reason: str = "cancelled") -> None:
        if self.status == NavStatus.driving:
            self.status = NavStatus.failed
            self.reason = reason
        self.follower.clear()

    @property
    def goal(self) -> np.ndarray | None:
        return None if self._goal is None else self._goal.copy()

    _FALLBACK_CODES = ("unreachable", "no_viewpoint", "goal_unknown", "start_outside_map", "goal_outside_map")

    def _replan(self, x: float, y: float, layers: OccupancyLayers) -> Plan:
        """Plan on the observed free space; failing that, through unknown cells too (optimistic);
        failing that (object goals), to the nearest reachable cells within ``fallback_radius``."""
        cfg = self.config
        base = self.planner_config.unknown_is_traversable
        optimistic = cfg.optimistic_fallback and not base  # already optimistic: the same plan again is no fallback
        tries: list[tuple[bool, float]] = [(base, 0.0)]
        if optimistic:
            tries.append((True, 0.0))
        if self._is_object and cfg.fallback_radius > self.planner_config.success_radius:
            tries.append((base, cfg.fallback_radius))
            if optimistic:
                tries.append((True, cfg.fallback_radius))
        first: PlanningFailure | None = None
        for k, (unknown_ok, fallback) in enumerate(tries):
            try:
                p = self._plan_on(x, y, layers, unknown_ok, fallback)
            except PlanningFailure as exc:
                if first is None:
                    first = exc
                if exc.code not in self._FALLBACK_CODES:
                    break
                continue
            if unknown_ok and not tries[0][0]:
                p.info["optimistic"] = True
            if fallback:
                p.info["relaxed"] = True
            return p
        assert first is not None
        raise first  # the first reason is the informative one

    def note_collision(self, x: float, y: float, yaw: float) -> None:
        """The robot bumped into something the map does not show: remember an obstacle just ahead of
        it (behind it when it was reversing) for this drive's plans."""
        cfg, oc = self.config, self.occupancy_config
        if cfg.bump_radius <= 0 or len(self._bumps) >= cfg.max_bumps:
            return
        sign = -1.0 if self._last_linear < 0 else 1.0
        d = oc.robot_radius + 0.5 * oc.cell_size
        self._bumps.append((x + sign * d * np.cos(yaw), y + sign * d * np.sin(yaw)))

    def _with_bumps(self, layers: OccupancyLayers) -> OccupancyLayers:
        if not self._bumps:
            return layers
        key = (id(layers), layers.version, len(self._bumps))
        if self._bumped is not None and self._bumped[0] == key:
            return self._bumped[1]
        from services.planning.occupancy import OCCUPIED
        from shared.grid import dilate_disk

        g = layers.grid
        pts = np.asarray(self._bumps)
        r, c = g.world_to_cell(pts)
        inside = g.contains(r, c)
        seed = np.zeros(g.shape, dtype=bool)
        seed[r[inside], c[inside]] = True
        bump = dilate_disk(seed, self.config.bump_radius, g.cell_size)
        occ = layers.occupied | bump
        state = layers.state.copy()
        state[bump] = OCCUPIED
        out = OccupancyLayers(g, layers.floor_z, state, occ, layers.free & ~bump,
                              layers.inflated | dilate_disk(bump, self.occupancy_config.inflation_radius, g.cell_size),
                              layers.version, layers.driven)
        self._bumped = (key, out)
        return out

    def _plan_on(self, x: float, y: float, layers: OccupancyLayers, unknown_ok: bool, fallback: float = 0.0) -> Plan:
        oc = self.occupancy_config
        if unknown_ok:  # the start or the goal may lie beyond the map: grow it with unknown cells
            key = (id(layers), layers.version, round(x, 1), round(y, 1))
            if self._covered is None or self._covered[0] != key:
                self._covered = (key, layers.covering([(x, y), self._goal[:2]], margin=1.0))
            layers = self._covered[1]
        layers = self._with_bumps(layers)
        trav = layers.traversable(unknown_ok)
        pc = self.planner_config if not fallback else self.planner_config.model_copy(update={"fallback_radius": fallback})
        return plan(layers.grid, layers.occupied, trav, (x, y), self._goal, goal_is_object=self._is_object,
                    config=pc, inflation_radius=oc.inflation_radius, robot_radius=oc.robot_radius,
                    success_radius=self._radius, unknown=layers.unknown,
                    speed=layers.speed(self.planner_config, oc.inflation_radius) if self.planner_config.travel_time
                    else None, visibility=self.visibility if self._is_object else None,
                    target_extent=self.target_extent)

    def step(self, x: float, y: float, yaw: float, layers: OccupancyLayers, collided: bool = False) -> NavStep:
        """One control step for a robot at ``(x, y)`` heading ``yaw`` on the current ``layers``."""
        if self.status != NavStatus.driving:
            return NavStep(Command(stop=self.status == NavStatus.arrived), self.status, self.reason)
        xy = np.array([x, y])
        if self._last_xy is not None:
            self.travelled_m += float(np.linalg.norm(xy - self._last_xy))
        self._last_xy = xy
        self.steps += 1
        cfg = self.config
        if self.steps > cfg.max_steps:
            self.status, self.reason = NavStatus.failed, f"step budget of {cfg.max_steps} exhausted"
            return NavStep(Command(stop=True), self.status, self.reason)
        replanned = False
        if collided:
            self.note_collision(x, y, yaw)
        need = (
            self.plan is None
            or layers.version != self._planned_version
            or self._since_plan >= cfg.replan_every
            or collided
            or (self.follower.has_path and not self.follower.aligning
                and self.follower.deviation(x, y) > cfg.max_deviation)
        )
        if need and not self.follower.aligning:
            try:
                self.plan = self._replan(x, y, layers)
                self.follower.set_path(self.plan.waypoints, self.plan.final_yaw)
                self._failures = 0
                replanned = True
            except PlanningFailure as exc:
                self._failures += 1
                if self._failures >= cfg.max_failed_replans or self.plan is None:
                    self.status, self.reason = NavStatus.failed, f"{exc.code}: {exc.reason}"
                    self.follower.clear()
                    return NavStep(Command(stop=False), self.status, self.reason)
            self._planned_version = layers.version
            self._since_plan = 0
        self._since_plan += 1
        cmd = self.follower.command(x, y, yaw)
        self._last_linear = float(cmd.linear)
        if cmd.done:
            self.status = NavStatus.arrived
            self.reason = None
        return NavStep(cmd, self.status, self.reason, replanned, self.plan)
