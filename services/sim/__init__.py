"""The GauScoreMap simulator: procedural homes (or scanned meshes), an HM3D-style robot, Instance
ImageNav episodes and metrics, survey recordings.

Conventions: REP-103 world (x forward, y left, z up, metres), floor at z = 0, optical cameras
(x right, y down, z forward), ``world_from_camera`` 4x4, RGB uint8, depth float32 metres (0 = invalid).

>>> from services.sim import generate_home, Scene, Robot, RobotConfig, sample_episodes
>>> scene = generate_home(seed=3)                      # or Scene.load(dir) / Scene.from_mesh(ply)
>>> r = scene.render(K, 320, 240, world_from_camera)   # RenderResult(rgb, depth, instance, semantic)
>>> fs = scene.free_space(cell_size=0.05, radius=0.17) # FreeSpace(grid, free, navigable, occupied)
>>> robot = Robot(scene, RobotConfig(image_width=320, image_height=240, hfov_deg=79))
>>> robot.step_discrete("move_forward"); obs = robot.observe()
>>> eps = sample_episodes(scene, count=10, seed=0)     # EpisodeSet (Habitat IIN JSON via .save/.load)

Modules: :mod:`.scene` (Scene, rendering, persistence), :mod:`.home` (generator),
:mod:`.furniture` (object models), :mod:`.textures` (materials), :mod:`.navigation` (free space,
geodesics, coverage), :mod:`.robot`, :mod:`.episodes`, :mod:`.metrics`, :mod:`.survey`,
:mod:`.categories`, :mod:`.env` (a Habitat-like episode runner); ``cli.py`` and ``node.py`` are the command line and the Zenoh wiring.
"""

from shared.categories import GOAL_CATEGORIES, SEMANTIC_CLASSES, SEMANTIC_ID, semantic_id
from services.sim.episodes import (
    Episode,
    EpisodeConfig,
    EpisodeError,
    EpisodeSet,
    Goal,
    ImageGoal,
    ViewPoint,
    goal_distance_field,
    sample_episodes,
)
from services.sim.env import EnvReset, EnvStep, IINEnv
from services.sim.home import HomeConfig, HomeError, generate_home
from services.sim.metrics import AgentStep, EpisodeContext, Measurements, evaluate_trajectory
from services.sim.navigation import FreeSpace, GeodesicField, NavigationError
from services.sim.robot import DepthNoise, Observation, PoseNoise, Robot, RobotConfig, RobotError, StepResult
from services.sim.scene import RenderResult, Room, Scene, SceneError, SceneObject, scene_from_arrays
from services.sim.survey import SurveyConfig, record_survey, survey
from services.sim.textures import Material


def load_scene(path, up: str = "z") -> Scene:
    """A scene from a folder written by :meth:`Scene.save` or from a mesh file (PLY/OBJ/GLB...)."""
    from pathlib import Path

    p = Path(path)
    if p.is_dir():
        return Scene.load(p)
    if p.is_file():
        return Scene.from_mesh(p, up=up)
    raise SceneError(f"{p} is neither a scene folder nor a mesh file")


__all__ = [
    "Scene", "SceneObject", "Room", "RenderResult", "SceneError", "scene_from_arrays", "load_scene", "Material",
    "generate_home", "HomeConfig", "HomeError",
    "FreeSpace", "GeodesicField", "NavigationError",
    "Robot", "RobotConfig", "RobotError", "Observation", "StepResult", "DepthNoise", "PoseNoise",
    "sample_episodes", "Episode", "EpisodeSet", "EpisodeConfig", "EpisodeError", "Goal", "ImageGoal", "ViewPoint",
    "goal_distance_field", "IINEnv", "EnvReset", "EnvStep",
    "Measurements", "EpisodeContext", "AgentStep", "evaluate_trajectory",
    "SurveyConfig", "survey", "record_survey",
    "GOAL_CATEGORIES", "SEMANTIC_CLASSES", "SEMANTIC_ID", "semantic_id",
]
