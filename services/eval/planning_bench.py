"""``gsm plan bench``: the planning service's numbers (printed, never asserted).

1. *Planning time* on a 20 m x 20 m apartment at 5 cm (400 x 400 cells, target <= 50 ms): one
   :func:`~services.planning.planner.plan` call (Fast Marching travel time from the start, goal
   selection, gradient descent), for point goals and for object goals, over random start/goal pairs,
   with the speed field cached as the occupancy layers do (and, for point goals, also computed
   inside the call).
2. *Occupancy update per keyframe*: integrating one depth frame (ray casting) at 320x240 and
   640x480, deriving the layers, and splatting 100k / 300k Gaussians.
3. *Exploration* of generated homes (the simulator's, ``services.sim``): coverage of the free space
   and steps / wall time (target >= 90 % within 1500 steps).
4. *Path length over the geodesic optimum* on the apartments (target <= 1.1): the planned path's
   length divided by the shortest free path (the shorter of the Fast Marching distance and the
   distance-field path pulled taut).

The apartments are procedural: a rectangle split recursively into rooms by 10 cm walls with 0.9 m
doors, furniture boxes along the walls, inflated by the robot radius plus margin.
"""

from __future__ import annotations

import math
import platform
import time
from typing import Any

import numpy as np

from services.planning.config import OccupancyConfig, PlannerConfig
from shared.grid import Grid2D, dilate_disk

__all__ = ["synthetic_apartment", "run_bench"]


def synthetic_apartment(size_m: float = 20.0, cell: float = 0.05, seed: int = 0, min_room: float = 3.0):
    """``(grid, occupied)``: a procedural apartment (walls, doors, furniture) on a square grid."""
    rng = np.random.default_rng(seed)
    n = int(round(size_m / cell))
    grid = Grid2D((0.0, 0.0), cell, (n, n))
    occ = np.zeros((n, n), bool)
    t = max(1, int(round(0.10 / cell)))
    door = int(round(0.9 / cell))
    occ[:t, :] = occ[-t:, :] = occ[:, :t] = occ[:, -t:] = True

    def split(r0: int, r1: int, c0: int, c1: int, depth: int) -> None:
        h, w = (r1 - r0) * cell, (c1 - c0) * cell
        if depth > 5 or (h < 2 * min_room and w < 2 * min_room):
            # furniture: 1-3 boxes against the walls
            for _ in range(int(rng.integers(1, 4))):
                bh, bw = int(rng.uniform(0.4, 1.2) / cell), int(rng.uniform(0.4, 2.0) / cell)
                if bh >= (r1 - r0) // 2 or bw >= (c1 - c0) // 2:
                    continue
                side = int(rng.integers(4))
                if side == 0:
                    rr, cc = r0 + t, int(rng.integers(c0 + t, c1 - bw - t))
                elif side == 1:
                    rr, cc = r1 - bh, int(rng.integers(c0 + t, c1 - bw - t))
                elif side == 2:
                    rr, cc = int(rng.integers(r0 + t, r1 - bh - t)), c0 + t
                else:
                    rr, cc = int(rng.integers(r0 + t, r1 - bh - t)), c1 - bw
                occ[rr : rr + bh, cc : cc + bw] = True
            return
        if h >= w:
            r = int(rng.integers(r0 + int(min_room / cell), r1 - int(min_room / cell)))
            occ[r : r + t, c0:c1] = True
            d = int(rng.integers(c0 + t + 1, c1 - door - t - 1))
            occ[r : r + t, d : d + door] = False
            split(r0, r, c0, c1, depth + 1)
            split(r + t, r1, c0, c1, depth + 1)
        else:
            c = int(rng.integers(c0 + int(min_room / cell), c1 - int(min_room / cell)))
            occ[r0:r1, c : c + t] = True
            d = int(rng.integers(r0 + t + 1, r1 - door - t - 1))
            occ[d : d + door, c : c + t] = False
            split(r0, r1, c0, c, depth + 1)
            split(r0, r1, c + t, c1, depth + 1)

    split(0, n, 0, n, 0)
    return grid, occ


def _pairs(trav: np.ndarray, grid: Grid2D, k: int, rng: np.random.Generator, min_dist: float = 3.0):
    from scipy import ndimage

    lab, _ = ndimage.label(trav)
    big = lab == np.argmax(np.bincount(lab.ravel())[1:]) + 1
    cells = np.argwhere(big)
    out = []
    while len(out) < k:
        a, b = cells[rng.integers(len(cells), size=2)]
        pa, pb = grid.cell_to_world(*a), grid.cell_to_world(*b)
        if np.linalg.norm(pa - pb) >= min_dist:
            out.append((pa, pb))
    return out


