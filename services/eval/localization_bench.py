"""``gsm localize bench``: GauScoreMap beside the GaussNav-style peer and the retrieval floor on one
small generated home, on the same goals (printed, never asserted).

Stages (each reused from ``--work`` when already there): generate the home (``services.sim``), record a
coverage survey (``record_survey``), build the map offline (``services.mapping.build.build_map``), lift
it (``services.lifting.pipeline.lift_map`` with the configured encoder), fine-tune the scorer
(:func:`services.localization.mapstate.train_map`, ``--train-budget`` seconds), prepare every goal
category's global regions as the service does after training (``LocalizationService.prepare``; per
map, reported with the preparation times, not per goal), sample Instance
ImageNav episodes (``sample_episodes``; by default one per distinct goal image, :func:`bench_episodes`)
and localize each episode's goal image with every method.

Per method: correct instance rate (the estimated target lies on the goal object: its box grown by
0.25 m in x, y, the rule of ``gsm eval iin``), goal-camera position / rotation error medians, latency
median (wall, warm: one untimed goal first fills each method's per-map caches) and compute per goal
(process CPU seconds, and the method's own work counters: rays scored, views matched, descriptor
comparisons). The goal's category is given (the episode's), as a detector would name it; with
``--no-category`` it is not (as in Instance ImageNav): the localizer decides
(``OpenCategoryConfig``; ``GSM_LOCALIZATION_OPEN_CATEGORY__ENABLED=false`` for the paper's path on
the classifier's top-1), and ``category`` is the share of goals whose estimated category is the
episode's.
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
from typing import Sequence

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


def _refine_summary(info) -> dict | None:
    if not info:
        return None
    return {"accepted": int(info.get("accepted", 0)), "results": [it.get("result") for it in info.get("iterations", [])]}


def _median(v):
    v = [x for x in v if x is not None and math.isfinite(x)]
    return float(np.median(v)) if v else math.nan


def run(args: argparse.Namespace) -> dict:
    import torch

    from services.localization.config import LocalizationSettings
    from services.localization.service import LocalizationService
    from services.sim.metrics import target_on_goal_object
    from shared.geometry import rotation_angle_deg

    torch.set_num_threads(2)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    no_cat = bool(getattr(args, "no_category", False))
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="gsm-locbench-"))
    t_all = time.perf_counter()
    scene, mdir, times = prepare_home(work, args.seed, args.rooms, args.area, args.width, args.height, args.max_frames,
                                      args.iters_per_keyframe, args.train_budget)
    settings = LocalizationSettings()
    settings.train.time_budget_s = float(args.train_budget)
    pre = getattr(args, "pretrained", None)
    if pre is not None:  # the fine-tuning's start weights ('none': random init)
        settings.train.pretrained = None if pre == "none" else pre
    svc, mid = LocalizationService.for_map_dir(mdir, settings, auto_train=False)
    t = time.perf_counter()
    from services.localization.mapstate import readiness

    if not readiness(mdir).trained:
        _log(f"fine-tuning the scorer ({args.train_budget:.0f} s budget)")
        rep = svc.train(mid, progress_bar=True)
        times["train_steps"] = rep.steps
    times["train_s"] = time.perf_counter() - t
    times.update(prepare_service(svc, mid, settings))
    distinct = getattr(args, "goals", "distinct") == "distinct"
    eps, picked = bench_episodes(scene, args.episodes, args.seed, distinct=distinct)
    from shared.mapdir import MapDir

    md = MapDir.open(mdir)
    goals = []
    for ep in picked:
        ig = eps.image_goal_of(ep)
        goals.append((ep, eps.goal_of(ep), ig, ig.render(scene).rgb))
    rows: dict[str, list[dict]] = {m: [] for m in methods}
    for m in methods:
        # one untimed goal fills the method's per-map caches (graph, keyframe features, descriptors)
        ep, goal, ig, rgb = goals[0]
        t0 = time.perf_counter()
        try:
            svc.localize(mid, rgb, None if no_cat else ep.object_category, np.array(ep.start_position[:2]), ig.hfov, m,
                         oracle_position=goal.position)
        except Exception as exc:  # noqa: BLE001 - reported per goal below
            _log(f"{m}: warm-up failed: {type(exc).__name__}: {exc}")
        cold_ms = (time.perf_counter() - t0) * 1e3
        for ep, goal, ig, rgb in goals:
            T_true = ig.world_from_camera()
            c0, w0 = time.process_time(), time.perf_counter()
            try:
                est = svc.localize(mid, rgb, None if no_cat else ep.object_category, np.array(ep.start_position[:2]),
                                   ig.hfov, m, oracle_position=goal.position)
            except Exception as exc:  # noqa: BLE001
                rows[m].append({"episode": ep.episode_id, "error": f"{type(exc).__name__}: {exc}"})
                continue
            wall = (time.perf_counter() - w0) * 1e3
            cpu = time.process_time() - c0
            rows[m].append({
                "episode": ep.episode_id, "category": ep.object_category,
                "correct_instance": target_on_goal_object(scene, ep, est.target_position),
                "position_error_m": float(np.linalg.norm(est.world_from_camera[:3, 3] - T_true[:3, 3])),
                "rotation_error_deg": float(rotation_angle_deg(est.world_from_camera[:3, :3], T_true[:3, :3])),
                "estimated_category": est.category, "category_source": est.details.get("category_source"),
                "category_correct": float(est.category == ep.object_category),
                "latency_ms": wall, "cpu_s": cpu, "compute": est.compute, "candidates": len(est.candidates),
                "cold_ms": cold_ms, "timings_ms": est.timings_ms,
                "refine": _refine_summary(est.details.get("refine")),
            })
        _log(f"{m}: {len(rows[m])} goals")
    summary = {}
    for m, rs in rows.items():
        ok = [r for r in rs if "error" not in r]
        summary[m] = {
            "goals": len(rs), "errors": len(rs) - len(ok),
            "correct_instance": float(np.mean([r["correct_instance"] for r in ok])) if ok else math.nan,
            "category_correct": float(np.mean([r["category_correct"] for r in ok])) if ok else math.nan,
            "position_error_median_m": _median([r["position_error_m"] for r in ok]),
            "rotation_error_median_deg": _median([r["rotation_error_deg"] for r in ok]),
            "latency_median_ms": _median([r["latency_ms"] for r in ok]),
            "cpu_median_s": _median([r["cpu_s"] for r in ok]),
            "cold_first_ms": ok[0]["cold_ms"] if ok else math.nan,
            "compute_median": {k: _median([r["compute"].get(k) for r in ok]) for k in
                               sorted({k for r in ok for k in r["compute"]})},
            "stage_ms_median": {k: _median([r["timings_ms"].get(k) for r in ok]) for k in
                                sorted({k for r in ok for k in r["timings_ms"]})},
        }
    times["total_s"] = time.perf_counter() - t_all
    return {"machine": f"{platform.machine()} {os.cpu_count()} cpus, torch {torch.__version__}",
            "category": "none given (the localizer decides)" if no_cat else "the episode's (given)",
            "goal_set": (f"{len(picked)} distinct goal images" if distinct
                         else f"the first {len(picked)} episodes ({len({(e.goal_key, e.goal_image_id) for e in picked})} "
                              f"distinct goal images)"),
            "open_category": settings.open_category.model_dump(mode="json"),
            "home": {"seed": int(scene.meta.get("seed", args.seed)), "rooms": int(scene.meta.get("n_rooms", args.rooms)),
                     "area_m2": round(float(scene.meta.get("area_m2", args.area)), 1), "objects": len(scene.objects),
                     "name": str(scene.meta.get("name", ""))},
            "map": {"gaussians": int(md.meta.get("num_gaussians", 0)), "keyframes": int(md.meta.get("num_keyframes", 0))},
            "work": str(work), "times_s": times, "summary": summary, "rows": rows}


def prepare_service(svc, mid: str, settings) -> dict[str, float]:
    """Every goal category's regions of the map (both methods') and the scorer's per-Gaussian keys, as
    the service computes them after training (``LocalizerConfig.prepare_regions``), before any goal
    is timed; returns the seconds of each."""
    secs = svc.prepare(mid) if settings.localizer.prepare_regions else {}
    keys = secs.pop("gaussian_keys", 0.0)
    kf = secs.pop("keyframe_features", 0.0)
    return {"prepare_regions_s": sum(secs.values()), "prepare_keys_s": keys, "prepare_keyframe_features_s": kf}


def bench_episodes(scene, n: int, seed: int, distinct: bool = True, draw_factor: int = 5):
    """The bench's goals: ``(EpisodeSet, episodes)`` with ``n`` episodes of ``scene``'s seeded episode set.

    ``distinct``: the first episode of each distinct goal image (goal object, goal image id) of a
    longer draw (``draw_factor`` x ``n`` episodes; the episode sampler is prefix-stable, so its first
    episodes are the plain set's), at most ``n`` of them -- fewer when the home has fewer goal images.
    The plain set repeats images (a home's 5 goal objects x 3 images: 11, 9 and 8 distinct images in
    the first 12 episodes of bench homes 0, 1 and 3), which weighs the medians by the repeats.
    """
    from services.sim import EpisodeConfig, sample_episodes

    if not distinct:
        eps = sample_episodes(scene, n, seed=seed, config=EpisodeConfig())
        return eps, list(eps.episodes)
    eps = sample_episodes(scene, draw_factor * n, seed=seed, config=EpisodeConfig())
    seen: set[tuple[str, int]] = set()
    picked = []
    for ep in eps.episodes:
        key = (ep.goal_key, int(ep.goal_image_id))
        if key not in seen:
            seen.add(key)
            picked.append(ep)
        if len(picked) == n:
            break
    return eps, picked


def print_summary(res: dict) -> None:
    print(f"localization bench: home seed {res['home']['seed']} ({res['home']['rooms']} rooms, {res['home']['area_m2']} m2, "
          f"{res['home']['objects']} objects), map {res['map']['gaussians']} Gaussians / {res['map']['keyframes']} "
          f"keyframes, {res['machine']}")
    oc = res.get("open_category") or {}
    print(f"  goals: {res.get('goal_set', 'episodes')}; goal category: {res.get('category', 'given')}" + (
        f"; open-category selection {'on' if oc.get('enabled') else 'off'}" if res.get("category", "").startswith("none") else ""))
    t = res["times_s"]
    print("  prep: " + ", ".join(f"{k} {v:.1f}" for k, v in t.items()))
    print(f"  {'method':<12} {'goals':>5} {'correct':>8} {'category':>8} {'pos err m':>10} {'rot err deg':>12} "
          f"{'latency ms':>11} {'cpu s':>7}  compute per goal")
    for m, s in res["summary"].items():
        comp = ", ".join(f"{k} {v:.0f}" for k, v in s["compute_median"].items() if math.isfinite(v))
        print(f"  {m:<12} {s['goals']:>5} {s['correct_instance']:>8.2f} {s.get('category_correct', math.nan):>8.2f} "
              f"{s['position_error_median_m']:>10.2f} "
              f"{s['rotation_error_median_deg']:>12.1f} {s['latency_median_ms']:>11.0f} {s['cpu_median_s']:>7.2f}  {comp}"
              + (f"  ({s['errors']} errors)" if s["errors"] else ""))
    g, n = res["summary"].get("gauscoremap"), res["summary"].get("gaussnav")
    if g and n and g["cpu_median_s"] > 0:
        print(f"  gaussnav / gauscoremap CPU per goal: {n['cpu_median_s'] / g['cpu_median_s']:.2f}x")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``gsm localize bench``."""
    from services.localization.config import METHOD_NAMES as METHODS

    p.add_argument("--seed", type=int, default=0, help="home seed")
    p.add_argument("--rooms", type=int, default=2)
    p.add_argument("--area", type=float, default=35.0, help="home footprint (m^2)")
    p.add_argument("--episodes", type=int, default=12, help="goals (episodes) per home")
    p.add_argument("--goals", choices=["distinct", "episodes"], default="distinct",
                   help="distinct: one episode per distinct goal image (default); episodes: the first --episodes "
                        "episodes as sampled (goal images repeat)")
    p.add_argument("--methods", default="gauscoremap,gaussnav,retrieval",
                   help=f"comma-separated, of {', '.join(METHODS)}")
    p.add_argument("--work", type=Path, default=None, help="keep the home, survey and map here (reused when present)")
    p.add_argument("--train-budget", type=float, default=180.0, help="fine-tuning seconds")
    p.add_argument("--pretrained", default=None, help="fine-tuning start weights: 'builtin', a checkpoint path or "
                                                      "'none' (random); only used when the map is not trained yet")
    p.add_argument("--max-frames", type=int, default=None, help="survey frames at most")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--iters-per-keyframe", type=int, default=None, help="mapping optimisation steps per keyframe")
    p.add_argument("--real", type=Path, action="append", default=[], metavar="DIR",
                   help="a real RGB-D recording (e.g. ../shared/data/7scenes-redkitchen-50; repeatable) instead of a "
                        "generated home: map it with held-out frames, localize those (--work: one folder per recording)")
    p.add_argument("--holdout-every", type=int, default=10, help="--real: every N-th frame is a goal, not mapped")
    p.add_argument("--no-category", action="store_true",
                   help="generated homes: do not give the goal's category (Instance ImageNav): the localizer decides")
    p.add_argument("--json", type=Path, default=None, help="also write the numbers here")


def main(args: argparse.Namespace) -> int:
    if getattr(args, "real", None):
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        results = []
        for rec in args.real:
            work = Path(args.work) / Path(rec).name if args.work else Path(tempfile.mkdtemp(prefix="gsm-locbench-real-"))
            res = run_real_bench(Path(rec), work, methods, holdout_every=args.holdout_every,
                                 train_budget_s=float(args.train_budget), progress=True, max_frames=args.max_frames)
            print_real(res)
            results.append(res)
        if args.json:
            Path(args.json).write_text(json.dumps(results if len(results) > 1 else results[0], indent=2, default=float) + "\n")
        return 0
    res = run(args)
    print_summary(res)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2, default=float) + "\n")
    return 0


