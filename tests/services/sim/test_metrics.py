"""Metrics on hand-computed trajectories."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.metrics import (
    AgentStep,
    EpisodeContext,
    Measure,
    Measurements,
    MetricError,
    evaluate_trajectory,
)

GOAL = np.array([10.0, 0.0])


def euclid(p) -> float:
    return float(np.linalg.norm(np.asarray(p)[:2] - GOAL))


def test_straight_success():
    # 0 -> 9.5 in 0.25 m steps along x, then STOP: d_T = 0.5 <= 1, l_agent = 9.5 < l_opt = 10
    xs = np.arange(0.0, 9.5 + 1e-9, 0.25)
    traj = np.stack([xs, np.zeros_like(xs)], 1)
    traj = np.vstack([traj, traj[-1:]])  # the STOP action does not move
    m = evaluate_trajectory(euclid, traj, stopped=True)
    assert m["distance_to_goal"] == pytest.approx(0.5)
    assert m["success"] == 1.0
    assert m["spl"] == pytest.approx(1.0)  # 10 / max(10, 9.5)
    assert m["soft_spl"] == pytest.approx(0.95)  # (1 - 0.5 / 10) * 10 / 10
    assert m["num_steps"] == len(traj) - 1


def test_detour_success_spl_is_the_path_ratio():
    # 0,0 -> 0,3 -> 9,3 -> 9,0 -> stop; l_agent = 3 + 9 + 3 = 15; d_T = 1.0 exactly
    traj = np.array([[0, 0], [0, 3], [9, 3], [9, 0], [9, 0]], float)
    m = evaluate_trajectory(euclid, traj, stopped=True)
    assert m["distance_to_goal"] == 1.0
    assert m["success"] == 1.0  # boundary: <= 1.0 m counts
    assert m["spl"] == pytest.approx(10.0 / 15.0)
    assert m["soft_spl"] == pytest.approx((1 - 1.0 / 10) * 10 / 15)
    assert m["num_steps"] == 4


def test_stop_too_far_fails_and_soft_spl_keeps_progress():
    traj = np.array([[0, 0], [4, 0], [8, 0], [8, 0]])
    m = evaluate_trajectory(euclid, traj, stopped=True)
    assert m["success"] == 0.0 and m["spl"] == 0.0
    assert m["soft_spl"] == pytest.approx((1 - 2 / 10) * 10 / 10)


def test_reaching_without_stop_is_not_success():
    traj = np.array([[0, 0], [5, 0], [9.8, 0]])
    m = evaluate_trajectory(euclid, traj, stopped=False)
    assert m["distance_to_goal"] == pytest.approx(0.2)
    assert m["success"] == 0.0 and m["spl"] == 0.0
    assert m["soft_spl"] == pytest.approx(0.98)


def test_moving_away_clips_soft_success_at_zero_and_unreachable_is_zero():
    m = evaluate_trajectory(euclid, np.array([[0, 0], [-5, 0], [-5, 0]]), stopped=True)
    assert m["soft_spl"] == 0.0 and m["distance_to_goal"] == pytest.approx(15.0)
    inf = evaluate_trajectory(lambda p: math.inf, np.array([[0, 0], [1, 0]]), stopped=True)
    assert inf["success"] == 0.0 and inf["spl"] == 0.0 and inf["soft_spl"] == 0.0


def test_dependencies_order_and_errors():
    m = Measurements(EpisodeContext(euclid), uuids=["spl"])
    assert m.order.index("distance_to_goal") < m.order.index("success") < m.order.index("spl")
    with pytest.raises(MetricError):
        m.update(AgentStep((0.0, 0.0)))
    with pytest.raises(MetricError):
        Measurements(EpisodeContext(euclid), uuids=["teleport_count"])

    class A(Measure):
        uuid = "a"
        depends_on = ("b",)

    class B(Measure):
        uuid = "b"
        depends_on = ("a",)

    with pytest.raises(MetricError):
        Measurements(EpisodeContext(euclid), uuids=["a"], registry={"a": A, "b": B})


def test_success_distance_is_a_parameter():
    traj = np.array([[0, 0], [8.5, 0], [8.5, 0]])
    assert evaluate_trajectory(euclid, traj, stopped=True)["success"] == 0.0
    assert evaluate_trajectory(euclid, traj, stopped=True, success_distance=1.5)["success"] == 1.0


def test_target_on_goal_object_uses_the_grown_box_from_above():
    from types import SimpleNamespace

    from services.sim.metrics import target_on_goal_object

    obj = SimpleNamespace(id=3, bbox_min=[1.0, 1.0, 0.0], bbox_max=[2.0, 1.5, 0.8])
    scene = SimpleNamespace(objects=[SimpleNamespace(id=1, bbox_min=[0, 0, 0], bbox_max=[0.1, 0.1, 0.1]), obj])
    ep = SimpleNamespace(goal_object_id="3")
    assert target_on_goal_object(scene, ep, [1.5, 1.2, 5.0]) == 1.0  # height does not matter
    assert target_on_goal_object(scene, ep, [2.2, 1.7]) == 1.0  # within the 0.25 m margin
    assert target_on_goal_object(scene, ep, [2.3, 1.2]) == 0.0
    assert target_on_goal_object(scene, ep, [2.2, 1.2], margin=0.1) == 0.0
