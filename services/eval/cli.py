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
    p.add_argument("--homes", type=int, default=10)
    p.add_argument("--episodes", type=int, default=10, help="episodes per home")
    p.add_argument("--methods", default=None, help="comma-separated subset of the methods")
    p.add_argument("--out", type=Path, default=Path("out/eval-iin"))
    p.set_defaults(func=lambda a: __import__("services.eval.iin", fromlist=["main"]).main(a))
