"""``gsm demo`` and ``gsm eval``: the main job and the Instance ImageNav benchmark; and the commands of
other services that need the simulator or the whole system (``gsm map bench``, ``gsm lift bench``,
``gsm localize bench|fovbench|pretrain|calibrate``,
``gsm plan explore``, ``gsm plan bench``, ``gsm gateway bench``), added to those services' commands by
:func:`register_service_benches` after every service has registered its own.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path
from typing import Callable

from shared.cli_util import SubParsers, add_encoder_args, command_subparsers, map_subparsers, print_report


def register(subparsers: SubParsers) -> None:
    p = subparsers.add_parser("demo", help="the main job: generate a home, explore, map, localize a goal image, drive")
    p.add_argument("--quick", action="store_true", help="a smaller home and budget (about 3 minutes)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    p.add_argument("--record", type=Path, default=None, metavar="RUN.mcap",
                   help="also record the run as ROS 2 messages in MCAP (Foxglove, Rerun; docs/ros2.md)")
    p.set_defaults(func=_main_of("demo"))

    ev = subparsers.add_parser("eval", help="benchmarks of the whole system")
    esub = ev.add_subparsers(dest="eval_command", required=True, metavar="WHAT")
    p = esub.add_parser("iin", help="Instance ImageNav episodes on generated homes, every method, one report")
    p.add_argument("--quick", action="store_true", help="1 home, 2 episodes, 3 methods (CI smoke scale)")
    p.add_argument("--preset", choices=("full", "fast", "iin"), default="full",
                   help="full: 3-5 rooms, 1200 exploration steps, 320x240; fast: 2-3 rooms, 600 steps, 160x120, "
                        "60 s fine-tuning, keyframes every 0.4 m / 30 deg (the same >= 10 homes x 10 episodes x all "
                        "methods at a fraction of the cost); iin: the HM3D v3 agent's camera (360x640, HFOV 42), "
                        "3-5 rooms, counted budgets only (1200 steps, 600 fine-tuning steps; docs/eval-iin.md)")
    p.add_argument("--first-seed", type=int, default=None, help="seed of the first generated home (default 100)")
    p.add_argument("--mesh", type=Path, action="append", default=None, metavar="PLY",
                   help="also evaluate this scanned mesh (z-up) as a home, goal objects from its geometry "
                        "(repeatable; reported in its own row)")
    p.add_argument("--homes", type=int, default=10)
    p.add_argument("--episodes", type=int, default=10, help="episodes per home")
    p.add_argument("--methods", default=None, help="comma-separated subset of the methods")
    p.add_argument("--explore-steps", type=int, default=None, help="exploration budget per home (default 1200)")
    p.add_argument("--size", default=None, help="simulated camera WxH (default 320x240)")
    p.add_argument("--real", type=Path, action="append", default=None, metavar="DIR",
                   help="also localize the held-out frames of this real RGB-D recording (repeatable); "
                        "the table goes beside the simulator's in report.md / report.json")
    p.add_argument("--real-train-budget", type=float, default=120.0, help="scorer fine-tuning per recording (s)")
    p.add_argument("--real-holdout-every", type=int, default=10,
                   help="every N-th frame of a recording is a goal image, not mapped (2 for 5-frame recordings)")
    p.add_argument("--out", type=Path, default=Path("out/eval-iin"),
                   help="results folder; a rerun with the same folder skips the homes already finished")
    p.set_defaults(func=_main_of("iin"))
    p = esub.add_parser("mapgap", help="correct instance on exploration-built vs survey-built maps of the same "
                                       "iin-preset homes, with each lost episode's cause (docs/eval-iin.md)")
    p.add_argument("--seeds", default="102,104", help="comma-separated home seeds (rooms as gsm eval iin draws them)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per home")
    p.add_argument("--maps", default="exploration,survey", help="which maps to build: exploration, look, survey")
    p.add_argument("--factor", type=int, default=1, help="map the recordings at 1/factor of the camera's size")
    p.add_argument("--relocalize", action="store_true",
                   help="localize the episodes again on the maps in --out (the localizer's settings from the environment)")
    p.add_argument("--views-only", action="store_true",
                   help="only the recordings and how often each saw the goal objects (no map: minutes, not hours)")
    p.add_argument("--out", type=Path, default=Path("out/mapgap"), help="work folder (recordings and maps reused)")
    p.set_defaults(func=_main_of("mapgap"))
    importlib.import_module("services.eval.localize_real").register(esub)


def register_service_benches(subparsers: SubParsers) -> None:
    """``gsm map bench``, ``gsm lift bench``, ``gsm localize bench|fovbench|pretrain|calibrate``, ``gsm plan explore|bench``,
    ``gsm gateway bench``."""
    from services.mapping.cli import add_budget_args

    maps = map_subparsers(subparsers)
    q = maps.add_parser("bench", help="renderer speed and map quality numbers (printed)")
    q.add_argument("--input", type=Path, action="append", default=[], help="also build these recordings (repeatable)")
    q.add_argument("--format", default="auto")
    q.add_argument("--real-data", type=Path, default=None,
                   help="folder with the small real sets (default: ../shared/data beside the repo, if present)")
    q.add_argument("--skip-render", action="store_true")
    q.add_argument("--skip-build", action="store_true")
    q.add_argument("--quick", action="store_true", help="fewer iterations and frames")
    q.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    q.add_argument("--work", type=Path, default=None, help="where bench maps are written (default: a temp dir)")
    add_budget_args(q)
    q.set_defaults(func=_main_of("mapping_bench"))

    lift = command_subparsers(subparsers, "lift", "feature lifting: scores, relevancy images, benchmark")
    p = lift.add_parser("bench", help="encoder ms/keyframe, lifting time, field memory, per-category AUROC")
    p.add_argument("--keyframes", type=int, default=100, help="keyframes of the synthetic lifting run")
    p.add_argument("--gaussians", type=int, default=100_000, help="Gaussians of the synthetic lifting run")
    p.add_argument("--encoder-frames", type=int, default=5, help="real frames timed through the encoder")
    p.add_argument("--scene", default=None, help="simulator scene seed/name for the AUROC (default: a generated home)")
    p.add_argument("--auroc-keyframes", type=int, default=12, help="keyframes rendered in the home for AUROC")
    add_encoder_args(p, "permit the oracle (ground-truth AUROC check)")
    p.add_argument("--skip-auroc", action="store_true")
    p.add_argument("--json", type=Path, default=None)
    p.set_defaults(func=_main_of("lifting_bench"))

    plans = command_subparsers(subparsers, "plan", "plan a collision-free path on a map; explore; bench",
                               required=False)
    e = plans.add_parser("explore", help="frontier exploration of a simulated home; coverage vs its free space")
    e.add_argument("--seed", type=int, default=0, help="generated home seed")
    e.add_argument("--scene", type=Path, default=None, help="a saved scene folder instead of a generated home")
    e.add_argument("--budget", type=int, default=1500, help="step budget")
    e.add_argument("--image", default="160x90", help="camera WIDTHxHEIGHT (the IIN embodiment's is 640x360)")
    e.add_argument("--hfov", type=float, default=42.0, help="camera horizontal field of view (deg)")
    e.add_argument("--png", type=Path, default=None, dest="exp_png")
    e.add_argument("--json", action="store_true", dest="exp_json")
    e.set_defaults(func=_plan_explore)

    b = plans.add_parser("bench", help="planning / occupancy / exploration / path-quality benchmark (printed)")
    b.add_argument("--quick", action="store_true", help="fewer repetitions and one small home")
    b.add_argument("--json", type=Path, default=None, dest="bench_json", help="also write the results here")
    b.set_defaults(func=_plan_bench)

    loc = command_subparsers(subparsers, "localize")  # made by services.localization.cli
    gw = command_subparsers(subparsers, "gateway", "REST gateway tools: load benchmark")
    for sub, name, module, help_ in (
            (loc, "bench", "localization_bench", "gauscoremap vs gaussnav vs retrieval on a small generated home "
                                                 "(printed)"),
            (loc, "fovbench", "localization_fovbench", "goal frames of a real recording with and without their field "
                                                       "of view"),
            (loc, "calibrate", "localization_calibrate", "fit the confidence model on generated homes (or check it on "
                                                         "a real map)"),
            (loc, "pretrain", "localization_pretrain", "pre-train one scorer on generated homes (and/or maps): the "
                                                       "start of every map's fine-tuning"),
            (gw, "bench", "gateway_bench", "goal requests under load (1/4/16 clients) against a ready map")):
        b = sub.add_parser(name, help=help_)
        importlib.import_module(f"services.eval.{module}").add_arguments(b)
        b.set_defaults(func=_main_of(module))


def _main_of(module: str) -> Callable[[argparse.Namespace], int]:
    """A sub-command's ``func``: ``services.eval.<module>.main(args)``, imported when the command runs."""
    return lambda args: importlib.import_module(f"services.eval.{module}").main(args)


