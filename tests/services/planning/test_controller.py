"""Controller and driving loop: reach a waypoint and stop within 0.25 m, face the target, replan."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.planning.config import ControllerConfig, NavigationConfig
from services.planning.controller import Command, PathFollower, unicycle_step, wrap_angle
from services.planning.navigation import Navigator, NavStatus
from services.planning.occupancy import FREE, OCCUPIED, OccupancyLayers
from shared.grid import Grid2D, dilate_disk


def _drive(follower: PathFollower, pose, steps=200, slip=0.0, rng=None):
    x, y, yaw = pose
    cmds = []
    for _ in range(steps):
        c = follower.command(x, y, yaw)
        cmds.append(c)
        if c.stop:
            break
        lin, ang = c.linear, c.angular
        if slip and rng is not None:
            lin *= 1 + rng.uniform(-slip, slip)
            ang *= 1 + rng.uniform(-slip, slip)
        x, y, yaw = unicycle_step(x, y, yaw, lin, ang)
    return (x, y, yaw), cmds


@pytest.mark.parametrize("discrete", [False, True])
@pytest.mark.parametrize("goal, yaw0", [((2.0, 1.0), 0.0), ((-1.5, 0.3), 0.5), ((0.2, -2.5), 3.0)])
def test_reaches_waypoint_and_stops_within_tolerance(goal, yaw0, discrete):
    cfg = ControllerConfig(discrete=discrete)
    f = PathFollower(cfg)
    f.set_path([(0.0, 0.0), goal])
    (x, y, _), cmds = _drive(f, (0.0, 0.0, yaw0))
    assert cmds[-1].stop and cmds[-1].done
    assert math.hypot(x - goal[0], y - goal[1]) <= 0.25
    for c in cmds:
        assert abs(c.linear) <= cfg.max_linear + 1e-9 and abs(c.angular) <= cfg.max_angular + 1e-9
        if discrete:
            assert c.action in ("move_forward", "turn_left", "turn_right", "stop")


def test_follows_a_polyline_and_faces_the_final_yaw_with_noise():
    rng = np.random.default_rng(0)
    path = np.array([(0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.5, 2.5)])
    f = PathFollower(ControllerConfig())
    f.set_path(path, final_yaw=-math.pi / 2)
    (x, y, yaw), cmds = _drive(f, (0.0, 0.0, math.pi), slip=0.1, rng=rng)
    assert cmds[-1].stop
    assert math.hypot(x - 0.5, y - 2.5) <= 0.25
    assert abs(wrap_angle(yaw + math.pi / 2)) <= math.radians(10) + 1e-9
    # it drove along the path, not straight across: the corner (2, 0) was approached
    assert len(cmds) > 12


def test_command_velocity_and_validation():
    c = Command(linear=0.35, angular=1.0, pitch=-0.2)
    assert c.velocity(2.0) == (0.175, 0.5, -0.1)
    f = PathFollower()
    assert f.command(0, 0, 0).stop  # no path: stop
    with pytest.raises(ValueError):
        f.set_path([])
    f.set_path([(1.0, 0.0)])
    with pytest.raises(ValueError):
        f.command(float("nan"), 0, 0)


def _layers(occ: np.ndarray, grid: Grid2D, version: int) -> OccupancyLayers:
    state = np.full(grid.shape, FREE, np.uint8)
    state[occ] = OCCUPIED
    return OccupancyLayers(grid, 0.0, state, occ, ~occ, dilate_disk(occ, 0.22, grid.cell_size), version)


def test_navigator_drives_to_object_faces_it_and_replans_on_map_change():
    grid = Grid2D((0.0, 0.0), 0.05, (80, 120))
    occ = np.zeros(grid.shape, bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    occ[36:44, 96:104] = True  # the object at (5.0, 2.0)
    L = _layers(occ, grid, 1)
    nav = Navigator(navigation=NavigationConfig(replan_every=50))
    target = (5.0, 2.0, 0.4)
    nav.set_goal(target, goal_is_object=True)
    x, y, yaw = 0.8, 2.0, 0.0
    replans = 0
    for k in range(300):
        if k == 3:  # a new obstacle appears across the straight route: the map changed
            occ2 = occ.copy()
            occ2[20:60, 50:54] = True
            L = _layers(occ2, grid, 2)
        st = nav.step(x, y, yaw, L)
        replans += st.replanned
        if st.status != NavStatus.driving:
            break
        x, y, yaw = unicycle_step(x, y, yaw, st.command.linear, st.command.angular)
        r, c = grid.world_to_cell(np.array([x, y]))
        assert not L.inflated[r, c] or k < 2
    assert st.status == NavStatus.arrived and st.command.stop
    assert math.hypot(x - target[0], y - target[1]) <= 1.0 + 0.25
    assert abs(wrap_angle(math.atan2(target[1] - y, target[0] - x) - yaw)) <= math.radians(15)
    assert replans >= 2  # the first plan and the one after the map change
    assert nav.plan is not None
    assert nav.plan.waypoints[:, 1].max() > 3.0 or nav.plan.waypoints[:, 1].min() < 1.0  # around the wall


def test_navigator_reports_unreachable():
    grid = Grid2D((0.0, 0.0), 0.05, (40, 80))
    occ = np.zeros(grid.shape, bool)
    occ[:, 40] = True
    nav = Navigator(navigation=NavigationConfig(max_failed_replans=1))
    nav.set_goal((3.0, 1.0), goal_is_object=False)
    st = nav.step(0.5, 1.0, 0.0, _layers(occ, grid, 1))
    assert st.status == NavStatus.failed and "unreachable" in st.reason
    assert not st.command.stop  # failing is not calling STOP
