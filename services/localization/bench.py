"""``gsm localize bench``: GauScoreMap beside the GaussNav-style peer and the retrieval floor on one
small generated home, on the same goals (printed, never asserted).

Stages (each reused from ``--work`` when already there): generate the home (``services.sim``), record a
coverage survey (``record_survey``), build the map offline (``services.mapping.build.build_map``), lift
it (``services.lifting.pipeline.lift_map`` with the configured encoder), fine-tune the scorer
(:func:`services.localization.mapstate.train_map`, ``--train-budget`` seconds), sample Instance
ImageNav episodes (``sample_episodes``) and localize each episode's goal image with every method.

Per method: correct instance rate (the estimated target lies on the goal object: its box grown by
0.25 m in x, y, the rule of ``gsm eval iin``), goal-camera position / rotation error medians, latency
median (wall, warm: one untimed goal first fills each method's per-map caches) and compute per goal
(process CPU seconds, and the method's own work counters: rays scored, views matched, descriptor
comparisons). The goal's category is given (the episode's), as a detector would name it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _log(msg: str) -> None:
    print(f"[bench] {msg}", file=sys.stderr, flush=True)


def prepare_home(work: Path, seed: int, rooms: int, area: float, width: int, height: int,
                 max_frames: int | None, iters_per_keyframe: int | None, train_budget: float):
    """The home, its map (built, lifted, trained) under ``work``; returns (scene, map path, timings)."""
    from services.sim import HomeConfig, RobotConfig, Scene, SurveyConfig, generate_home, record_survey

    times: dict[str, float] = {}
    work.mkdir(parents=True, exist_ok=True)
    sdir = work / "scene"
    t = time.perf_counter()
    if (sdir / "scene.json").is_file():
        scene = Scene.load(sdir)
    else:
        _log(f"generating home seed {seed} ({rooms} rooms, {area} m2)")
        scene = generate_home(seed, HomeConfig(rooms=rooms, area_m2=area))
        scene.save(sdir)
    times["home_s"] = time.perf_counter() - t
    survey_dir = work / "survey"
    t = time.perf_counter()
    if not (survey_dir / "meta.json").is_file():
        _log("recording the survey")
        record_survey(scene, survey_dir, RobotConfig(image_width=width, image_height=height, hfov_deg=79.0),
                      SurveyConfig(max_frames=max_frames), overwrite=True)
    times["survey_s"] = time.perf_counter() - t
    mdir = work / "map"
    t = time.perf_counter()
    from shared.mapdir import MapDir

    if not ((mdir / "meta.json").is_file() and MapDir.open(mdir).status("mapping") == "done"):
        from services.mapping.build import build_map
        from services.mapping.config import MappingConfig
        from shared.datasets import open_dataset

        if mdir.exists():
            import shutil

            shutil.rmtree(mdir)
        cfg = MappingConfig()
        if iters_per_keyframe is not None:
            cfg.optim.iters_per_keyframe = iters_per_keyframe
        _log("building the map")
        build_map(open_dataset(survey_dir, "gsm"), mdir, cfg, holdout_every=0, map_id="bench", progress=True,
                  source=f"gsm:{survey_dir}")
    times["map_build_s"] = time.perf_counter() - t
    from services.localization.mapstate import readiness

    t = time.perf_counter()
    r = readiness(mdir)
    if not r.lifted:
        from services.lifting.pipeline import lift_map
        from shared.encoders import load_encoder

        _log("lifting")
        lift_map(mdir, load_encoder())
    times["lift_s"] = time.perf_counter() - t
    return scene, mdir, times


def _correct_instance(scene, ep, target) -> float:
    obj = next(o for o in scene.objects if str(o.id) == str(ep.goal_object_id))
    lo, hi = np.asarray(obj.bbox_min) - 0.25, np.asarray(obj.bbox_max) + 0.25
    t = np.asarray(target, np.float64)
    return float(np.all(t[:2] >= lo[:2]) and np.all(t[:2] <= hi[:2]))


def _median(v):
    v = [x for x in v if x is not None and math.isfinite(x)]
    return float(np.median(v)) if v else math.nan


def run(args: argparse.Namespace) -> dict:
    import torch

    from services.localization.config import LocalizationSettings
    from services.localization.service import LocalizationService
    from services.sim import EpisodeConfig, sample_episodes
    from shared.geometry import rotation_angle_deg

    torch.set_num_threads(2)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="gsm-locbench-"))
    t_all = time.perf_counter()
    scene, mdir, times = prepare_home(work, args.seed, args.rooms, args.area, args.width, args.height, args.max_frames,
                                      args.iters_per_keyframe, args.train_budget)
    settings = LocalizationSettings()
    settings.train.time_budget_s = float(args.train_budget)
    svc, mid = LocalizationService.for_map_dir(mdir, settings, auto_train=False)
    t = time.perf_counter()
    from services.localization.mapstate import readiness

    if not readiness(mdir).trained:
        _log(f"fine-tuning the scorer ({args.train_budget:.0f} s budget)")
        rep = svc.train(mid, progress_bar=True)
        times["train_steps"] = rep.steps
    times["train_s"] = time.perf_counter() - t
    eps = sample_episodes(scene, args.episodes, seed=args.seed, config=EpisodeConfig())
    from shared.mapdir import MapDir

    md = MapDir.open(mdir)
    goals = []
    for ep in eps.episodes:
        ig = eps.image_goal_of(ep)
        goals.append((ep, eps.goal_of(ep), ig, ig.render(scene).rgb))
    rows: dict[str, list[dict]] = {m: [] for m in methods}
    for m in methods:
        # one untimed goal fills the method's per-map caches (graph, keyframe features, descriptors)
        ep, goal, ig, rgb = goals[0]
        t0 = time.perf_counter()
        try:
            svc.localize(mid, rgb, ep.object_category, np.array(ep.start_position[:2]), ig.hfov, m,
                         oracle_position=goal.position)
        except Exception as exc:  # noqa: BLE001 - reported per goal below
            _log(f"{m}: warm-up failed: {type(exc).__name__}: {exc}")
        cold_ms = (time.perf_counter() - t0) * 1e3
        for ep, goal, ig, rgb in goals:
            T_true = ig.world_from_camera()
            c0, w0 = time.process_time(), time.perf_counter()
            try:
                est = svc.localize(mid, rgb, ep.object_category, np.array(ep.start_position[:2]), ig.hfov, m,
                                   oracle_position=goal.position)
            except Exception as exc:  # noqa: BLE001
                rows[m].append({"episode": ep.episode_id, "error": f"{type(exc).__name__}: {exc}"})
                continue
            wall = (time.perf_counter() - w0) * 1e3
            cpu = time.process_time() - c0
            rows[m].append({
                "episode": ep.episode_id, "category": ep.object_category,
                "correct_instance": _correct_instance(scene, ep, est.target_position),
                "position_error_m": float(np.linalg.norm(est.world_from_camera[:3, 3] - T_true[:3, 3])),
                "rotation_error_deg": float(rotation_angle_deg(est.world_from_camera[:3, :3], T_true[:3, :3])),
                "latency_ms": wall, "cpu_s": cpu, "compute": est.compute, "candidates": len(est.candidates),
                "cold_ms": cold_ms,
            })
        _log(f"{m}: {len(rows[m])} goals")
    summary = {}
    for m, rs in rows.items():
        ok = [r for r in rs if "error" not in r]
        summary[m] = {
            "goals": len(rs), "errors": len(rs) - len(ok),
            "correct_instance": float(np.mean([r["correct_instance"] for r in ok])) if ok else math.nan,
            "position_error_median_m": _median([r["position_error_m"] for r in ok]),
            "rotation_error_median_deg": _median([r["rotation_error_deg"] for r in ok]),
            "latency_median_ms": _median([r["latency_ms"] for r in ok]),
            "cpu_median_s": _median([r["cpu_s"] for r in ok]),
            "cold_first_ms": ok[0]["cold_ms"] if ok else math.nan,
            "compute_median": {k: _median([r["compute"].get(k) for r in ok]) for k in
                               sorted({k for r in ok for k in r["compute"]})},
        }
    times["total_s"] = time.perf_counter() - t_all
    return {"machine": f"{platform.machine()} {os.cpu_count()} cpus, torch {torch.__version__}",
            "home": {"seed": args.seed, "rooms": args.rooms, "area_m2": args.area, "objects": len(scene.objects)},
            "map": {"gaussians": int(md.meta.get("num_gaussians", 0)), "keyframes": int(md.meta.get("num_keyframes", 0))},
            "work": str(work), "times_s": times, "summary": summary, "rows": rows}


def print_summary(res: dict) -> None:
    print(f"localization bench: home seed {res['home']['seed']} ({res['home']['rooms']} rooms, {res['home']['area_m2']} m2, "
          f"{res['home']['objects']} objects), map {res['map']['gaussians']} Gaussians / {res['map']['keyframes']} "
          f"keyframes, {res['machine']}")
    t = res["times_s"]
    print("  prep: " + ", ".join(f"{k} {v:.1f}" for k, v in t.items()))
    print(f"  {'method':<12} {'goals':>5} {'correct':>8} {'pos err m':>10} {'rot err deg':>12} {'latency ms':>11} "
          f"{'cpu s':>7}  compute per goal")
    for m, s in res["summary"].items():
        comp = ", ".join(f"{k} {v:.0f}" for k, v in s["compute_median"].items() if math.isfinite(v))
        print(f"  {m:<12} {s['goals']:>5} {s['correct_instance']:>8.2f} {s['position_error_median_m']:>10.2f} "
              f"{s['rotation_error_median_deg']:>12.1f} {s['latency_median_ms']:>11.0f} {s['cpu_median_s']:>7.2f}  {comp}"
              + (f"  ({s['errors']} errors)" if s["errors"] else ""))
    g, n = res["summary"].get("gauscoremap"), res["summary"].get("gaussnav")
    if g and n and g["cpu_median_s"] > 0:
        print(f"  gaussnav / gauscoremap CPU per goal: {n['cpu_median_s'] / g['cpu_median_s']:.2f}x")


def main(args: argparse.Namespace) -> int:
    res = run(args)
    print_summary(res)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2, default=float) + "\n")
    return 0
