"""Instance ImageNav episodes: sampling on a scene, and Habitat's JSON schema in and out.

In memory everything is REP-103 (x forward, y left, z up, metres; floor at z = 0):

* :class:`ViewPoint`: an agent base position on the floor + heading from which the goal object is
  visible (``iou`` as habitat-lab defines it: IoU of the object's pixels and a centred rectangle
  of half the image size, rendered from the agent camera turned toward the object);
* :class:`ImageGoal`: a goal camera (optical ``world_from_camera`` as position + xyzw), HFOV, size,
  and the coverages measured when it was sampled;
* :class:`Goal`: one object (or one view for image-goal episodes) with its view points and images;
* :class:`Episode`: start pose, goal key, goal image index, geodesic start distance.

On disk (:meth:`EpisodeSet.save` / :meth:`EpisodeSet.load`, ``.json`` or ``.json.gz``) the file is
habitat-lab's ``InstanceImageNav-v1`` schema (``episodes`` + ``goals`` keyed ``<scene>_<object_id>``)
in Habitat's y-up world: points via :func:`shared.geometry.rep103_to_habitat_points`, agent
rotations via :func:`shared.geometry.rep103_to_habitat_quat_xyzw`, and goal-camera rotations as
Habitat sensor rotations (an OpenGL camera: x right, y up, looking along -z), so real Habitat
episode files load too.

Sampling (:func:`sample_episodes`) follows the HM3D IIN v3 statistics: 512x512 goal images, HFOV
60-120 deg, camera 0.78-1.56 m above the floor and 0.5-2.0 m (horizontally) from the object
centre, object_coverage >= 0.7 (visible object pixels / pixels of the object rendered alone on an
unbounded image plane) and frame_coverage >= 0.025 (visible object pixels / image pixels), both
measured on instance renders at ``coverage_scale`` of the image size. Starts lie at a geodesic
distance of ``start_distance_range`` from the nearest view point on the agent's free space,
preferably in another room and along a path that is not a straight line.
"""

from __future__ import annotations

import gzip
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared.categories import GOAL_CATEGORIES
from services.sim.navigation import FreeSpace, GeodesicField
from services.sim.scene import Scene, SceneObject
from shared.geometry import (
    HABITAT_FROM_REP103,
    REP103_FROM_HABITAT,
    camera_pose_from_base,
    habitat_to_rep103_points,
    habitat_to_rep103_quat_xyzw,
    intrinsics_from_hfov,
    pose_to_matrix,
    quat_xyzw_from_yaw,
    quat_xyzw_to_rotmat,
    rep103_to_habitat_points,
    rep103_to_habitat_quat_xyzw,
    rotmat_to_quat_xyzw,
    yaw_from_quat_xyzw,
)

# optical camera (x right, y down, z forward) <-> OpenGL camera (x right, y up, z backward)
GL_FROM_OPTICAL = np.diag([1.0, -1.0, -1.0])
DATASET_TYPE = "InstanceImageNav-v1"


class EpisodeError(RuntimeError):
    """Episodes cannot be made or read (no goal objects, no free space, malformed file, ...)."""


# ============================================================================================ types
@dataclass
class ViewPoint:
    position: list[float]
    yaw: float
    iou: float | None = None


@dataclass
class ImageGoal:
    """A goal camera: ``position`` (m) and ``rotation`` (xyzw) of the optical ``world_from_camera``."""

    position: list[float]
    rotation: list[float]
    hfov: float
    width: int = 512
    height: int = 512
    frame_coverage: float | None = None
    object_coverage: float | None = None

    def world_from_camera(self) -> np.ndarray:
        return pose_to_matrix(self.position, self.rotation)

    def K(self) -> np.ndarray:
        return intrinsics_from_hfov(self.width, self.height, self.hfov)

    def render(self, scene: Scene, ids: bool = False):
        """The goal image (:class:`~services.sim.scene.RenderResult`) rendered in ``scene``."""
        return scene.render(self.K(), self.width, self.height, self.world_from_camera(), ids=ids)


@dataclass
class Goal:
    key: str
    object_id: str
    object_category: str | None
    position: list[float]
    view_points: list[ViewPoint] = field(default_factory=list)
    image_goals: list[ImageGoal] = field(default_factory=list)
    object_surface_area: float | None = None
    room_id: str | None = None
    room_name: str | None = None


