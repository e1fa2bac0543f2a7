"""Path following: per-step velocity commands for a differential-drive robot.

Commands are *per step* (``ControllerConfig.step_s`` seconds, 1 s by default, like the 2023 IIN
continuous action space): ``linear`` metres forward (<= ``max_linear``, 0.35 m) and ``angular``
radians counter-clockwise (<= ``max_angular``, 60 deg). :meth:`Command.velocity` turns them into
m/s and rad/s for a :class:`~shared.messages.VelocityCommand` held for ``step_s``.

:class:`PathFollower` is a pure-pursuit controller: it projects the robot onto the path (never going
back along it), aims at the point ``lookahead`` metres further, turns in place when that point is
more than ``turn_in_place`` off the heading and otherwise drives an arc towards it, slowing down so
as not to overshoot the end. Within ``goal_tolerance`` of the end it turns to ``final_yaw`` (if
given) and then answers ``stop``. With ``discrete=True`` it emits Habitat's discrete actions instead
(MOVE_FORWARD ``discrete_forward`` m, TURN_LEFT / TURN_RIGHT ``discrete_turn``, STOP).

Heading convention: yaw about world z, 0 along +x, counter-clockwise positive (REP-103).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.planning.config import ControllerConfig

__all__ = ["Command", "PathFollower", "wrap_angle", "unicycle_step"]


def wrap_angle(a: float) -> float:
    """Angle in (-pi, pi]."""
    return float(math.atan2(math.sin(a), math.cos(a)))


def unicycle_step(x: float, y: float, yaw: float, linear: float, angular: float) -> tuple[float, float, float]:
    """Pose after driving ``linear`` metres along an arc that turns by ``angular`` radians
    (constant velocities over one step): the motion model the controller assumes."""
    if abs(angular) < 1e-9:
        return x + linear * math.cos(yaw), y + linear * math.sin(yaw), yaw
    r = linear / angular
    nyaw = yaw + angular
    return x + r * (math.sin(nyaw) - math.sin(yaw)), y - r * (math.cos(nyaw) - math.cos(yaw)), wrap_angle(nyaw)


@dataclass
class Command:
    """One step's motion: ``linear`` m forward, ``angular`` rad CCW, ``pitch`` rad camera tilt (up +).

    ``stop`` asks the robot to call STOP (the episode's end); ``done`` says the follower finished.
    ``action`` names the discrete action when the discrete mode produced it.
    """

    linear: float = 0.0
    angular: float = 0.0
    pitch: float = 0.0
    stop: bool = False
    done: bool = False
    action: str | None = None

    def velocity(self, step_s: float = 1.0) -> tuple[float, float, float]:
        """``(linear m/s, angular rad/s, camera pitch rad/s)`` for a command held ``step_s`` seconds."""
        return self.linear / step_s, self.angular / step_s, self.pitch / step_s

    def to_dict(self) -> dict[str, Any]:
        return {"linear": self.linear, "angular": self.angular, "pitch": self.pitch, "stop": self.stop,
                "done": self.done, "action": self.action}


class PathFollower:
    """Pure-pursuit path follower (see the module docstring)."""

    def __init__(self, config: ControllerConfig | None = None):
        self.config = config or ControllerConfig()
        self._path: np.ndarray | None = None
        self._cum: np.ndarray | None = None
        self._final_yaw: float | None = None
        self._seg = 0
        self._aligning = False

    # ------------------------------------------------------------------------------ path
    def set_path(self, waypoints_xy: Any, final_yaw: float | None = None) -> None:
        """Follow ``waypoints_xy`` ``[N, 2]`` (world, metres), then turn to ``final_yaw`` (rad)."""
        p = np.asarray(waypoints_xy, dtype=np.float64).reshape(-1, 2)
        if len(p) == 0 or not np.all(np.isfinite(p)):
            raise ValueError("a path needs at least one finite waypoint")
        if final_yaw is not None and not math.isfinite(final_yaw):
            raise ValueError("final_yaw must be finite or None")
        self._path = p
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1) if len(p) > 1 else np.zeros(0)
        self._cum = np.concatenate([[0.0], np.cumsum(seg)])
        self._final_yaw = final_yaw
        self._seg = 0
        self._aligning = False

    def clear(self) -> None:
        self._path = None
        self._cum = None
        self._final_yaw = None
        self._seg = 0
        self._aligning = False

    @property
    def has_path(self) -> bool:
        return self._path is not None

    @property
    def aligning(self) -> bool:
        """Whether the robot stands at the path's end, turning to the final heading."""
        return self._aligning

    @property
    def goal(self) -> np.ndarray | None:
        return None if self._path is None else self._path[-1].copy()

    def _project(self, x: float, y: float) -> tuple[float, float, int]:
        """(arc length of the closest point at or after the current segment, its distance, segment)."""
        p = self._path
        assert p is not None and self._cum is not None
        if len(p) == 1:
            return 0.0, float(math.hypot(x - p[0, 0], y - p[0, 1])), 0
        best = (math.inf, 0.0, self._seg)
        q = np.array([x, y])
        # search the current segment and a few ahead (the robot moves at most 0.35 m per step)
        for i in range(self._seg, len(p) - 1):
            a, b = p[i], p[i + 1]
            ab = b - a
            L2 = float(ab @ ab)
            t = 0.0 if L2 < 1e-18 else float(np.clip((q - a) @ ab / L2, 0.0, 1.0))
            c = a + t * ab
            d = float(np.linalg.norm(q - c))
            s = float(self._cum[i] + t * math.sqrt(L2))
            if d < best[0] - 1e-9:
                best = (d, s, i)
            if self._cum[i] > self._cum[self._seg] + 3.0:  # far enough along
                break
        self._seg = best[2]
        return best[1], best[0], best[2]

    def _point_at(self, s: float) -> np.ndarray:
        p, cum = self._path, self._cum
        assert p is not None and cum is not None
        if len(p) == 1 or s >= cum[-1]:
            return p[-1].copy()
        i = int(np.searchsorted(cum, s, side="right") - 1)
        i = min(max(i, 0), len(p) - 2)
        L = cum[i + 1] - cum[i]
        t = 0.0 if L < 1e-12 else (s - cum[i]) / L
        return p[i] + t * (p[i + 1] - p[i])

    def deviation(self, x: float, y: float) -> float:
        """Distance (m) from ``(x, y)`` to the path ahead (inf without a path)."""
        if self._path is None:
            return math.inf
        seg = self._seg
        _, d, _ = self._project(x, y)
        self._seg = seg
        return d

    def remaining(self, x: float, y: float) -> float:
        """Path length (m) from the projection of ``(x, y)`` to the end."""
        if self._path is None:
            return 0.0
        seg = self._seg
        s, _, _ = self._project(x, y)
        self._seg = seg
        return float(self._cum[-1] - s)

    # ------------------------------------------------------------------------------ control
    def command(self, x: float, y: float, yaw: float) -> Command:
        """The next step's command for a robot at ``(x, y)`` heading ``yaw``."""
        cfg = self.config
        if not all(math.isfinite(v) for v in (x, y, yaw)):
            raise ValueError("robot pose must be finite")
        if self._path is None:
            return Command(stop=True, done=True, action="stop" if cfg.discrete else None)
        goal = self._path[-1]
        dg = math.hypot(goal[0] - x, goal[1] - y)
        tol = cfg.goal_tolerance
        if cfg.discrete:
            tol = max(tol, 0.6 * cfg.discrete_forward)
        if self._aligning or dg <= tol:
            self._aligning = True
            return self._align(yaw)
        s, _, _ = self._project(x, y)
        target = self._point_at(s + cfg.lookahead)
        if math.hypot(target[0] - x, target[1] - y) < 1e-6:
            target = goal
        err = wrap_angle(math.atan2(target[1] - y, target[0] - x) - yaw)
        if cfg.discrete:
            if abs(err) > 0.5 * cfg.discrete_turn:
                return self._turn(err)
            return Command(linear=cfg.discrete_forward, action="move_forward")
        if abs(err) > cfg.turn_in_place:
            return Command(angular=float(np.clip(err, -cfg.max_angular, cfg.max_angular)))
        ang = float(np.clip(err, -cfg.max_angular, cfg.max_angular))
        # chord of the arc that turns by `ang` reaches a point `lin` away: do not overshoot the end
        lin = min(cfg.max_linear, dg, float(self._cum[-1] - s) + tol)
        lin *= max(0.0, math.cos(err))
        return Command(linear=float(lin), angular=ang)

    def _turn(self, err: float) -> Command:
        cfg = self.config
        if err > 0:
            return Command(angular=cfg.discrete_turn, action="turn_left")
        return Command(angular=-cfg.discrete_turn, action="turn_right")

    def _align(self, yaw: float) -> Command:
        cfg = self.config
        if self._final_yaw is not None:
            err = wrap_angle(self._final_yaw - yaw)
            limit = 0.5 * cfg.discrete_turn if cfg.discrete else cfg.yaw_tolerance
            if abs(err) > limit:
                if cfg.discrete:
                    return self._turn(err)
                return Command(angular=float(np.clip(err, -cfg.max_angular, cfg.max_angular)))
        return Command(stop=True, done=True, action="stop" if cfg.discrete else None)
