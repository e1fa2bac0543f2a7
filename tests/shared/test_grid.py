"""Tests of shared/grid.py: grid conventions, Fast Marching distances, path extraction."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import ndimage

from shared.grid import (
    GoalNotFreeError,
    Grid2D,
    GridError,
    StartNotFreeError,
    UnreachableError,
    dilate_disk,
    extract_path,
    geodesic_distance,
    path_is_free,
    path_length,
    segment_is_free,
    traverse_cells,
)

# ---------------------------------------------------------------------------------------------
# Grid2D
# ---------------------------------------------------------------------------------------------


def test_grid_conventions_x_is_col_y_is_row():
    g = Grid2D(origin=(-1.0, 2.0), cell_size=0.5, shape=(4, 6))
    r, c = g.world_to_cell(np.array([[-1.0, 2.0], [0.24, 2.26], [1.99, 3.99]]))
    assert r.tolist() == [0, 0, 3]
    assert c.tolist() == [0, 2, 5]
    # cell centre of (row 1, col 3): x = -1 + 3.5*0.5, y = 2 + 1.5*0.5
    assert np.allclose(g.cell_to_world(1, 3), [0.75, 2.75])
    assert g.extent() == (-1.0, 2.0, 2.0, 4.0)
    assert g.size_m == (3.0, 2.0)
    assert not g.contains_world(np.array([2.01, 3.0]))
    assert g.contains_world(np.array([1.99, 3.99]))


def test_grid_continuous_round_trip_and_lookup():
    g = Grid2D((0.3, -0.7), 0.05, (50, 80))
    rng = np.random.default_rng(0)
    xy = rng.uniform([0.3, -0.7], [0.3 + 4.0, -0.7 + 2.5], size=(100, 2))
    rc = g.world_to_continuous(xy)
    assert np.allclose(g.continuous_to_world(rc), xy)
    r, c = g.world_to_cell(xy)
    assert np.array_equal(np.floor(rc[:, 0] + 0.5).astype(int), r)
    assert np.array_equal(np.floor(rc[:, 1] + 0.5).astype(int), c)
    field = np.arange(50 * 80, dtype=float).reshape(50, 80)
    vals = g.lookup(field, np.vstack([xy, [[100.0, 100.0]]]))
    assert np.array_equal(vals[:-1], field[r, c]) and np.isnan(vals[-1])
    assert Grid2D.from_dict(g.to_dict()) == g


def test_grid_from_bounds_covers_and_snaps():
    g = Grid2D.from_bounds(-1.02, 0.31, 2.0, 1.0, 0.1, pad=0.2)
    assert g.origin[0] <= -1.22 + 1e-9 and g.origin[1] <= 0.11 + 1e-9
    assert np.isclose(g.origin[0] / 0.1, round(g.origin[0] / 0.1))
    assert g.contains_world(np.array([2.2, 1.2]))
    with pytest.raises(GridError):
        Grid2D.from_bounds(1.0, 0.0, 0.0, 1.0, 0.1)


def test_grid_rejects_bad_input():
    with pytest.raises(GridError):
        Grid2D((0.0, 0.0), 0.0, (3, 3))
    with pytest.raises(GridError):
        Grid2D((0.0, 0.0), 0.1, (0, 3))
    with pytest.raises(GridError):
        Grid2D((float("nan"), 0.0), 0.1, (3, 3))
    g = Grid2D((0.0, 0.0), 0.1, (3, 3))
    with pytest.raises(GridError):
        g.lookup(np.zeros((2, 2)), np.zeros((1, 2)))


def test_disk_mask_and_dilate():
    g = Grid2D((0.0, 0.0), 0.1, (21, 21))
    m = g.disk_mask((1.05, 1.05), 0.3)
    assert m[10, 10] and m[10, 13] and not m[10, 14] and not m[13, 13]
    obst = np.zeros((21, 21), bool)
    obst[10, 10] = True
    assert np.array_equal(dilate_disk(obst, 0.3, 0.1), m)
    assert not dilate_disk(np.zeros((3, 3), bool), 1.0, 0.1).any()


# ---------------------------------------------------------------------------------------------
# Fast Marching distance: known optima
# ---------------------------------------------------------------------------------------------


def test_open_field_distance_is_euclidean_within_a_cell():
    H, W, cs = 81, 121, 0.1
    free = np.ones((H, W), bool)
    goal = np.zeros((H, W), bool)
    goal[40, 30] = True
    D = geodesic_distance(free, goal, cs)
    rr, cc = np.mgrid[:H, :W]
    exact = np.hypot(rr - 40, cc - 30) * cs
    assert D[40, 30] == 0.0
    assert np.abs(D - exact).max() < cs
    far = exact > 3.0
    assert np.abs(D[far] - exact[far]).max() / exact[far].min() < 0.02


def _taut(*pts):
    pts = [np.asarray(p, float) for p in pts]
    return sum(float(np.linalg.norm(b - a)) for a, b in zip(pts[:-1], pts[1:]))


def test_distance_around_a_wall_matches_known_optimum():
    # wall: col 50, rows 0..69, i.e. the square region rows [-0.5, 69.5] x cols [49.5, 50.5]
    H, W, cs = 100, 100, 0.05
    free = np.ones((H, W), bool)
    free[:70, 50] = False
    goal = np.zeros((H, W), bool)
    goal[20, 80] = True
    D = geodesic_distance(free, goal, cs)
    start = (20.0, 20.0)
    # the shortest free curve between the cell centres wraps the wall's two end corners
    opt = _taut(start, (69.5, 49.5), (69.5, 50.5), (20, 80)) * cs
    assert abs(D[20, 20] - opt) < 2 * cs  # FMM diffraction at a corner costs ~1.5 cells
    taut = extract_path(D, start, simplify_tol_cells=math.inf)
    assert path_is_free(free, taut)
    assert np.array_equal(taut[-1], [20.0, 80.0])
    assert opt - 1e-9 <= path_length(taut, cs) < opt + cs
    path = extract_path(D, start)
    assert path_is_free(free, path)
    assert path_length(path, cs) < opt + 2 * cs


def test_u_shaped_corridor_known_optimum():
    # a room with a block in the middle that leaves a U-shaped corridor: down, across, up
    H = W = 60
    cs = 0.1
    free = np.zeros((H, W), bool)
    free[5:55, 5:55] = True
    free[15:55, 25:35] = False  # the block: rows [14.5, 54.5] x cols [24.5, 34.5]
    goal = np.zeros((H, W), bool)
    goal[50, 45] = True
    D = geodesic_distance(free, goal, cs)
    start = (50.0, 15.0)
    opt = _taut(start, (14.5, 24.5), (14.5, 34.5), (50, 45)) * cs
    assert abs(D[50, 15] - opt) < 2 * cs
    taut = extract_path(D, start, simplify_tol_cells=math.inf)
    assert path_is_free(free, taut)
    assert opt - 1e-9 <= path_length(taut, cs) < opt + cs
    path = extract_path(D, start)
    assert path_is_free(free, path)
    assert path_length(path, cs) < opt + 2 * cs
    assert path[:, 0].min() < 15.0  # it went round the block, not through it


def test_travel_time_uniform_speed_scales_distance():
    H, W, cs = 40, 40, 0.1
    free = np.ones((H, W), bool)
    free[10:30, 20] = False
    goal = np.zeros((H, W), bool)
    goal[5, 35] = True
    D = geodesic_distance(free, goal, cs)
    T = geodesic_distance(free, goal, cs, speed=np.full((H, W), 0.5))
    f = np.isfinite(D)
    assert np.array_equal(f, np.isfinite(T))
    assert np.allclose(T[f], D[f] / 0.5, rtol=1e-6, atol=1e-9)


def test_slow_band_pushes_the_path_away():
    # a slow strip along the straight line makes the fast route longer but quicker
    H, W, cs = 41, 61, 0.1
    free = np.ones((H, W), bool)
    goal = np.zeros((H, W), bool)
    goal[20, 55] = True
    speed = np.ones((H, W))
    speed[14:27, 10:50] = 0.05
    T = geodesic_distance(free, goal, cs, speed=speed)
    path = extract_path(T, (20.0, 5.0))
    inside = (np.abs(path[:, 0] - 20) < 6) & (path[:, 1] > 12) & (path[:, 1] < 48)
    assert not inside.any()


def test_unreachable_goal_is_inf_and_answered_as_such():
    H = W = 30
    free = np.ones((H, W), bool)
    free[10:20, 10] = free[10:20, 19] = False
    free[10, 10:20] = free[19, 10:20] = False  # closed box around (11..18, 11..18)
    goal = np.zeros((H, W), bool)
    goal[15, 15] = True
    D = geodesic_distance(free, goal, 0.1)
    assert np.isinf(D[2, 2]) and np.isfinite(D[12, 12]) and np.isinf(D[10, 10])
    with pytest.raises(UnreachableError):
        extract_path(D, (2.0, 2.0))
    with pytest.raises(StartNotFreeError):
        extract_path(D, (-5.0, 2.0))
    blocked = goal & False
    blocked[10, 10] = True
    with pytest.raises(GoalNotFreeError):
        geodesic_distance(free, blocked, 0.1)
    # a goal cell with no free neighbour: only itself is reachable
    walled = np.ones((5, 5), bool)
    walled[1:4, 1:4] = False
    walled[2, 2] = True
    lone = np.zeros((5, 5), bool)
    lone[2, 2] = True
    D = geodesic_distance(walled, lone, 0.1)
    assert D[2, 2] == 0.0 and np.isinf(np.delete(D.ravel(), 12)).all()


def test_distance_rejects_bad_input():
    free = np.ones((5, 5), bool)
    goal = np.zeros((5, 5), bool)
    goal[2, 2] = True
    with pytest.raises(GridError):
        geodesic_distance(free.astype(int), goal, 0.1)
    with pytest.raises(GridError):
        geodesic_distance(free, goal[:4], 0.1)
    with pytest.raises(GridError):
        geodesic_distance(free, goal, -1.0)
    with pytest.raises(GridError):
        extract_path(np.full((5, 5), np.nan), (1, 1))


def test_narrow_band_limits_the_march():
    free = np.ones((50, 50), bool)
    goal = np.zeros((50, 50), bool)
    goal[25, 25] = True
    D = geodesic_distance(free, goal, 0.1, narrow_m=1.0)
    assert np.isfinite(D[25, 30]) and np.isinf(D[0, 0])


# ---------------------------------------------------------------------------------------------
# Cell traversal
# ---------------------------------------------------------------------------------------------


def test_traverse_cells_exact_and_corners():
    assert traverse_cells(0.0, 0.0, 0.0, 3.0, (5, 5)) == [(0, 0), (0, 1), (0, 2), (0, 3)]
    # exactly through the corner between (0,0),(0,1),(1,0),(1,1): side cells count
    cells = traverse_cells(0.0, 0.0, 1.0, 1.0, (5, 5))
    assert set(cells) == {(0, 0), (1, 0), (0, 1), (1, 1)}
    free = np.ones((3, 3), bool)
    free[1, 0] = False
    assert not segment_is_free(free, (0.0, 0.0), (1.0, 1.0))
    assert segment_is_free(free, (0.0, 0.0), (0.0, 2.0))
    assert not segment_is_free(free, (0.0, 0.0), (0.0, 3.0))  # leaves the grid


def _dense_segment_cells(p0, p1, n=400):
    t = np.linspace(0.0, 1.0, n)[:, None]
    q = p0[None] * (1 - t) + p1[None] * t
    return np.floor(q + 0.5).astype(int)


# ---------------------------------------------------------------------------------------------
# Property test: random maps; paths never cross obstacles, reachability is consistent
# ---------------------------------------------------------------------------------------------


@st.composite
def random_map(draw):
    H = draw(st.integers(12, 40))
    W = draw(st.integers(12, 40))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    free = np.ones((H, W), bool)
    for _ in range(int(rng.integers(0, 12))):
        r0, c0 = rng.integers(0, H), rng.integers(0, W)
        h, w = rng.integers(1, max(2, H // 2)), rng.integers(1, max(2, W // 2))
        free[r0 : r0 + h, c0 : c0 + w] = False
    free &= rng.random((H, W)) > draw(st.sampled_from([0.0, 0.05, 0.2]))
    cells = np.argwhere(free)
    if len(cells) < 2:
        free[0, 0] = free[H - 1, W - 1] = True
        cells = np.argwhere(free)
    g = cells[int(rng.integers(len(cells)))]
    s = cells[int(rng.integers(len(cells)))]
    jitter = rng.uniform(-0.49, 0.49, size=2)
    return free, tuple(g), (s[0] + jitter[0], s[1] + jitter[1])


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(random_map())
def test_property_paths_never_cross_obstacles(m):
    free, g, start = m
    cs = 0.05
    goal = np.zeros_like(free)
    goal[g] = True
    D = geodesic_distance(free, goal, cs)
    # finite exactly on the 4-connected free component of the goal
    lab, _ = ndimage.label(free, structure=[[0, 1, 0], [1, 1, 1], [0, 1, 0]])
    assert np.array_equal(np.isfinite(D), lab == lab[g])
    si, sj = int(math.floor(start[0] + 0.5)), int(math.floor(start[1] + 0.5))
    if not np.isfinite(D[si, sj]):
        with pytest.raises(UnreachableError):
            extract_path(D, start)
        return
    for simplify, tol in ((False, 0.25), (True, 0.25), (True, math.inf)):
        path = extract_path(D, start, simplify=simplify, simplify_tol_cells=tol)
        assert np.allclose(path[0], start)
        assert tuple(path[-1].astype(int)) == g
        assert path_is_free(free, path)
        for a, b in zip(path[:-1], path[1:]):  # independent dense check
            cells = _dense_segment_cells(a, b)
            assert (cells >= 0).all() and (cells[:, 0] < free.shape[0]).all() and (cells[:, 1] < free.shape[1]).all()
            assert free[cells[:, 0], cells[:, 1]].all()
        # no worse than the field's own estimate (plus the start's sub-cell offset)
        assert path_length(path, cs) <= 1.1 * D[si, sj] + 2 * cs
