"""``gsm plan``: plan on a map directory, draw its occupancy (exploring a simulated home and the benchmark,
``gsm plan explore`` / ``gsm plan bench``, use the simulator and live in ``services/eval``).

::

    gsm plan --map MAPDIR --start X,Y --goal X,Y,Z [--point] [--radius 1.0] [--json] [--png out.png]
    gsm plan occupancy --map MAPDIR [--png out.png] [--json]
    gsm plan explore [--seed 0 | --scene SCENEDIR] [--budget 1500] [--image 160x90] [--png out.png] [--json]
    gsm plan bench [--quick] [--json out.json]

``gsm plan`` prints the path in the world frame (REP-103, metres). Exit status: 0 with a path,
2 when there is none (the JSON says ``"reachable": false`` with a ``code`` and a ``reason``), 1 for
bad input (no map, malformed numbers).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path
from typing import Any

from shared.cli_util import SubParsers, command_subparsers, parse_floats, print_report


def _xy(text: str) -> list[float]:
    return parse_floats(text, 2, "start")


def _xyz(text: str) -> list[float]:
    return parse_floats(text, (2, 3), "goal")


def register(subparsers: SubParsers) -> None:
    p = subparsers.add_parser("plan", help="plan a collision-free path on a map (Fast Marching); explore; bench",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    # "-1.2,0.5" is a coordinate list, not an option (argparse only knows plain negative numbers);
    # "--start=-1.2,0.5" works everywhere as well
    p._negative_number_matcher = re.compile(r"^-\d+$|^-\d*\.\d+$|^-[\d.]+(,-?[\d.]+)+$")
    p.add_argument("--map", type=Path, help="map directory (gaussians.ply + keyframes)")
    p.add_argument("--start", type=_xy, help="robot position X,Y (world metres)")
    p.add_argument("--goal", type=_xyz, help="target X,Y[,Z] (world metres)")
    p.add_argument("--point", action="store_true", help="the goal is a floor point to reach, not an object to see")
    p.add_argument("--radius", type=float, default=None, help="object goals: success radius (m, default 1.0)")
    p.add_argument("--extent", type=lambda t: parse_floats(t, 3, "extent"), default=None,
                   help="object goals: the object's box size X,Y,Z (m) around the target, for line of sight")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--png", type=Path, default=None, help="write a top-down PNG of occupancy, path, robot, target")
    p.add_argument("--no-cache", action="store_true", help="rebuild the occupancy instead of reusing the cached one")
    p.set_defaults(func=_cmd_plan)
    sub = command_subparsers(subparsers, "plan", parser=p, required=False)

    q = sub.add_parser("occupancy", help="build (or update) a map's occupancy and show it")
    q.add_argument("--map", type=Path, required=True, dest="occ_map")
    q.add_argument("--png", type=Path, default=None, dest="occ_png")
    q.add_argument("--json", action="store_true", dest="occ_json")
    q.add_argument("--no-cache", action="store_true", dest="occ_no_cache")
    q.set_defaults(func=_cmd_occupancy)


def _fail(msg: str) -> int:
    print(f"gsm plan: error: {msg}", file=sys.stderr)
    return 1


def _cmd_plan(args: argparse.Namespace) -> int:
    if args.map is None or args.start is None or args.goal is None:
        return _fail("--map, --start and --goal are required (or give a subcommand: occupancy, explore, bench)")
    from services.planning.config import PlanningSettings
    from services.planning.maps import load_occupancy
    from services.planning.occupancy import OccupancyError
    from services.planning.planner import PlanningFailure, plan
    from shared.mapdir import MapDirError

    st = PlanningSettings()
    if args.radius is not None and not (args.radius > 0 and math.isfinite(args.radius)):
        return _fail(f"--radius must be a positive number, got {args.radius}")
    try:
        om = load_occupancy(args.map, st.occupancy, use_cache=not args.no_cache, progress=True)
    except (MapDirError, OccupancyError) as exc:
        return _fail(str(exc))
    L = om.layers()
    oc = st.occupancy
    goal = list(args.goal) + ([] if len(args.goal) == 3 else [L.floor_z])
    out: dict[str, Any]
    path = None
    goal_xy = None
    final_yaw = None
    try:
        pc = st.planner
        vis = None if args.point else om.visibility(goal, pc.camera_height, args.extent, pc.object_radius)
        res = plan(L.grid, L.occupied, L.traversable(pc.unknown_is_traversable), args.start, goal,
                   goal_is_object=not args.point, config=pc, inflation_radius=oc.inflation_radius,
                   robot_radius=oc.robot_radius, success_radius=args.radius, unknown=L.unknown,
                   visibility=vis, target_extent=args.extent)
        out = res.to_dict()
        path, goal_xy, final_yaw = res.waypoints, res.goal_xy, res.final_yaw
        rc = 0
    except PlanningFailure as exc:
        out = {"reachable": False, "code": exc.code, "reason": exc.reason}
        rc = 2
    out.update({"map": str(args.map), "start": list(args.start), "goal": goal, "frame": "world",
                "floor_z": L.floor_z, "grid": L.grid.to_dict()})
    if args.png is not None:
        from services.planning.render import encode_png, topdown_image

        yaw0 = None
        if path is not None and len(path) > 1:
            d = path[1] - path[0]
            yaw0 = math.atan2(d[1], d[0])
        robot = tuple(args.start) + ((yaw0,) if yaw0 is not None else ())
        img = topdown_image(L.grid, L.state, L.inflated, path_xy=path, robot=robot, target_xyz=goal, goal_xy=goal_xy,
                            max_px=st.image_max_px)
        args.png.parent.mkdir(parents=True, exist_ok=True)
        args.png.write_bytes(encode_png(img))
        out["png"] = str(args.png)
    if args.json:
        print(json.dumps(out, indent=2))
    elif rc == 0:
        print(f"path: {len(path)} waypoints, {out['length_m']:.2f} m, planned in {out['planning_ms']:.1f} ms"
              + ("" if final_yaw is None else f", final yaw {math.degrees(final_yaw):.0f} deg")
              + ("" if out.get("sees_target", True) else " (no line of sight to the target)"))
        for x, y in path:
            print(f"  {x:8.3f} {y:8.3f}")
    else:
        print(f"unreachable ({out['code']}): {out['reason']}")
    return rc


def _cmd_occupancy(args: argparse.Namespace) -> int:
    from services.planning.config import PlanningSettings
    from services.planning.maps import load_occupancy
    from services.planning.occupancy import OccupancyError
    from shared.mapdir import MapDirError

    st = PlanningSettings()
    try:
        om = load_occupancy(args.occ_map, st.occupancy, use_cache=not args.occ_no_cache, progress=True)
    except (MapDirError, OccupancyError) as exc:
        return _fail(str(exc))
    L = om.layers()
    a = L.grid.cell_size**2
    info = {
        "map": str(args.occ_map), "grid": L.grid.to_dict(), "floor_z": L.floor_z,
        "free_m2": float(L.free.sum() * a), "occupied_m2": float(L.occupied.sum() * a),
        "unknown_m2": float(L.unknown.sum() * a), "traversable_m2": float(L.traversable().sum() * a),
        "gaussians": om.num_gaussians, "frames": om.num_frames,
    }
    if args.occ_png is not None:
        from services.planning.render import encode_png, topdown_image

        args.occ_png.parent.mkdir(parents=True, exist_ok=True)
        args.occ_png.write_bytes(encode_png(topdown_image(L.grid, L.state, L.inflated, max_px=st.image_max_px)))
        info["png"] = str(args.occ_png)
    print_report(info, args.occ_json)
    return 0