@dataclass
class Episode:
    episode_id: str
    scene_id: str
    start_position: list[float]
    start_yaw: float
    goal_object_id: str
    goal_image_id: int
    object_category: str | None
    geodesic_distance: float
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def goal_key(self) -> str:
        return goal_key(self.scene_id, self.goal_object_id)

    @property
    def start_xy(self) -> np.ndarray:
        return np.asarray(self.start_position[:2], np.float64)


def goal_key(scene_id: str, object_id: str) -> str:
    """habitat-lab's goal key: ``basename(scene_id)`` without ``.glb`` / ``.basis``, ``_``, object id."""
    sid = os.path.basename(scene_id)
    for ext in (".glb", ".basis"):
        if sid.endswith(ext):
            sid = sid[: -len(ext)]
    return f"{sid}_{object_id}"


# ===================================================================== habitat conversion (the edge)
def _hab_point(p) -> list[float]:
    return [float(v) for v in rep103_to_habitat_points(np.asarray(p, np.float64))]


def _rep_point(p) -> list[float]:
    return [float(v) for v in habitat_to_rep103_points(np.asarray(p, np.float64))]


def _hab_agent_rot(yaw: float) -> list[float]:
    return [float(v) for v in rep103_to_habitat_quat_xyzw(quat_xyzw_from_yaw(yaw))]


def _rep_agent_yaw(q) -> float:
    return yaw_from_quat_xyzw(habitat_to_rep103_quat_xyzw(np.asarray(q, np.float64)))


def camera_rotation_to_habitat(q_world_from_optical) -> list[float]:
    """xyzw of a Habitat sensor rotation (y-up world, OpenGL camera) from our optical camera's."""
    R = quat_xyzw_to_rotmat(q_world_from_optical)
    return [float(v) for v in rotmat_to_quat_xyzw(HABITAT_FROM_REP103 @ R @ GL_FROM_OPTICAL)]


def camera_rotation_from_habitat(q_habitat_sensor) -> list[float]:
    """Inverse of :func:`camera_rotation_to_habitat`."""
    R = quat_xyzw_to_rotmat(q_habitat_sensor)
    return [float(v) for v in rotmat_to_quat_xyzw(REP103_FROM_HABITAT @ R @ GL_FROM_OPTICAL)]


def _opt(v, conv=float):
    return None if v is None else conv(v)


