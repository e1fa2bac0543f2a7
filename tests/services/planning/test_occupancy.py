"""Occupancy from Gaussians and from depth frames: a known box scene, floor estimation, unknown space."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.planning.config import OccupancyConfig
from services.planning.occupancy import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    OccupancyError,
    OccupancyMap,
)
from shared.geometry import camera_pose_from_base, intrinsics_from_hfov, make_se3

FLOOR = 0.12
BOX = (np.array([0.52, -0.31, FLOOR]), np.array([1.03, 0.33, FLOOR + 0.6]))


def _box_surface(lo, hi, n, rng, sigma=0.012):
    """Gaussians on the faces of a box (no bottom), flat along each face's normal."""
    if n == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    pts, scl = [], []
    size = hi - lo
    faces = [(0, lo[0]), (0, hi[0]), (1, lo[1]), (1, hi[1]), (2, hi[2])]
    for _ in range(n):
        ax, val = faces[rng.integers(len(faces))]
        p = lo + rng.random(3) * size
        p[ax] = val
        s = np.full(3, 0.025)
        s[ax] = 0.004
        pts.append(p)
        scl.append(s)
    return np.array(pts), np.array(scl)


def _box_scene_gaussians(rng, n_floor=6000, n_box=3000):
    fl = np.c_[rng.uniform(-2, 2, n_floor), rng.uniform(-2, 2, n_floor), rng.normal(FLOOR, 0.003, n_floor)]
    fs = np.tile([0.03, 0.03, 0.004], (n_floor, 1))
    bm, bs = _box_surface(*BOX, n_box, rng)
    means = np.r_[fl, bm]
    scales = np.r_[fs, bs]
    op = np.r_[np.full(n_floor, 0.9), np.full(n_box, 0.8)]
    return means, scales, op


def _touching(grid, lo, hi, grow=0.0):
    X, Y = grid.cell_centres()
    h = 0.5 * grid.cell_size + grow
    return (X + h > lo[0]) & (X - h < hi[0]) & (Y + h > lo[1]) & (Y - h < hi[1])


def test_gaussian_box_scene_occupancy_is_right():
    rng = np.random.default_rng(0)
    means, scales, op = _box_scene_gaussians(rng)
    om = OccupancyMap(OccupancyConfig())
    om.set_gaussians(means, scales, op)
    assert abs(om.floor_z - FLOOR) < 0.01  # estimated, not assumed
    L = om.layers()
    touch = _touching(L.grid, *BOX)
    # every cell the box touches is occupied, nothing farther than one cell from it is
    assert L.occupied[touch].all()
    assert not (L.occupied & ~_touching(L.grid, *BOX, grow=L.grid.cell_size)).any()
    # the floor Gaussians are no obstacle; without observations nothing is free (it is unknown)
    assert not L.free.any() and (L.state[~L.occupied] == UNKNOWN).all()
    # inflation: cells within the robot radius + margin of the box are inflated
    X, Y = L.grid.cell_centres()
    dx = np.maximum(np.maximum(BOX[0][0] - X, X - BOX[1][0]), 0)
    dy = np.maximum(np.maximum(BOX[0][1] - Y, Y - BOX[1][1]), 0)
    dist = np.hypot(dx, dy)  # centre distance to the box footprint
    assert L.inflated[dist <= 0.22 - L.grid.cell_size].all()
    assert not L.inflated[dist > 0.22 + L.grid.cell_size].any()


def test_gaussians_outside_the_band_or_faint_do_not_block():
    rng = np.random.default_rng(1)
    means, scales, op = _box_scene_gaussians(rng, n_box=0)
    n = 400
    # a ceiling-height blob (above the robot), faint large floaters, a tiny low bump (5 cm)
    ceiling = np.c_[rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), np.full(n, FLOOR + 2.4)]
    floaters = np.c_[rng.uniform(-1, 1, 30), rng.uniform(-1, 1, 30), np.full(30, FLOOR + 0.8)]
    bump = np.c_[rng.uniform(1.2, 1.4, n), rng.uniform(1.2, 1.4, n), np.full(n, FLOOR + 0.02)]
    om = OccupancyMap(OccupancyConfig())
    om.set_gaussians(
        np.r_[means, ceiling, floaters, bump],
        np.r_[scales, np.full((n, 3), 0.05), np.full((30, 3), 0.3), np.full((n, 3), 0.01)],
        np.r_[op, np.full(n, 0.9), np.full(30, 0.08), np.full(n, 0.9)],
    )
    assert abs(om.floor_z - FLOOR) < 0.01
    assert not om.layers().occupied.any()


