"""The Habitat-like runner: a scripted discrete-action agent solves an episode."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.env import IINEnv
from services.sim.episodes import EpisodeError, goal_distance_field
from services.sim.robot import RobotConfig


def test_scripted_agent_succeeds_and_metrics_add_up(small_home, small_episodes):
    env = IINEnv(small_home, small_episodes, RobotConfig(image_width=32, image_height=24))
    first = env.reset(0)
    assert first.goal_image.shape == (512, 512, 3) and first.category == first.episode.object_category
    assert first.observation.rgb.shape == (24, 32, 3)
    field = goal_distance_field(small_home, small_episodes.goal_of(first.episode))
    path = field.path_from(first.episode.start_xy)
    k = 1
    for _ in range(400):
        r = env.robot.state
        if field.at((r.x, r.y)) < 0.6:
            step = env.step("stop")
            break
        while k < len(path) - 1 and math.hypot(path[k][0] - r.x, path[k][1] - r.y) < 0.2:
            k += 1
        want = math.atan2(path[k][1] - r.y, path[k][0] - r.x)
        err = math.atan2(math.sin(want - r.yaw), math.cos(want - r.yaw))
        step = env.step("turn_left" if err > math.radians(20) else "turn_right" if err < -math.radians(20) else "move_forward")
    assert step.done and step.result.stopped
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