@dataclass
class EpisodeSet:
    """Episodes and their goals (keyed by :func:`goal_key`)."""

    episodes: list[Episode]
    goals: dict[str, Goal]
    meta: dict[str, Any] = field(default_factory=dict)

    def goal_of(self, ep: Episode) -> Goal:
        try:
            return self.goals[ep.goal_key]
        except KeyError:
            raise EpisodeError(f"episode {ep.episode_id} refers to missing goal {ep.goal_key}") from None

    def image_goal_of(self, ep: Episode) -> ImageGoal:
        g = self.goal_of(ep)
        if not 0 <= ep.goal_image_id < len(g.image_goals):
            raise EpisodeError(f"episode {ep.episode_id}: goal_image_id {ep.goal_image_id} out of range")
        return g.image_goals[ep.goal_image_id]

    # ---------------------------------------------------------------------------------- habitat
    def to_habitat(self) -> dict[str, Any]:
        goals = {}
        for k, g in self.goals.items():
            goals[k] = {
                "position": _hab_point(g.position), "radius": None, "object_id": g.object_id,
                "object_name": None if g.object_category is None else f"{g.object_category}_{g.object_id}",
                "object_name_id": None, "object_category": g.object_category, "room_id": g.room_id, "room_name": g.room_name,
                "view_points": [{"agent_state": {"position": _hab_point(v.position), "rotation": _hab_agent_rot(v.yaw)},
                                 "iou": v.iou} for v in g.view_points],
                "image_goals": [{"position": _hab_point(ig.position), "rotation": camera_rotation_to_habitat(ig.rotation),
                                 "hfov": float(ig.hfov), "image_dimensions": [int(ig.height), int(ig.width)],
                                 "frame_coverage": ig.frame_coverage, "object_coverage": ig.object_coverage}
                                for ig in g.image_goals],
                "object_surface_area": g.object_surface_area,
            }
        eps = []
        for e in self.episodes:
            eps.append({
                "episode_id": e.episode_id, "scene_id": e.scene_id, "scene_dataset_config": "default",
                "additional_obj_config_paths": [], "start_position": _hab_point(e.start_position),
                "start_rotation": _hab_agent_rot(e.start_yaw), "info": {"geodesic_distance": e.geodesic_distance, **e.info},
                "goals": [], "start_room": None, "shortest_paths": None, "goal_object_id": e.goal_object_id,
                "goal_image_id": int(e.goal_image_id), "object_category": e.object_category,
            })
        return {"episodes": eps, "goals": goals, "gsm": {**self.meta, "dataset_type": DATASET_TYPE,
                                                          "frame": "Habitat y-up world (converted from REP-103 at write)"}}

    @classmethod
    def from_habitat(cls, d: dict[str, Any]) -> "EpisodeSet":
        if not isinstance(d, dict) or "episodes" not in d:
            raise EpisodeError("not an episode file: no 'episodes' list")
        try:
            goals = {}
            for k, g in d.get("goals", {}).items():
                vps = [ViewPoint(_rep_point(v["agent_state"]["position"]), _rep_agent_yaw(v["agent_state"]["rotation"]),
                                 _opt(v.get("iou"))) for v in (g.get("view_points") or [])]
                igs = []
                for ig in g.get("image_goals") or []:
                    H, W = (int(x) for x in ig["image_dimensions"])
                    igs.append(ImageGoal(_rep_point(ig["position"]), camera_rotation_from_habitat(ig["rotation"]), float(ig["hfov"]),
                                         width=W, height=H, frame_coverage=_opt(ig.get("frame_coverage")),
                                         object_coverage=_opt(ig.get("object_coverage"))))
                goals[k] = Goal(k, str(g["object_id"]), g.get("object_category"), _rep_point(g["position"]), vps, igs,
                                _opt(g.get("object_surface_area")), _opt(g.get("room_id"), str), g.get("room_name"))
            eps = []
            for e in d["episodes"]:
                info = dict(e.get("info") or {})
                geo = float(info.pop("geodesic_distance", float("nan")))
                eps.append(Episode(str(e["episode_id"]), str(e["scene_id"]), _rep_point(e["start_position"]),
                                   _rep_agent_yaw(e["start_rotation"]), str(e["goal_object_id"]), int(e["goal_image_id"]),
                                   e.get("object_category"), geo, info))
        except (KeyError, TypeError, ValueError) as exc:
            raise EpisodeError(f"malformed Instance ImageNav episode file: {type(exc).__name__}: {exc}") from exc
        out = cls(eps, goals, dict(d.get("gsm") or {}))
        for e in eps:
            if e.goal_key not in goals:
                raise EpisodeError(f"episode {e.episode_id} refers to goal {e.goal_key}, which the file lacks")
        return out

    def save(self, path: str | Path) -> Path:
        from shared.fsutil import atomic_write_bytes

        p = Path(path)
        data = json.dumps(self.to_habitat()).encode()
        if p.name.endswith(".gz"):
            data = gzip.compress(data, mtime=0)
        atomic_write_bytes(p, data)
        return p

    @classmethod
    def load(cls, path: str | Path) -> "EpisodeSet":
        p = Path(path)
        if not p.is_file():
            raise EpisodeError(f"episode file {p} does not exist")
        raw = p.read_bytes()
        try:
            if raw[:2] == b"\x1f\x8b":
                raw = gzip.decompress(raw)
            d = json.loads(raw)
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise EpisodeError(f"{p} is not (gzipped) JSON: {exc}") from exc
        return cls.from_habitat(d)


