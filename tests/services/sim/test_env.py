"""The Habitat-like runner: a scripted discrete-action agent solves an episode."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.env import IINEnv
from services.sim.episodes import EpisodeError, goal_distance_field
from services.sim.robot import RobotConfig


def _greedy_action(env, field) -> str:
    """The discrete action of a geodesic follower: the heading (in 30 deg turns from the current
    one) whose whole 0.25 m forward step stays in free space and ends nearest to the goal."""
    r = env.robot.state
    best = None
    for k in range(-5, 7):  # k > 0: to the left
        a = r.yaw + k * math.radians(30)
        vals = [field.at((r.x + s * math.cos(a), r.y + s * math.sin(a))) for s in np.linspace(0.02, 0.25, 12)]
        if np.all(np.isfinite(vals)) and (best is None or vals[-1] < best[0] - 1e-9):
            best = (vals[-1], k)
    k = 0 if best is None else best[1]
    return "move_forward" if k == 0 else "turn_left" if k > 0 else "turn_right"


def test_scripted_agent_succeeds_and_metrics_add_up(small_home, small_episodes):
    env = IINEnv(small_home, small_episodes, RobotConfig(image_width=32, image_height=24))
    first = env.reset(0)
    assert first.goal_image.shape == (512, 512, 3) and first.category == first.episode.object_category
    assert first.observation.rgb.shape == (24, 32, 3)
    field = goal_distance_field(small_home, small_episodes.goal_of(first.episode))
    step = None
    for _ in range(400):
        r = env.robot.state
        if field.at((r.x, r.y)) < 0.6:
            step = env.step("stop")
            break
        step = env.step(_greedy_action(env, field))
    assert step is not None and step.done and step.result.stopped
    m = env.metrics()
    assert m["success"] == 1.0 and m["distance_to_goal"] < 1.0
    assert 0.3 < m["spl"] <= 1.0 and m["soft_spl"] > 0.3
    assert m["num_steps"] == env.robot.steps
    with pytest.raises(EpisodeError):
        env.step("move_forward")
    # the same episode, stopping at once, fails (it starts >= 3 m away)
    env.reset(first.episode.episode_id)
    env.step((0.0, 0.0, 0.0, 1.0))
    assert env.metrics()["success"] == 0.0 and env.metrics()["num_steps"] == 1
    with pytest.raises(EpisodeError):
        env.reset(99)
    assert np.isfinite(env.metrics()["distance_to_goal"])