def test_rotated_and_incremental_gaussians():
    rng = np.random.default_rng(2)
    means, scales, op = _box_scene_gaussians(rng)
    q = np.tile([0.0, 0.0, 0.0, 1.0], (len(means), 1))
    a = OccupancyMap(OccupancyConfig())
    a.set_gaussians(means, scales, op, quats_xyzw=q)
    b = OccupancyMap(OccupancyConfig())
    k = len(means) // 2
    perm = rng.permutation(len(means))
    b.set_gaussians(means[perm[:k]], scales[perm[:k]], op[perm[:k]])
    b.add_gaussians(means[perm[k:]], scales[perm[k:]], op[perm[k:]])
    La, Lb = a.layers(), b.layers()
    assert La.grid == Lb.grid and np.array_equal(La.occupied, Lb.occupied)
    # a thin wall Gaussian rotated by 45 deg about z covers a diagonal footprint
    c = OccupancyMap(OccupancyConfig(), floor_z=0.0)
    yaw = math.pi / 4
    qz = np.array([[0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]])
    c.set_gaussians(np.array([[0.0, 0.0, 0.7]]), np.array([[0.5, 0.005, 0.5]]), np.array([0.99]), quats_xyzw=qz)
    L = c.layers()
    on_diag = L.grid.lookup(L.occupied, np.array([[0.3, 0.3], [-0.3, -0.3]]))
    off_diag = L.grid.lookup(L.occupied, np.array([[0.3, -0.3], [-0.3, 0.3]]))
    assert on_diag.all() and not off_diag.any()


def test_bad_gaussian_input_raises():
    om = OccupancyMap()
    with pytest.raises(OccupancyError):
        om.set_gaussians(np.zeros((3, 2)), np.zeros((3, 3)), np.zeros(3))
    with pytest.raises(OccupancyError):
        om.set_gaussians(np.zeros((3, 3)), np.zeros((3, 3)), np.full(3, 2.0))
    with pytest.raises(OccupancyError):
        om.set_gaussians(np.full((3, 3), np.nan), np.zeros((3, 3)), np.zeros(3))
    with pytest.raises(OccupancyError):
        om.layers()


# ------------------------------------------------------------------------------------- depth frames
def _scan(scene, om, positions, pitch=-25.0, w=160, h=120):
    K = intrinsics_from_hfov(w, h, 79.0)
    T0 = make_se3(np.eye(3), [0, 0, scene.floor_z])
    for x, y in positions:
        for yaw in np.radians(np.arange(0, 360, 45)):
            T = T0 @ camera_pose_from_base(x, y, yaw, 1.31, math.radians(pitch))
            om.integrate_depth(scene.render_depth(K, w, h, T, max_depth=5.0), K, T)
        om.mark_robot(x, y)
    return om


def test_depth_box_scene_occupancy_free_and_unknown(box_scene_factory):
    scene = box_scene_factory(floor_z=0.2, boxes=[(BOX[0] + [0, 0, 0.08], BOX[1] + [0, 0, 0.08])])
    om = _scan(scene, OccupancyMap(OccupancyConfig()), [(-1.0, 0.0), (-1.0, 1.2), (1.5, -1.5)])
    assert abs(om.floor_z - 0.2) < 0.01
    L = om.layers()
    touch = _touching(L.grid, *BOX)
    assert L.occupied[touch].all()
    X, Y = L.grid.cell_centres()
    interior = (np.abs(X) < 1.9) & (np.abs(Y) < 1.9)
    assert not (L.occupied & interior & ~touch).any()
    # the visible floor is observed free; outside the room nothing was seen
    seen = L.state[interior & ~_touching(L.grid, *BOX, grow=0.1)]
    assert (seen == FREE).mean() > 0.9
    outside = (np.abs(X) > 2.3) | (np.abs(Y) > 2.3)
    assert (L.state[outside] == UNKNOWN).all()
    # the walls' inner faces are occupied, the cells behind them were never seen
    assert (L.state[(np.abs(X) > 2.0) & (np.abs(X) < 2.05) & (np.abs(Y) < 1.5)] == OCCUPIED).all()
    assert (L.state[(np.abs(X) > 2.05) & (np.abs(X) < 2.1) & (np.abs(Y) < 1.5)] == UNKNOWN).all()