# ========================================================================================= sampling
@dataclass
class EpisodeConfig:
    """Sampling parameters (defaults: HM3D IIN v3 statistics and the HM3D v2 embodiment)."""

    success_distance: float = 1.0
    robot_radius: float = 0.17
    robot_height: float = 1.41
    camera_height: float = 1.31
    cell_size: float = 0.05
    view_point_max_dist: float = 1.0
    view_point_spacing: float = 0.25
    view_render: tuple[int, int] = (64, 48)
    view_hfov: float = 79.0
    images_per_goal: int = 3
    image_size: int = 512
    hfov_range: tuple[float, float] = (60.0, 120.0)
    camera_height_range: tuple[float, float] = (0.78, 1.56)
    distance_range: tuple[float, float] = (0.5, 2.0)
    min_object_coverage: float = 0.7
    min_frame_coverage: float = 0.025
    coverage_scale: float = 0.5
    max_image_attempts: int = 200
    start_distance_range: tuple[float, float] = (3.0, 30.0)
    other_room_prob: float = 0.7
    min_geodesic_ratio: float = 1.05
    categories: tuple[str, ...] = GOAL_CATEGORIES


def _free_space(scene: Scene, cfg: EpisodeConfig) -> FreeSpace:
    return scene.free_space(cell_size=cfg.cell_size, radius=cfg.robot_radius, height=cfg.robot_height)


def _iou_centre(mask: np.ndarray) -> float:
    H, W = mask.shape
    rect = np.zeros_like(mask)
    rect[H // 4: H - H // 4, W // 4: W - W // 4] = True
    inter = (mask & rect).sum()
    union = (mask | rect).sum()
    return float(inter / union) if union else 0.0


def object_view_points(scene: Scene, obj: SceneObject, cfg: EpisodeConfig, region: np.ndarray | None = None) -> list[ViewPoint]:
    """Free positions within ``view_point_max_dist`` of the object's footprint (on a
    ``view_point_spacing`` lattice) from which the agent camera, turned toward it, sees it."""
    fs = _free_space(scene, cfg)
    X, Y = fs.grid.cell_centres()
    lo, hi = np.asarray(obj.bbox_min), np.asarray(obj.bbox_max)
    dx = np.maximum(np.maximum(lo[0] - X, X - hi[0]), 0.0)
    dy = np.maximum(np.maximum(lo[1] - Y, Y - hi[1]), 0.0)
    near = np.hypot(dx, dy) <= cfg.view_point_max_dist
    step = max(1, int(round(cfg.view_point_spacing / fs.cell_size)))
    lattice = np.zeros_like(near)
    lattice[::step, ::step] = True
    cand = fs.free & near & lattice & (region if region is not None else True)
    r, c = np.nonzero(cand)
    if len(r) == 0:
        return []
    xy = fs.grid.cell_to_world(r, c)
    ctr = np.asarray(obj.center)
    w, h = cfg.view_render
    K = intrinsics_from_hfov(w, h, cfg.view_hfov)
    poses, yaws = [], []
    for p in xy:
        d = ctr[:2] - p
        yaw = math.atan2(d[1], d[0])
        pitch = float(np.clip(math.atan2(ctr[2] - (scene.floor_z + cfg.camera_height), max(1e-3, np.hypot(*d))), -1.0, 0.5))
        poses.append(camera_pose_from_base(p[0], p[1], yaw, scene.floor_z + cfg.camera_height, pitch))
        yaws.append(yaw)
    out = []
    for k0 in range(0, len(poses), 256):
        inst = scene.render_ids_batch(K, w, h, np.asarray(poses[k0:k0 + 256]))
        for k, im in enumerate(inst):
            m = im == obj.id
            if m.sum() >= 2:
                i = k0 + k
                out.append(ViewPoint([float(xy[i, 0]), float(xy[i, 1]), scene.floor_z], float(yaws[i]), round(_iou_centre(m), 5)))
    return out


def measure_coverage(scene: Scene, obj_id: int, K: np.ndarray, width: int, height: int, T: np.ndarray,
                     bbox_min, bbox_max) -> tuple[float, float] | None:
    """``(frame_coverage, object_coverage)`` of object ``obj_id`` in a view, or None when the object
    reaches behind the camera (its coverage is then not defined)."""
    corners = np.array([[x, y, z] for x in (bbox_min[0], bbox_max[0]) for y in (bbox_min[1], bbox_max[1])
                        for z in (bbox_min[2], bbox_max[2])])
    Tinv = np.linalg.inv(T)
    pc = corners @ Tinv[:3, :3].T + Tinv[:3, 3]
    if pc[:, 2].min() <= 0.05:
        return None
    r = scene.render(K, width, height, T, rgb=False, ids=True)
    vis = int((r.instance == obj_id).sum())
    if vis == 0:
        return 0.0, 0.0
    uv = np.stack([K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2], K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]], 1)
    u0 = int(math.floor(min(0.0, uv[:, 0].min()))) - 2
    v0 = int(math.floor(min(0.0, uv[:, 1].min()))) - 2
    u1 = int(math.ceil(max(width - 1.0, uv[:, 0].max()))) + 2
    v1 = int(math.ceil(max(height - 1.0, uv[:, 1].max()))) + 2
    cw, ch = u1 - u0 + 1, v1 - v0 + 1
    if cw * ch > 64 * width * height:
        return vis / float(width * height), 0.0  # mostly out of view: coverage far below any threshold
    Kc = K.copy()
    Kc[0, 2] -= u0
    Kc[1, 2] -= v0
    total = int(scene.render_object_mask(obj_id, Kc, cw, ch, T).sum())
    return vis / float(width * height), (min(1.0, vis / total) if total else 0.0)