# ------------------------------------------------------------------------------------------ real data
#: the real sets of ``../shared/data`` (folder name -> reader format, frame subfolder): 7-Scenes and
#: SUN3D share one file layout and differ in their world's up axis, so the format is named here
REAL_SETS = {"7scenes": ("7scenes", "rgbd-frames"), "sun3d": ("sun3d", "seq-01"), "replica": ("replica", "office0"),
             "nyu": ("nyu", "")}


def resolve_recording(recording: Path, fmt: str = "auto") -> tuple[str, Path]:
    """(reader format, folder to open) of a recording folder: ``fmt`` when given, else from the folder's
    name for the shelf's real sets (:data:`REAL_SETS`), else ``shared.datasets.detect_format``."""
    from shared.datasets import DatasetError, detect_format

    p = Path(recording)
    if not p.is_dir():
        raise DatasetError(f"{p} is not a folder")
    if fmt != "auto":
        return fmt, p
    for key, (f, sub) in REAL_SETS.items():
        if p.name.lower().startswith(key):
            return f, (p / sub if sub and (p / sub).is_dir() else p)
    return detect_format(p), p


def lift_if_needed(mdir: Path, encoder=None, progress: bool = True) -> float:
    """Lift the map at ``mdir`` with ``encoder`` (default: the configured one) unless it is lifted;
    returns the seconds it took."""
    from services.localization.mapstate import readiness

    t = time.perf_counter()
    if not readiness(mdir).lifted:
        from services.lifting.pipeline import lift_map
        from shared.encoders import load_encoder

        if progress:
            _log("lifting")
        lift_map(mdir, encoder or load_encoder())
    return time.perf_counter() - t