def _plan_fail(msg: str) -> int:
    print(f"gsm plan: error: {msg}", file=sys.stderr)
    return 1


def _plan_explore(args: argparse.Namespace) -> int:
    from services.eval.simexplore import SimUnavailable, explore_sim_home

    try:
        w, h = (int(v) for v in args.image.lower().split("x"))
    except ValueError:
        return _plan_fail(f"--image must look like 160x90, got {args.image!r}")
    if args.budget < 1:
        return _plan_fail("--budget must be >= 1")
    try:
        from services.sim.robot import RobotConfig, RobotError

        try:
            rc = RobotConfig(image_width=w, image_height=h, hfov_deg=args.hfov)
        except RobotError as exc:
            return _plan_fail(str(exc))
        res = explore_sim_home(seed=args.seed, scene_dir=args.scene, budget=args.budget, progress=True,
                               png=args.exp_png, robot_config=rc)
    except SimUnavailable as exc:
        return _plan_fail(str(exc))
    print_report(res, args.exp_json)
    return 0


def _plan_bench(args: argparse.Namespace) -> int:
    from services.eval.planning_bench import run_bench

    res = run_bench(quick=args.quick)
    if args.bench_json is not None:
        args.bench_json.parent.mkdir(parents=True, exist_ok=True)
        args.bench_json.write_text(json.dumps(res, indent=2))
    return 0
