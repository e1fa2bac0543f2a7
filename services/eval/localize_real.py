"""``gsm eval localize-real``: goal-camera precision on a real RGB-D recording, with novel viewpoints.

Protocol (the stretch protocol; printed, never asserted):

* the map is built from every ``stride``-th frame of the recording *outside* a held-out stretch
  ``[A, B)`` of the trajectory (``services.mapping.build.build_map`` on that subset), lifted, its
  scorer fine-tuned;
* **far** goals: frames inside the stretch (the camera's path there was never mapped: novel
  viewpoints), every ``stride``-th from ``A + stride // 2``;
* **near** goals: frames half-way between two mapped frames outside the stretch (``i + stride // 2``
  for a mapped ``i``), evenly thinned to ``--goals`` of them;
* each goal image is localized by every method (no category given: the encoder classifies it, as a
  user's photo; the true horizontal field of view given), errors against the recording's own pose.

Per method and goal set: median position (cm) / rotation (deg) error of the goal camera, recall at
5 cm / 5 deg and 2 cm / 2 deg (both within), and the median process CPU seconds per goal (warm: one
untimed goal first fills each method's per-map caches).

The work folder keeps the built, lifted and trained map (``map/``) with a stamp of what built it
(``stretch_bench.json``): a rerun with the same recording, stride and stretch costs the goals only.
"""

from __future__ import annotations

import argparse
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

#: recall thresholds: (cm, deg) pairs, both must hold
RECALL_AT = ((5.0, 5.0), (2.0, 2.0))
DEFAULT_METHODS = "gauscoremap,gauscoremap+refine,gaussnav,retrieval"


def _log(msg: str) -> None:
    print(f"[localize-real] {msg}", file=sys.stderr, flush=True)


def parse_stretch(text: str) -> tuple[int, int]:
    """``"A:B"`` -> (A, B), the held-out frames ``A <= i < B``."""
    try:
        a, b = (int(v) for v in str(text).split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--holdout-stretch must be A:B (frame numbers), got {text!r}") from None
    if not (0 <= a < b):
        raise argparse.ArgumentTypeError(f"--holdout-stretch needs 0 <= A < B, got {a}:{b}")
    return a, b


def split_frames(n: int, stride: int, stretch: tuple[int, int], max_goals: int | None = None
                 ) -> tuple[list[int], list[int], list[int]]:
    """(mapped, near, far) frame indices of an ``n``-frame recording: mapped = every ``stride``-th frame
    outside ``stretch``; far = every ``stride``-th frame inside it from ``A + stride // 2``; near = the
    frame half-way after each mapped one whose next mapped frame follows (both sides mapped, outside
    the stretch). ``max_goals`` thins each goal set evenly."""
    a, b = stretch
    if stride < 2:
        raise ValueError(f"stride must be >= 2 (near goals lie between mapped frames), got {stride}")
    if b > n:
        raise ValueError(f"the stretch {a}:{b} ends after the recording's {n} frames")
    mapped = [i for i in range(0, n, stride) if not (a <= i < b)]
    ms = set(mapped)
    half = stride // 2
    near = [i + half for i in mapped if i + stride in ms and not (a <= i + half < b)]
    far = list(range(a + half, b, stride))
    if not far:
        raise ValueError(f"the stretch {a}:{b} holds no goal frame at stride {stride}")
    return mapped, _thin(near, max_goals), _thin(far, max_goals)


def _thin(v: list[int], k: int | None) -> list[int]:
    if k is None or len(v) <= k:
        return list(v)
    return [v[int(j)] for j in np.linspace(0, len(v) - 1, k).round().astype(int)]


class FrameSubset(Sequence):
    """The frames ``indices`` of a dataset, in that order (what ``build_map`` fuses)."""

    def __init__(self, dataset, indices: Sequence[int]) -> None:
        self.dataset, self.indices = dataset, list(indices)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k):
        return self.dataset[self.indices[k]]