def bench_planning(reps: int = 20, seeds: tuple[int, ...] = (0, 1, 2)) -> dict[str, Any]:
    from services.planning.planner import PlanningFailure, plan
    from shared.grid import extract_path, geodesic_distance, path_length

    oc = OccupancyConfig()
    pc = PlannerConfig()
    res: dict[str, Any] = {"grid": "20 m x 20 m at 0.05 m (400 x 400)"}
    from services.planning.planner import speed_field

    t_point, t_cold, t_obj, ratios, ratios_dist = [], [], [], [], []
    # warm up the compiled kernels
    g0, o0 = synthetic_apartment(seed=99)
    tr0 = ~dilate_disk(o0, oc.inflation_radius, oc.cell_size)
    a0, b0 = _pairs(tr0, g0, 1, np.random.default_rng(0))[0]
    plan(g0, o0, tr0, a0, b0, goal_is_object=False, config=pc)
    for seed in seeds:
        grid, occ = synthetic_apartment(seed=seed)
        inflated = dilate_disk(occ, oc.inflation_radius, oc.cell_size)
        trav = ~inflated
        speed = speed_field(occ, grid.cell_size, oc.inflation_radius, pc)  # per map version, cached by the layers
        rng = np.random.default_rng(seed)
        for a, b in _pairs(trav, grid, reps, rng):
            try:
                p = plan(grid, occ, trav, a, b, goal_is_object=False, config=pc,
                         inflation_radius=oc.inflation_radius, robot_radius=oc.robot_radius, speed=speed)
                pcold = plan(grid, occ, trav, a, b, goal_is_object=False, config=pc,
                             inflation_radius=oc.inflation_radius, robot_radius=oc.robot_radius)
            except PlanningFailure:
                continue
            t_point.append(p.planning_ms)
            t_cold.append(pcold.planning_ms)
            # geodesic optimum: shortest free path between the same cells
            sr, sc = (int(v) for v in grid.world_to_cell(a))
            gm = np.zeros(grid.shape, bool)
            gm[tuple(int(v) for v in grid.world_to_cell(p.goal_xy))] = True
            trav_s = trav.copy()
            trav_s |= grid.disk_mask(a, oc.robot_radius) & ~occ
            D = geodesic_distance(trav_s, gm, grid.cell_size)
            taut = extract_path(D, (float(sr), float(sc)), gm, simplify_tol_cells=math.inf)
            opt = min(float(D[sr, sc]), path_length(taut, grid.cell_size))
            opt += float(np.linalg.norm(grid.cell_to_world(sr, sc) - a))
            if opt > 0:
                ratios.append(p.length_m / opt)
            pd = plan(grid, occ, trav, a, b, goal_is_object=False, config=pc.model_copy(update={"travel_time": False}),
                      inflation_radius=oc.inflation_radius, robot_radius=oc.robot_radius)
            if opt > 0:
                ratios_dist.append(pd.length_m / opt)
            # object goal: the point b treated as an object to see (nearest viewpoint within 1 m)
            try:
                po = plan(grid, occ, trav, a, np.r_[b, 0.5], goal_is_object=True, config=pc,
                          inflation_radius=oc.inflation_radius, robot_radius=oc.robot_radius, speed=speed)
                t_obj.append(po.planning_ms)
            except PlanningFailure:
                pass
    # plain Fast Marching on the full grid
    grid, occ = synthetic_apartment(seed=seeds[0])
    trav = ~dilate_disk(occ, oc.inflation_radius, oc.cell_size)
    gm = np.zeros(grid.shape, bool)
    gm[tuple(np.argwhere(trav)[0])] = True
    tf = []
    for _ in range(5):
        t0 = time.perf_counter()
        geodesic_distance(trav, gm, grid.cell_size)
        tf.append((time.perf_counter() - t0) * 1000)
    res.update({
        "plan_point_ms_median": float(np.median(t_point)), "plan_point_ms_p90": float(np.percentile(t_point, 90)),
        "plan_point_with_speed_field_ms_median": float(np.median(t_cold)),
        "plan_object_ms_median": float(np.median(t_obj)) if t_obj else None,
        "plan_object_ms_p90": float(np.percentile(t_obj, 90)) if t_obj else None,
        "fmm_full_grid_ms_median": float(np.median(tf)),
        "plans": len(t_point),
        "length_over_optimum_travel_time_median": float(np.median(ratios)),
        "length_over_optimum_travel_time_max": float(np.max(ratios)),
        "length_over_optimum_distance_median": float(np.median(ratios_dist)),
        "length_over_optimum_distance_max": float(np.max(ratios_dist)),
    })
    return res


def _room_scene():
    """A 6 m x 4 m room with furniture, as triangles in an open3d raycaster (for timing only)."""
    import open3d as o3d

    def box(lo, hi):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        V = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        T = [(a, b, c) for a, b, c, d in quads] + [(a, c, d) for a, b, c, d in quads]
        return V, np.array(T)

    parts = [box((-4, -3, -0.1), (4, 3, 0)), box((-3.1, -2, 0), (-3, 2, 2.5)), box((3, -2, 0), (3.1, 2, 2.5)),
             box((-3, -2.1, 0), (3, -2, 2.5)), box((-3, 2, 0), (3, 2.1, 2.5)),
             box((1.0, -1.0, 0), (1.6, -0.4, 0.8)), box((-2.0, 0.8, 0), (-1.2, 1.8, 0.5))]
    V, T, off = [], [], 0
    for v, t in parts:
        V.append(v)
        T.append(t + off)
        off += len(v)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(np.concatenate(V).astype(np.float32)),
                     o3d.core.Tensor(np.concatenate(T).astype(np.uint32)))
    return rc


