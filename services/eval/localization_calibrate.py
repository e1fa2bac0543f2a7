"""``gsm localize calibrate``: fit the confidence model (``services.localization.confidence``) on generated
homes, and check it on a real recording.

Fit: each home of ``--seeds`` is built as the bench builds its homes (``localization_bench.prepare_home``, reused from
``--work``), trained, its goals sampled (``localization_bench.bench_episodes``); every goal image is localized in its
own home with its category and without (label: the goal camera within 0.5 m and the target on the goal
instance) and in every *other* home without (out of map: label 0). The features of each estimate
(``confidence_features``) and the labels fit a logistic regression; the reliability table and the
expected calibration error are reported on leave-one-home-out predictions (each home's goals predicted
by the model fitted on the other homes), so they say how the model does on a home it has not seen;
the shipped model is the fit on all homes (``--out``, default the package's ``confidence_model.json``,
with the commit it was fitted at).

Check (``--check-map MAP --check-recording REC [--out-of-map REC2]``): goal frames of a real recording
(every ``--check-every``-th, mapped or not) localized in its map with the shipped model: confidence beside
the camera's error; frames of another recording as out-of-map goals.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from services.localization.confidence import (
    FEATURES, LABEL, MODEL_PATH, ConfidenceModel, confidence_features, expected_calibration_error, fit_logistic,
    reliability,
)

#: within this distance (m) of the true goal camera an estimate counts as right
RIGHT_WITHIN_M = 0.5


def _log(msg: str) -> None:
    print(f"[calibrate] {msg}", file=sys.stderr, flush=True)


def git_commit() -> str | None:
    """The repository's HEAD commit (None outside a git checkout)."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                             text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def _settings(train_budget: float):
    from services.localization.config import LocalizationSettings

    s = LocalizationSettings()
    s.train.time_budget_s = float(train_budget)
    s.confidence.enabled = False  # the features are computed here, from the raw estimate
    return s


def _row(svc, mid: str, est, rgb: np.ndarray, label: int, **meta) -> dict:
    from shared.geometry import intrinsics_from_hfov

    H, W = rgb.shape[:2]
    K = intrinsics_from_hfov(W, H, float(est.details["focal"]["hfov_deg"]))
    f = confidence_features(est, K, W, H, svc.context(mid).gmap, rgb)
    return {**meta, "label": int(label), "features": f, "heuristic": float(est.confidence)}


def _goals(work: Path, seed: int, rooms: int, area: float, episodes: int):
    """(scene, [(episode, image goal, rgb)]) of generated home ``seed``: the scene reused from
    ``work/home<seed>/scene`` (as ``bench.prepare_home`` keeps it), else generated there; the bench's goals."""
    from services.eval.localization_bench import bench_episodes
    from services.sim import HomeConfig, Scene, generate_home

    sdir = Path(work) / f"home{seed}" / "scene"
    if (sdir / "scene.json").is_file():
        scene = Scene.load(sdir)
    else:
        scene = generate_home(int(seed), HomeConfig(rooms=rooms, area_m2=area))
        scene.save(sdir)
    eps, picked = bench_episodes(scene, episodes, int(seed))
    return scene, [(ep, eps.image_goal_of(ep), eps.image_goal_of(ep).render(scene).rgb) for ep in picked]


