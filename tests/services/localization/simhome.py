"""A small generated home as a localization test fixture (test helper, not product code).

The simulator generates a 2-room, 30 m^2 home; its robot surveys it (RGB-D + poses + instance ids at
a small resolution); the "map" is made of Gaussians back-projected from the survey's pixels (what the
mapping service's seeding does before any optimisation), each labelled with the instance id of the
pixel it came from. Goal images come from the simulator's IIN goal sampler (viewpoints 0.5-2 m from
the object, 0.78-1.56 m high, HFOV 60-120 deg), which no survey frame took.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.gaussians import GaussianMap


@dataclass
class SimHome:
    scene: object
    gmap: GaussianMap
    instance: np.ndarray  # [N] object id per Gaussian (-1: walls, floor, ...)
    keyframes: list  # (rgb, depth, K, world_from_camera, name)


def build_sim_home(seed: int = 2, width: int = 160, height: int = 120, every: int = 3, voxel: float = 0.04,
                   stride: int = 2) -> SimHome:
    from services.sim.home import HomeConfig, generate_home
    from services.sim.robot import Robot, RobotConfig
    from services.sim.survey import SurveyConfig, survey

    scene = generate_home(seed, HomeConfig(rooms=2, area_m2=30.0))
    rc = RobotConfig(image_width=width, image_height=height, hfov_deg=79.0)
    robot = Robot(scene, rc)
    obs = list(survey(robot, SurveyConfig(spacing=1.4, ids=True)))
    obs = obs[::every]
    pts, cols, inst, scl = [], [], [], []
    kfs = []
    for i, o in enumerate(obs):
        kfs.append((o.rgb, o.depth, o.K, o.world_from_camera, f"kf{i}"))
        d = o.depth[::stride, ::stride]
        v, u = np.nonzero(d > 0)
        z = d[v, u].astype(np.float64)
        uu, vv = u * stride, v * stride
        K = o.K
        pc = np.stack([(uu - K[0, 2]) / K[0, 0] * z, (vv - K[1, 2]) / K[1, 1] * z, z], axis=1)
        T = o.world_from_camera
        pts.append(pc @ T[:3, :3].T + T[:3, 3])
        cols.append(o.rgb[vv, uu].astype(np.float64) / 255.0)
        inst.append(o.instance[vv, uu])
        scl.append(z * stride / K[0, 0] * 0.6)
    P = np.concatenate(pts)
    C = np.concatenate(cols)
    I = np.concatenate(inst)
    S = np.concatenate(scl)
    # one Gaussian per voxel (the first sample that fell into it)
    key = np.floor(P / voxel).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    P, C, I, S = P[first], C[first], I[first], np.clip(S[first], 0.01, 0.05)
    gmap = GaussianMap.from_activated(P, C, S, opacities=0.9)
    return SimHome(scene, gmap, I.astype(np.int64), kfs)


def goal_images(home: SimHome, object_id: int, n: int, seed: int = 0, size: int = 256):
    """``n`` IIN-style goal images of one object: [(rgb, K, world_from_camera)]."""
    from services.sim.episodes import EpisodeConfig, object_image_goals

    obj = home.scene.object(object_id)
    cfg = EpisodeConfig(image_size=size)
    rng = np.random.default_rng(seed)
    out = []
    for ig in object_image_goals(home.scene, obj, cfg, rng, n):
        r = ig.render(home.scene)
        out.append((r.rgb, ig.K(), ig.world_from_camera()))
    return out


def same_class_pair(home: SimHome, category: str = "chair", min_gaussians: int = 150) -> list[int]:
    """Two instances of ``category`` that the survey observed well (>= ``min_gaussians`` each): the best
    observed one and the best observed one of a *different* model (shape / material), else of the
    same model; [] when the home has no such pair."""
    objs = [o for o in home.scene.objects if o.category == category]
    seen = sorted(((int(np.count_nonzero(home.instance == o.id)), o) for o in objs), key=lambda t: -t[0])
    seen = [(n, o) for n, o in seen if n >= min_gaussians]
    if len(seen) < 2:
        return []
    first = seen[0][1]
    other = [o for _, o in seen[1:] if o.description != first.description] or [o for _, o in seen[1:]]
    return [first.id, other[0].id]


__all__ = ["SimHome", "build_sim_home", "goal_images", "same_class_pair", "math"]
