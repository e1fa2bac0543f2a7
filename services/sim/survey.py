"""A survey of a scene along a coverage route, recorded in the ``gsm`` format.

The route is planned on the simulator's own free space (:mod:`services.sim.navigation`): waypoints
one per ``spacing`` x ``spacing`` block of the robot's reachable region (at the block's point
farthest from obstacles), visited greedily by geodesic distance; between waypoints the robot
follows the Fast Marching path (turns of at most ``turn_step_deg``, moves of at most
``forward_step_m``, i.e. within the discrete action sizes), and at every waypoint it turns a full
circle at each camera pitch of ``pitches_deg``. The robot executes every motion itself
(:meth:`services.sim.robot.Robot.move`), so collisions and noise apply as in any other run, and one
observation is recorded after every step.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from services.sim.navigation import GeodesicField, NavigationError, coverage_waypoints
from services.sim.robot import Observation, Robot, RobotConfig
from services.sim.scene import Scene
from shared.grid import GridError, PathExtractionError


@dataclass
class SurveyConfig:
    spacing: float = 1.4
    turn_step_deg: float = 30.0
    forward_step_m: float = 0.25
    pitches_deg: tuple[float, ...] = (0.0,)
    spin: bool = True
    max_frames: int | None = None
    ids: bool = True

    def __post_init__(self) -> None:
        if self.spacing <= 0 or self.forward_step_m <= 0 or not (0 < self.turn_step_deg <= 180):
            raise ValueError("spacing, forward_step_m and turn_step_deg must be positive")


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def survey(robot: Robot, cfg: SurveyConfig | None = None) -> Iterator[Observation]:
    """Drive ``robot`` along the coverage route, yielding an observation after every step (and one at
    the start). Stops early at ``cfg.max_frames``."""
    cfg = cfg or SurveyConfig()
    fs = robot.free
    wps = coverage_waypoints(fs, cfg.spacing, start_xy=(robot.state.x, robot.state.y))
    n = 0
    turn = math.radians(cfg.turn_step_deg)

    def emit() -> Iterator[Observation]:
        nonlocal n
        n += 1
        yield robot.observe(ids=cfg.ids)

    def done() -> bool:
        return cfg.max_frames is not None and n >= cfg.max_frames

    yield from emit()
    for i, wp in enumerate(wps):
        if done():
            return
        if i > 0:
            try:
                path = GeodesicField(fs.grid, *_field(fs, wp)).path_from((robot.state.x, robot.state.y))
            except (GridError, PathExtractionError, NavigationError):
                continue
            for target in path[1:]:
                dx, dy = target[0] - robot.state.x, target[1] - robot.state.y
                dist = math.hypot(dx, dy)
                if dist < 1e-3:
                    continue
                dyaw = _wrap(math.atan2(dy, dx) - robot.state.yaw)
                while abs(dyaw) > 1e-6 and not done():
                    st = float(np.clip(dyaw, -turn, turn))
                    robot.move(0.0, st)
                    dyaw -= st
                    yield from emit()
                while dist > 1e-3 and not done():
                    st = min(dist, cfg.forward_step_m)
                    res = robot.move(st, 0.0)
                    dist -= st
                    yield from emit()
                    if res.moved_m < 0.2 * st:
                        dist = 0.0  # blocked: give up this leg
                if done():
                    return
        if cfg.spin:
            for pitch in cfg.pitches_deg:
                dp = math.radians(pitch) - robot.state.pitch
                if abs(dp) > 1e-6:
                    robot.move(0.0, 0.0, dp)
                    yield from emit()
                steps = int(round(2 * math.pi / turn))
                for _ in range(steps - 1):
                    if done():
                        return
                    robot.move(0.0, turn)
                    yield from emit()
            if abs(robot.state.pitch) > 1e-6 and not done():
                robot.move(0.0, 0.0, -robot.state.pitch)
                yield from emit()


def _field(fs, wp):
    from shared.grid import geodesic_distance

    goal = np.zeros(fs.grid.shape, bool)
    r, c = fs.grid.world_to_cell(np.asarray(wp)[:2])
    goal[int(r), int(c)] = True
    return geodesic_distance(fs.free, goal, fs.cell_size), goal


def record_survey(scene: Scene, out: str | Path, robot_config: RobotConfig | None = None, cfg: SurveyConfig | None = None,
                  overwrite: bool = False, progress: bool = True, scene_dir: str | None = None) -> Path:
    """Run :func:`survey` in ``scene`` and write it as a ``gsm`` recording at ``out``.

    ``poses.jsonl`` holds the robot's *reported* camera poses (noisy when pose noise is on; then
    ``poses_true.jsonl`` holds the truth)."""
    from shared.datasets import GsmWriter

    rc = robot_config or RobotConfig()
    cfg = cfg or SurveyConfig()
    robot = Robot(scene, rc)
    meta = {"scene": scene.name, "scene_dir": scene_dir, "robot": _jsonable(asdict(rc)), "survey": _jsonable(asdict(cfg)),
            "semantic_classes": list(__import__("shared.categories", fromlist=["SEMANTIC_CLASSES"]).SEMANTIC_CLASSES)}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(desc="survey", unit="frame", total=cfg.max_frames)
    noisy = rc.pose_noise is not None
    with GsmWriter(out, rc.K, rc.image_width, rc.image_height, source=f"gsm simulator survey of {scene.name}",
                   meta=meta, overwrite=overwrite) as w:
        for obs in survey(robot, cfg):
            w.write(obs.to_frame(), true_world_from_camera=obs.true_world_from_camera if noisy else None)
            if bar is not None:
                bar.update(1)
        w.meta["path_length_m"] = round(robot.path_length, 3)
        w.meta["collisions"] = robot.collisions
    if bar is not None:
        bar.close()
    return Path(out)


def _jsonable(d):
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    return d


__all__ = ["SurveyConfig", "survey", "record_survey"]
