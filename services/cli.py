"""``gsm``: the one command line of GauScoreMap.

Core commands live here (``up``, ``node``, ``schemas``, ``bench bus``); every service folder that has a
``cli.py`` with ``register(subparsers)`` adds its own (``gsm sim ...``, ``gsm map build``, ...).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from services import has_module, service_names


def build_parser(service_commands: bool = True) -> argparse.ArgumentParser:
    """The whole command line; without ``service_commands`` only the core commands (no service's CLI
    imported: what ``gsm health`` needs)."""
    parser = argparse.ArgumentParser(prog="gsm", description="GauScoreMap: find and drive to the object in a photo.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("up", help="start every service as its own process on loopback; Ctrl-C stops them")
    p.add_argument("--services", default=None, help="comma-separated subset (default: all with a node)")
    p.add_argument("--base-port", type=int, default=7460, help="first loopback TCP port for the peers")
    p.add_argument("--for", dest="run_for", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--grace", type=float, default=None, help="seconds the services get to stop before SIGKILL "
                                                             "(default 30)")
    p.set_defaults(func=lambda a: __import__("services.up", fromlist=["main"]).main(a))

    p = sub.add_parser("node", help="run one service node in the foreground (settings from GSM_* env)")
    p.add_argument("service", choices=[s for s in service_names() if has_module(s, "node")] or ["none"])
    p.set_defaults(func=lambda a: importlib.import_module(f"services.{a.service}.node").main())

    p = sub.add_parser("health", help="ask a service over the bus how it is (exit 0 when ready)")
    p.add_argument("service")
    p.add_argument("--timeout", type=float, default=5.0)
    p.set_defaults(func=_health)

    p = sub.add_parser("schemas", help="write api_schemas/ from the code, or --check for drift")
    p.add_argument("--check", action="store_true", help="fail if the committed schemas differ")
    p.add_argument("--dir", type=Path, default=None)
    p.set_defaults(func=lambda a: __import__("services.schemas", fromlist=["main"]).main(a))

    sec = sub.add_parser("security", help="credentials and configs of a secured bus (see docs/security.md)")
    ssub = sec.add_subparsers(dest="security_command", required=True, metavar="WHAT")
    p = ssub.add_parser("init", help="make a CA, certificates, passwords, the router's access control and "
                        "one client config per service and robot")
    p.add_argument("--out", type=Path, required=True, help="folder to write (never commit it)")
    p.add_argument("--robots", default="robot0", help="comma-separated robot ids that get credentials")
    p.add_argument("--hosts", default="localhost,127.0.0.1,router", help="names and addresses of the router "
                   "that its certificate holds (clients verify them)")
    p.add_argument("--listen", default="tls/0.0.0.0:7447", help="the router's endpoints")
    p.add_argument("--connect", default="tls/router:7447", help="the endpoints clients connect to "
                   "(GSM_ZENOH_CONNECT overrides)")
    p.add_argument("--uid", type=int, default=None, help="owner of the files (the containers' user, e.g. 10001)")
    p.set_defaults(func=lambda a: __import__("shared.security", fromlist=["main"]).main(a))
    p = ssub.add_parser("roles", help="what each principal may do on the bus (from the key table)")
    p.add_argument("--robots", default="robot0")
    p.set_defaults(func=lambda a: __import__("shared.security", fromlist=["print_roles"]).print_roles(a))

    bench = sub.add_parser("bench", help="benchmarks (printed, never asserted)")
    bsub = bench.add_subparsers(dest="bench_command", required=True, metavar="WHAT")
    p = bsub.add_parser("bus", help="RGB-D frames between two processes: our codec vs raw zenoh puts")
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--rate", type=float, default=30.0, help="frames per second (0 = as fast as possible)")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    p.set_defaults(func=lambda a: __import__("shared.busbench", fromlist=["main"]).main(a))

    p = bsub.add_parser("chaos", help="the demo's stack under load while each service in turn is SIGKILLed and "
                        "restarted: answers correct / 503 / wrong / lost, keyframes kept (docs/chaos.md)")
    p.add_argument("--minutes", type=float, default=10.0, help="length of the soak after the setup")
    p.add_argument("--kill-period", type=float, default=40.0, help="seconds between two kills")
    p.add_argument("--explore-steps", type=int, default=300, help="exploration of the setup's home")
    p.add_argument("--real", type=Path, default=None, help="real RGB-D recording (7-Scenes layout) replayed at "
                   "10 Hz into a live map (default ../shared/data/7scenes-redkitchen-50)")
    p.add_argument("--out", type=Path, default=Path("out/chaos"), help="logs, maps and chaos.json")
    p.set_defaults(func=lambda a: __import__("services.eval.chaos", fromlist=["main"]).main(a))

    for name in service_names() if service_commands else []:
        if has_module(name, "cli"):
            importlib.import_module(f"services.{name}.cli").register(sub)
    if service_commands:
        # after every service's own commands: the benches and harnesses that need the simulator
        importlib.import_module("services.eval.cli").register_service_benches(sub)
    return parser


def _health(args: argparse.Namespace) -> int:
    import zenoh

    from shared import keys, runtime
    from shared.messages import Empty, HealthStatus
    from shared.settings import CommonSettings, zenoh_config

    # a client of the bus: it listens nowhere, even beside a router's GSM_ZENOH_LISTEN in its container
    with zenoh.open(zenoh_config(CommonSettings(zenoh_listen=[]))) as session:
        try:
            h = runtime.query(session, keys.key("service.health", service=args.service, instance="*"), Empty(),
                              HealthStatus, timeout=args.timeout)
        except runtime.ServiceTimeout:
            print(f"{args.service}: no instance answered within {args.timeout:.1f} s", file=sys.stderr)
            return 1
    print(h.model_dump_json(indent=2))
    return 0 if h.state == "ready" else 1


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # `gsm health` runs every few seconds in each container: no service's CLI, and no check of an
    # environment that the container's node checked when it started (each costs over a second of CPU)
    health = argv[:1] == ["health"]
    args = build_parser(service_commands=not health).parse_args(argv)
    if not health:
        from services.configuration import UnknownSettingError, check_environment

        try:
            check_environment()  # a mistyped GSM_ variable would otherwise be ignored
        except UnknownSettingError as exc:
            print(f"gsm: {exc}", file=sys.stderr)
            return 2
    rc = args.func(args)
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