def object_image_goals(scene: Scene, obj: SceneObject, cfg: EpisodeConfig, rng: np.random.Generator, n: int,
                       region: np.ndarray | None = None) -> list[ImageGoal]:
    """Up to ``n`` goal cameras of an object satisfying the v3 constraints (module docstring)."""
    fs = _free_space(scene, cfg)
    X, Y = fs.grid.cell_centres()
    ctr = np.asarray(obj.center)
    d = np.hypot(X - ctr[0], Y - ctr[1])
    ring = fs.free & (d >= cfg.distance_range[0]) & (d <= cfg.distance_range[1])
    if region is not None:
        ring &= region
    r, c = np.nonzero(ring)
    if len(r) == 0:
        return []
    cells = fs.grid.cell_to_world(r, c)
    S = max(32, int(round(cfg.image_size * cfg.coverage_scale)))
    q = 64
    out: list[ImageGoal] = []
    for _ in range(cfg.max_image_attempts):
        if len(out) >= n:
            break
        p = cells[int(rng.integers(len(cells)))] + (rng.random(2) - 0.5) * fs.cell_size
        horiz = float(np.hypot(*(ctr[:2] - p)))
        if not (cfg.distance_range[0] <= horiz <= cfg.distance_range[1]):
            continue
        h = float(rng.uniform(*cfg.camera_height_range))
        hfov = float(rng.uniform(*cfg.hfov_range))
        yaw = math.atan2(ctr[1] - p[1], ctr[0] - p[0]) + float(rng.uniform(-1, 1)) * 0.25 * math.radians(hfov) / 2
        pitch = math.atan2(ctr[2] - (scene.floor_z + h), max(horiz, 1e-3)) + float(rng.uniform(-0.08, 0.08))
        pitch = float(np.clip(pitch, -1.2, 1.2))
        T = camera_pose_from_base(float(p[0]), float(p[1]), yaw, scene.floor_z + h, pitch)
        # quick screen at low resolution
        Kq = intrinsics_from_hfov(q, q, hfov)
        inst = scene.render(Kq, q, q, T, rgb=False, ids=True).instance
        if (inst == obj.id).mean() < 0.5 * cfg.min_frame_coverage:
            continue
        Ks = intrinsics_from_hfov(S, S, hfov)
        cov = measure_coverage(scene, obj.id, Ks, S, S, T, obj.bbox_min, obj.bbox_max)
        if cov is None:
            continue
        fc, oc = cov
        if fc < cfg.min_frame_coverage or oc < cfg.min_object_coverage:
            continue
        pos, quat = T[:3, 3], rotmat_to_quat_xyzw(T[:3, :3])
        out.append(ImageGoal([float(v) for v in pos], [float(v) for v in quat], round(hfov, 4), cfg.image_size, cfg.image_size,
                             round(fc, 5), round(oc, 5)))
    return out


