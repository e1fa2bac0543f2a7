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


def test_navigator_plans_through_unknown_space_when_the_seen_free_space_does_not_connect():
    """An episode starting in a corner the exploration never saw: only the robot's footprint is
    known there, so the observed free space does not reach the goal; the optimistic fallback plans
    through the unknown cells (never through obstacles) and drives; without it the robot gives up."""
    from services.planning.occupancy import UNKNOWN

    grid = Grid2D((0.0, 0.0), 0.05, (60, 100))  # 3 m x 5 m
    occ = np.zeros(grid.shape, bool)
    occ[:, 0] = occ[:, -1] = occ[0, :] = occ[-1, :] = True
    occ[:45, 50] = True  # a wall with a gap at its top end
    state = np.full(grid.shape, FREE, np.uint8)
    state[:, :40] = UNKNOWN  # the start's part of the room was never observed
    state[occ] = OCCUPIED

    def layers(version: int) -> OccupancyLayers:
        return OccupancyLayers(grid, 0.0, state, occ, state == FREE, dilate_disk(occ, 0.22, grid.cell_size), version)

    start, goal = (0.6, 1.0), (4.0, 1.0)
    strict = Navigator(navigation=NavigationConfig(max_failed_replans=1, optimistic_fallback=False))
    strict.set_goal(goal, goal_is_object=False)
    st = strict.step(*start, 0.0, layers(1))
    assert st.status == NavStatus.failed and "unreachable" in st.reason

    nav = Navigator()
    nav.set_goal(goal, goal_is_object=False)
    x, y, yaw = start[0], start[1], 0.0
    for k in range(300):
        st = nav.step(x, y, yaw, layers(1))
        if k == 0:
            assert st.status == NavStatus.driving and st.plan.info.get("optimistic") is True
            w = st.plan.waypoints
            assert w[:, 1].max() > 2.2  # around the wall through its gap, not through it
        if st.status != NavStatus.driving:
            break
        x, y, yaw = unicycle_step(x, y, yaw, st.command.linear, st.command.angular)
        r, c = grid.world_to_cell(np.array([x, y]))
        assert not occ[r, c]
    assert st.status == NavStatus.arrived and math.hypot(x - goal[0], y - goal[1]) <= 0.25


def test_navigator_starts_outside_the_mapped_area():
    """The exploration never reached the episode's start: it lies beyond the map's grid. The map is
    grown with unknown cells around it and the robot drives in (optimistic fallback)."""
    grid = Grid2D((0.0, 0.0), 0.05, (40, 60))  # 2 m x 3 m, all observed free
    occ = np.zeros(grid.shape, bool)
    occ[:, -1] = True
    state = np.full(grid.shape, FREE, np.uint8)
    state[occ] = OCCUPIED
    layers = OccupancyLayers(grid, 0.0, state, occ, state == FREE, dilate_disk(occ, 0.22, grid.cell_size), 1)
    start, goal = (-1.5, 1.0), (2.0, 1.0)
    strict = Navigator(navigation=NavigationConfig(max_failed_replans=1, optimistic_fallback=False))
    strict.set_goal(goal, goal_is_object=False)
    st = strict.step(*start, 0.0, layers)
    assert st.status == NavStatus.failed and "start_outside_map" in st.reason
    nav = Navigator()
    nav.set_goal(goal, goal_is_object=False)
    x, y, yaw = start[0], start[1], 0.0
    for _ in range(100):
        st = nav.step(x, y, yaw, layers)
        if st.status != NavStatus.driving:
            break
        x, y, yaw = unicycle_step(x, y, yaw, st.command.linear, st.command.angular)
    assert st.status == NavStatus.arrived and math.hypot(x - goal[0], y - goal[1]) <= 0.25
    big = layers.covering([start], margin=1.0)
    assert big.grid.contains_world(np.array(start)) and big.unknown[big.grid.world_to_cell(np.array(start))]
    assert big.occupied.sum() == occ.sum() and layers.covering([(1.0, 1.0)]) is layers


