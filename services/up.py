"""``gsm up``: every service that has a node, each as its own OS process, peer-to-peer on loopback.

Peers listen on consecutive loopback ports and connect to each other (multicast scouting off, no
router). The launcher shows which services are alive (liveliness tokens) and, on Ctrl-C / SIGTERM,
stops them all with SIGTERM: each finishes its in-flight work within ``GSM_SHUTDOWN_GRACE_S``, flushes
its state and exits 0; the launcher waits ``--grace`` seconds for that (SIGKILL only past it, and says
so) and exits 0 when every service did.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from services import has_module, service_names

# A service's own grace (GSM_SHUTDOWN_GRACE_S, 4 s) covers its in-flight work; then it flushes (mapping:
# the last optimisation step, the snapshot) and the interpreter exits. Ctrl-C while exploring took 10.8 s
# in all on a 2-core machine, 16.7-20.3 s at load average 28-43.
GRACE_S = 30.0
# Start order: producers of data before consumers (all of them retry connections anyway).
ORDER = ["sim", "ros", "mapping", "lifting", "localization", "planning", "gateway"]


# Started only when their setting says so (they wait for hardware that may not be there).
OPTIONAL = {"ros": "GSM_ROS_ENABLED"}


def default_services() -> list[str]:
    have = [s for s in service_names() if has_module(s, "node")
            and (s not in OPTIONAL or os.environ.get(OPTIONAL[s], "").lower() in ("1", "true", "yes"))]
    return sorted(have, key=lambda s: (ORDER.index(s) if s in ORDER else len(ORDER), s))


def peer_env(index: int, ports: list[int], base: dict[str, str] | None = None) -> dict[str, str]:
    """Environment for peer ``index`` of a full loopback mesh over ``ports``."""
    from services.configuration import settings_env
    from shared.settings import CommonSettings

    env = dict(os.environ if base is None else base)
    env.update(settings_env(CommonSettings, {
        "zenoh_mode": "peer", "zenoh_multicast": False, "zenoh_listen": [f"tcp/127.0.0.1:{ports[index]}"],
        "zenoh_connect": [f"tcp/127.0.0.1:{p}" for i, p in enumerate(ports) if i != index]}))
    env["PYTHONUNBUFFERED"] = "1"
    return env


@dataclass
class Topology:
    """Processes started by :func:`launch`; :meth:`stop` ends them cleanly."""

    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    ports: dict[str, int] = field(default_factory=dict)
    launcher_endpoint: str = ""

    def stop(self, grace_s: float = GRACE_S) -> dict[str, int]:
        """SIGTERM to every service, then wait up to ``grace_s`` for all; exit codes by service (a
        service killed past the grace period shows -9)."""
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        codes: dict[str, int] = {}
        for name, p in self.procs.items():
            try:
                codes[name] = p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                print(f"gsm up: {name} did not stop within {grace_s:.0f} s: killed", file=sys.stderr, flush=True)
                p.kill()
                codes[name] = p.wait()
        return codes


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the launcher dies, even by SIGKILL (Linux), so that
    no service outlives a killed ``gsm up``, demo or test."""
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def free_base_port(n_services: int, avoid: tuple[int, ...] = (), tries: int = 100) -> int:
    """A ``base_port`` for :func:`launch` whose whole block ``base .. base + n_services`` is free on
    loopback now (one free port is not enough: the services listen on the ports after it), and
    holds none of ``avoid``."""
    for _ in range(tries):
        socks: list[socket.socket] = []
        try:
            s = socket.socket()
            socks.append(s)
            s.bind(("127.0.0.1", 0))
            base = s.getsockname()[1]
            if base + n_services > 65535 or any(base <= a <= base + n_services for a in avoid):
                continue
            for k in range(1, n_services + 1):
                t = socket.socket()
                socks.append(t)
                t.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for t in socks:
                t.close()
    raise RuntimeError(f"no block of {n_services + 1} free loopback ports found")


def launch(
    services: list[str],
    base_port: int = 7460,
    extra_env: dict[str, str] | None = None,
    log_dir: Path | None = None,
) -> Topology:
    """Start ``services`` (names of ``services/<name>/node.py``) as a loopback peer mesh.

    Port ``base_port`` is left for an observer (the launcher, a test, the demo): every node connects to
    it too. Service ``i`` listens on ``base_port + 1 + i``.
    """
    ports = [base_port] + [base_port + 1 + i for i in range(len(services))]
    topo = Topology(launcher_endpoint=f"tcp/127.0.0.1:{base_port}")
    base = dict(os.environ)
    base.update(extra_env or {})
    for i, name in enumerate(services):
        topo.procs[name] = start_node(name, peer_env(i + 1, ports, base), log_dir)
        topo.ports[name] = ports[i + 1]
    return topo


def start_node(name: str, env: dict[str, str], log_dir: Path | None = None) -> subprocess.Popen:
    """``gsm node <name>`` as a child process with ``env``; output appended to ``log_dir/<name>.log``."""
    out = None
    if log_dir is not None:
        log_dir.mkdir(parents=True, exist_ok=True)
        out = open(log_dir / f"{name}.log", "ab")
    return subprocess.Popen(
        [sys.executable, "-m", "services.cli", "node", name], env=env, stdout=out, stderr=out,
        start_new_session=True,  # Ctrl-C reaches the launcher only; it forwards SIGTERM
        preexec_fn=_die_with_parent,
    )


def observer_settings(topo: Topology, ports: list[int]):
    from shared.settings import CommonSettings

    return CommonSettings(
        zenoh_mode="peer", zenoh_multicast=False, zenoh_listen=[topo.launcher_endpoint],
        zenoh_connect=[f"tcp/127.0.0.1:{p}" for p in ports],
    )


def main(args: argparse.Namespace) -> int:
    import zenoh

    from shared import runtime
    from shared.settings import zenoh_config

    services = args.services.split(",") if args.services else default_services()
    unknown = [s for s in services if not has_module(s, "node")]
    if unknown:
        print(f"gsm up: no node for {', '.join(unknown)} (have: {', '.join(default_services())})", file=sys.stderr)
        return 2
    if not services:
        print("gsm up: no service has a node yet", file=sys.stderr)
        return 2
    topo = launch(services, args.base_port)
    stop = {"now": False}

    def on_signal(*_: object) -> None:
        stop["now"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    t_end = None if args.run_for is None else time.monotonic() + args.run_for
    last = None
    with zenoh.open(zenoh_config(observer_settings(topo, list(topo.ports.values())))) as session:
        print(f"gsm up: started {', '.join(f'{s} (pid {p.pid})' for s, p in topo.procs.items())}; Ctrl-C stops")
        print(f"gsm up: warning: the bus is open (no TLS, no passwords, no access control) on loopback ports "
              f"{args.base_port}-{args.base_port + len(services)}; deployments secure it (docs/security.md)", flush=True)
        while not stop["now"] and (t_end is None or time.monotonic() < t_end):
            alive = {s for s, _ in runtime.alive(session)}
            dead = [s for s, p in topo.procs.items() if p.poll() is not None]
            line = "alive: " + (", ".join(sorted(alive)) or "-") + (f" | exited: {', '.join(dead)}" if dead else "")
            if line != last:
                print(line, flush=True)
                last = line
            time.sleep(1.0)
    grace = GRACE_S if args.grace is None else args.grace
    print(f"gsm up: stopping {', '.join(topo.procs)} (up to {grace:.0f} s)", flush=True)
    codes = topo.stop(grace)
    print("stopped: " + ", ".join(f"{s} exit {c}" for s, c in codes.items()))
    return 0 if all(c == 0 for c in codes.values()) else 1