def view_image_goal(scene: Scene, cfg: EpisodeConfig, rng: np.random.Generator, region: np.ndarray,
                    tries: int = 200) -> tuple[ImageGoal, ViewPoint] | None:
    """An image goal for a scene without objects: a camera at a free position whose view is
    informative (>= 95 % valid depth, median depth 1-6 m)."""
    fs = _free_space(scene, cfg)
    r, c = np.nonzero(fs.free & region)
    if len(r) == 0:
        return None
    q = 64
    for _ in range(tries):
        k = int(rng.integers(len(r)))
        p = fs.grid.cell_to_world(r[k], c[k])
        h = float(rng.uniform(*cfg.camera_height_range))
        hfov = float(rng.uniform(*cfg.hfov_range))
        yaw = float(rng.uniform(-math.pi, math.pi))
        pitch = float(rng.uniform(-0.35, 0.15))
        T = camera_pose_from_base(float(p[0]), float(p[1]), yaw, scene.floor_z + h, pitch)
        dep = scene.render(intrinsics_from_hfov(q, q, hfov), q, q, T, rgb=False, ids=False).depth
        valid = dep > 0
        if valid.mean() < 0.95 or not (1.0 <= float(np.median(dep[valid])) <= 6.0):
            continue
        quat = rotmat_to_quat_xyzw(T[:3, :3])
        ig = ImageGoal([float(v) for v in T[:3, 3]], [float(v) for v in quat], round(hfov, 4), cfg.image_size, cfg.image_size)
        return ig, ViewPoint([float(p[0]), float(p[1]), scene.floor_z], yaw, None)
    return None


def goal_distance_field(scene: Scene, goal: Goal, cfg: EpisodeConfig | None = None) -> GeodesicField:
    """Geodesic distance field (m) to the goal's view points on the agent's free space."""
    cfg = cfg or EpisodeConfig()
    fs = _free_space(scene, cfg)
    if not goal.view_points:
        raise EpisodeError(f"goal {goal.key} has no view points")
    return fs.geodesic_from(goal_xy=np.array([v.position[:2] for v in goal.view_points]))


def _room_index(scene: Scene, xy: np.ndarray) -> np.ndarray:
    out = np.full(len(xy), -1, np.int64)
    for room in scene.rooms:
        x0, y0, x1, y1 = room.rect
        m = (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1) & (out < 0)
        out[m] = room.id
    return out


def _sample_start(scene: Scene, fs: FreeSpace, field_: GeodesicField, goal: Goal, goal_room: int, cfg: EpisodeConfig,
                  rng: np.random.Generator) -> tuple[np.ndarray, float] | None:
    D = field_.distance
    lo, hi = cfg.start_distance_range
    mask = np.isfinite(D) & (D >= lo) & (D <= hi)
    r, c = np.nonzero(mask)
    if len(r) == 0:
        return None
    xy = fs.grid.cell_to_world(r, c)
    geo = D[r, c]
    vp = np.array([v.position[:2] for v in goal.view_points])
    eu = np.sqrt(((xy[:, None, :] - vp[None, :, :]) ** 2).sum(-1)).min(1) if len(vp) <= 400 else np.hypot(*(xy - vp.mean(0)).T)
    ratio_ok = geo >= cfg.min_geodesic_ratio * np.maximum(eu, 1e-6)
    rooms = _room_index(scene, xy)
    other = rooms != goal_room if goal_room >= 0 else np.zeros(len(xy), bool)
    tiers = []
    if rng.random() < cfg.other_room_prob:
        tiers.append(other & ratio_ok)
        tiers.append(other)
    tiers += [ratio_ok, np.ones(len(xy), bool)]
    for t in tiers:
        idx = np.flatnonzero(t)
        if len(idx):
            k = int(idx[int(rng.integers(len(idx)))])
            return xy[k], float(field_.at(xy[k]))
    return None


