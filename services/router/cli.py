"""``gsm router``: the project's Zenoh router (see :mod:`services.router.router`).

::

    gsm router [--listen tcp/127.0.0.1:7447[,tls/...]] [--config ROUTER.json5]

``--config`` is ``GSM_ZENOH_CONFIG_FILE`` (e.g. the ``router.json5`` of ``gsm security init``);
``gsm health router`` answers 0 once it routes.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from shared.cli_util import SubParsers


def register(subparsers: SubParsers) -> None:
    p = subparsers.add_parser("router", help="run a Zenoh router (router mode, the project's config) until SIGTERM",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--listen", default=None, help="comma-separated endpoints (default: GSM_ZENOH_LISTEN, "
                   "else the config file's, else tcp/127.0.0.1:7447)")
    p.add_argument("--config", type=Path, default=None, help="Zenoh JSON5 config applied first "
                   "(default: GSM_ZENOH_CONFIG_FILE)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from services.router import router

    if args.config is not None:
        if not args.config.is_file():
            print(f"gsm router: no config file {args.config}", file=sys.stderr)
            return 2
        os.environ["GSM_ZENOH_CONFIG_FILE"] = str(args.config)
    listen = [e.strip() for e in args.listen.split(",") if e.strip()] if args.listen else None
    return router.main(listen)