def collect_home(work: Path, seed: int, others: dict, episodes: int, train_budget: float, *, rooms: int = 2,
                 area: float = 35.0, max_frames: int | None = 120, method: str = "gauscoremap") -> list[dict]:
    """Feature rows (``{"home", "episode", "kind", "label", "features", ...}``) of generated home ``seed``:
    its own goals with and without their category, and the goal images of ``others`` (seed -> goals,
    :func:`_goals`) as out-of-map goals, as many as its own."""
    import torch

    from services.eval.localization_bench import prepare_home, prepare_service as _prepare
    from services.localization.mapstate import readiness
    from services.localization.service import LocalizationService
    from services.sim.metrics import target_on_goal_object

    torch.set_num_threads(2)
    scene, mdir, _ = prepare_home(Path(work) / f"home{seed}", int(seed), rooms, area, 320, 240, max_frames, None,
                                  train_budget)
    settings = _settings(train_budget)
    svc, mid = LocalizationService.for_map_dir(mdir, settings, auto_train=False)
    if not readiness(mdir).trained:
        _log(f"home {seed}: fine-tuning the scorer ({train_budget:.0f} s)")
        svc.train(mid, progress_bar=False)
    _prepare(svc, mid, settings)
    _, goals = _goals(work, seed, rooms, area, episodes)
    rows = []
    t = time.perf_counter()
    for ep, ig, rgb in goals:
        T_true = ig.world_from_camera()
        for cat in (ep.object_category, None):
            try:
                est = svc.localize(mid, rgb, cat, np.array(ep.start_position[:2]), ig.hfov, method)
            except Exception as exc:  # noqa: BLE001 - a failed goal is no estimate to calibrate
                _log(f"home {seed} episode {ep.episode_id}: {type(exc).__name__}: {exc}")
                continue
            err = float(np.linalg.norm(est.world_from_camera[:3, 3] - T_true[:3, 3]))
            right = bool(target_on_goal_object(scene, ep, est.target_position)) and err < RIGHT_WITHIN_M
            rows.append(_row(svc, mid, est, rgb, right, home=int(seed), episode=str(ep.episode_id),
                             kind="in_map" if cat else "in_map_no_category", position_error_m=err))
    away = [(o, g) for o, gs in others.items() if o != seed for g in gs]
    for o, (ep, ig, rgb) in away[: len(goals)]:
        try:
            est = svc.localize(mid, rgb, None, None, ig.hfov, method)
        except Exception as exc:  # noqa: BLE001
            _log(f"home {seed}, goal of home {o}: {type(exc).__name__}: {exc}")
            continue
        rows.append(_row(svc, mid, est, rgb, 0, home=int(seed), episode=f"home{o}:{ep.episode_id}", kind="out_of_map"))
    _log(f"home {seed}: {len(rows)} estimates in {time.perf_counter() - t:.0f} s")
    return rows


def collect_homes(work: Path, seeds: Sequence[int], episodes: int, train_budget: float, *, rooms: int = 2,
                  area: float = 35.0, max_frames: int | None = 120, method: str = "gauscoremap",
                  reuse: bool = True) -> list[dict]:
    """:func:`collect_home` of every home of ``seeds`` (each the others' goals as out-of-map goals); a
    home's rows are kept in ``work/home<seed>/calibration_rows.json`` with the seeds and settings they
    came from and reused while those hold (``reuse``; after a code change: ``--fresh``)."""
    from services.localization.config import LocalizationSettings

    others = {int(s): _goals(work, int(s), rooms, area, episodes)[1] for s in seeds}
    stamp = {"seeds": [int(s) for s in seeds], "episodes": episodes, "method": method,
             "settings": LocalizationSettings().model_dump(mode="json", exclude={"confidence"})}
    rows = []
    for s in seeds:
        cache = Path(work) / f"home{s}" / "calibration_rows.json"
        if reuse and cache.is_file():
            got = json.loads(cache.read_text())
            if got.get("stamp") == json.loads(json.dumps(stamp)):
                _log(f"home {s}: {len(got['rows'])} rows reused from {cache}")
                rows += got["rows"]
                continue
        rs = collect_home(work, int(s), others, episodes, train_budget, rooms=rooms, area=area, max_frames=max_frames,
                          method=method)
        cache.write_text(json.dumps({"stamp": stamp, "rows": rs}, default=float) + "\n")
        rows += rs
    return rows


def fit_rows(rows: list[dict], l2: float = 1.0, bins: int = 5) -> tuple[ConfidenceModel, dict]:
    """The model fitted on all ``rows`` and its report: leave-one-home-out reliability table and ECE
    (homes with both labels among the others), and the in-sample ones."""
    X = np.array([[r["features"][f] for f in FEATURES] for r in rows], np.float64)
    y = np.array([r["label"] for r in rows], np.float64)
    homes = np.array([r["home"] for r in rows])
    model = fit_logistic(X, y, l2)
    p_in = model.predict(X)
    p_cv = np.full(len(rows), np.nan)
    for h in np.unique(homes):
        tr = homes != h
        if len(np.unique(y[tr])) == 2:
            p_cv[~tr] = fit_logistic(X[tr], y[tr], l2).predict(X[~tr])
    ok = np.isfinite(p_cv)
    kinds = sorted({r["kind"] for r in rows})
    rep = {"n": len(rows), "right": int(y.sum()), "by_kind": {k: {"n": sum(r["kind"] == k for r in rows),
                                                                   "right": sum(r["label"] for r in rows if r["kind"] == k)}
                                                               for k in kinds},
           "ece_in_sample": expected_calibration_error(p_in, y, bins), "reliability_in_sample": reliability(p_in, y, bins),
           "ece_leave_one_home_out": expected_calibration_error(p_cv[ok], y[ok], bins) if ok.any() else None,
           "reliability_leave_one_home_out": reliability(p_cv[ok], y[ok], bins) if ok.any() else [],
           "heuristic_ece": expected_calibration_error(np.clip([r["heuristic"] for r in rows], 0, 1), y, bins),
           "out_of_map_max_confidence_leave_one_home_out": float(np.nanmax(np.where(
               [r["kind"] == "out_of_map" for r in rows], p_cv, np.nan))) if ok.any() and "out_of_map" in kinds else None}
    for r, a, b in zip(rows, p_in, p_cv):
        r["p_in_sample"], r["p_leave_one_home_out"] = float(a), (None if not math.isfinite(b) else float(b))
    return model, rep