def test_depth_cliff_and_grid_growth(box_scene_factory):
    # one view from far away, then views that push the grid out in every direction: the evidence
    # of the first frame survives the growth (cell-aligned copy)
    scene = box_scene_factory(room=(-4.0, -4.0, 4.0, 4.0), boxes=[(BOX[0], BOX[1])])
    a = _scan(scene, OccupancyMap(OccupancyConfig(pad=0.2)), [(-1.0, 0.0)])
    first = a.layers()
    _scan(scene, a, [(3.0, 3.0), (-3.0, -3.0)])
    later = a.layers()
    xy = np.c_[first.grid.cell_centres()[0].ravel(), first.grid.cell_centres()[1].ravel()]
    was_occ = first.occupied.ravel()
    assert later.grid.lookup(later.occupied, xy[was_occ]).all()


def test_state_dict_round_trip(box_scene_factory):
    scene = box_scene_factory(boxes=[BOX])
    om = _scan(scene, OccupancyMap(OccupancyConfig()), [(-1.0, 0.0)])
    rng = np.random.default_rng(0)
    om.set_gaussians(*_box_scene_gaussians(rng))
    back = OccupancyMap.from_state_dict(om.state_dict(), OccupancyConfig())
    A, B = om.layers(), back.layers()
    assert A.grid == B.grid and np.array_equal(A.state, B.state) and abs(A.floor_z - B.floor_z) < 1e-9


def test_line_of_sight_through_gaussians_and_depth(box_scene_factory):
    # a wall at x = 0 (Gaussians) with an object flush against its east side
    rng = np.random.default_rng(4)
    n = 6000
    wall = np.c_[rng.normal(0.0, 0.005, n), rng.uniform(-2, 2, n), rng.uniform(0, 2.5, n)]
    wall_s = np.tile([0.005, 0.04, 0.04], (n, 1))
    obj_lo, obj_hi = np.array([0.06, -0.3, 0.0]), np.array([0.56, 0.3, 0.8])
    om_, os_ = _box_surface(obj_lo, obj_hi, 2000, rng)
    floor = np.c_[rng.uniform(-2, 2, 4000), rng.uniform(-2, 2, 4000), np.zeros(4000)]
    om = OccupancyMap(OccupancyConfig())
    om.set_gaussians(np.r_[wall, om_, floor], np.r_[wall_s, os_, np.tile([0.03, 0.03, 0.004], (4000, 1))],
                     np.r_[np.full(n, 0.9), np.full(2000, 0.9), np.full(4000, 0.9)])
    target = (obj_lo + obj_hi) / 2
    extent = obj_hi - obj_lo
    assert om.line_of_sight((1.2, 0.0, 1.31), target, extent)  # from the open side
    assert not om.line_of_sight((-0.8, 0.0, 1.31), target, extent)  # from behind the wall
    vis = om.visibility(target, 1.31, extent)
    assert vis(np.array([1.0, 0.5])) and not vis(np.array([-0.5, 0.2]))
    # the same with depth evidence only (no Gaussians): a BoxScene room split by a wall
    scene = box_scene_factory(boxes=[((-0.05, -2.0, 0.0), (0.0, 2.0, 2.5)), (obj_lo, obj_hi)])
    od = _scan(scene, OccupancyMap(OccupancyConfig()), [(1.2, 0.0), (-1.0, 0.0)])
    assert od.line_of_sight((1.2, 0.0, 1.31), target, extent)
    assert not od.line_of_sight((-0.8, 0.0, 1.31), target, extent)
