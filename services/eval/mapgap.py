"""``gsm eval mapgap``: where the goal instance is lost on exploration-built maps that survey-built
maps of the same home keep (the exploration-map gap of ``gsm eval iin``), on a bounded number of homes.

Per home (the ``iin`` preset's: the generated home of ``seed`` with its rooms as ``gsm eval iin``
draws them, its episodes, the v3 camera 360x640 HFOV 42 for every observation):

1. two recordings of the same camera, every step's RGB-D frame in the ``gsm`` format: the frontier
   exploration (:class:`services.planning.exploration.Explorer` in-process, from the first episode's
   start, as the planning service runs it; the frames the mapping service would get) and the coverage
   survey (:func:`services.sim.survey.record_survey`: a full turn every 2 m at pitch 0); with ``look``,
   the exploration again with ``look_around_m`` (a full turn after every 1.5 m driven);
2. each one built into a map offline (``build_map``, the preset's 180 px optimisation width, the same
   keyframe rule as the live mapper), lifted, its scorer fine-tuned for the preset's 600 steps;
3. every episode's goal image localized without its category (as ``gsm eval iin`` asks), and per
   episode the evidence of where the instance went: how many of the map's keyframes see the goal
   object (>= ``MIN_PX`` pixels at 1/4 size) and from how far and how high the camera looked at it,
   how many Gaussians lie on it, and whether a candidate region of the localizer lies on it at all
   (and its rank), and whether the goal image's category was read right.

The cause of a wrong instance is read from that evidence (:func:`failure_cause`): ``not seen`` (no
keyframe sees the object), ``category`` (no candidate region lies on it, and the goal image was read
as another category), ``no region`` (seen, category right, but no candidate region lies on it),
``ranked`` (a region on it exists but another one won), ``target`` (the winning region lies on it,
the reported target does not). Printed, and written as JSON; docs/eval-iin.md has the
numbers. Heavy (minutes per map): a benchmark, never a test.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

MIN_PX = 20  # an object is "seen" by a keyframe with at least this many pixels at 1/4 of its size
RENDER_SCALE = 0.25


# The ``look`` map's exploration turns a full circle, camera level, after every 1.5 m driven (about the
# survey's spacing): what the narrow camera's exploration adds to see the objects beside its path.
LOOK_AROUND_M = 1.5
# The survey: a full turn at pitch 0 every 2 m, in steps of 40 deg (about the 42 deg camera's width). The
# bench's 1.4 m / 30 deg survey records ~3x the exploration's frames, too many to map in a bounded run
# on this CPU; this one records about as many as the exploration.
SURVEY_SPACING_M, SURVEY_TURN_DEG = 2.0, 40.0


def _explorations() -> dict:
    from services.planning.config import PlanningSettings

    ex = PlanningSettings().exploration
    return {"exploration": ex, "look": ex.model_copy(update={"look_around_m": LOOK_AROUND_M})}


EXPLORATIONS = _explorations()  # map kind -> the ExplorationConfig of its recording (``survey`` is not one)


def _log(msg: str) -> None:
    print(f"[mapgap] {msg}", file=sys.stderr, flush=True)


def record_exploration(scene, out: Path, rc, start_xyyaw, budget: int, exploration=None) -> dict:
    """Frontier exploration of ``scene`` from ``start_xyyaw`` (x, y m, yaw rad) with the robot camera
    ``rc`` (``RobotConfig``), every step's observation written as a ``gsm`` recording at ``out``.
    ``exploration``: an ``ExplorationConfig`` (default: the planning service's). Returns steps,
    done reason, path length."""
    from services.planning.config import ExplorationConfig, PlanningSettings
    from services.planning.exploration import Explorer
    from services.planning.occupancy import OccupancyMap
    from services.sim.robot import Robot
    from shared.datasets import GsmWriter

    st = PlanningSettings()
    ex_cfg = (exploration or st.exploration or ExplorationConfig()).model_copy(update={"budget_steps": budget})
    explorer = Explorer(OccupancyMap(st.occupancy), ex_cfg, st.controller, st.planner)
    robot = Robot(scene, rc, start=tuple(start_xyyaw))
    with GsmWriter(out, rc.K, rc.image_width, rc.image_height, source=f"gsm frontier exploration of {scene.name}",
                   overwrite=True) as w:
        for _ in range(budget + 1):
            obs = robot.observe(ids=False)
            w.write(obs.to_frame())
            o = robot.odom
            step = explorer.step(o.x, o.y, o.yaw, o.pitch, obs.depth, obs.K, obs.world_from_camera)
            if not step.running:
                break
            c = step.command
            robot.move(c.linear, c.angular, c.pitch)
    return {"steps": explorer.steps, "done_reason": explorer.done_reason or "budget", "frames": w.n,
            "path_m": float(robot.path_length)}


def downscaled(rec: Path, out: Path, factor: int) -> Path:
    """The ``gsm`` recording ``rec`` at 1/``factor`` of its size in ``out`` (colour area-averaged, depth
    the nearest sample, intrinsics scaled): the same trajectory, a cheaper map."""
    import cv2

    from shared.datasets import Frame, GsmWriter, open_dataset

    if (out / "meta.json").is_file() and json.loads((out / "meta.json").read_text()).get("complete"):
        return out
    ds = open_dataset(rec, "gsm")
    f0 = ds[0]
    w, h = f0.width // factor, f0.height // factor
    K = f0.K.copy()
    K[:2] *= np.array([[w / f0.width], [h / f0.height]])
    with GsmWriter(out, K, w, h, source=f"{rec.name} at 1/{factor} size", overwrite=True) as wr:
        for i in range(len(ds)):
            f = ds[i]
            wr.write(Frame(rgb=cv2.resize(f.rgb, (w, h), interpolation=cv2.INTER_AREA),
                           depth=cv2.resize(f.depth, (w, h), interpolation=cv2.INTER_NEAREST), K=K,
                           world_from_camera=f.world_from_camera, stamp_ns=f.stamp_ns, seq=i))
    return out


def cameras(src: Path) -> list[tuple[np.ndarray, np.ndarray, int, int]]:
    """``(K, world_from_camera, width, height)`` of every keyframe of the map directory ``src``, or of
    every frame of the ``gsm`` recording ``src`` (read from its poses, no image loaded)."""
    src = Path(src)
    if (src / "poses.jsonl").is_file():
        from shared.geometry import pose_to_matrix

        intr = json.loads((src / "intrinsics.json").read_text())
        K = np.asarray(intr["K"], np.float64)
        rows = [json.loads(x) for x in (src / "poses.jsonl").read_text().splitlines() if x.strip()]
        return [(K, pose_to_matrix(r["position"], r["orientation"]), int(intr["width"]), int(intr["height"]))
                for r in rows]
    from shared.mapdir import MapDir

    return [(kf.K, kf.world_from_camera, kf.width, kf.height) for kf in MapDir.open(src).keyframe_infos()]


def object_views(scene, src: Path, object_ids) -> dict[str, dict]:
    """Per object id: how the :func:`cameras` of ``src`` (a map's keyframes or a recording's frames) saw
    it, rendered in the true scene at :data:`RENDER_SCALE` (``keyframes``: those with >=
    :data:`MIN_PX` pixels of it; ``max_px_share``: the largest share of a frame it filled; ``dist_m``:
    the nearest and median camera-to-object distance of those views; ``elev_deg``: the median elevation
    of the object's centre in those views, above the optical axis)."""
    want = {int(i) for i in object_ids}
    objs = {o.id: o for o in scene.objects if o.id in want}
    rows = {i: {"keyframes": 0, "px": [], "dist": [], "elev": []} for i in want}
    for K0, T, width, height in cameras(src):
        w, h = max(8, int(round(width * RENDER_SCALE))), max(8, int(round(height * RENDER_SCALE)))
        K = K0.copy()
        K[:2] *= np.array([[w / width], [h / height]])
        rr = scene.render(K, w, h, T, ids=True, rgb=False, max_depth=8.0)
        inst = rr.instance[(rr.depth > 0)]
        counts = np.bincount(inst[inst >= 0], minlength=max(want) + 1) if inst.size else np.zeros(max(want) + 1)
        for i in want:
            if counts[i] >= MIN_PX:
                o = objs[i]
                c = (np.asarray(o.bbox_min) + np.asarray(o.bbox_max)) / 2
                pc = np.linalg.inv(T) @ np.r_[c, 1.0]
                r = rows[i]
                r["keyframes"] += 1
                r["px"].append(counts[i] / (w * h))
                r["dist"].append(float(np.linalg.norm(pc[:3])))
                r["elev"].append(float(np.degrees(math.atan2(-pc[1], max(pc[2], 1e-6)))))
    out = {}
    for i, r in rows.items():
        out[str(i)] = {"keyframes": r["keyframes"], "max_px_share": float(max(r["px"], default=0.0)),
                       "dist_m_min": float(min(r["dist"], default=math.nan)),
                       "dist_m_median": float(np.median(r["dist"])) if r["dist"] else math.nan,
                       "elev_deg_median": float(np.median(r["elev"])) if r["elev"] else math.nan}
    return out


def gaussians_on(scene, mdir: Path, object_ids, margin: float = 0.05) -> dict[str, int]:
    """Per object id: the map's Gaussians whose mean lies in the object's box grown by ``margin`` m."""
    from shared.mapdir import MapDir

    g = MapDir.open(mdir).load_gaussians()
    mu = np.asarray(g.means)
    out = {}
    for o in scene.objects:
        if str(o.id) in {str(i) for i in object_ids}:
            lo, hi = np.asarray(o.bbox_min) - margin, np.asarray(o.bbox_max) + margin
            out[str(o.id)] = int(np.all((mu >= lo) & (mu <= hi), axis=1).sum())
    return out


def failure_cause(correct: float, views: int, category_ok: bool, candidate_rank: int | None,
                  winner_on_goal: bool = False) -> str:
    """Why an episode's instance was lost (see the module docstring); ``ok`` when it was not."""
    if correct >= 0.5:
        return "ok"
    if views == 0:
        return "not seen"
    if winner_on_goal:
        return "target"
    if candidate_rank is None:
        return "no region" if category_ok else "category"
    return "ranked"


def build_and_prepare(rec: Path, mdir: Path, opt_width: int, train_steps: int):
    """The map of recording ``rec`` at ``mdir`` (built, lifted; reused when there), and its trained
    localization service: ``(service, map id, times)``."""
    from services.eval.localization_bench import lift_if_needed, trained_service
    from services.localization.config import LocalizationSettings
    from services.mapping.build import build_map
    from services.mapping.config import MappingConfig
    from shared.datasets import open_dataset
    from shared.mapdir import MapDir

    times: dict[str, float] = {}
    t = time.perf_counter()
    if not ((mdir / "meta.json").is_file() and MapDir.open(mdir).status("mapping") == "done"):
        if mdir.exists():
            import shutil

            shutil.rmtree(mdir)
        cfg = MappingConfig()
        cfg.optim.max_opt_width = opt_width
        build_map(open_dataset(rec, "gsm"), mdir, cfg, holdout_every=0, map_id=mdir.name, progress=False,
                  source=f"gsm:{rec.name}")
    times["map_s"] = time.perf_counter() - t
    times["lift_s"] = lift_if_needed(mdir, progress=False)
    settings = LocalizationSettings()
    settings.train.iterations = int(train_steps)
    svc, mid, tt = trained_service(mdir, ["gauscoremap"], settings, 86400.0, progress=False)
    times.update(tt)
    return svc, mid, times


def candidate_rows(scene, ep, est) -> list[dict]:
    """The candidates of estimate ``est``, best selection score first: kind, category, size, mean
    semantic score, selection score, whether its centroid lies on ``ep``'s goal object, whether it won."""
    from services.sim.metrics import target_on_goal_object

    rows = [{"id": int(c.region_id), "kind": c.kind, "category": c.category, "n": int(c.n_gaussians),
             "semantic": round(float(c.semantic_score), 4),
             "score": None if c.geometric_score is None else round(float(c.geometric_score), 5),
             "on_goal": bool(target_on_goal_object(scene, ep, c.centroid) > 0),
             "winner": est.region_id is not None and int(c.region_id) == int(est.region_id)}
            for c in est.candidates]
    return sorted(rows, key=lambda r: -(r["score"] if r["score"] is not None else -1.0))


def localize_rows(svc, mid: str, scene, eps, views: dict, on_obj: dict, method: str = "gauscoremap") -> list[dict]:
    """Every episode of ``eps`` localized without its category, with the evidence of
    :func:`failure_cause`: ``goal_candidate_rank`` is the rank, by selection score, of the best
    candidate lying on the goal object (None: none does)."""
    from services.sim.metrics import target_on_goal_object

    rows = []
    for ep in eps.episodes:
        ig = eps.image_goal_of(ep)
        rgb = ig.render(scene).rgb
        est = svc.localize(mid, rgb, None, np.array(ep.start_position[:2]), ig.hfov, method)
        correct = target_on_goal_object(scene, ep, est.target_position)
        cands = candidate_rows(scene, ep, est)
        rank = next((k for k, c in enumerate(cands) if c["on_goal"]), None)
        win = next((c for c in cands if c["winner"]), None)
        gid = str(ep.goal_object_id)
        v = views.get(gid, {})
        rows.append({"episode": ep.episode_id, "category": ep.object_category, "goal_object": gid,
                     "correct_instance": correct, "estimated_category": est.category,
                     "classifier_category": est.details.get("classifier_category"),
                     "candidates": len(cands), "goal_candidate_rank": rank,
                     "winner": win, "target_rule": est.details.get("target_rule"),
                     "pnp_inliers": est.details.get("pnp_inliers"), "support": est.details.get("support"),
                     "goal_keyframes": v.get("keyframes", 0), "goal_dist_m_min": v.get("dist_m_min"),
                     "goal_elev_deg": v.get("elev_deg_median"), "goal_px_share": v.get("max_px_share"),
                     "goal_gaussians": on_obj.get(gid, 0),
                     "cause": failure_cause(correct, v.get("keyframes", 0), est.category == ep.object_category, rank,
                                            bool(win and win["on_goal"])),
                     "top_candidates": cands[:8] + ([cands[rank]] if rank is not None and rank >= 8 else [])})
    return rows


def record(scene, rec: Path, kind: str, rc, start_xyyaw, budget: int = 1200) -> dict:
    """The ``kind`` recording (``exploration``, ``look`` or ``survey``) of ``scene`` at ``rec`` with the
    camera ``rc``, unless a complete one is there."""
    from services.sim import SurveyConfig, record_survey

    if (rec / "meta.json").is_file() and json.loads((rec / "meta.json").read_text()).get("complete"):
        return {}
    _log(f"recording the {kind} of {scene.name}")
    if kind in EXPLORATIONS:
        return record_exploration(scene, rec, rc, start_xyyaw, budget, EXPLORATIONS[kind])
    if kind != "survey":
        raise ValueError(f"unknown map kind {kind!r} (exploration, look, survey)")
    record_survey(scene, rec, rc, SurveyConfig(spacing=SURVEY_SPACING_M, turn_step_deg=SURVEY_TURN_DEG, ids=False),
                  overwrite=True, progress=False)
    return {}


def _home(out: Path, seed: int, rooms: int, episodes: int):
    """``(folder, scene, episodes, robot camera, start)`` of home ``seed`` as the ``iin`` preset makes it
    (the exploration starts at its first episode's start)."""
    from services.eval.iin import EvalConfig, make_home
    from services.sim import RobotConfig

    cfg = EvalConfig.iin(homes=1, episodes_per_home=episodes)
    hdir = out / f"home{seed}"
    hdir.mkdir(parents=True, exist_ok=True)
    scene, eps = make_home(hdir, cfg, seed, rooms)
    rc = RobotConfig(image_width=cfg.sim_size[0], image_height=cfg.sim_size[1], hfov_deg=cfg.sim_hfov)
    first = eps.episodes[0]
    return hdir, scene, eps, rc, (float(first.start_position[0]), float(first.start_position[1]), float(first.start_yaw))


def home_views(out: Path, seed: int, rooms: int, episodes: int, kinds, budget: int = 1200) -> dict:
    """Only the recordings of one home and how each saw the goal objects (:func:`object_views` of every
    frame; no map): ``{kind: {"frames", "views"}}``, and the objects' categories and heights."""
    hdir, scene, eps, rc, start = _home(out, seed, rooms, episodes)
    goal_ids = sorted({str(e.goal_object_id) for e in eps.episodes}, key=int)
    objs = {str(o.id): o for o in scene.objects}
    res = {"seed": seed, "rooms": rooms, "objects": {i: {"category": objs[i].category, "height_m": round(
        float(objs[i].bbox_max[2] - objs[i].bbox_min[2]), 2)} for i in goal_ids}, "kinds": {}}
    for kind in kinds:
        rec = hdir / f"rec_{kind}"
        record(scene, rec, kind, rc, start, budget)
        res["kinds"][kind] = {"frames": len(cameras(rec)), "views": object_views(scene, rec, goal_ids)}
    return res


def print_views(r: dict) -> None:
    kinds = list(r["kinds"])
    print(f"home {r['seed']} ({r['rooms']} rooms): frames seeing each goal object, median elevation above the axis")
    print("| goal object (height) | " + " | ".join(f"{k}: {r['kinds'][k]['frames']} frames" for k in kinds) + " |")
    print("|---|" + "---|" * len(kinds))
    for i, o in r["objects"].items():
        cells = []
        for k in kinds:
            v = r["kinds"][k]["views"][i]
            cells.append(f"{v['keyframes']}, {v['elev_deg_median']:+.0f} deg" if v["keyframes"] else "not seen")
        print(f"| {o['category']} ({o['height_m']:.2f} m) | " + " | ".join(cells) + " |")


def run_home(out: Path, seed: int, rooms: int, episodes: int, kinds=("exploration", "survey"),
             budget: int = 1200, opt_width: int = 180, train_steps: int = 600, factor: int = 1,
             relocalize: bool = False) -> dict:
    """One home (see the module docstring); its work under ``out/home<seed>``, reused when there.
    ``factor`` > 1 maps the recordings at 1/factor of the camera's size (the same trajectories).
    ``relocalize``: the episodes localized again on the maps there (the localizer's settings as the
    environment gives them now), not read from an earlier run's results."""
    hdir, scene, eps, rc, start = _home(out, seed, rooms, episodes)
    goal_ids = sorted({str(e.goal_object_id) for e in eps.episodes}, key=int)
    res: dict = {"seed": seed, "rooms": rooms, "objects": len(scene.objects), "episodes": len(eps.episodes), "maps": {}}
    for kind in kinds:
        tag = kind if factor == 1 else f"{kind}_1of{factor}"
        rec, mdir, done = hdir / f"rec_{kind}", hdir / f"map_{tag}", hdir / f"mapgap_{tag}.json"
        if done.is_file() and not relocalize:  # measured by an earlier run
            res["maps"][kind] = json.loads(done.read_text())
            continue
        # a relocalized map keeps its recording's and its build's numbers from the first run
        prev = {k: v for k, v in json.loads(done.read_text()).items() if k not in ("rows", "correct_instance")} \
            if done.is_file() else {}
        t = time.perf_counter()
        info = record(scene, rec, kind, rc, start, budget)
        if not prev:
            info["record_s"] = time.perf_counter() - t
        _log(f"home {seed}: building / lifting / training the {tag} map")
        src = rec if factor == 1 else downscaled(rec, hdir / f"rec_{tag}", factor)
        svc, mid, times = build_and_prepare(src, mdir, opt_width // factor, train_steps)
        frame_views = object_views(scene, rec, goal_ids)  # every frame of the recording
        views = object_views(scene, mdir, goal_ids)
        on_obj = gaussians_on(scene, mdir, goal_ids)
        rows = localize_rows(svc, mid, scene, eps, views, on_obj)
        from shared.mapdir import MapDir

        from services.localization.config import LocalizationSettings

        md = MapDir.open(mdir)
        m = {**times, **prev, **info, "localization_settings": LocalizationSettings().model_dump(mode="json"),
             "frames": json.loads((rec / "meta.json").read_text()).get("frames"),
             "keyframes": int(md.meta.get("num_keyframes", 0)), "gaussians": int(md.meta.get("num_gaussians", 0)),
             "correct_instance": float(np.mean([r["correct_instance"] for r in rows])), "rows": rows,
             "frame_views": frame_views}
        res["maps"][kind] = m
        _log(f"home {seed} {tag}: correct instance {m['correct_instance']:.2f} ({m['keyframes']} keyframes)")
        done.write_text(json.dumps(m, indent=2, default=float) + "\n")
    return res


def print_table(results: list[dict]) -> None:
    print("| home | map | frames / keyframes | correct instance | episode: goal keyframes, nearest m, "
          "Gaussians on it, rank of a region on it, cause |")
    print("|---|---|---|---|---|")
    for r in results:
        for kind, m in r["maps"].items():
            eps = "; ".join(f"{x['episode']}: {x['goal_keyframes']}, {x['goal_dist_m_min']:.1f}, {x['goal_gaussians']}, "
                            f"{x['goal_candidate_rank']}, {x['cause']}" for x in m["rows"])
            print(f"| {r['seed']} ({r['rooms']} rooms) | {kind} | {m['frames']} / {m['keyframes']} | "
                  f"{m['correct_instance']:.2f} | {eps} |")


def main(args: argparse.Namespace) -> int:
    from services.eval.iin import EvalConfig, home_plan

    seeds = [int(s) for s in args.seeds.split(",")]
    rooms = dict(home_plan(EvalConfig.iin(homes=max(seeds) - 99, episodes_per_home=args.episodes)))
    out = Path(args.out)
    kinds = tuple(k.strip() for k in args.maps.split(","))
    if args.views_only:
        views = [home_views(out, s, rooms.get(s, 3), args.episodes, kinds) for s in seeds]
        (out / "views.json").write_text(json.dumps(views, indent=2, default=float) + "\n")
        for r in views:
            print_views(r)
        return 0
    results = [run_home(out, s, rooms.get(s, 3), args.episodes, kinds, factor=args.factor,
                        relocalize=args.relocalize) for s in seeds]
    (out / "mapgap.json").write_text(json.dumps(results, indent=2, default=float) + "\n")
    print_table(results)
    return 0
