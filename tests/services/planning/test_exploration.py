"""Frontier exploration: frontiers on a hand-made map, coverage of small homes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.planning.config import ExplorationConfig, OccupancyConfig
from services.planning.controller import unicycle_step
from services.planning.exploration import Explorer, coverage, find_frontiers, frontier_mask
from services.planning.occupancy import FREE, OCCUPIED, UNKNOWN, OccupancyLayers
from shared.geometry import camera_pose_from_base, intrinsics_from_hfov
from shared.grid import Grid2D, dilate_disk


def _layers(state: np.ndarray, grid: Grid2D) -> OccupancyLayers:
    occ = state == OCCUPIED
    return OccupancyLayers(grid, 0.0, state, occ, state == FREE, dilate_disk(occ, 0.22, grid.cell_size), 1)


def test_frontiers_cluster_and_rank_by_gain_and_distance():
    grid = Grid2D((0.0, 0.0), 0.05, (60, 120))
    state = np.full(grid.shape, UNKNOWN, np.uint8)
    state[10:50, 10:60] = FREE  # the known room, left half
    state[9, 10:60] = state[50, 10:60] = state[10:50, 9] = OCCUPIED
    state[10:50, 60] = OCCUPIED
    state[25:35, 60] = FREE  # a 0.5 m opening east: a big unknown beyond
    state[10:50, 61:] = UNKNOWN
    state[40:50, 61:64] = UNKNOWN
    L = _layers(state, grid)
    fm = frontier_mask(L)
    assert fm[25:35, 60].all() and not fm[15:20, 20:30].any()
    fr, field_, trav = find_frontiers(L, (1.0, 1.5), ExplorationConfig(blind_radius=0.0), OccupancyConfig())
    assert len(fr) >= 1
    best = fr[0]
    assert abs(best.centroid_xy[0] - 3.025) < 0.1 and 1.2 < best.centroid_xy[1] < 1.8
    assert best.gain_m2 > 1.0 and np.isfinite(best.cost_m)
    assert trav[best.goal_rc]


def _two_rooms(box_scene_factory):
    boxes = [((-0.05, -2.0, 0.0), (0.05, 0.5, 2.5)), ((-0.05, 1.5, 0.0), (0.05, 2.0, 2.5)),  # wall with a door
             ((1.5, -1.0, 0.0), (2.0, -0.4, 0.7)), ((-2.0, 0.8, 0.0), (-1.4, 1.6, 0.5))]
    scene = box_scene_factory(room=(-3.0, -2.0, 3.0, 2.0), boxes=boxes)
    grid = Grid2D.from_bounds(-3.0, -2.0, 3.0, 2.0, 0.05)
    X, Y = grid.cell_centres()
    occ = ~((X > -3) & (X < 3) & (Y > -2) & (Y < 2))
    for lo, hi in boxes:
        occ |= (X > lo[0]) & (X < hi[0]) & (Y > lo[1]) & (Y < hi[1])
    return scene, grid, ~dilate_disk(occ, 0.17, 0.05)


def test_exploration_covers_a_small_home(box_scene_factory):
    scene, gt_grid, gt_free = _two_rooms(box_scene_factory)
    K = intrinsics_from_hfov(160, 120, 79.0)
    ex = Explorer()
    x, y, yaw, pitch = -2.0, -1.0, 0.0, 0.0
    for _ in range(1500):
        T = camera_pose_from_base(x, y, yaw, 1.31, pitch)
        st = ex.step(x, y, yaw, pitch, scene.render_depth(K, 160, 120, T, max_depth=5.0), K, T)
        if not st.running:
            break
        c = st.command
        assert abs(c.linear) <= 0.35 + 1e-9 and abs(c.angular) <= math.radians(60) + 1e-9
        pitch += c.pitch
        nx, ny, yaw = unicycle_step(x, y, yaw, c.linear, c.angular)
        r, cc = gt_grid.world_to_cell(np.array([nx, ny]))
        if gt_grid.contains(r, cc) and gt_free[r, cc]:  # the fake robot does not enter obstacles
            x, y = nx, ny
    assert ex.done_reason == "explored"
    cov = coverage(ex.map.layers(), gt_grid, gt_free)
    assert cov["fraction"] >= 0.9, cov
    assert ex.image((x, y, yaw)).shape[2] == 3


def test_budget_stops_exploration():
    ex = Explorer(exploration=ExplorationConfig(budget_steps=3))
    K = intrinsics_from_hfov(32, 24, 79.0)
    depth = np.full((24, 32), 2.0, np.float32)
    T = camera_pose_from_base(0, 0, 0, 1.31, -0.4)
    reasons = [ex.step(0.0, 0.0, 0.0, -0.4, depth, K, T).done_reason for _ in range(5)]
    assert reasons[-1] == "budget" and not ex.running
    with pytest.raises(ValueError):
        ex.step(0.0, 0.0, 0.0, 0.0, depth)


def test_a_blacklisted_goal_at_a_doorway_keeps_the_frontier_beyond_it():
    """Regression (home 101 of the evaluation: exploration ended "explored" after 30 steps at 22 %
    coverage): the robot reached the goal cell at a doorway of a frontier seen through the door and
    blacklisted it; the whole frontier cluster was dropped with it, though its other goal cells lie
    farther through the door. Only the goals near the blacklisted place may go."""
    grid = Grid2D((0.0, 0.0), 0.05, (80, 160))  # 4 m x 8 m
    state = np.full(grid.shape, UNKNOWN, np.uint8)
    state[5:75, 5:75] = FREE  # the room the robot is in (x 0.25..3.75)
    state[4, 5:75] = state[75, 5:75] = state[4:76, 4] = OCCUPIED
    state[4:76, 75] = OCCUPIED
    state[30:50, 75] = FREE  # a 1 m doorway east at x = 3.75..3.8
    state[20:60, 76:120] = FREE  # what was seen through it: a wedge of the next room, its edges unknown
    L = _layers(state, grid)
    cfg = ExplorationConfig(blind_radius=0.0)
    fr, _, _ = find_frontiers(L, (1.0, 2.0), cfg, OccupancyConfig())
    beyond = [f for f in fr if f.centroid_xy[0] > 3.8]
    assert beyond
    door_goal = beyond[0].goal_xy.copy()
    fr2, _, _ = find_frontiers(L, (1.0, 2.0), cfg, OccupancyConfig(), blacklist=[door_goal])
    beyond2 = [f for f in fr2 if f.centroid_xy[0] > 3.8]
    assert beyond2, "the frontier beyond the door was dropped with its blacklisted goal"
    assert beyond2[0].size == beyond[0].size  # the same cluster, another goal cell
    assert np.linalg.norm(beyond2[0].goal_xy - door_goal) >= cfg.blacklist_radius


def _turns_in_place(box_scene_factory, look_around_m, steps: int = 20) -> list[int]:
    """(length, camera level all along) of the runs of pure full-rate turns after the initial one, in
    the first ``steps`` steps of exploring the two-room scene."""
    scene, gt_grid, gt_free = _two_rooms(box_scene_factory)
    K = intrinsics_from_hfov(64, 48, 79.0)
    ex = Explorer(exploration=ExplorationConfig(look_around_m=look_around_m))
    x, y, yaw, pitch = -2.0, -1.0, 0.0, 0.0
    kinds, pitches = [], []
    for _ in range(steps):
        T = camera_pose_from_base(x, y, yaw, 1.31, pitch)
        st = ex.step(x, y, yaw, pitch, scene.render_depth(K, 64, 48, T, max_depth=5.0), K, T)
        if not st.running:
            break
        c = st.command
        pitch += c.pitch
        kinds.append("turn" if c.linear == 0 and abs(c.angular - math.radians(60)) < 1e-9 else "drive")
        pitches.append(pitch)
        nx, ny, yaw = unicycle_step(x, y, yaw, c.linear, c.angular)
        r, cc = gt_grid.world_to_cell(np.array([nx, ny]))
        if gt_grid.contains(r, cc) and gt_free[r, cc]:
            x, y = nx, ny
    runs, n = [], 0
    for k, p in zip(kinds[6:] + ["drive"], pitches[6:] + [None]):  # after the initial full turn (6 x 60 deg)
        if k == "turn":
            n += 1
            level = level and abs(p) < 1e-9 if n > 1 else abs(p) < 1e-9
        elif n:
            runs.append((n, level))
            n = 0
    return runs


def test_look_around_turns_a_full_circle_after_the_set_distance(box_scene_factory):
    """A narrow camera sees the objects beside its path only from few keyframes: with look_around_m the
    explorer turns a full circle (6 x 60 deg) again after that distance, camera level, as a survey does."""
    assert (6, True) in _turns_in_place(box_scene_factory, 0.6)  # level while it turns (look_around_pitch 0)
    assert not [r for r in _turns_in_place(box_scene_factory, None) if r[0] == 6]
