"""``gsm eval iin``: full Instance ImageNav episodes on generated homes, several methods on the same
episodes, the map built once per home and reused across its episodes (as in the paper).

Per home: generate it, sample episodes, start every service as a process, explore over Zenoh, finalize
the map (lifting and per-map training follow in the services), then for every episode and method: put
the simulated robot at the episode's start (``sim.reset``), localize the goal image (``map.localize``
with the method's name), drive with the planning service (``robot.navigate``) until it stops, and
score the trajectory with Habitat's metrics on the simulator's ground truth.

``gt_global`` skips localization and drives to the true object (the paper's "GT global localization");
``gt_region`` passes the true object position to the localizer (its "GT match").

**Resumable**: every finished home appends its episodes and stage times to ``<out>/progress/``
(``episodes.jsonl``, ``homes.jsonl``, fsync'ed); a rerun with the same ``--out`` skips the homes
listed there (``run.json`` holds the configuration: a different one is refused, more homes extend
the run) and redoes an interrupted home from its exploration, so that all methods of a home share one
map. A home whose services fail is reported and retried by the next rerun; the others go on.
Progress (per episode, per home, with an estimate of the time left) goes to stderr.

**Cost** (``report.md`` "Cost", ``report.json["cost"]``): per home, exploration + map / lift /
fine-tuning are paid once, then every (episode, method) costs a localization query and a drive.
The ``full`` preset (3-5 rooms, 1200 exploration steps, 320x240, the service's 180 s fine-tuning)
does not fit ~100 minutes for 10 homes x 10 episodes x 8 methods on a shared 2-core machine; the
``fast`` preset (:meth:`EvalConfig.fast`: 2-3 rooms, 600 steps, 160x120, 60 s fine-tuning, keyframes
every 0.4 m / 30 deg) keeps
>= 10 homes, 100 episodes and every method on every episode, trading smaller homes (shorter
episodes), coarser maps (fewer Gaussians from smaller images) and a shorter per-map fine-tuning
(a weaker scorer: ``gauscoremap`` vs ``no_finetune`` narrows) for time. The numbers measured are in
docs/benchmarks.md.

The ``iin`` preset (:meth:`EvalConfig.iin`) is the benchmark's own embodiment (the HM3D v3 agent's
360x640 HFOV 42 camera, 3-5 rooms) with counted budgets only; ``--mesh`` adds scanned meshes as homes
with goal objects from their geometry; every home's row reports its exploration coverage. See
docs/eval-iin.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.eval.demo import localization_errors
from services.eval.pipeline import Deployment, PipelineError, service_env
from services.eval.report import EpisodeResult, cpu_markdown, homes_markdown, write_report

METHODS = ["gauscoremap", "gaussnav", "retrieval", "no_global", "no_local", "no_finetune", "gt_region", "gt_global"]
TRAINED_METHODS = {"gauscoremap", "no_global", "no_finetune", "gt_region"}  # they read the map's trained scorer
LABELS = {
    "gauscoremap": "GauScoreMap", "gaussnav": "GaussNav-style", "no_global": "w.o. Global Semantic Scoring",
    "no_local": "w.o. Local Geometric Scoring", "no_finetune": "w.o. Finetuning", "gt_region": "w. GT Match",
    "gt_global": "w. GT Global Localization", "retrieval": "Retrieval (floor)",
}


@dataclass(frozen=True)
class EvalConfig:
    homes: int = 10
    episodes_per_home: int = 10
    first_seed: int = 100
    rooms: tuple[int, int] = (3, 5)
    explore_steps: int = 1200
    sim_size: tuple[int, int] = (320, 240)
    nav_max_steps: int = 500
    methods: tuple[str, ...] = tuple(METHODS)
    train_budget_s: float | None = None  # per-map scorer fine-tuning; None: the localization service's default
    keyframe_translation_m: float | None = None  # mapping's keyframe selection; None: its defaults
    keyframe_rotation_deg: float | None = None
    # fields below are left out of run.json while at their defaults (earlier runs resume)
    sim_hfov: float = 79.0
    train_steps: int | None = None  # per-map fine-tuning as a step count (with ``counted``)
    counted: bool = False  # every budget a count: the same maps, scorer and episodes on any machine
    map_opt_width: int | None = None  # mapping optimises keyframes downscaled to this width; None: its default
    stage_timeout_s: float = 1800.0  # a stage (exploration, map preparation) that takes longer has failed
    mesh_homes: tuple[str, ...] = ()  # scanned meshes (z-up) evaluated as extra homes, each in its own row

    @classmethod
    def quick(cls) -> "EvalConfig":
        return cls(homes=1, episodes_per_home=2, rooms=(2, 2), explore_steps=300, sim_size=(160, 120),
                   nav_max_steps=300, methods=("gauscoremap", "gaussnav", "gt_global"), train_budget_s=40.0)

    @classmethod
    def fast(cls, homes: int = 10, episodes_per_home: int = 10) -> "EvalConfig":
        """The full scale (>= 10 homes, >= 100 episodes, every method on every episode) at a fraction
        of the ``full`` preset's cost: smaller homes and images, fewer keyframes, a shorter
        fine-tuning (see the module docstring for the trade-off)."""
        return cls(homes=homes, episodes_per_home=episodes_per_home, rooms=(2, 3), explore_steps=600,
                   sim_size=(160, 120), nav_max_steps=400, train_budget_s=60.0, keyframe_translation_m=0.4,
                   keyframe_rotation_deg=30.0)

    @classmethod
    def iin(cls, homes: int = 10, episodes_per_home: int = 10) -> "EvalConfig":
        """The HM3D v3 Instance ImageNav embodiment: the agent's RGB-D camera (360 wide x 640 tall, HFOV
        42 deg; the body is the simulator's 1.41 m x 0.17 m with the camera at 1.31 m) for every
        observation, 3-5 rooms, and only counted budgets (:func:`counted_env`): 1200 exploration
        steps, 500 steps per drive, the mapper's steps per keyframe on keyframes downscaled to 180 px
        wide (half the camera's width), 600 fine-tuning steps (about the service's 180 s on a 2-core
        CPU). The goal images keep the benchmark's statistics (512x512, HFOV 60-120 deg)."""
        return cls(homes=homes, episodes_per_home=episodes_per_home, rooms=(3, 5), explore_steps=1200,
                   sim_size=(360, 640), sim_hfov=42.0, nav_max_steps=500, train_steps=600, counted=True,
                   map_opt_width=180, stage_timeout_s=4 * 3600.0)

    def service_env(self) -> dict[str, str]:
        """Settings of the services for this configuration (environment of their processes)."""
        if not self.counted:
            env = service_env(self.train_budget_s, self.keyframe_translation_m, self.keyframe_rotation_deg,
                              train_steps=self.train_steps)
        else:  # the step count is the budget; the time budget stays only as a guard against a hang
            env = {**service_env(COUNTED_GUARD_S, self.keyframe_translation_m, self.keyframe_rotation_deg,
                                 train_steps=self.train_steps, machine_independent=True), **counted_env()}
        from services.configuration import settings_env
        from services.lifting.config import LiftingSettings
        from services.sim.config import SimSettings

        # no goal is asked before the map is final, whose lifting is a full pass of its own: the live
        # previews would only cost CPU (their keyframes are encoded ahead, which the final lift reuses)
        env.update(settings_env(LiftingSettings, {"live": False}))
        env.update(settings_env(SimSettings, {"idle_rate_hz": SIM_IDLE_RATE_HZ}))
        if self.map_opt_width is not None:
            from services.mapping.config import MappingConfig

            env.update(settings_env(MappingConfig, {"optim.max_opt_width": self.map_opt_width}))
        return env


