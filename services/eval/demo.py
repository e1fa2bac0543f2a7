"""``gsm demo``: the main job on the built-in default.

Generate a home, let the simulated robot explore it over Zenoh, build and lift the map, train the
scorer (all services on their own, as processes), send a goal image through the REST gateway, drive to
the target, and print the result (target pose, path length, success, SPL, time per stage). Saves
``result.json``, ``demo.png`` (top-down map with path and goal beside the score map), ``map.ply``
(standard 3DGS PLY), ``goal.png`` and the services' logs under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from services.eval.pipeline import Deployment, PipelineError, service_env


@dataclass(frozen=True)
class DemoConfig:
    seed: int = 7
    rooms: int = 3
    area_m2: float = 55.0
    explore_steps: int = 900
    sim_size: tuple[int, int] = (320, 240)
    nav_max_steps: int = 500
    train_budget_s: float = 150.0  # per-map fine-tuning of the scorer (the localization service's budget)
    # keyframe selection of the mapping service (None: its defaults, 0.15 m / 12 deg: nearly every step of
    # the simulated robot, 0.35 m / up to 60 deg, makes one); fewer keyframes make mapping, lifting and
    # fine-tuning cheaper, at some map quality
    keyframe_translation_m: float | None = None
    keyframe_rotation_deg: float | None = None

    @classmethod
    def quick(cls, seed: int = 7) -> "DemoConfig":
        """A smaller home, images and budgets: the whole chain in about 3 minutes on 2 cores."""
        return cls(seed=seed, rooms=2, area_m2=32.0, explore_steps=300, sim_size=(160, 120), train_budget_s=30.0,
                   keyframe_translation_m=0.4, keyframe_rotation_deg=30.0)

    def service_env(self) -> dict[str, str]:
        return service_env(self.train_budget_s, self.keyframe_translation_m, self.keyframe_rotation_deg)


class Stages:
    """Times every stage and shows it as it happens (stderr)."""

    def __init__(self) -> None:
        self.times: dict[str, float] = {}
        self._t0 = time.perf_counter()

    def run(self, name: str, fn, *a, **kw):
        print(f"[demo] {name} ...", file=sys.stderr, flush=True)
        t = time.perf_counter()
        out = fn(*a, **kw)
        self.times[name] = time.perf_counter() - t
        print(f"[demo] {name} done in {self.times[name]:.1f} s", file=sys.stderr, flush=True)
        return out

    @property
    def total(self) -> float:
        return time.perf_counter() - self._t0


def _ticker(prefix: str, fmt):
    last = {"t": 0.0}

    def show(d: dict) -> None:
        if time.monotonic() - last["t"] > 5.0:
            print(f"[demo]   {prefix}: {fmt(d)}", file=sys.stderr, flush=True)
            last["t"] = time.monotonic()

    return show


def prepare(out: Path, cfg: DemoConfig):
    """The home, one Instance ImageNav episode and its goal image."""
    from services.sim import HomeConfig, generate_home, sample_episodes

    scene = generate_home(cfg.seed, HomeConfig(rooms=cfg.rooms, area_m2=cfg.area_m2))
    scene.save(out / "scene")
    eps = sample_episodes(scene, count=1, seed=cfg.seed)
    eps.save(out / "episode.json")
    ep = eps.episodes[0]
    ig = eps.image_goal_of(ep)
    rgb = ig.render(scene).rgb
    ok, png = cv2.imencode(".png", rgb[:, :, ::-1])
    assert ok
    (out / "goal.png").write_bytes(png.tobytes())
    return scene, eps, ep, ig, png.tobytes()


def episode_metrics(scene, eps, ep, positions: np.ndarray, stopped: bool) -> dict:
    """Habitat's metrics of a trajectory (geodesic distances on the simulator's free space)."""
    from services.sim import evaluate_trajectory, goal_distance_field

    fld = goal_distance_field(scene, eps.goal_of(ep))
    m = evaluate_trajectory(fld.at, positions, stopped=stopped)
    m["geodesic_start_m"] = float(fld.at(positions[0]))
    m["path_length_m"] = float(np.sum(np.linalg.norm(np.diff(positions, axis=0), axis=1))) if len(positions) > 1 else 0.0
    return m


def localization_errors(est: dict, ig) -> dict:
    from shared.geometry import quat_xyzw_to_rotmat, rotation_angle_deg

    p = np.asarray(est["goal_camera"]["position"])
    R = quat_xyzw_to_rotmat(est["goal_camera"]["orientation"])
    T = ig.world_from_camera()
    return {"position_error_m": float(np.linalg.norm(p - T[:3, 3])),
            "rotation_error_deg": rotation_angle_deg(R, T[:3, :3])}


def compose_picture(topdown: bytes | None, scores: bytes | None, goal_png: bytes, out: Path) -> Path | None:
    """One PNG: the top-down map with path and target, the score map, and the goal image."""
    tiles = [cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR) for b in (topdown, scores, goal_png) if b]
    tiles = [t for t in tiles if t is not None]
    if not tiles:
        return None
    h = max(t.shape[0] for t in tiles[:2]) if len(tiles) > 1 else tiles[0].shape[0]
    h = min(max(h, 256), 900)
    row = [cv2.resize(t, (max(1, int(t.shape[1] * h / t.shape[0])), h), interpolation=cv2.INTER_AREA) for t in tiles]
    pic = np.concatenate(row, axis=1)
    path = out / "demo.png"
    cv2.imwrite(str(path), pic)
    return path


def run(out: Path, cfg: DemoConfig, record: Path | None = None) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    st = Stages()
    scene, eps, ep, ig, goal_png = st.run("generate home and goal", prepare, out, cfg)
    print(f"[demo] home: {len(scene.objects)} objects; goal: a {ep.object_category} (object {ep.goal_object_id}), "
          f"start ({ep.start_position[0]:.2f}, {ep.start_position[1]:.2f}), geodesic {ep.geodesic_distance:.2f} m",
          file=sys.stderr)
    start = (float(ep.start_position[0]), float(ep.start_position[1]), float(ep.start_yaw))
    result: dict = {"seed": cfg.seed, "episode_id": ep.episode_id, "category": ep.object_category}
    rec = None
    if record is not None:  # what the system saw and produced, as ROS 2 messages (docs/ros2.md)
        from services.ros.node import attach_recorder
        from services.ros.record import McapRecorder

        rec = McapRecorder(record)  # before the services start: a file that exists stops the demo here
    try:
        dep = st.run("start services", Deployment, out, out / "scene", "demo", start, sim_size=cfg.sim_size,
                     extra_env=cfg.service_env())
    except BaseException:
        if rec is not None:
            rec.close()
        raise
    if rec is not None:
        attach_recorder(dep.bus, rec, "robot0", dep.map_id)  # goals, plans and grids come as bus events
    try:
        st.run("wait for services", dep.wait_ready)
        ex = st.run("explore", dep.explore, cfg.explore_steps,
                    _ticker("exploring", lambda d: f"{d['steps']} steps, {d['coverage_m2']:.1f} m2 seen"))
        result["exploration"] = ex
        info = st.run("build, lift, train", dep.finalize_and_wait,
                      _ticker("map", lambda d: f"{d['n_gaussians']} Gaussians, {d['n_keyframes']} keyframes, "
                                               f"{d['status']}"))
        result["map"] = {k: info[k] for k in ("n_gaussians", "n_keyframes", "status")}
        st0 = st.run("reset robot to the episode start", dep.reset_robot, *start)
        time.sleep(0.3)
        goal = st.run("localize goal image (gateway)", dep.localize, goal_png, "gauscoremap", None, start)
        est = goal["estimate"]
        result["estimate"] = est
        result["localization"] = localization_errors(est, ig)
        region = next((c for c in est["candidates"] if c["region_id"] == est.get("region_id")), None)
        p0 = st0.world_from_base.position
        dep.trajectory.start((float(p0[0]), float(p0[1])), st0.step)
        nav = st.run("drive to the target", dep.navigate, est["target_position"],
                     region["extent"] if region else None, cfg.nav_max_steps)
        positions = dep.trajectory.stop()
        result["navigation"] = nav
        result["metrics"] = episode_metrics(scene, eps, ep, positions, stopped=nav["state"] == "arrived")
        dep.download_ply(out / "map.ply")
        pic = compose_picture(dep.image("topdown"), dep.image("scores"), goal_png, out)
        result["picture"] = str(pic) if pic else None
        if rec is not None:
            from services.ros.node import record_gaussians

            record_gaussians(dep.bus, rec, dep.map_id, 200_000)
            result["recording"] = str(rec.close())
    finally:
        if rec is not None and "recording" not in result:
            rec.close()  # a failed run still leaves a readable recording of what happened
        codes = dep.close()
        result["service_exit_codes"] = codes
    result["timings_s"] = {**st.times, "total": st.total}
    (out / "result.json").write_text(json.dumps(result, indent=2, default=float))
    return result


def print_summary(r: dict) -> None:
    m, loc, est = r.get("metrics", {}), r.get("localization", {}), r.get("estimate", {})
    cam = est.get("goal_camera", {})
    print("GauScoreMap demo")
    print(f"  goal: {r.get('category')} (episode {r.get('episode_id')})")
    if cam:
        print(f"  goal camera: position {np.round(cam['position'], 3).tolist()}, "
              f"orientation (xyzw) {np.round(cam['orientation'], 3).tolist()}")
        print(f"  target position: {np.round(est['target_position'], 3).tolist()}, confidence {est['confidence']:.2f}")
    if loc:
        print(f"  localization error: {loc['position_error_m']:.2f} m, {loc['rotation_error_deg']:.1f} deg")
    if m:
        print(f"  path length {m['path_length_m']:.2f} m (geodesic optimum {m['geodesic_start_m']:.2f} m), "
              f"success {m['success']:.0f}, SPL {m['spl']:.3f}, soft SPL {m['soft_spl']:.3f}, "
              f"distance to goal {m['distance_to_goal']:.2f} m")
    for k, v in r.get("timings_s", {}).items():
        print(f"  {k:<36} {v:7.1f} s")


def main(args: argparse.Namespace) -> int:
    cfg = DemoConfig.quick(args.seed) if args.quick else DemoConfig(seed=args.seed)
    try:
        r = run(Path(args.out), cfg, getattr(args, "record", None))
    except PipelineError as exc:
        print(f"demo failed: {exc}", file=sys.stderr)
        return 1
    print_summary(r)
    print(f"  saved: {args.out}/result.json, {args.out}/demo.png, {args.out}/map.ply")
    return 0 if not math.isnan(r.get("metrics", {}).get("spl", math.nan)) else 1