def _render(rc, K, w, h, T):
    import open3d as o3d

    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    d = (T[:3, :3] @ (np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))).T
    rays = np.concatenate([np.broadcast_to(T[:3, 3], d.shape), d], 1).astype(np.float32)
    t = rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return np.where(np.isfinite(t) & (t <= 5.0), t, 0.0).reshape(h, w).astype(np.float32)


def bench_occupancy(reps: int = 10) -> dict[str, Any]:
    from services.planning.occupancy import OccupancyMap
    from shared.geometry import camera_pose_from_base, intrinsics_from_hfov

    rc = _room_scene()
    out: dict[str, Any] = {}
    for w, h in ((320, 240), (640, 480)):
        K = intrinsics_from_hfov(w, h, 79.0)
        om = OccupancyMap(OccupancyConfig())
        frames = []
        rng = np.random.default_rng(0)
        for i in range(reps + 1):
            T = camera_pose_from_base(rng.uniform(-2, 2), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3), 1.31,
                                      math.radians(-25))
            frames.append((_render(rc, K, w, h, T), T))
        om.integrate_depth(frames[0][0], K, frames[0][1])  # warm-up (compiles)
        om.layers()
        ti, tl = [], []
        for d, T in frames[1:]:
            t0 = time.perf_counter()
            om.integrate_depth(d, K, T)
            t1 = time.perf_counter()
            om.layers()
            t2 = time.perf_counter()
            ti.append((t1 - t0) * 1000)
            tl.append((t2 - t1) * 1000)
        out[f"integrate_depth_{w}x{h}_ms_median"] = float(np.median(ti))
        out[f"layers_after_frame_{w}x{h}_ms_median"] = float(np.median(tl))
    out["occupancy_grid_cells"] = int(np.prod(om.grid.shape))
    rng = np.random.default_rng(1)
    for n in (100_000, 300_000):
        means = np.c_[rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(0, 2.5, n)]
        scales = rng.uniform(0.005, 0.05, (n, 3))
        q = rng.normal(size=(n, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        op = rng.uniform(0.1, 1.0, n)
        om = OccupancyMap(OccupancyConfig())
        om.set_gaussians(means[:100], scales[:100], op[:100], q[:100])  # warm-up
        t0 = time.perf_counter()
        om.set_gaussians(means, scales, op, q)
        om.layers()
        out[f"gaussians_{n // 1000}k_ms"] = float((time.perf_counter() - t0) * 1000)
    return out


def bench_exploration(seeds: tuple[int, ...] = (0, 1, 2), budget: int = 1500) -> dict[str, Any]:
    from services.eval.simexplore import SimUnavailable, explore_sim_home

    runs = []
    for s in seeds:
        try:
            r = explore_sim_home(seed=s, budget=budget, progress=False)
        except SimUnavailable as exc:
            return {"skipped": str(exc)}
        runs.append(r)
    return {
        "homes": len(runs),
        "coverage": [round(r["coverage"], 4) for r in runs],
        "steps": [r["steps"] for r in runs],
        "wall_s": [round(r["wall_s"], 1) for r in runs],
        "free_m2": [round(r["free_m2"], 1) for r in runs],
        "done": [r["done_reason"] for r in runs],
    }


def run_bench(quick: bool = False, printer=print) -> dict[str, Any]:
    """Run every part and print a table; returns the numbers."""
    res: dict[str, Any] = {"machine": f"{platform.machine()} {platform.processor() or ''} "
                                      f"{__import__('os').cpu_count()} cores, python {platform.python_version()}"}
    printer(f"gsm plan bench ({'quick' if quick else 'full'}) on {res['machine']}")
    t0 = time.perf_counter()
    res["planning"] = bench_planning(reps=5 if quick else 20, seeds=(0,) if quick else (0, 1, 2))
    printer("planning (20 m x 20 m, 5 cm):")
    for k, v in res["planning"].items():
        printer(f"  {k}: {_fmt(v)}")
    res["occupancy"] = bench_occupancy(reps=3 if quick else 10)
    printer("occupancy:")
    for k, v in res["occupancy"].items():
        printer(f"  {k}: {_fmt(v)}")
    res["exploration"] = bench_exploration(seeds=(0,) if quick else (0, 1, 2), budget=1500)
    printer("exploration (generated homes, 1500-step budget):")
    for k, v in res["exploration"].items():
        printer(f"  {k}: {_fmt(v)}")
    res["total_s"] = time.perf_counter() - t0
    printer(f"total {res['total_s']:.1f} s")
    return res


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 10 else f"{v:.1f}"
    return str(v)
