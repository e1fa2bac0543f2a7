"""``gsm eval iin``: full Instance ImageNav episodes on generated homes, several methods on the same
episodes, the map built once per home and reused across its episodes (as in the paper).

Per home: generate it, sample episodes, start every service as a process, explore over Zenoh, finalize
the map (lifting and per-map training follow in the services), then for every episode and method: put
the simulated robot at the episode's start (``sim.reset``), localize the goal image (``map.localize``
with the method's name), drive with the planning service (``robot.navigate``) until it stops, and
score the trajectory with Habitat's metrics on the simulator's ground truth.

``gt_global`` skips localization and drives to the true object (the paper's "GT global localization");
``gt_region`` passes the true object position to the localizer (its "GT match").
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.eval.demo import localization_errors
from services.eval.pipeline import Deployment, PipelineError
from services.eval.report import EpisodeResult, write_report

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

    @classmethod
    def quick(cls) -> "EvalConfig":
        return cls(homes=1, episodes_per_home=2, rooms=(2, 2), explore_steps=300, sim_size=(160, 120),
                   nav_max_steps=300, methods=("gauscoremap", "gaussnav", "gt_global"))


def _correct_instance(scene, ep, target) -> float:
    """1 if the estimated target lies on the goal object (its box grown by 0.25 m), else 0."""
    obj = next(o for o in scene.objects if str(o.id) == str(ep.goal_object_id))
    lo, hi = np.asarray(obj.bbox_min) - 0.25, np.asarray(obj.bbox_max) + 0.25
    t = np.asarray(target, np.float64)
    return float(np.all(t[:2] >= lo[:2]) and np.all(t[:2] <= hi[:2]))


def run_episode(dep: Deployment, scene, eps, ep, method: str, goal_rgb: np.ndarray, cfg: EvalConfig) -> EpisodeResult:
    from services.eval.demo import episode_metrics
    from shared import keys
    from shared.messages import GoalQuery, Pose, TargetEstimate
    from shared.geometry import quat_xyzw_from_yaw

    goal = eps.goal_of(ep)
    ig = eps.image_goal_of(ep)
    start = (float(ep.start_position[0]), float(ep.start_position[1]), float(ep.start_yaw))
    dep.reset_robot(*start)
    time.sleep(0.5)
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
        correct = _correct_instance(scene, ep, target)
    last = dep.trajectory.last
    dep.trajectory.start((last.world_from_base.position[0], last.world_from_base.position[1]), last.step)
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


def run(out: Path, cfg: EvalConfig) -> dict:
    import cv2

    from services.sim import HomeConfig, generate_home, sample_episodes

    results: list[EpisodeResult] = []
    homes = []
    rng = np.random.default_rng(cfg.first_seed)
    for h in range(cfg.homes):
        seed = cfg.first_seed + h
        rooms = int(rng.integers(cfg.rooms[0], cfg.rooms[1] + 1))
        home_dir = out / f"home{seed}"
        home_dir.mkdir(parents=True, exist_ok=True)
        t_home = time.perf_counter()
        scene = generate_home(seed, HomeConfig(rooms=rooms))
        scene.save(home_dir / "scene")
        eps = sample_episodes(scene, count=cfg.episodes_per_home, seed=seed)
        eps.save(home_dir / "episodes.json")
        first = eps.episodes[0]
        print(f"[eval] home {seed}: {rooms} rooms, {len(eps.episodes)} episodes", file=sys.stderr, flush=True)
        dep = Deployment(home_dir, home_dir / "scene", f"home{seed}",
                         (float(first.start_position[0]), float(first.start_position[1]), float(first.start_yaw)),
                         sim_size=cfg.sim_size)
        stage: dict[str, float] = {}
        ex = info = None
        try:
            t = time.perf_counter()
            dep.wait_ready()
            ex = dep.explore(cfg.explore_steps)
            stage["explore_s"] = time.perf_counter() - t
            t = time.perf_counter()
            info = dep.finalize_and_wait(need_training=bool(set(cfg.methods) & TRAINED_METHODS))
            stage["map_lift_train_s"] = time.perf_counter() - t
            for ep in eps.episodes:
                rgb = eps.image_goal_of(ep).render(scene).rgb
                cv2.imwrite(str(home_dir / f"goal_{ep.episode_id}.png"), rgb[:, :, ::-1])
                for method in cfg.methods:
                    try:
                        r = run_episode(dep, scene, eps, ep, method, rgb, cfg)
                    except Exception as exc:  # noqa: BLE001 - a failed episode counts as a failure, with why
                        print(f"[eval]   {ep.episode_id} {method}: failed ({exc})", file=sys.stderr)
                        r = EpisodeResult(method=method, episode_id=ep.episode_id, scene_id=ep.scene_id,
                                          category=ep.object_category or "?", success=0.0, spl=0.0, soft_spl=0.0,
                                          distance_to_goal_m=math.nan, num_steps=0, path_length_m=0.0,
                                          geodesic_m=ep.geodesic_distance)
                    results.append(r)
                    print(f"[eval]   {ep.episode_id} {method:<12} success {r.success:.0f} SPL {r.spl:.2f} "
                          f"loc err {r.loc_position_error_m:.2f} m", file=sys.stderr, flush=True)
        finally:
            dep.close()
        homes.append({"seed": seed, "rooms": rooms, "exploration": ex,
                      "n_gaussians": info["n_gaussians"] if info else None, **stage,
                      "total_s": time.perf_counter() - t_home})
    order = [m for m in METHODS if m in cfg.methods]
    report = write_report(results, out, order=order, title="Instance ImageNav on generated homes",
                          extra={"homes": homes, "config": cfg.__dict__, "labels": LABELS})
    return report


def main(args: argparse.Namespace) -> int:
    cfg = EvalConfig.quick() if args.quick else EvalConfig(homes=args.homes, episodes_per_home=args.episodes)
    if args.methods:
        cfg = EvalConfig(**{**cfg.__dict__, "methods": tuple(args.methods.split(","))})
    try:
        report = run(Path(args.out), cfg)
    except PipelineError as exc:
        print(f"eval failed: {exc}", file=sys.stderr)
        return 1
    print((Path(args.out) / "report.md").read_text())
    print(json.dumps({m: v["overall"]["success"]["value"] for m, v in report["summary"].items()}))
    return 0