# A standing robot's frames while the map is prepared and between episodes: every service decodes
# each one (360x640 RGB-D, 1.6 MB), ~6 CPU-s per minute at 2 Hz across the processes; 0.5 Hz still
# beats the planner's shortest wait for a state (3 s), and every command or reset publishes at once.
SIM_IDLE_RATE_HZ = 0.5
COUNTED_GUARD_S = 86400.0  # wall-clock limits that stay in a counted run only guard against a hang
# The wall-clock limits of the exploration / mapping / training path beside the fine-tuning's time
# budget, made guards (never reached on a working machine) so that counts decide: the mapper's CPU
# cap per keyframe and its finalize drain (the map freezes only after every frame is fused), the
# planner's waits for the step's state and frame (a busy machine would otherwise drive and map on a
# stale frame). ``service_env(machine_independent=True)`` removes the live mapper's wall cap and drops.
COUNTED_MAPPING = {"optim.cpu_budget_per_keyframe_s": COUNTED_GUARD_S, "finalize_drain_s": COUNTED_GUARD_S}
COUNTED_PLANNING = {"step_timeout_s": 14.0,  # two misses (28 s) still end exploration ("no robot state")
                    "frame_wait_s": 10.0}


def counted_env() -> dict[str, str]:
    """The environment that turns the limits above into guards (variables of the services' settings)."""
    from services.configuration import settings_env
    from services.mapping.config import MappingConfig
    from services.planning.config import PlanningSettings

    return {**settings_env(MappingConfig, COUNTED_MAPPING), **settings_env(PlanningSettings, COUNTED_PLANNING)}


