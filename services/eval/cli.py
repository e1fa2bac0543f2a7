"""``gsm demo`` and ``gsm eval``: the main job and the Instance ImageNav benchmark."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("demo", help="the main job: generate a home, explore, map, localize a goal image, drive")
    p.add_argument("--quick", action="store_true", help="a smaller home and budget (about 3 minutes)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    p.set_defaults(func=lambda a: __import__("services.eval.demo", fromlist=["main"]).main(a))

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
    p.set_defaults(func=lambda a: __import__("services.eval.iin", fromlist=["main"]).main(a))
