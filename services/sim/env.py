"""A Habitat-like episode runner: a robot, an episode's goal image, actions, metrics.

>>> env = IINEnv(scene, episodes, RobotConfig())           # HM3D v2 IIN embodiment by default
>>> first = env.reset(0)                                  # robot at the episode start
>>> first.goal_image.shape, first.observation.rgb.shape
>>> while not env.done:
...     step = env.step((0.5, 0.0, 0.0, -1.0))            # continuous: linear, angular, pitch, stop
...     # or env.step("move_forward") for the discrete action space
>>> env.metrics()   # distance_to_goal, success, spl, soft_spl, num_steps

An episode ends with STOP or after ``RobotConfig.max_steps`` actions (1000, as in the benchmark).
Metrics use the geodesic distance to the goal's view points on the robot's free space
(:func:`services.sim.episodes.goal_distance_field`) and the episode file's success distance.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from services.sim.episodes import Episode, EpisodeConfig, EpisodeError, EpisodeSet, goal_distance_field
from services.sim.metrics import AgentStep, EpisodeContext, Measurements
from services.sim.robot import Observation, Robot, RobotConfig, StepResult
from services.sim.scene import Scene


@dataclass
class EnvReset:
    """What an agent gets at the start: the first observation, the goal image (uint8 RGB) and its
    HFOV (deg), the goal's category (None for image-goal episodes) and the episode."""

    observation: Observation
    goal_image: np.ndarray
    goal_hfov: float
    category: str | None
    episode: Episode


@dataclass
class EnvStep:
    observation: Observation
    result: StepResult
    metrics: dict[str, float]
    done: bool


class IINEnv:
    """Instance ImageNav episodes on a scene (see the module docstring)."""

    def __init__(self, scene: Scene, episodes: EpisodeSet, robot_config: RobotConfig | None = None,
                 ids: bool = False) -> None:
        self.scene = scene
        self.episodes = episodes
        self.robot_config = robot_config or RobotConfig()
        self.ids = ids
        self.success_distance = float(episodes.meta.get("success_distance", 1.0))
        self._cfg = EpisodeConfig(robot_radius=self.robot_config.radius, robot_height=self.robot_config.height,
                                  cell_size=self.robot_config.cell_size, success_distance=self.success_distance)
        self.robot: Robot | None = None
        self.episode: Episode | None = None
        self._measures: Measurements | None = None
        self.done = True

    def reset(self, which: int | str = 0) -> EnvReset:
        """Start episode ``which`` (an index into the set, or an ``episode_id``)."""
        eps = self.episodes.episodes
        if isinstance(which, str):
            match = [e for e in eps if e.episode_id == which]
            if not match:
                raise EpisodeError(f"no episode with id {which!r}")
            ep = match[0]
        else:
            if not 0 <= int(which) < len(eps):
                raise EpisodeError(f"episode index {which} out of range (0..{len(eps) - 1})")
            ep = eps[int(which)]
        goal = self.episodes.goal_of(ep)
        ig = self.episodes.image_goal_of(ep)
        field = goal_distance_field(self.scene, goal, self._cfg)
        x, y = ep.start_xy
        if self.robot is None:
            self.robot = Robot(self.scene, self.robot_config, start=(float(x), float(y), ep.start_yaw))
        else:
            self.robot.reset(float(x), float(y), ep.start_yaw)
        self._measures = Measurements(EpisodeContext(field.at, self.success_distance))
        self._measures.reset(AgentStep((float(x), float(y))))
        self.episode = ep
        self.done = False
        return EnvReset(self.robot.observe(ids=self.ids), ig.render(self.scene).rgb, ig.hfov, goal.object_category, ep)

    def step(self, action: str | Sequence[float]) -> EnvStep:
        """One action: a discrete action name, or ``(linear, angular, camera_pitch, stop)`` in [-1, 1]."""
        if self.done or self.robot is None or self._measures is None:
            raise EpisodeError("the episode is over: call reset()")
        if isinstance(action, str):
            res = self.robot.step_discrete(action)
        else:
            a = list(action)
            if len(a) != 4:
                raise EpisodeError(f"a continuous action has 4 numbers (linear, angular, pitch, stop), got {len(a)}")
            res = self.robot.step_continuous(*a)
        m = self._measures.update(AgentStep((self.robot.state.x, self.robot.state.y), stop=res.stopped))
        self.done = res.stopped or self.robot.steps >= self.robot_config.max_steps
        return EnvStep(self.robot.observe(ids=self.ids), res, m, self.done)

    def metrics(self) -> dict[str, float]:
        if self._measures is None:
            raise EpisodeError("no episode has started")
        return self._measures.values()


__all__ = ["IINEnv", "EnvReset", "EnvStep"]