def trained_service(mdir: Path, methods: Sequence[str], settings, train_budget_s: float, encoder=None,
                    progress: bool = True) -> tuple:
    """The localization service of the map at ``mdir`` (``settings``: LocalizationSettings), its scorer
    fine-tuned first (within ``train_budget_s`` seconds) when one of ``methods`` needs it, and its
    per-map caches prepared. Returns (service, map id, times: train_s, train_steps when trained, the
    preparation's)."""
    from services.localization.methods import methods_needing
    from services.localization.mapstate import readiness
    from services.localization.service import LocalizationService

    settings.train.time_budget_s = float(train_budget_s)
    svc, mid = LocalizationService.for_map_dir(mdir, settings, auto_train=False, text_encoder=encoder)
    times: dict[str, float] = {}
    t = time.perf_counter()
    if any("trained" in methods_needing(m) for m in methods) and not readiness(mdir).trained:
        if progress:
            _log(f"fine-tuning the scorer ({train_budget_s:.0f} s budget)")
        times["train_steps"] = svc.train(mid, progress_bar=progress).steps
    times["train_s"] = time.perf_counter() - t
    times.update(prepare_service(svc, mid, settings))
    return svc, mid, times


def heldout_indices(n: int, holdout_every: int) -> list[int]:
    """The frames ``services.mapping.build.build_map`` leaves out (its rule: the middle one of every
    ``holdout_every``); checked against the build report."""
    return [i for i in range(n) if holdout_every > 0 and i % holdout_every == holdout_every // 2]


def hfov_of(K: np.ndarray, width: int) -> float:
    """Horizontal field of view (deg) of intrinsics ``K`` at ``width`` pixels (the localizers take a
    goal image's hfov; a principal point off the centre is an approximation there)."""
    return float(np.degrees(2.0 * np.arctan(width / (2.0 * float(K[0, 0])))))


def run_real_bench(recording: Path, work: Path, methods: Sequence[str], *, holdout_every: int = 10, train_budget_s: float = 120.0,
                   progress: bool = True, fmt: str = "auto", max_frames: int | None = None,
                   settings=None, mapping_config=None, encoder=None) -> dict:
    """Localization on a real RGB-D recording: the map is built from it (``build_map``) with every
    ``holdout_every``-th frame held out, lifted, its scorer fine-tuned (``train_budget_s``), and every
    held-out frame is localized as a goal image by each of ``methods`` (no category given: the
    encoder classifies the goal image, as for a user's photo). Stages are reused from ``work`` when
    there (a map built with another holdout is rebuilt).

    Returns ``{"dataset", "frames", "held_out", "methods": {m: {"position_error_m_median",
    "rotation_error_deg_median", "localize_ms_median", "cpu_s_median", "n", "errors",
    "within_0.5m_30deg"}}, "map", "times_s", "rows"}``. Real recordings have no instance labels, so
    there is no correct-instance rate; ``within_0.5m_30deg`` is the share of goals whose camera is
    found within 0.5 m and 30 deg. Errors are against the recording's own pose of the frame."""
    import shutil

    import torch

    from services.localization.config import LocalizationSettings
    from services.localization.methods import methods_needing
    from shared.datasets import open_dataset
    from shared.geometry import rotation_angle_deg
    from shared.mapdir import MapDir

    methods = [m for m in methods]
    for m in methods:
        methods_needing(m)  # unknown method -> typed error before any work
    if holdout_every < 2:
        raise ValueError(f"holdout_every must be >= 2 (goal frames are held out of the map), got {holdout_every}")
    torch.set_num_threads(2)
    t_all = time.perf_counter()
    recording = Path(recording)
    fmt_, root = resolve_recording(recording, fmt)
    ds = open_dataset(root, fmt_)
    n = len(ds) if max_frames is None else min(len(ds), int(max_frames))
    held = heldout_indices(n, holdout_every)
    if not held:
        raise ValueError(f"{recording}: {n} frames hold out none at holdout_every={holdout_every}")
    name = recording.name
    work = Path(work)
    mdir = work / "map"
    times: dict[str, float] = {}
    stamp = {"recording": str(recording.resolve()), "format": fmt_, "frames": n, "holdout_every": holdout_every}
    stamp_path = work / "bench_real.json"
    same = stamp_path.is_file() and json.loads(stamp_path.read_text()) == stamp
    t = time.perf_counter()
    if not (same and (mdir / "meta.json").is_file() and MapDir.open(mdir).status("mapping") == "done"):
        from services.mapping.build import build_map
        from services.mapping.config import MappingConfig

        if mdir.exists():
            shutil.rmtree(mdir)
        work.mkdir(parents=True, exist_ok=True)
        if progress:
            _log(f"building the map of {name} ({n} frames, every {holdout_every}th held out)")
        rep = build_map(ds, mdir, mapping_config or MappingConfig(), holdout_every=holdout_every, max_frames=n,
                        map_id="".join(c if c.isalnum() or c in "-_" else "_" for c in name)[:64] or "real",
                        progress=progress, source=f"{fmt_}:{root}")
        if rep.heldout_frames and list(rep.heldout_frames) != held[: len(rep.heldout_frames)]:
            raise RuntimeError(f"the map build held out {rep.heldout_frames}, this bench expected {held}")
        stamp_path.write_text(json.dumps(stamp))
    times["map_build_s"] = time.perf_counter() - t
    times["lift_s"] = lift_if_needed(mdir, encoder, progress)
    settings = settings or LocalizationSettings()
    svc, mid, svc_times = trained_service(mdir, methods, settings, train_budget_s, encoder, progress)
    times.update(svc_times)
    goals = []
    for i in held:
        fr = ds[i]
        goals.append((i, fr.rgb, hfov_of(fr.K, fr.width), np.asarray(fr.world_from_camera, np.float64)))
    rows: dict[str, list[dict]] = {m: [] for m in methods}
    for m in methods:
        i0, rgb0, hf0, _ = goals[0]
        try:  # one untimed goal fills the method's per-map caches
            svc.localize(mid, rgb0, None, None, hf0, m)
        except Exception as exc:  # noqa: BLE001 - reported per goal below
            if progress:
                _log(f"{m}: warm-up failed: {type(exc).__name__}: {exc}")
        for i, rgb, hf, T_true in goals:
            c0, w0 = time.process_time(), time.perf_counter()
            try:
                est = svc.localize(mid, rgb, None, None, hf, m)
            except Exception as exc:  # noqa: BLE001
                rows[m].append({"frame": i, "error": f"{type(exc).__name__}: {exc}"})
                continue
            wall = (time.perf_counter() - w0) * 1e3
            cpu = time.process_time() - c0
            pe = float(np.linalg.norm(est.world_from_camera[:3, 3] - T_true[:3, 3]))
            re = float(rotation_angle_deg(est.world_from_camera[:3, :3], T_true[:3, :3]))
            rows[m].append({"frame": i, "category": est.category, "category_source": est.details.get("category_source"),
                            "position_error_m": pe, "rotation_error_deg": re, "latency_ms": wall, "cpu_s": cpu,
                            "compute": est.compute})
        if progress:
            _log(f"{m}: {len(rows[m])} goals")
    out_methods = {}
    for m, rs in rows.items():
        ok = [r for r in rs if "error" not in r]
        out_methods[m] = {
            "position_error_m_median": _median([r["position_error_m"] for r in ok]),
            "rotation_error_deg_median": _median([r["rotation_error_deg"] for r in ok]),
            "localize_ms_median": _median([r["latency_ms"] for r in ok]),
            "cpu_s_median": _median([r["cpu_s"] for r in ok]),
            "n": len(ok), "errors": len(rs) - len(ok),
            "within_0.5m_30deg": float(np.mean([r["position_error_m"] < 0.5 and r["rotation_error_deg"] < 30 for r in ok]))
            if ok else math.nan,
        }
    md = MapDir.open(mdir)
    times["total_s"] = time.perf_counter() - t_all
    return {"dataset": name, "format": fmt_, "frames": n, "held_out": held, "methods": out_methods,
            "category": "the encoder's classification of each goal image (real recordings name no category)",
            "map": {"gaussians": int(md.meta.get("num_gaussians", 0)), "keyframes": int(md.meta.get("num_keyframes", 0))},
            "machine": f"{platform.machine()} {os.cpu_count()} cpus, torch {torch.__version__}",
            "times_s": times, "rows": rows}


def print_real(res: dict) -> None:
    print(f"localization bench (real): {res['dataset']} ({res['format']}, {res['frames']} frames, {len(res['held_out'])} "
          f"held out as goals), map {res['map']['gaussians']} Gaussians / {res['map']['keyframes']} keyframes, "
          f"{res['machine']}; category: encoder's guess")
    print("  prep: " + ", ".join(f"{k} {v:.1f}" for k, v in res["times_s"].items()))
    print(f"  {'method':<20} {'n':>3} {'pos err m':>10} {'rot err deg':>12} {'<0.5m&30deg':>12} {'latency ms':>11} {'cpu s':>7}")
    for m, s in res["methods"].items():
        print(f"  {m:<20} {s['n']:>3} {s['position_error_m_median']:>10.2f} {s['rotation_error_deg_median']:>12.1f} "
              f"{s['within_0.5m_30deg']:>12.2f} {s['localize_ms_median']:>11.0f} {s['cpu_s_median']:>7.2f}"
              + (f"  ({s['errors']} errors)" if s["errors"] else ""))