def prepare_map(recording: Path, work: Path, stride: int, stretch: tuple[int, int], *, mapping_config=None,
                encoder=None, fmt: str = "auto", progress: bool = True):
    """Build (or reuse) the stretch protocol's map under ``work``: returns (dataset, format, map dir,
    stage seconds). The map is rebuilt when the stamp (recording, format, stride, stretch, frames)
    differs."""
    import shutil

    from services.eval.localization_bench import lift_if_needed, resolve_recording
    from shared.datasets import open_dataset
    from shared.mapdir import MapDir

    fmt_, root = resolve_recording(Path(recording), fmt)
    ds = open_dataset(root, fmt_)
    mapped, _, _ = split_frames(len(ds), stride, stretch)
    work = Path(work)
    mdir = work / "map"
    stamp = {"recording": str(Path(recording).resolve()), "format": fmt_, "frames": len(ds), "stride": stride,
             "stretch": list(stretch)}
    stamp_path = work / "stretch_bench.json"
    times: dict[str, float] = {}
    t = time.perf_counter()
    same = stamp_path.is_file() and json.loads(stamp_path.read_text()) == stamp
    if not (same and (mdir / "meta.json").is_file() and MapDir.open(mdir).status("mapping") == "done"):
        from services.mapping.build import build_map
        from services.mapping.config import MappingConfig

        if mdir.exists():
            shutil.rmtree(mdir)
        work.mkdir(parents=True, exist_ok=True)
        stamp_path.unlink(missing_ok=True)
        if progress:
            _log(f"building the map of {Path(recording).name} from {len(mapped)} frames (stretch {stretch[0]}:{stretch[1]} out)")
        name = "".join(c if c.isalnum() or c in "-_" else "_" for c in Path(recording).name)[:64] or "real"
        build_map(FrameSubset(ds, mapped), mdir, mapping_config or MappingConfig(), map_id=name, progress=progress,
                  source=f"{fmt_}:{root}")
        stamp_path.write_text(json.dumps(stamp))
    times["map_build_s"] = time.perf_counter() - t
    times["lift_s"] = lift_if_needed(mdir, encoder, progress)
    return ds, fmt_, mdir, times


def goal_errors(est_T: np.ndarray, true_T: np.ndarray) -> tuple[float, float]:
    """(position error cm, rotation error deg) of an estimated world_from_camera against the truth."""
    from shared.geometry import rotation_angle_deg

    return (float(np.linalg.norm(np.asarray(est_T)[:3, 3] - np.asarray(true_T)[:3, 3])) * 100.0,
            float(rotation_angle_deg(np.asarray(est_T)[:3, :3], np.asarray(true_T)[:3, :3])))


def summarize(rows: list[dict]) -> dict:
    """Medians, recalls and CPU of one method's rows on one goal set (a failed goal counts as a miss)."""
    ok = [r for r in rows if "error" not in r]
    out = {"n": len(rows), "errors": len(rows) - len(ok),
           "position_cm_median": _median([r["position_cm"] for r in ok]),
           "rotation_deg_median": _median([r["rotation_deg"] for r in ok]),
           "cpu_s_median": _median([r["cpu_s"] for r in ok])}
    for cm, deg in RECALL_AT:
        hit = [r["position_cm"] <= cm and r["rotation_deg"] <= deg for r in ok]
        out[f"recall_{cm:g}cm_{deg:g}deg"] = float(sum(hit) / len(rows)) if rows else math.nan
    return out


def _median(v):
    v = [x for x in v if x is not None and math.isfinite(x)]
    return float(np.median(v)) if v else math.nan


