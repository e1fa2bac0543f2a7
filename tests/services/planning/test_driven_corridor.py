"""The driven corridor: a doorway the robot drove through stays passable when the Gaussian map
draws its jambs wider than they are (the cause of "unreachable" goals in the evaluation: after
exploration, the rooms behind such a doorway were cut off by the inflation)."""

from __future__ import annotations

import numpy as np
import pytest

from services.planning.config import OccupancyConfig, PlannerConfig
from services.planning.occupancy import OccupancyMap
from services.planning.planner import PlanningFailure, plan

DOOR = 0.50  # real opening (m): a 0.34 m robot fits with 8 cm either side
WALL_X = (-0.05, 0.05)


def _wall_gaussians(rng, door: float | None, sigma: float = 0.035, per_m2: int = 900):
    """Opaque Gaussians on the faces of a 10 cm wall at x = 0 from y = -2 to 2 (height 0..2 m), with a
    doorway of width ``door`` centred on y = 0 (None: no doorway). ``sigma`` is the splats' size:
    the mapping's Gaussians are a few centimetres wide, so their footprints overhang the faces."""
    segs = [(-2.0, -door / 2), (door / 2, 2.0)] if door else [(-2.0, 2.0)]
    pts = []
    for y0, y1 in segs:
        n = int(per_m2 * (y1 - y0) * 2.0)
        for x in WALL_X:  # the two long faces
            pts.append(np.c_[np.full(n, x), rng.uniform(y0, y1, n), rng.uniform(0.0, 2.0, n)])
        for y in (y0, y1):  # the jambs
            if abs(y) < 2.0:
                m = int(per_m2 * 0.1 * 2.0)
                pts.append(np.c_[rng.uniform(*WALL_X, m), np.full(m, y), rng.uniform(0.0, 2.0, m)])
    means = np.concatenate(pts)
    return means, np.full(means.shape, sigma), np.full(len(means), 0.9)


def _observe_floor(om: OccupancyMap, cam_xy, side: float, rng, n: int = 20000) -> None:
    """Depth rays from a camera at ``cam_xy`` (1.31 m up) to floor points on its side of the wall
    (``side`` = -1 / +1) and in the doorway, as a camera looking around would give."""
    xs = rng.uniform(0.06, 2.0, n) * side
    ys = rng.uniform(-2.0, 2.0, n)
    door = np.c_[rng.uniform(-0.3, 0.3, n // 10), rng.uniform(-DOOR / 2, DOOR / 2, n // 10)]
    pts = np.r_[np.c_[xs, ys], door]
    om.integrate_points(np.array([cam_xy[0], cam_xy[1], 1.31]), np.c_[pts, np.zeros(len(pts))])


def _map(door: float | None, seed: int = 0) -> OccupancyMap:
    rng = np.random.default_rng(seed)
    om = OccupancyMap(OccupancyConfig(), floor_z=0.0)
    _observe_floor(om, (-1.0, 0.0), -1.0, rng)
    _observe_floor(om, (1.0, 0.0), 1.0, rng)
    om.set_gaussians(*_wall_gaussians(rng, door))
    return om


def _plan(om: OccupancyMap, start=(-1.0, 0.3), goal=(1.0, -0.3, 0.0)):
    L = om.layers()
    oc = om.config
    return plan(L.grid, L.occupied, L.traversable(), start, goal, goal_is_object=False, config=PlannerConfig(),
                inflation_radius=oc.inflation_radius, robot_radius=oc.robot_radius, unknown=L.unknown)


def _clearance_m(om: OccupancyMap, xy: np.ndarray) -> np.ndarray:
    from scipy import ndimage

    L = om.layers()
    d = ndimage.distance_transform_edt(~L.occupied) * L.grid.cell_size
    r, c = L.grid.world_to_cell(xy)
    return d[r, c]


def test_the_map_draws_the_doorway_narrower_than_robot_plus_margin():
    """The premise: without the robot's path, the doorway is closed by the inflation."""
    om = _map(DOOR)
    L = om.layers()
    door_cells = L.grid.disk_mask((0.0, 0.0), 0.12)
    assert not L.occupied[door_cells].any()  # the opening is there ...
    assert not L.traversable()[L.grid.disk_mask((0.0, 0.0), 0.3)].any()  # ... but inflated shut
    with pytest.raises(PlanningFailure) as e:
        _plan(om)
    assert e.value.code == "unreachable"


def test_the_driven_path_through_the_doorway_reopens_it():
    om = _map(DOOR)
    # keyframe camera centres of a drive from the left room through the door into the right room
    om.add_robot_path([(-1.0, 0.3), (-0.7, 0.15), (-0.35, 0.02), (0.0, 0.0), (0.35, -0.02), (0.7, -0.15)])
    p = _plan(om)
    assert p.waypoints[0] == pytest.approx([-1.0, 0.3])
    assert p.goal_xy == pytest.approx([1.0, -0.3], abs=0.05)
    # the path crosses the wall inside the real opening, away from the jambs
    w = p.waypoints
    k = int(np.nonzero((w[:-1, 0] < 0) & (w[1:, 0] >= 0))[0][0])
    y_cross = w[k, 1] + (w[k + 1, 1] - w[k, 1]) * (0 - w[k, 0]) / (w[k + 1, 0] - w[k, 0])
    assert abs(y_cross) < DOOR / 2 - 0.1
    dense = np.concatenate([a + np.linspace(0, 1, 20)[:, None] * (b - a) for a, b in zip(w[:-1], w[1:])])
    assert _clearance_m(om, dense).min() > 0.05
    # it survives a save / load of the state (the cached artifact of a map)
    om2 = OccupancyMap.from_state_dict(om.state_dict(), om.config)
    assert np.array_equal(om2.layers().traversable(), om.layers().traversable())


def test_a_path_jump_through_a_solid_wall_opens_nothing():
    om = _map(None)
    # two positions on either side of the wall, within the joining gap: the segment crosses
    # occupied cells, so it is not joined and the wall stays closed
    om.add_robot_path([(-1.0, 0.3), (-0.3, 0.0), (0.3, 0.0), (1.0, -0.3)])
    assert om.config.path_max_gap >= 0.6
    with pytest.raises(PlanningFailure) as e:
        _plan(om)
    assert e.value.code == "unreachable"
    # positions too far apart are not joined either (a reset of the robot, not a drive)
    om = _map(DOOR)
    om.add_robot_path([(-1.0, 0.0), (1.0, 0.0)])
    with pytest.raises(PlanningFailure):
        _plan(om)


def test_robot_path_input_is_checked():
    om = _map(DOOR)
    from services.planning.occupancy import OccupancyError

    with pytest.raises(OccupancyError):
        om.add_robot_path([(0.0, np.nan)])
    om.add_robot_path(np.zeros((0, 2)))  # nothing to add is fine
