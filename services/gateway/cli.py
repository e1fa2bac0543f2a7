"""``gsm gateway``: the REST gateway's commands.

::

    gsm gateway bench [--work out/bench-load] [--clients 1,4,16] [--requests-per-client 3] [--replicas N]
                      [--with-category] [--json out.json]

``bench`` prepares (or reuses) a small ready map, starts every service as a process on loopback and
sends goal images through the gateway with 1, 4 and 16 concurrent clients: latency, throughput,
errors and the memory of every process (see :mod:`services.gateway.bench`). The gateway itself runs
with ``gsm node gateway``.
"""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("gateway", help="REST gateway tools: load benchmark",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="gateway_command", required=True, metavar="COMMAND")
    b = sub.add_parser("bench", help="goal requests under load (1/4/16 clients) against a ready map")
    from services.gateway.bench import add_arguments

    add_arguments(b)
    b.set_defaults(func=_bench)


def _bench(args: argparse.Namespace) -> int:
    from services.gateway.bench import main

    return main(args)