def run(recording: Path, work: Path, methods: Sequence[str], stretch: tuple[int, int], *, stride: int = 4,
        max_goals: int | None = 16, train_budget_s: float = 120.0, settings=None, mapping_config=None,
        encoder=None, fmt: str = "auto", progress: bool = True) -> dict:
    """The stretch protocol on ``recording`` (module docstring); returns the table's numbers and every
    goal's row (``{"summary": {method: {"near": ..., "far": ...}}, "rows": ..., ...}``)."""
    import torch

    from services.eval.localization_bench import hfov_of, trained_service
    from services.localization.config import LocalizationSettings
    from services.localization.methods import methods_needing
    from shared.mapdir import MapDir

    methods = list(methods)
    for m in methods:
        methods_needing(m)  # an unknown method fails before any work
    torch.set_num_threads(2)
    t_all = time.perf_counter()
    commit = _commit()  # the code that runs, not the HEAD when the run ends
    ds, fmt_, mdir, times = prepare_map(recording, work, stride, stretch, mapping_config=mapping_config,
                                        encoder=encoder, fmt=fmt, progress=progress)
    mapped, near, far = split_frames(len(ds), stride, stretch, max_goals)
    settings = settings or LocalizationSettings()
    svc, mid, svc_times = trained_service(mdir, settings=settings, methods=methods, train_budget_s=train_budget_s,
                                          encoder=encoder, progress=progress)
    times.update(svc_times)
    colour = _colour_model(svc, mid, settings)
    goals = [(kind, i) for kind, ids in (("near", near), ("far", far)) for i in ids]
    frames = {i: ds[i] for _, i in goals}
    rows: dict[str, list[dict]] = {m: [] for m in methods}
    for m in methods:
        f0 = frames[goals[0][1]]
        try:  # one untimed goal fills the method's per-map caches
            svc.localize(mid, f0.rgb, None, None, hfov_of(f0.K, f0.width), m)
        except Exception as exc:  # noqa: BLE001 - reported per goal below
            _log(f"{m}: warm-up failed: {type(exc).__name__}: {exc}")
        for kind, i in goals:
            fr = frames[i]
            c0 = time.process_time()
            try:
                est = svc.localize(mid, fr.rgb, None, None, hfov_of(fr.K, fr.width), m)
            except Exception as exc:  # noqa: BLE001 - a failed goal is a miss, with its reason
                rows[m].append({"frame": i, "set": kind, "error": f"{type(exc).__name__}: {exc}"})
                continue
            cpu = time.process_time() - c0
            pe, re = goal_errors(est.world_from_camera, fr.world_from_camera)
            rows[m].append({"frame": i, "set": kind, "position_cm": pe, "rotation_deg": re, "cpu_s": cpu,
                            "category": est.category, "stages": _stage_summary(est.details)})
        if progress:
            s = summarize([r for r in rows[m] if r["set"] == "near"]), summarize([r for r in rows[m] if r["set"] == "far"])
            _log(f"{m}: near {s[0]['position_cm_median']:.2f} cm / {s[0]['rotation_deg_median']:.2f} deg, "
                 f"far {s[1]['position_cm_median']:.2f} cm / {s[1]['rotation_deg_median']:.2f} deg")
    summary = {m: {k: summarize([r for r in rs if r["set"] == k]) for k in ("near", "far")} for m, rs in rows.items()}
    md = MapDir.open(mdir)
    times["total_s"] = time.perf_counter() - t_all
    return {"dataset": Path(recording).name, "format": fmt_, "frames": len(ds), "stride": stride,
            "stretch": list(stretch), "mapped_frames": len(mapped), "near_goals": near, "far_goals": far,
            "map": {"gaussians": int(md.meta.get("num_gaussians", 0)), "keyframes": int(md.meta.get("num_keyframes", 0))},
            "machine": f"{platform.machine()} {os.cpu_count()} cpus, torch {torch.__version__}", "commit": commit,
            "category": "the encoder's classification of each goal image", "colour_model": colour, "times_s": times,
            "summary": summary, "rows": rows}


def _colour_model(svc, mid: str, settings) -> dict | None:
    """How well the map's keyframe colour images agree with their poses and intrinsics: the epipolar
    residual of neighbouring keyframes' matches under the recorded camera and under a self-calibrated
    colour camera (``services.localization.colour_model``): what bounds any keyframe-based pose."""
    from services.localization.keyframe_pose import KeyframePoser

    c = KeyframePoser(svc.context(mid), settings.keyframe_pose).colour_model()
    return None if c is None else c.as_dict()