def calibrate(args) -> int:
    import torch

    seeds = [int(s) for s in str(args.seeds).split(",") if s.strip()]
    if len(seeds) < 2:
        print("gsm localize calibrate: --seeds needs two homes at least (out-of-map goals come from the others)",
              file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    rows = collect_homes(Path(args.work), seeds, args.episodes, args.train_budget, rooms=args.rooms, area=args.area,
                         max_frames=args.max_frames, reuse=not args.fresh)
    model, rep = fit_rows(rows, args.l2)
    commit = git_commit()
    model.meta = {"label": LABEL, "fitted_at_commit": commit, "fitted_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                  "command": "gsm localize calibrate " + " ".join(sys.argv[3:]), "seeds": seeds, "l2": args.l2,
                  "machine": f"{platform.machine()} {os.cpu_count()} cpus, torch {torch.__version__}",
                  **{k: rep[k] for k in ("n", "right", "by_kind", "ece_leave_one_home_out", "ece_in_sample",
                                         "reliability_leave_one_home_out")}}
    out = Path(args.out) if args.out else MODEL_PATH
    model.save(out)
    print_report(rep, model)
    print(f"model -> {out} (commit {commit}), {time.perf_counter() - t0:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps({"report": rep, "model": model.to_dict(), "rows": rows}, indent=1,
                                              default=float) + "\n")
    return 0


def print_report(rep: dict, model: ConfidenceModel) -> None:
    print(f"confidence calibration: {rep['n']} estimates, {rep['right']} right; " +
          ", ".join(f"{k} {v['right']}/{v['n']}" for k, v in rep["by_kind"].items()))
    print("  coefficients (standardised): " + ", ".join(f"{f} {c:+.2f}" for f, c in zip(model.features, model.coef)) +
          f", intercept {model.intercept:+.2f}")
    for name in ("leave_one_home_out", "in_sample"):
        print(f"  reliability ({name.replace('_', ' ')}): ECE {rep['ece_' + name]:.3f}")
        print(f"    {'bin':<11} {'n':>4} {'mean conf':>10} {'observed':>9}")
        for b in rep["reliability_" + name]:
            print(f"    {b['bin'][0]:.1f}-{b['bin'][1]:.1f}    {b['n']:>4} {b['mean_confidence']:>10.2f} {b['observed']:>9.2f}")
    print(f"  the selection's heuristic (share x semantic) as a probability: ECE {rep['heuristic_ece']:.3f}")
    if rep.get("out_of_map_max_confidence_leave_one_home_out") is not None:
        print(f"  out-of-map goals: highest confidence {rep['out_of_map_max_confidence_leave_one_home_out']:.2f}")


