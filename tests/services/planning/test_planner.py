"""Planner: known optima, obstacles never crossed, unreachable answered as such, object goals."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.planning.config import PlannerConfig
from services.planning.planner import PlanningFailure, line_of_sight, plan
from shared.grid import Grid2D, dilate_disk, path_is_free

CS = 0.05
R_INF = 0.22


def _layers(occ: np.ndarray, grid: Grid2D):
    inflated = dilate_disk(occ, R_INF, grid.cell_size)
    return occ, ~inflated


def _room(w_m=4.0, h_m=3.0):
    grid = Grid2D((0.0, 0.0), CS, (int(h_m / CS), int(w_m / CS)))
    occ = np.zeros(grid.shape, bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    return grid, occ


def _free_in_world(trav: np.ndarray, grid: Grid2D, xy: np.ndarray) -> bool:
    rc = grid.world_to_continuous(xy)
    return path_is_free(trav, rc)


def test_straight_corridor_matches_optimum_within_a_cell():
    grid, occ = _room(6.0, 1.5)
    occ, trav = _layers(occ, grid)
    p = plan(grid, occ, trav, (0.6, 0.75), (5.4, 0.75), goal_is_object=False)
    assert abs(p.length_m - 4.8) < CS
    assert np.allclose(p.waypoints[0], [0.6, 0.75]) and np.allclose(p.waypoints[-1], [5.4, 0.75])
    assert _free_in_world(trav, grid, p.waypoints)


def test_path_around_a_wall_matches_known_optimum():
    # a wall from the bottom to y = 2 m at x = 2 m; inflated, its end becomes a disc of radius
    # R_INF around (2, 2): the optimum wraps that disc
    grid, occ = _room(4.0, 3.0)
    c = int(2.0 / CS)
    occ[: int(2.0 / CS), c] = True
    occ, trav = _layers(occ, grid)
    a, b = np.array([1.0, 0.8]), np.array([3.0, 0.8])
    p = plan(grid, occ, trav, a, b, goal_is_object=False, config=PlannerConfig(travel_time=False))
    # optimum: tangent lines from a and b to the disc around the wall end (+ arc), which lies
    # R_INF + half the wall's cell beyond the wall's top cell centre
    centre = grid.cell_to_world(int(2.0 / CS) - 1, c)
    rad = R_INF + 0.5 * CS
    d = np.linalg.norm(centre - a)
    tangent = math.sqrt(d * d - rad * rad)
    ang_a = math.atan2(a[1] - centre[1], a[0] - centre[0])
    ang_b = math.atan2(b[1] - centre[1], b[0] - centre[0])
    turn = (2 * math.pi - abs(ang_b - ang_a)) - 2 * math.acos(rad / d)  # over the top of the disc
    opt = 2 * tangent + rad * turn
    assert opt - CS <= p.length_m <= opt + 2 * CS
    assert _free_in_world(trav, grid, p.waypoints)
    # the travel-time planner keeps its distance from the wall but stays within 10 % of the optimum
    q = plan(grid, occ, trav, a, b, goal_is_object=False)
    assert _free_in_world(trav, grid, q.waypoints)
    assert p.length_m <= q.length_m <= 1.1 * opt


def test_unreachable_goal_is_answered_as_such():
    grid, occ = _room(4.0, 3.0)
    occ[:, int(2.0 / CS)] = True  # a wall without a door
    occ, trav = _layers(occ, grid)
    with pytest.raises(PlanningFailure) as e:
        plan(grid, occ, trav, (1.0, 1.5), (3.0, 1.5), goal_is_object=False)
    assert e.value.code == "unreachable" and "not connected" in e.value.reason
    with pytest.raises(PlanningFailure) as e:
        plan(grid, occ, trav, (1.0, 1.5), (3.0, 1.5, 0.4), goal_is_object=True)
    assert e.value.code == "unreachable"


@pytest.mark.parametrize(
    "start, goal, obj, code",
    [
        ((-1.0, 1.0), (1.0, 1.0), False, "start_outside_map"),
        ((1.0, 1.0), (9.0, 1.0), False, "goal_outside_map"),
        ((0.0, 0.02), (1.0, 1.0), False, "start_in_obstacle"),
        ((1.0, 1.0), (0.03, 1.5), False, "goal_in_obstacle"),
        ((1.0, 1.0), (float("nan"), 1.0), False, "bad_request"),
        ((1.0, 1.0), (20.0, 20.0, 0.5), True, "no_viewpoint"),
    ],
)
def test_failures_have_codes(start, goal, obj, code):
    grid, occ = _room(4.0, 3.0)
    occ, trav = _layers(occ, grid)
    with pytest.raises(PlanningFailure) as e:
        plan(grid, occ, trav, start, goal, goal_is_object=obj, config=PlannerConfig(goal_snap_radius=0.1))
    assert e.value.code == code


def test_goal_in_unknown_space_is_named():
    grid, occ = _room(4.0, 3.0)
    occ, trav = _layers(occ, grid)
    unknown = np.zeros(grid.shape, bool)
    unknown[:, int(3.0 / CS):] = True
    trav &= ~unknown
    with pytest.raises(PlanningFailure) as e:
        plan(grid, occ, trav, (1.0, 1.5), (3.5, 1.5), goal_is_object=False, unknown=unknown,
             config=PlannerConfig(goal_snap_radius=0.1))
    assert e.value.code == "goal_unknown"


def test_object_goal_plans_to_nearest_visible_cell_and_faces_it():
    grid, occ = _room(6.0, 4.0)
    # an object (box) at (4.5, 2.0)
    occ[int(1.8 / CS) : int(2.2 / CS), int(4.3 / CS) : int(4.7 / CS)] = True
    occ, trav = _layers(occ, grid)
    target = np.array([4.5, 2.0, 0.5])
    p = plan(grid, occ, trav, (1.0, 2.0), target, goal_is_object=True)
    end = p.waypoints[-1]
    assert p.sees_target
    assert np.linalg.norm(end - target[:2]) <= 1.0 + 1e-9
    # reached from the start's side, as near the start as the radius allows
    assert end[0] < 4.5 and abs(end[0] - 3.5) < 2 * CS
    yaw_to = math.atan2(target[1] - end[1], target[0] - end[0])
    assert abs(math.remainder(p.final_yaw - yaw_to, 2 * math.pi)) < 0.1
    assert _free_in_world(trav, grid, p.waypoints)


def test_object_goal_needs_line_of_sight():
    # the target stands against a thin wall; the cells right behind the wall are nearer to the
    # start but cannot see it, so the planner must come round to the target's side
    grid, occ = _room(6.0, 4.0)
    wall_c = int(3.0 / CS)
    occ[: int(3.0 / CS), wall_c] = True  # wall x = 3 m from y = 0 to 3 m, open above
    occ[int(1.3 / CS) : int(1.7 / CS), wall_c + 1 : wall_c + 1 + int(0.3 / CS)] = True  # object east of it
    occ, trav = _layers(occ, grid)
    target = np.array([3.2, 1.5, 0.4])
    # on the 2-D grid the object merges with the wall: only its extent tells them apart
    p = plan(grid, occ, trav, (1.0, 1.5), target, goal_is_object=True, target_extent=(0.3, 0.4, 0.8))
    end = p.waypoints[-1]
    assert p.sees_target and end[0] > 3.0  # on the object's side of the wall
    gap = np.maximum(np.abs(end - target[:2]) - np.array([0.15, 0.2]), 0.0)
    assert np.linalg.norm(gap) <= 1.0 + 1e-9  # within the success radius of the object's box
    assert _free_in_world(trav, grid, p.waypoints)
    # line_of_sight itself: from behind the wall no, from the open side yes
    obj = np.zeros_like(occ)
    obj[int(1.3 / CS) : int(1.7 / CS), wall_c + 1 : wall_c + 1 + int(0.3 / CS)] = True
    behind = np.array([grid.world_to_cell(np.array([2.5, 1.5]))]).reshape(1, 2)
    front = np.array([grid.world_to_cell(np.array([4.0, 1.5]))]).reshape(1, 2)
    t_rc = grid.world_to_continuous(target[:2])
    assert not line_of_sight(occ, obj, behind, t_rc)[0]
    assert line_of_sight(occ, obj, front, t_rc)[0]


def test_start_in_inflated_zone_can_leave():
    grid, occ = _room(4.0, 3.0)
    occ, trav = _layers(occ, grid)
    p = plan(grid, occ, trav, (0.15, 1.5), (2.0, 1.5), goal_is_object=False)  # 15 cm from the wall
    assert p.length_m > 1.5


@st.composite
def random_room(draw):
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    grid, occ = _room(3.0, 2.5)
    for _ in range(int(rng.integers(0, 6))):
        x0, y0 = rng.uniform(0, 3.0), rng.uniform(0, 2.5)
        w, h = rng.uniform(0.05, 1.2), rng.uniform(0.05, 1.2)
        r0, c0 = int(y0 / CS), int(x0 / CS)
        occ[r0 : r0 + max(1, int(h / CS)), c0 : c0 + max(1, int(w / CS))] = True
    occ, trav = _layers(occ, grid)
    cells = np.argwhere(trav)
    if len(cells) < 2:
        return None
    a = grid.cell_to_world(*cells[rng.integers(len(cells))]) + rng.uniform(-0.02, 0.02, 2)
    b = grid.cell_to_world(*cells[rng.integers(len(cells))])
    obj = bool(rng.integers(2))
    return grid, occ, trav, a, np.r_[b, 0.5], obj


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(random_room())
def test_property_paths_never_enter_inflated_cells(case):
    if case is None:
        return
    grid, occ, trav, a, b, obj = case
    try:
        p = plan(grid, occ, trav, a, b, goal_is_object=obj)
    except PlanningFailure as e:
        assert e.code in ("unreachable", "no_viewpoint", "start_in_obstacle")
        return
    # the robot's footprint at the start may lie in the inflated zone; everything after it may not
    start_zone = grid.disk_mask(a, 0.17) & ~occ
    assert _free_in_world(trav | start_zone, grid, p.waypoints)
    rc = grid.world_to_continuous(p.waypoints)
    r, c = np.floor(rc + 0.5).astype(int).T
    assert not occ[r, c].any()
    inside_zone = start_zone[r, c]
    first_out = np.argmax(~inside_zone) if (~inside_zone).any() else len(r)
    assert trav[r[first_out:], c[first_out:]].all()
    if obj:
        assert np.linalg.norm(p.waypoints[-1] - b[:2]) <= 1.0 + 1e-9


def test_large_object_goal_counts_from_its_box_not_its_centre():
    """A couch 2.4 m x 1.6 m in a corner with a table in front: no free cell lies within 1 m of its
    centre, but its side is reachable; with its extent known the robot goes there."""
    grid, occ = _room(6.0, 5.0)
    couch = (slice(int(0.05 / CS), int(1.65 / CS)), slice(int(0.05 / CS), int(2.45 / CS)))  # y 0..1.6, x 0..2.4
    occ[couch] = True
    occ[int(1.65 / CS) : int(2.3 / CS), int(0.5 / CS) : int(2.0 / CS)] = True  # the table in front
    occ, trav = _layers(occ, grid)
    target = np.array([1.25, 0.85, 0.4])
    with pytest.raises(PlanningFailure) as e:
        plan(grid, occ, trav, (4.5, 3.5), target, goal_is_object=True)
    assert e.value.code == "no_viewpoint"
    p = plan(grid, occ, trav, (4.5, 3.5), target, goal_is_object=True, target_extent=(2.4, 1.6, 0.8))
    end = p.waypoints[-1]
    gap = np.maximum(np.abs(end - target[:2]) - np.array([1.2, 0.8]), 0.0)
    assert np.linalg.norm(gap) <= 1.0 + 1e-9 and np.linalg.norm(end - target[:2]) > 1.0
    assert _free_in_world(trav, grid, p.waypoints)
    # without goal_from_extent the centre rule holds again
    with pytest.raises(PlanningFailure):
        plan(grid, occ, trav, (4.5, 3.5), target, goal_is_object=True, target_extent=(2.4, 1.6, 0.8),
             config=PlannerConfig(goal_from_extent=False))