def _stage_summary(details: dict) -> dict:
    """What the pose stages did on a goal (for the rows): the keyframe stage's and the refinement's outcome."""
    out = {}
    kp = details.get("keyframe_pose")
    if isinstance(kp, dict):
        out["keyframe_pose"] = kp.get("result")
    rf = details.get("refine")
    if isinstance(rf, dict):
        out["refine_accepted"] = int(rf.get("accepted", 0))
    return out


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10,
                              cwd=Path(__file__).resolve().parents[2]).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def print_table(res: dict) -> None:
    print(f"localization, stretch protocol: {res['dataset']} ({res['frames']} frames; map from every {res['stride']}th "
          f"outside {res['stretch'][0]}:{res['stretch'][1]}: {res['mapped_frames']} frames, {res['map']['keyframes']} "
          f"keyframes, {res['map']['gaussians']} Gaussians); {len(res['near_goals'])} near / {len(res['far_goals'])} "
          f"far goals; {res['machine']}, commit {res['commit']}")
    c = res.get("colour_model")
    if c:
        print(f"  keyframe colour vs poses: epipolar residual median {c['epipolar_px_recorded']:.2f} px with the "
              f"recorded K, {c['epipolar_px_calibrated']:.2f} px with a self-calibrated colour camera (focal "
              f"{c['focal_px']:.1f} px, principal point {c['cx']:.1f}, {c['cy']:.1f}, rotated {c['rotation_deg']:.2f} deg; "
              f"{c['pairs']} keyframe pairs, {c['matches']} matches)")
    print("  prep: " + ", ".join(f"{k} {v:.1f}" for k, v in res["times_s"].items()))
    rk = [f"recall_{cm:g}cm_{deg:g}deg" for cm, deg in RECALL_AT]
    print(f"  {'method':<22} {'set':<4} {'n':>3} {'pos cm':>8} {'rot deg':>8} " +
          " ".join(f"{'R@' + k[7:].replace('cm_', '/').replace('deg', ''):>8}" for k in rk) + f" {'cpu s':>7}")
    for m, sets in res["summary"].items():
        for k in ("near", "far"):
            s = sets[k]
            print(f"  {m:<22} {k:<4} {s['n']:>3} {s['position_cm_median']:>8.2f} {s['rotation_deg_median']:>8.2f} " +
                  " ".join(f"{s[x]:>8.2f}" for x in rk) + f" {s['cpu_s_median']:>7.2f}" +
                  (f"  ({s['errors']} failed)" if s["errors"] else ""))


def main(args: argparse.Namespace) -> int:
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    res = run(args.real, args.work, methods, args.holdout_stretch, stride=args.stride, max_goals=args.goals,
              train_budget_s=args.train_budget)
    print_table(res)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2, default=float) + "\n")
    return 0


def register(esub) -> None:
    """``gsm eval localize-real`` on the eval CLI's subcommands."""
    p = esub.add_parser("localize-real", help="goal-camera precision on a real RGB-D recording: map without a "
                                              "stretch of the trajectory, near and far goals, every method")
    p.add_argument("--real", type=Path, required=True, metavar="DIR", help="the recording (e.g. "
                   "../shared/data/7scenes-redkitchen-400)")
    p.add_argument("--holdout-stretch", type=parse_stretch, required=True, metavar="A:B",
                   help="frames A <= i < B are left out of the map; far goals come from them")
    p.add_argument("--stride", type=int, default=4, help="the map uses every N-th frame outside the stretch")
    p.add_argument("--goals", type=int, default=16, help="goals per set (near, far) at most, evenly spaced")
    p.add_argument("--methods", default=DEFAULT_METHODS, help="comma-separated localization methods")
    p.add_argument("--work", type=Path, required=True, help="keeps the built map: a rerun costs the goals only")
    p.add_argument("--train-budget", type=float, default=120.0, help="scorer fine-tuning seconds")
    p.add_argument("--json", type=Path, default=None, help="also write the numbers and every goal's row here")
    p.set_defaults(func=main)
