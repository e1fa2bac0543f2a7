"""Frontier exploration of a simulated home (``services.sim``), with coverage against its free space.

:func:`explore_sim_home` generates a home (``services.sim.home.generate_home``) or loads a saved
scene, puts the simulated robot (``services.sim.robot.Robot``, HM3D v2 IIN embodiment) at its
default start, and runs the :class:`~services.planning.exploration.Explorer` loop in-process: observe
(depth + reported camera pose), decide, move. Coverage is the share of the simulator's free space
(the robot-centre free cells of the start's connected region) that the occupancy map marks as
observed free. The same loop runs over Zenoh in ``services/planning/node.py``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from services.planning.config import ExplorationConfig, OccupancyConfig
from services.planning.exploration import Explorer, coverage
from services.planning.occupancy import OccupancyMap

__all__ = ["SimUnavailable", "explore_sim_home", "explore_robot"]


class SimUnavailable(RuntimeError):
    """The simulator (services.sim) cannot be used: missing, or the scene cannot be made."""


def explore_robot(robot: Any, explorer: Explorer, budget: int, progress: bool = False) -> dict[str, Any]:
    """Run ``explorer`` on a ``services.sim.robot.Robot`` until it is done or ``budget`` steps."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=budget, desc="explore", unit="step", file=sys.stderr)
    t0 = time.perf_counter()
    collisions = 0
    for _ in range(budget):
        obs = robot.observe(ids=False, rgb=False)  # the explorer uses depth only; no colours (~3x faster)
        o = robot.odom  # the reported pose (= true pose without pose noise)
        st = explorer.step(o.x, o.y, o.yaw, o.pitch, obs.depth, obs.K, obs.world_from_camera)
        if not st.running:
            break
        c = st.command
        res = robot.move(c.linear, c.angular, c.pitch)
        collisions += int(res.collided)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(frontiers=explorer.num_frontiers)
    if bar is not None:
        bar.close()
    return {"steps": explorer.steps, "done_reason": explorer.done_reason or "budget",
            "wall_s": time.perf_counter() - t0, "collisions": collisions, "path_m": float(robot.path_length)}


def explore_sim_home(
    seed: int = 0,
    scene_dir: str | Path | None = None,
    budget: int = 1500,
    progress: bool = False,
    png: str | Path | None = None,
    home_config: Any = None,
    robot_config: Any = None,
    exploration: ExplorationConfig | None = None,
    occupancy: OccupancyConfig | None = None,
) -> dict[str, Any]:
    """Explore one simulated home; returns coverage, steps, wall time and the free area.

    Args:
        seed: generated home seed (ignored with ``scene_dir``).
        scene_dir: a saved ``services.sim.scene.Scene`` folder instead.
        budget: step budget.
        png: write the final top-down picture here.
        home_config / robot_config: ``services.sim`` configs (defaults: the generator's and the
            IIN embodiment at 160 x 90 pixels, to keep the CPU time small).
    """
    try:
        from services.sim.robot import Robot, RobotConfig
        from services.sim.scene import Scene
    except ImportError as exc:  # pragma: no cover - the simulator ships with the project
        raise SimUnavailable(f"services.sim is not importable: {exc}") from exc
    t0 = time.perf_counter()
    if scene_dir is not None:
        scene = Scene.load(scene_dir)
    else:
        from services.sim.home import HomeError, generate_home

        try:
            scene = generate_home(int(seed), home_config)
        except HomeError as exc:
            raise SimUnavailable(f"cannot generate home {seed}: {exc}") from exc
    rc = robot_config or RobotConfig(image_width=160, image_height=90)
    robot = Robot(scene, rc)
    t_setup = time.perf_counter() - t0
    oc = occupancy or OccupancyConfig(robot_radius=rc.radius, robot_height=rc.height)
    ex_cfg = exploration or ExplorationConfig(budget_steps=budget)
    explorer = Explorer(OccupancyMap(oc), ex_cfg)
    explorer.controller_config.max_linear = min(explorer.controller_config.max_linear, rc.max_linear_m)
    explorer.controller_config.max_angular = min(explorer.controller_config.max_angular, rc.max_angular_rad)
    run = explore_robot(robot, explorer, budget, progress=progress)
    fs = robot.free
    comp = fs.labels() == fs.component_of(np.array([robot.state.x, robot.state.y]))
    cov = coverage(explorer.map.layers(), fs.grid, comp & fs.free)
    out = {
        "scene": str(scene_dir) if scene_dir is not None else f"generated home seed {seed}",
        "coverage": cov["fraction"], "seen_m2": cov["seen_m2"], "free_m2": cov["total_m2"],
        **run, "setup_s": t_setup, "image": f"{rc.image_width}x{rc.image_height} hfov {rc.hfov_deg}",
    }
    if png is not None:
        from services.planning.render import encode_png

        s = robot.state
        Path(png).parent.mkdir(parents=True, exist_ok=True)
        Path(png).write_bytes(encode_png(explorer.image((s.x, s.y, s.yaw))))
        out["png"] = str(png)
    return out