def _drive_with_hidden_obstacle(nav_cfg: NavigationConfig):
    """A wall with two doorways; the map shows both open, but the near one is blocked by something
    the map missed. The robot's centre may not come within 0.17 m of a real obstacle."""
    grid = Grid2D((0.0, 0.0), 0.05, (80, 100))  # 4 m x 5 m
    occ = np.zeros(grid.shape, bool)
    occ[:, 0] = occ[:, -1] = occ[0, :] = occ[-1, :] = True
    occ[:, 50] = True  # the wall at x = 2.5 m
    occ[30:45, 50] = False  # doorway A, y 1.5..2.25 (the near one)
    occ[62:77, 50] = False  # doorway B, y 3.1..3.85
    real = occ.copy()
    real[34:41, 48:53] = True  # what blocks doorway A in reality
    state = np.where(occ, OCCUPIED, FREE).astype(np.uint8)
    layers = OccupancyLayers(grid, 0.0, state, occ, ~occ, dilate_disk(occ, 0.22, grid.cell_size), 1)
    clear = ~dilate_disk(real, 0.17, grid.cell_size)
    nav = Navigator(navigation=nav_cfg)
    goal = (4.0, 1.8)
    nav.set_goal(goal, goal_is_object=False)
    x, y, yaw, collided = 1.0, 1.8, 0.0, False
    for _ in range(nav_cfg.max_steps + 1):
        st = nav.step(x, y, yaw, layers, collided=collided)
        if st.status != NavStatus.driving:
            break
        nx, ny, nyaw = unicycle_step(x, y, yaw, st.command.linear, st.command.angular)
        r, c = grid.world_to_cell(np.array([nx, ny]))
        collided = not clear[r, c]
        x, y, yaw = (x, y, nyaw) if collided else (nx, ny, nyaw)
    return st, (x, y), goal


def test_collisions_mark_what_the_map_missed_and_the_robot_goes_around():
    st, (x, y), goal = _drive_with_hidden_obstacle(NavigationConfig(max_steps=150))
    assert st.status == NavStatus.arrived and math.hypot(x - goal[0], y - goal[1]) <= 0.25
    # without remembering the bumps it pushes into the blocked doorway until the budget is spent
    st, (x, y), _ = _drive_with_hidden_obstacle(NavigationConfig(max_steps=150, bump_radius=0.0))
    assert st.status == NavStatus.failed and "budget" in st.reason and x < 2.6


def test_object_goal_deep_in_a_large_object_is_driven_to_as_near_as_possible():
    grid = Grid2D((0.0, 0.0), 0.05, (100, 120))  # 5 m x 6 m
    occ = np.zeros(grid.shape, bool)
    occ[:, 0] = occ[:, -1] = occ[0, :] = occ[-1, :] = True
    occ[20:80, 60:110] = True  # a 2.5 m x 3 m bed; its centre is 1.25 m from its nearest side
    state = np.where(occ, OCCUPIED, FREE).astype(np.uint8)
    layers = OccupancyLayers(grid, 0.0, state, occ, ~occ, dilate_disk(occ, 0.22, grid.cell_size), 1)
    target = (4.25, 2.5, 0.5)
    strict = Navigator(navigation=NavigationConfig(max_failed_replans=1, fallback_radius=0.0))
    strict.set_goal(target)
    assert strict.step(1.0, 2.5, 0.0, layers).status == NavStatus.failed
    nav = Navigator()
    nav.set_goal(target)
    x, y, yaw = 1.0, 2.5, 0.0
    for k in range(200):
        st = nav.step(x, y, yaw, layers)
        if k == 0:
            assert st.plan.info.get("relaxed") is True
        if st.status != NavStatus.driving:
            break
        x, y, yaw = unicycle_step(x, y, yaw, st.command.linear, st.command.angular)
    assert st.status == NavStatus.arrived
    # the nearest traversable cells are 1.25 + 0.22 (inflation) + a cell from the centre; the candidates
    # reach 0.3 m beyond the nearest, and the robot stops within 0.15 m of its path end
    assert 1.45 < math.hypot(x - target[0], y - target[1]) < 1.25 + 0.27 + 0.3 + 0.15
