"""Navigation metrics as small classes with declared dependencies (habitat-lab style).

A :class:`Measure` has a ``uuid`` and the uuids it ``depends_on``; :class:`Measurements` orders them
so that dependencies update first and passes each the current values of the others. Definitions
follow habitat-lab's ``DistanceToGoal``, ``Success``, ``SPL``, ``SoftSPL`` and ``NumSteps``:

* ``distance_to_goal``: geodesic distance (m) from the agent to the nearest goal view point;
* ``success``: 1 when STOP was called and ``distance_to_goal <= success_distance`` (1.0 m), else 0;
* ``spl``: ``success * l_opt / max(l_opt, l_agent)`` with ``l_opt`` the start's geodesic distance and
  ``l_agent`` the summed length of the agent's steps;
* ``soft_spl``: ``max(0, 1 - d_T / d_0) * l_opt / max(l_opt, l_agent)`` (no STOP needed);
* ``num_steps``: actions taken, STOP included.

The episode provides a geodesic distance function ``distance_fn(xy) -> metres`` (e.g.
:meth:`services.sim.navigation.GeodesicField.at` of a field built from the goal's view points).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, ClassVar, Iterable

import numpy as np


class MetricError(ValueError):
    """Bad metric setup: unknown uuid, cyclic dependencies, an update before reset."""


@dataclass
class AgentStep:
    """What the metrics see after each action: the agent's floor position (x, y) in metres and
    whether the action was STOP."""

    position: tuple[float, float]
    stop: bool = False


@dataclass
class EpisodeContext:
    """Per-episode inputs: ``distance_fn`` (geodesic metres to the goal from a world (x, y)),
    ``success_distance`` (m)."""

    distance_fn: Callable[[np.ndarray], float]
    success_distance: float = 1.0


class Measure:
    """Base class: subclasses set ``uuid`` / ``depends_on`` and implement reset / update."""

    uuid: ClassVar[str] = ""
    depends_on: ClassVar[tuple[str, ...]] = ()

    def __init__(self) -> None:
        self.value: float = float("nan")

    def reset(self, ctx: EpisodeContext, start: AgentStep, values: dict[str, float]) -> None:
        raise NotImplementedError

    def update(self, ctx: EpisodeContext, step: AgentStep, values: dict[str, float]) -> None:
        raise NotImplementedError


class DistanceToGoal(Measure):
    uuid = "distance_to_goal"

    def reset(self, ctx, start, values):
        self.value = float(ctx.distance_fn(np.asarray(start.position, np.float64)))

    def update(self, ctx, step, values):
        self.value = float(ctx.distance_fn(np.asarray(step.position, np.float64)))


class Success(Measure):
    uuid = "success"
    depends_on = ("distance_to_goal",)

    def reset(self, ctx, start, values):
        self.value = 0.0

    def update(self, ctx, step, values):
        d = values["distance_to_goal"]
        self.value = 1.0 if (step.stop and math.isfinite(d) and d <= ctx.success_distance) else 0.0


class _PathMeasure(Measure):
    """A measure of the agent's path against the start's distance to the goal: ``agent_distance``
    (the path length so far) and ``start_distance``; :meth:`score` turns them into the value."""

    def reset(self, ctx, start, values):
        self._prev = np.asarray(start.position, np.float64)
        self.agent_distance = 0.0
        self.start_distance = values["distance_to_goal"]
        self.value = 0.0

    def update(self, ctx, step, values):
        p = np.asarray(step.position, np.float64)
        self.agent_distance += float(np.linalg.norm(p - self._prev))
        self._prev = p
        self.value = self.score(values)

    def score(self, values) -> float:
        raise NotImplementedError


class SPL(_PathMeasure):
    uuid = "spl"
    depends_on = ("success", "distance_to_goal")

    def score(self, values) -> float:
        l_opt = self.start_distance
        if not math.isfinite(l_opt):
            return 0.0
        denom = max(l_opt, self.agent_distance)
        return values["success"] * (l_opt / denom if denom > 0 else 1.0)


class SoftSPL(_PathMeasure):
    uuid = "soft_spl"
    depends_on = ("distance_to_goal",)

    def score(self, values) -> float:
        d0, d = self.start_distance, values["distance_to_goal"]
        if not math.isfinite(d0) or not math.isfinite(d):
            return 0.0
        soft = max(0.0, 1.0 - d / d0) if d0 > 0 else 1.0
        denom = max(d0, self.agent_distance)
        return soft * (d0 / denom if denom > 0 else 1.0)


class NumSteps(Measure):
    uuid = "num_steps"

    def reset(self, ctx, start, values):
        self.value = 0.0

    def update(self, ctx, step, values):
        self.value += 1.0


REGISTRY: dict[str, type[Measure]] = {m.uuid: m for m in (DistanceToGoal, Success, SPL, SoftSPL, NumSteps)}
DEFAULT_METRICS = ("distance_to_goal", "success", "spl", "soft_spl", "num_steps")


class Measurements:
    """A set of measures updated in dependency order.

    >>> m = Measurements(EpisodeContext(distance_fn=field.at))
    >>> m.reset(AgentStep((x0, y0)))
    >>> m.update(AgentStep((x1, y1)))               # after each action
    >>> m.update(AgentStep((x2, y2), stop=True))     # STOP
    >>> m.values()  # {"distance_to_goal": ..., "success": 1.0, "spl": ..., ...}
    """

    def __init__(self, ctx: EpisodeContext, uuids: Iterable[str] = DEFAULT_METRICS,
                 registry: dict[str, type[Measure]] | None = None) -> None:
        reg = registry or REGISTRY
        wanted = list(uuids)
        # add dependencies, then order topologically
        todo = list(wanted)
        need: dict[str, type[Measure]] = {}
        while todo:
            u = todo.pop()
            if u in need:
                continue
            if u not in reg:
                raise MetricError(f"unknown metric {u!r}; known: {', '.join(sorted(reg))}")
            need[u] = reg[u]
            todo.extend(reg[u].depends_on)
        order: list[str] = []
        state: dict[str, int] = {}

        def visit(u: str) -> None:
            if state.get(u) == 2:
                return
            if state.get(u) == 1:
                raise MetricError(f"cyclic metric dependencies through {u!r}")
            state[u] = 1
            for d in need[u].depends_on:
                visit(d)
            state[u] = 2
            order.append(u)

        for u in sorted(need):
            visit(u)
        self.ctx = ctx
        self.order = order
        self.measures = {u: need[u]() for u in order}
        self._started = False

    def reset(self, start: AgentStep) -> dict[str, float]:
        vals: dict[str, float] = {}
        for u in self.order:
            self.measures[u].reset(self.ctx, start, vals)
            vals[u] = self.measures[u].value
        self._started = True
        return vals

    def update(self, step: AgentStep) -> dict[str, float]:
        if not self._started:
            raise MetricError("reset() the measurements before updating them")
        vals: dict[str, float] = {}
        for u in self.order:
            self.measures[u].update(self.ctx, step, vals)
            vals[u] = self.measures[u].value
        return vals

    def values(self) -> dict[str, float]:
        return {u: m.value for u, m in self.measures.items()}


def evaluate_trajectory(distance_fn: Callable[[np.ndarray], float], positions: np.ndarray, stopped: bool,
                        success_distance: float = 1.0) -> dict[str, float]:
    """Metrics of a whole trajectory: ``positions [T+1, 2]`` from the start, one row per action,
    the last action being STOP when ``stopped``."""
    p = np.asarray(positions, np.float64).reshape(-1, 2)
    if len(p) < 1:
        raise MetricError("a trajectory needs at least the start position")
    m = Measurements(EpisodeContext(distance_fn, success_distance))
    m.reset(AgentStep(tuple(p[0])))
    for k in range(1, len(p)):
        m.update(AgentStep(tuple(p[k]), stop=stopped and k == len(p) - 1))
    return m.values()


__all__ = ["Measure", "Measurements", "EpisodeContext", "AgentStep", "DistanceToGoal", "Success", "SPL", "SoftSPL",
           "NumSteps", "REGISTRY", "DEFAULT_METRICS", "MetricError", "evaluate_trajectory"]


def target_on_goal_object(scene, episode, target, margin: float = 0.25) -> float:
    """1.0 if the estimated ``target`` (world x, y[, z], m) lies on the episode's goal object -- inside
    its box grown by ``margin`` m, seen from above -- else 0.0 (the "correct instance" rate)."""
    obj = next(o for o in scene.objects if str(o.id) == str(episode.goal_object_id))
    lo, hi = np.asarray(obj.bbox_min) - margin, np.asarray(obj.bbox_max) + margin
    t = np.asarray(target, np.float64)
    return float(np.all(t[:2] >= lo[:2]) and np.all(t[:2] <= hi[:2]))
