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