def run_episode(dep: Deployment, scene, eps, ep, method: str, goal_rgb: np.ndarray, cfg: EvalConfig) -> EpisodeResult:
    from services.eval.demo import episode_metrics
    from services.sim.metrics import target_on_goal_object
    from shared import keys
    from shared.messages import GoalQuery, Pose, TargetEstimate
    from shared.geometry import quat_xyzw_from_yaw

    goal = eps.goal_of(ep)
    ig = eps.image_goal_of(ep)
    start = (float(ep.start_position[0]), float(ep.start_position[1]), float(ep.start_yaw))
    st0 = dep.reset_robot(*start)
    time.sleep(0.3)  # the planner hears the new state too
    loc: dict = {}
    t0 = time.perf_counter()
    if method == "gt_global":
        target, extent = list(goal.position), None
        obj = next(o for o in scene.objects if str(o.id) == str(ep.goal_object_id))
        extent = (np.asarray(obj.bbox_max) - np.asarray(obj.bbox_min)).tolist()
        loc_ms, correct = 0.0, 1.0
        loc = {"position_error_m": math.nan, "rotation_error_deg": math.nan}
    else:
        q = GoalQuery(request_id=uuid.uuid4().hex[:12], map_id=dep.map_id, image=goal_rgb, method=method,
                      robot_pose=Pose(position=[start[0], start[1], 0.0], orientation=quat_xyzw_from_yaw(start[2]).tolist()),
                      hfov_deg=ig.hfov, oracle_position=list(goal.position) if method == "gt_region" else None)
        est: TargetEstimate = dep.bus.query(keys.key("map.localize", map_id=dep.map_id), q, TargetEstimate, timeout=300)
        loc_ms = (time.perf_counter() - t0) * 1e3
        target = list(est.target_position)
        region = next((c for c in est.candidates if c.region_id == est.region_id), None)
        extent = region.extent if region is not None else None
        loc = localization_errors(est.model_dump(mode="json"), ig)
        correct = target_on_goal_object(scene, ep, target)
    p0 = st0.world_from_base.position
    dep.trajectory.start((float(p0[0]), float(p0[1])), st0.step)
    nav = dep.navigate(target, extent, cfg.nav_max_steps)
    positions = dep.trajectory.stop()
    m = episode_metrics(scene, eps, ep, positions, stopped=nav["state"] == "arrived")
    return EpisodeResult(
        method=method, episode_id=ep.episode_id, scene_id=ep.scene_id, category=ep.object_category or "?",
        success=float(m["success"]), spl=float(m["spl"]), soft_spl=float(m["soft_spl"]),
        distance_to_goal_m=float(m["distance_to_goal"]), num_steps=int(m["num_steps"]),
        path_length_m=float(m["path_length_m"]), geodesic_m=float(m["geodesic_start_m"]),
        loc_position_error_m=loc["position_error_m"], loc_rotation_error_deg=loc["rotation_error_deg"],
        correct_instance=correct, localize_ms=loc_ms, timings_ms={"localize": loc_ms},
    )


class ResumeError(ValueError):
    """``--out`` holds a run with another configuration (the message names the differences)."""


RUN_FILE = "run.json"  # the configuration of the run in this folder
DONE_HOMES = "progress/homes.jsonl"  # one line per finished home (its stage times)
DONE_EPISODES = "progress/episodes.jsonl"  # one line per (episode, method) of the finished homes