def sample_episodes(scene: Scene, count: int, seed: int = 0, config: EpisodeConfig | None = None,
                    progress: bool = False) -> EpisodeSet:
    """``count`` Instance ImageNav episodes in ``scene`` (deterministic in seed and config).

    Goal objects are the scene's objects of ``config.categories`` (in a seeded order, episodes
    spread over them); a scene without such objects (a scanned mesh) gets image-goal episodes
    whose single view point is the goal camera's floor position. Every episode's start is on the
    same free-space component as its goal's view points (a path exists).
    """
    cfg = config or EpisodeConfig()
    if count < 1:
        raise EpisodeError("count must be >= 1")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xE915]))
    fs = _free_space(scene, cfg)
    region = fs.largest_component()
    objs = [o for o in scene.objects if o.category in cfg.categories]
    order = [objs[i] for i in rng.permutation(len(objs))]
    goals: dict[str, Goal] = {}
    fields: dict[str, GeodesicField] = {}
    bad: set[str] = set()
    episodes: list[Episode] = []
    scene_id = scene.name
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=count, desc="episodes", unit="ep")
    k = 0
    n_view = 0
    guard = 0
    while len(episodes) < count:
        guard += 1
        if guard > 50 * count + 10 * max(1, len(order)):
            raise EpisodeError(f"could only make {len(episodes)} of {count} episodes in {scene_id}")
        if order:
            live = [o for o in order if str(o.id) not in bad]
            if not live:
                raise EpisodeError(f"no object of {cfg.categories} in {scene_id} has view points, goal images and a start")
            obj = live[k % len(live)]
            k += 1
            oid = str(obj.id)
            key = goal_key(scene_id, oid)
            if key not in goals:
                vps = object_view_points(scene, obj, cfg, region)
                igs = object_image_goals(scene, obj, cfg, rng, cfg.images_per_goal, region) if vps else []
                if not vps or not igs:
                    bad.add(oid)
                    continue
                room = scene.rooms[obj.room_id] if 0 <= obj.room_id < len(scene.rooms) else None
                goals[key] = Goal(key, oid, obj.category, [float(v) for v in obj.center], vps, igs, round(obj.surface_area, 5),
                                  None if room is None else str(room.id), None if room is None else room.type)
            goal = goals[key]
            goal_room = obj.room_id
        else:
            made = view_image_goal(scene, cfg, rng, region)
            if made is None:
                raise EpisodeError(f"{scene_id}: no informative goal view found")
            ig, vp = made
            oid = f"view{n_view}"
            n_view += 1
            key = goal_key(scene_id, oid)
            goal = Goal(key, oid, None, list(ig.position), [vp], [ig])
            goals[key] = goal
            room = scene.room_at(*vp.position[:2])
            goal_room = -1 if room is None else room.id
        if key not in fields:
            fields[key] = goal_distance_field(scene, goal, cfg)
        st = _sample_start(scene, fs, fields[key], goal, goal_room, cfg, rng)
        if st is None:
            if order:
                bad.add(goal.object_id)
            else:
                del goals[key]
            continue
        xy, geo = st
        if not math.isfinite(geo):
            continue
        yaw = float(rng.uniform(-math.pi, math.pi))
        gi = int(rng.integers(len(goal.image_goals)))
        eu = float(np.min(np.hypot(*(np.array([v.position[:2] for v in goal.view_points]) - xy).T)))
        episodes.append(Episode(str(len(episodes)), scene_id, [float(xy[0]), float(xy[1]), scene.floor_z], yaw, goal.object_id, gi,
                                goal.object_category, round(geo, 5), {"euclidean_distance": round(eu, 5)}))
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    used = {e.goal_key for e in episodes}
    meta = {"generator": "gsm-episodes/1", "seed": int(seed), "scene": scene_id,
            "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.__dict__.items()},
            "success_distance": cfg.success_distance}
    return EpisodeSet(episodes, {k: g for k, g in goals.items() if k in used}, meta)


def write_goal_images(scene: Scene, eps: EpisodeSet, out_dir: str | Path) -> list[Path]:
    """Render every goal image to ``out_dir/<goal_key>_<k>.png``; returns the paths."""
    import cv2

    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    paths = []
    for key, g in eps.goals.items():
        for k, ig in enumerate(g.image_goals):
            rgb = ig.render(scene).rgb
            p = d / f"{key}_{k}.png"
            if not cv2.imwrite(str(p), rgb[:, :, ::-1]):
                raise EpisodeError(f"could not write {p}")
            paths.append(p)
    return paths


__all__ = ["Episode", "EpisodeSet", "EpisodeConfig", "EpisodeError", "Goal", "ImageGoal", "ViewPoint", "sample_episodes",
           "object_view_points", "object_image_goals", "measure_coverage", "goal_distance_field", "goal_key",
           "camera_rotation_to_habitat", "camera_rotation_from_habitat", "write_goal_images"]