# ---------------------------------------------------------------------------------------- real check
def check_real(map_dir: Path, recording: Path, every: int = 5, out_of_map: Path | None = None,
               out_of_map_frames: int = 5) -> dict:
    """Goal frames ``0, every, 2 every, ...`` of ``recording`` (mapped or held out) localized in its map
    ``map_dir`` with the shipped confidence (their true field of view given), and ``out_of_map_frames``
    frames spread over ``out_of_map`` (another recording) as goals that are not in the map."""
    import cv2

    from services.eval.localization_bench import hfov_of, resolve_recording
    from services.localization.service import LocalizationService
    from shared.datasets import open_dataset

    svc, mid = LocalizationService.for_map_dir(Path(map_dir).resolve(), auto_train=False)
    rows = []

    def run(ds, i, kind, T_true):
        fr = ds[i]
        ok, enc = cv2.imencode(".png", np.ascontiguousarray(fr.rgb[:, :, ::-1]))
        est = svc.localize(mid, enc.tobytes(), None, None, hfov_of(fr.K, fr.width), "gauscoremap")
        err = None if T_true is None else float(np.linalg.norm(est.world_from_camera[:3, 3] - T_true[:3, 3]))
        c = est.details.get("confidence", {})
        rows.append({"kind": kind, "frame": i, "position_error_m": err, "confidence": float(est.confidence),
                     "reason": c.get("reason"), "features": c.get("features")})
        _log(f"{kind} {i}: error {err if err is None else round(err, 3)} m, confidence {est.confidence:.2f}")

    fmt, root = resolve_recording(Path(recording))
    ds = open_dataset(root, fmt)
    for i in range(0, len(ds), max(1, int(every))):
        run(ds, i, "in_map", np.asarray(ds[i].world_from_camera, np.float64))
    if out_of_map is not None:
        fmt2, root2 = resolve_recording(Path(out_of_map))
        ds2 = open_dataset(root2, fmt2)
        for i in np.linspace(0, len(ds2) - 1, int(out_of_map_frames)).round().astype(int):
            run(ds2, int(i), "out_of_map", None)
    ins = [r for r in rows if r["kind"] == "in_map"]
    right = [r for r in ins if r["position_error_m"] < RIGHT_WITHIN_M]
    outs = [r for r in rows if r["kind"] == "out_of_map"]
    return {"recording": str(recording), "out_of_map": None if out_of_map is None else str(out_of_map), "rows": rows,
            "in_map_right": len(right), "in_map": len(ins),
            "confidence_right_median": float(np.median([r["confidence"] for r in right])) if right else None,
            "confidence_right_min": float(min(r["confidence"] for r in right)) if right else None,
            "confidence_out_of_map_max": float(max(r["confidence"] for r in outs)) if outs else None}


def check(args) -> int:
    res = check_real(args.check_map, args.check_recording, args.check_every, args.out_of_map)
    print(f"confidence on {res['recording']}: {res['in_map_right']}/{res['in_map']} goals within {RIGHT_WITHIN_M} m, "
          f"their confidence median {res['confidence_right_median']}, min {res['confidence_right_min']}; "
          f"out-of-map goals ({res['out_of_map']}): highest confidence {res['confidence_out_of_map_max']}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1, default=float) + "\n")
    return 0


def add_arguments(c) -> None:
    """The arguments of ``gsm localize calibrate``."""
    c.add_argument("--seeds", default="21,22", help="generated home seeds, comma-separated, two at least (not the bench "
                                                   "homes 0, 1, 3, the pre-training's 11-16 nor the evaluation's 100-109)")
    c.add_argument("--work", type=Path, default=Path("out/calibrate"), help="keep the homes here (home<seed>/; reused)")
    c.add_argument("--episodes", type=int, default=12, help="distinct goal images per home")
    c.add_argument("--train-budget", type=float, default=90.0, help="fine-tuning seconds per home")
    c.add_argument("--rooms", type=int, default=2)
    c.add_argument("--area", type=float, default=35.0, help="home footprint (m^2)")
    c.add_argument("--max-frames", type=int, default=120, help="survey frames at most per home")
    c.add_argument("--l2", type=float, default=1.0, help="L2 penalty of the logistic regression")
    c.add_argument("--fresh", action="store_true", help="localize every goal again (after a code change), not the "
                                                        "rows kept in the work folder")
    c.add_argument("--out", type=Path, default=None, help="model JSON (default: the package's confidence_model.json)")
    c.add_argument("--check-map", type=Path, default=None, help="instead of fitting: check the model on this map")
    c.add_argument("--check-recording", type=Path, default=None, help="--check-map's recording (goal frames)")
    c.add_argument("--check-every", type=int, default=5, help="every N-th frame of it is a goal")
    c.add_argument("--out-of-map", type=Path, default=None, help="another recording: its frames are out-of-map goals")
    c.add_argument("--json", type=Path, default=None, help="also write the rows and the report here")


def main(args) -> int:
    if args.check_map is not None:
        if args.check_recording is None:
            print("gsm localize calibrate: --check-map needs --check-recording", file=sys.stderr)
            return 2
        return check(args)
    return calibrate(args)