def append_lines(path: Path, rows: list[dict]) -> None:
    """Append JSON lines and make them durable (a crash later keeps them)."""
    import os

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8") as f:
        for r in rows:
            f.write(json.dumps(r, default=float) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _read_lines(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:  # a line cut by a crash mid-write
                continue
    return rows


def _repair(path: Path) -> None:
    """Drop a last line cut by a crash mid-write, so that the next append starts on a line of its own."""
    if not path.is_file():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as f:
            f.truncate(data.rfind(b"\n") + 1)


_LATER_FIELDS = ("sim_hfov", "train_steps", "counted", "map_opt_width", "stage_timeout_s", "mesh_homes")


def _config_json(cfg: EvalConfig) -> dict:
    d = json.loads(json.dumps(dataclasses.asdict(cfg)))
    d.pop("homes")  # more homes later extend the same run
    base = json.loads(json.dumps(dataclasses.asdict(EvalConfig())))
    for k in _LATER_FIELDS:  # at their defaults they are left out, so that runs made before them resume
        if d[k] == base[k]:
            d.pop(k)
    return d


def check_resume(out: Path, cfg: EvalConfig) -> None:
    """Record ``cfg`` in ``out`` on a first run; on a resume, a ResumeError where it differs from the recorded one."""
    from shared.fsutil import atomic_write_json

    path = out / RUN_FILE
    want = _config_json(cfg)
    if path.is_file():
        have = json.loads(path.read_text())
        diff = sorted(k for k in set(have) | set(want) if have.get(k) != want.get(k))
        if diff:
            raise ResumeError(f"{out} holds a run with another configuration ({', '.join(diff)}: "
                              f"{ {k: have.get(k) for k in diff} } there, { {k: want.get(k) for k in diff} } now); "
                              f"use another --out")
    else:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path, want)


def _failed(ep, method: str) -> EpisodeResult:
    return EpisodeResult(method=method, episode_id=ep.episode_id, scene_id=ep.scene_id,
                         category=ep.object_category or "?", success=0.0, spl=0.0, soft_spl=0.0,
                         distance_to_goal_m=math.nan, num_steps=0, path_length_m=0.0, geodesic_m=ep.geodesic_distance)


MESH_SEED0 = 1000  # scanned-mesh homes are numbered from here (their seed seeds their episodes)
MESH_START_DISTANCE = (1.5, 30.0)  # a scanned room is one room: starts >= 1.5 m (geodesic) from the goal


def reachable_floor(scene, start_xy):
    """``(free_space, mask)``: ``scene.free_space(0.05, 0.17)`` and the bool ``[H, W]`` mask on its grid of
    the floor a robot that starts at ``start_xy`` (world x, y; m) can see around it: cells within its
    radius of its free-space component that hold no obstacle."""
    from scipy.ndimage import binary_dilation

    fs = scene.free_space(cell_size=0.05, radius=0.17)
    label = fs.component_of(start_xy)
    comp = fs.labels() == label if label > 0 else fs.largest_component()
    r = int(math.ceil(fs.radius / fs.cell_size))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return fs, binary_dilation(comp, structure=(xx**2 + yy**2) <= r * r) & fs.navigable & ~fs.occupied


def exploration_coverage(scene, poses: np.ndarray, start_xy, hfov_deg: float, size: tuple[int, int],
                         camera_height: float = 1.31, max_depth: float = 5.0, render_scale: float = 0.25,
                         min_object_px: int = 20) -> dict:
    """How much of the home the exploration saw: the share of the reachable floor (:func:`reachable_floor`)
    that the robot's camera had in view (a floor hit within ``max_depth``) from at least one of
    ``poses`` (``[N, 4]`` base x, y (m), yaw, camera pitch (rad)), rendered in the true scene at
    ``render_scale`` of the camera's ``size`` (W, H) with its HFOV.

    Returns ``{"coverage", "seen_floor_m2", "reachable_floor_m2", "poses", "object_views"}``, the last
    ``{object id: number of poses that saw at least min_object_px of it}`` (at the rendered size): whether
    the exploration looked at a goal object at all, and how often."""
    from shared.geometry import camera_pose_from_base, intrinsics_from_hfov

    fs, floor = reachable_floor(scene, start_xy)
    w, h = max(8, int(round(size[0] * render_scale))), max(8, int(round(size[1] * render_scale)))
    K = intrinsics_from_hfov(w, h, hfov_deg)
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    seen = np.zeros_like(floor)
    views = np.zeros(max([o.id for o in scene.objects], default=0) + 1, np.int64)
    for x, y, yaw, pitch in np.unique(np.round(np.asarray(poses, np.float64), 3), axis=0):
        T = camera_pose_from_base(x, y, yaw, camera_height, pitch)
        rr = scene.render(K, w, h, T, ids=True, rgb=False, max_depth=max_depth)
        d = rr.depth.reshape(-1)
        inst = rr.instance[(rr.depth > 0) & (rr.instance > 0) & (rr.instance < len(views))]
        views += np.bincount(inst, minlength=len(views)) >= min_object_px
        ok = d > 0
        P = (rays[ok] * d[ok, None]) @ T[:3, :3].T + T[:3, 3]
        P = P[P[:, 2] < scene.floor_z + 0.05]
        r, c = fs.grid.world_to_cell(P[:, :2])
        inside = fs.grid.contains(r, c)
        seen[r[inside], c[inside]] = True
    a = fs.cell_size**2
    total = float(floor.sum() * a)
    return {"coverage": float((seen & floor).sum() / max(1, floor.sum())), "seen_floor_m2": float((seen & floor).sum() * a),
            "reachable_floor_m2": total, "poses": int(len(poses)),
            "object_views": {str(o.id): int(views[o.id]) for o in scene.objects}}


class PoseRecorder:
    """The robot's base pose and camera pitch at every new step heard on the bus (``poses()``: ``[N, 4]``
    x, y (m), yaw, pitch (rad))."""

    def __init__(self) -> None:
        import threading

        self.rows: list[tuple[float, float, float, float]] = []
        self.last_step = -1
        self.lock = threading.Condition()

    def on_state(self, s) -> None:
        from shared.geometry import yaw_from_quat_xyzw

        with self.lock:
            if s.step != self.last_step:
                p = s.world_from_base
                self.rows.append((float(p.position[0]), float(p.position[1]), float(yaw_from_quat_xyzw(p.orientation)),
                                  float(s.camera_pitch_rad)))
                self.last_step = s.step
                self.lock.notify_all()

    def wait_for(self, n: int, timeout_s: float) -> bool:
        """Wait until ``n`` poses are in (the last steps' states may still be on the bus when the
        exploration's reply arrives); False after ``timeout_s`` seconds."""
        with self.lock:
            return self.lock.wait_for(lambda: len(self.rows) >= n, timeout=timeout_s)

    def poses(self) -> np.ndarray:
        with self.lock:
            return np.asarray(self.rows, np.float64).reshape(-1, 4)


class StageCpu:
    """CPU seconds of a home's processes by stage: ``stages[stage][process]`` (user + system) spent
    since the previous :meth:`mark`; the services are counted from their start. Counts, unlike the
    wall seconds of the stages, do not grow with what else runs on the machine (idle loops aside)."""

    def __init__(self, read) -> None:
        self.read = read  # () -> {process: CPU seconds so far} (Deployment.cpu_seconds)
        now = read()
        self.last = {k: (v if k == "eval" else 0.0) for k, v in now.items()}
        self.stages: dict[str, dict[str, float]] = {}

    def mark(self, stage: str) -> None:
        now = self.read()
        spent = {k: round(v - self.last.get(k, 0.0), 2) for k, v in now.items()}
        if any(v > 0 for v in spent.values()):
            self.stages[stage] = spent
        self.last = now


def make_home(home_dir: Path, cfg: EvalConfig, seed: int, rooms: int):
    """The scene and episodes of home ``seed``: a generated home of ``rooms`` rooms, or for a seed from
    :data:`MESH_SEED0` on the scanned mesh ``cfg.mesh_homes[seed - MESH_SEED0]`` with goal objects
    from its geometry (:mod:`services.sim.scanned`)."""
    from services.sim import EpisodeConfig, HomeConfig, generate_home, sample_episodes
    from services.sim.scanned import SCAN_CATEGORY, scan_home

    if seed >= MESH_SEED0:
        scene = scan_home(cfg.mesh_homes[seed - MESH_SEED0])
        ecfg = EpisodeConfig(categories=(SCAN_CATEGORY,), start_distance_range=MESH_START_DISTANCE)
    else:
        scene, ecfg = generate_home(seed, HomeConfig(rooms=rooms)), None
    scene.save(home_dir / "scene")
    eps = sample_episodes(scene, count=cfg.episodes_per_home, seed=seed, config=ecfg)
    eps.save(home_dir / "episodes.json")
    return scene, eps


def run_home(out: Path, cfg: EvalConfig, seed: int, rooms: int, log=None) -> tuple[list[EpisodeResult], dict]:
    """One home: make it (:func:`make_home`), explore and build its map once, then every episode x
    method on it."""
    import cv2

    from shared import keys
    from shared.messages import RobotState

    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    home_dir = out / f"home{seed}"
    if home_dir.exists():  # an interrupted earlier try: its map and logs are not reused
        import shutil

        shutil.rmtree(home_dir)
    home_dir.mkdir(parents=True)
    t_home = time.perf_counter()
    scene, eps = make_home(home_dir, cfg, seed, rooms)
    first = eps.episodes[0]
    log(f"[eval] home {seed} ({scene.name}): {rooms or 'scanned'} rooms, {len(eps.episodes)} episodes")
    env = cfg.service_env()
    start = (float(first.start_position[0]), float(first.start_position[1]), float(first.start_yaw))
    dep = Deployment(home_dir, home_dir / "scene", f"home{seed}", start, sim_size=cfg.sim_size,
                     sim_hfov=cfg.sim_hfov, extra_env=env)
    stage: dict[str, float] = {}
    cpu = StageCpu(dep.cpu_seconds)
    results: list[EpisodeResult] = []
    ex = info = cov = None
    partial = home_dir / "episodes.partial.jsonl"  # progress of this home, episode by episode
    try:
        t = time.perf_counter()
        dep.wait_ready()
        rec = PoseRecorder()
        dep.bus.subscribe(keys.key("robot.state", robot_id="robot0"), RobotState, rec.on_state, queue_size=256,
                       name="exploration_poses")
        # A subscription reaches the simulator's session a moment after it is declared: wait for the first
        # idle state (2 Hz) so that the exploration's first steps are heard too.
        if not rec.wait_for(1, timeout_s=30.0):
            raise PipelineError("no robot state heard on the bus within 30 s")
        ex = dep.explore(cfg.explore_steps, timeout_s=cfg.stage_timeout_s)
        stage["explore_s"] = time.perf_counter() - t
        cpu.mark("explore")
        rec.wait_for(int(ex.get("steps") or 0), timeout_s=5.0)
        poses = rec.poses()
        np.save(home_dir / "exploration_poses.npy", poses)  # x, y, yaw, pitch per step (coverage can be redone)
        cov = exploration_coverage(scene, poses, start[:2], cfg.sim_hfov, cfg.sim_size)
        cov["map_free_m2"] = float(ex.get("coverage_m2") or 0.0)  # the planner's free cells (not eroded)
        cov["goal_views"] = {e.episode_id: cov["object_views"].get(str(e.goal_object_id), 0) for e in eps.episodes}
        log(f"[eval]   explored {ex.get('steps')} steps ({ex.get('done_reason')}): saw {cov['seen_floor_m2']:.1f} of "
            f"{cov['reachable_floor_m2']:.1f} m2 reachable floor (coverage {cov['coverage']:.2f})")
        t = time.perf_counter()
        info = dep.finalize_and_wait(need_training=bool(set(cfg.methods) & TRAINED_METHODS),
                                     timeout_s=cfg.stage_timeout_s)
        stage["map_lift_train_s"] = time.perf_counter() - t
        cpu.mark("map_lift_train")
        log(f"[eval]   map ready: {info['n_gaussians']} Gaussians, explore {stage['explore_s']:.0f} s, "
            f"map/lift/train {stage['map_lift_train_s']:.0f} s")
        t = time.perf_counter()
        for ep in eps.episodes:
            rgb = eps.image_goal_of(ep).render(scene).rgb
            cv2.imwrite(str(home_dir / f"goal_{ep.episode_id}.png"), rgb[:, :, ::-1])
            for method in cfg.methods:
                t_ep = time.perf_counter()
                try:
                    r = run_episode(dep, scene, eps, ep, method, rgb, cfg)
                except PipelineError:
                    raise  # the deployment is broken: this home cannot go on
                except Exception as exc:  # noqa: BLE001 - a failed episode counts as a failure, with why
                    log(f"[eval]   {ep.episode_id} {method}: failed ({type(exc).__name__}: {exc})")
                    r = _failed(ep, method)
                r.timings_ms["episode"] = (time.perf_counter() - t_ep) * 1e3
                results.append(r)
                append_lines(partial, [dataclasses.asdict(r)])
                log(f"[eval]   {ep.episode_id} {method:<12} success {r.success:.0f} SPL {r.spl:.2f} "
                    f"DTG {r.distance_to_goal_m:.2f} m, loc err {r.loc_position_error_m:.2f} m, "
                    f"{r.num_steps} steps, {r.timings_ms['episode'] / 1e3:.0f} s")
        stage["episodes_s"] = time.perf_counter() - t
        cpu.mark("episodes")
    finally:
        if "episodes" not in cpu.stages:
            cpu.mark("failed")  # what a failed home had spent, up to here
        dep.close()
    home = {"seed": seed, "scene_id": first.scene_id, "rooms": rooms, "kind": scene.meta.get("kind", "generated"),
            "exploration": ex, **(cov if ex is not None else {}), "n_gaussians": info["n_gaussians"] if info else None,
            # the counted cost of the map (a counted run drops no frame)
            **({k: info.get(k) for k in ("n_keyframes", "frames_received", "frames_dropped")} if info else {}),
            **stage, "cpu_s": cpu.stages, "total_s": time.perf_counter() - t_home, "episodes": len(eps.episodes),
            "method_episodes": len(results)}
    if results:
        home["per_method_episode_s"] = stage.get("episodes_s", math.nan) / len(results)
    return results, home


def home_plan(cfg: EvalConfig) -> list[tuple[int, int]]:
    """``(seed, rooms)`` of every home of the run: the generated ones, then the scanned meshes (rooms 0)."""
    rng = np.random.default_rng(cfg.first_seed)
    plan = []
    for h in range(cfg.homes):  # the rooms are drawn for every home, so a resumed run draws the same ones
        plan.append((cfg.first_seed + h, int(rng.integers(cfg.rooms[0], cfg.rooms[1] + 1))))
    return plan + [(MESH_SEED0 + i, 0) for i in range(len(cfg.mesh_homes))]


def run(out: Path, cfg: EvalConfig, log=None) -> dict:
    """All homes of ``cfg`` into ``out``, resumable: each finished home's episodes and stage times are
    appended to ``progress/episodes.jsonl`` / ``progress/homes.jsonl`` at once; a rerun with the same ``out`` (and the
    same configuration, ``run.json``; more homes are fine) skips the homes already there. A home that
    was interrupted is redone from its exploration, so that all methods of a home share one map."""
    from services.sim import EpisodeError, SceneError

    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    out.mkdir(parents=True, exist_ok=True)
    check_resume(out, cfg)
    for f in (DONE_EPISODES, DONE_HOMES):
        _repair(out / f)
    done_homes = {int(h["seed"]): h for h in _read_lines(out / DONE_HOMES)}
    plan = home_plan(cfg)
    todo = [(s, r) for s, r in plan if s not in done_homes]
    if len(todo) < len(plan):
        log(f"[eval] resuming in {out}: {len(plan) - len(todo)} of {len(plan)} homes done, {len(todo)} to go")
    t0 = time.perf_counter()
    failed: list[dict] = []
    for k, (seed, rooms) in enumerate(todo):
        try:
            results, home = run_home(out, cfg, seed, rooms, log)
        except (PipelineError, SceneError, EpisodeError) as exc:  # its services failed, or no episodes could be
            # made on it (a scan without objects): the next homes go on, a rerun retries this one
            log(f"[eval] home {seed} failed: {exc}")
            failed.append({"seed": seed, "error": str(exc)})
            continue
        # the home's results first, then the home: a crash in between redoes the home, and the
        # report keeps only episodes of homes listed as done
        append_lines(out / DONE_EPISODES, [dataclasses.asdict(r) for r in results])
        append_lines(out / DONE_HOMES, [home])
        done_homes[seed] = home
        el = time.perf_counter() - t0
        left = len(todo) - k - 1
        log(f"[eval] home {seed} done in {home['total_s']:.0f} s; {len(plan) - left}/{len(plan)} homes, "
            f"{el / 60:.1f} min this run, about {el / (k + 1) * left / 60:.0f} min to go")
    report = write_final_report(out, cfg, [s for s, _ in plan], failed_homes=failed)
    return report


def write_final_report(out: Path, cfg: EvalConfig, seeds: list[int] | None = None, real: list[dict] | None = None,
                       failed_homes: list[dict] | None = None) -> dict:
    """The report of the finished homes in ``out`` (all of them, or those of ``seeds``)."""
    homes = [h for h in _read_lines(out / DONE_HOMES) if seeds is None or int(h["seed"]) in seeds]
    keep = {h["scene_id"] for h in homes}
    rows = _read_lines(out / DONE_EPISODES)
    fields = {f.name for f in dataclasses.fields(EpisodeResult)}
    seen: dict[tuple[str, str, str], EpisodeResult] = {}
    for d in rows:  # the last line of an (episode, method) wins
        if d.get("scene_id") in keep and d.get("method") in cfg.methods:
            seen[(d["scene_id"], d["episode_id"], d["method"])] = EpisodeResult(**{k: v for k, v in d.items()
                                                                                   if k in fields})
    results = list(seen.values())
    order = [m for m in METHODS if m in cfg.methods]
    cost = _cost_summary(homes)
    if real is None and (out / "report.json").is_file():  # keep the real-data table of an earlier run
        try:
            real = json.loads((out / "report.json").read_text()).get("real")
        except (OSError, ValueError):
            real = None
    title = "Instance ImageNav on generated homes" + (" and scanned meshes" if cfg.mesh_homes else "")
    report = write_report(results, out, order=order, title=title,
                          extra={"homes": homes, "config": dataclasses.asdict(cfg), "labels": LABELS, "cost": cost,
                                 "failed_homes": failed_homes or []}, real=real)
    from shared.fsutil import atomic_write_bytes

    md = (out / "report.md").read_text() + "\n" + homes_markdown(homes, results, order) + "\n" + cpu_markdown(homes)
    atomic_write_bytes(out / "report.md", md.encode())
    return report


def _cost_summary(homes: list[dict]) -> dict:
    """Median cost per home and per (episode, method), from the homes' stage times (seconds)."""
    def med(k: str) -> float:
        v = [float(h[k]) for h in homes if isinstance(h.get(k), (int, float)) and math.isfinite(h[k])]
        return float(np.median(v)) if v else math.nan

    return {"homes": len(homes), "explore_s": med("explore_s"), "map_lift_train_s": med("map_lift_train_s"),
            "episodes_s": med("episodes_s"), "per_method_episode_s": med("per_method_episode_s"),
            "total_s": med("total_s"), "sum_total_s": float(sum(float(h.get("total_s", 0.0)) for h in homes))}


REAL_EXCLUDED = {"gt_global", "gt_region"}  # they need the true object, which a real recording does not have


def real_methods(methods) -> list[str]:
    """The localization methods of ``methods`` that run on a real recording."""
    from services.localization.methods import METHODS as LOC_METHODS

    return [m for m in methods if m in LOC_METHODS and m not in REAL_EXCLUDED]


def run_real(recordings, out: Path, methods, train_budget_s: float = 120.0, holdout_every: int = 10,
             log=None) -> list[dict]:
    """Goal-image localization on real RGB-D recordings (``services.eval.localization_bench.run_real_bench``
    per recording, its work under ``out/real/<name>``): one result dict per recording, or
    ``{"dataset", "error"}`` when a recording cannot be evaluated (the others go on)."""
    from services.eval.localization_bench import run_real_bench

    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    ms = real_methods(methods)
    out_rows = []
    for rec in recordings:
        rec = Path(rec)
        log(f"[eval] real recording {rec}: {', '.join(ms)}")
        t = time.perf_counter()
        try:
            r = run_real_bench(rec, out / "real" / rec.name, ms, holdout_every=holdout_every,
                               train_budget_s=train_budget_s, progress=True)
        except Exception as exc:  # noqa: BLE001 - one unreadable recording does not end the evaluation
            log(f"[eval]   {rec}: failed ({type(exc).__name__}: {exc})")
            out_rows.append({"dataset": rec.name, "path": str(rec), "error": f"{type(exc).__name__}: {exc}"})
            continue
        keep = {k: r[k] for k in ("dataset", "frames", "held_out", "methods", "map", "times_s") if k in r}
        keep["path"] = str(rec)
        keep["wall_s"] = time.perf_counter() - t
        for m, v in keep.get("methods", {}).items():
            log(f"[eval]   {m:<14} position {v.get('position_error_m_median', math.nan):.2f} m, rotation "
                f"{v.get('rotation_error_deg_median', math.nan):.1f} deg, {v.get('localize_ms_median', math.nan):.0f} ms")
        out_rows.append(keep)
    return out_rows


def main(args: argparse.Namespace) -> int:
    preset = "quick" if args.quick else getattr(args, "preset", "full")
    if preset == "quick":
        cfg = EvalConfig.quick()
    elif preset == "fast":
        cfg = EvalConfig.fast(homes=args.homes, episodes_per_home=args.episodes)
    elif preset == "iin":
        cfg = EvalConfig.iin(homes=args.homes, episodes_per_home=args.episodes)
    else:
        cfg = EvalConfig(homes=args.homes, episodes_per_home=args.episodes)
    if args.methods:
        methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
        bad = [m for m in methods if m not in METHODS]
        if bad:
            print(f"eval failed: unknown method(s) {', '.join(bad)} (known: {', '.join(METHODS)})", file=sys.stderr)
            return 2
        cfg = dataclasses.replace(cfg, methods=methods)
    if getattr(args, "explore_steps", None):
        cfg = dataclasses.replace(cfg, explore_steps=int(args.explore_steps))
    if getattr(args, "size", None):
        w, h = (int(v) for v in args.size.lower().split("x"))
        cfg = dataclasses.replace(cfg, sim_size=(w, h))
    if getattr(args, "first_seed", None) is not None:
        cfg = dataclasses.replace(cfg, first_seed=int(args.first_seed))
    if getattr(args, "mesh", None):
        meshes = tuple(str(m) for m in args.mesh)
        missing = [m for m in meshes if not Path(m).is_file()]
        if missing:
            print(f"eval failed: mesh file(s) not found: {', '.join(missing)}", file=sys.stderr)
            return 2
        cfg = dataclasses.replace(cfg, mesh_homes=meshes)
    out = Path(args.out)
    real_dirs = list(getattr(args, "real", None) or [])
    try:
        report = run(out, cfg) if home_plan(cfg) else write_final_report(out, cfg, [])
    except (PipelineError, ResumeError) as exc:
        print(f"eval failed: {exc}", file=sys.stderr)
        return 1
    failed = report.get("failed_homes", [])
    if real_dirs:
        real = run_real(real_dirs, out, cfg.methods, train_budget_s=args.real_train_budget,
                        holdout_every=getattr(args, "real_holdout_every", 10))
        report = write_final_report(out, cfg, [h for h, _ in home_plan(cfg)], real=real)
        failed = failed + [r for r in real if "error" in r]
    print((out / "report.md").read_text())
    print(json.dumps({m: v["overall"]["success"]["value"] for m, v in report["summary"].items()}))
    return 1 if failed else 0
