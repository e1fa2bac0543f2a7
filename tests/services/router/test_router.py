"""``gsm router``: a real router process that two client sessions talk through; SIGTERM exits 0."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import zenoh

from shared.settings import CommonSettings, zenoh_config
from tests.conftest import REPO


def client(endpoint: str) -> zenoh.Session:
    return zenoh.open(zenoh_config(CommonSettings(zenoh_mode="client", zenoh_connect=[endpoint])))


def wait_health(endpoint: str, env: dict, timeout_s: float = 20.0) -> subprocess.CompletedProcess:
    t_end = time.monotonic() + timeout_s
    while True:
        r = subprocess.run([sys.executable, "-m", "services.cli", "health", "router", "--timeout", "2"], cwd=REPO,
                           env={**env, "GSM_ZENOH_MODE": "client", "GSM_ZENOH_CONNECT": endpoint},
                           capture_output=True, text=True, timeout=30)
        if r.returncode == 0 or time.monotonic() > t_end:
            return r
        time.sleep(0.5)


def test_router_routes_between_clients_and_stops_on_sigterm(spawn, port):
    endpoint = f"tcp/127.0.0.1:{port}"
    router = spawn("-m", "services.cli", "router", "--listen", endpoint, env={"GSM_LOG_FORMAT": "text"})
    h = wait_health(endpoint, dict(os.environ))
    assert h.returncode == 0, h.stderr + h.stdout
    assert '"service": "router"' in h.stdout and '"state": "ready"' in h.stdout

    got: list[bytes] = []
    with client(endpoint) as a, client(endpoint) as b:
        sub = b.declare_subscriber("gsm/v1/test/router", lambda s: got.append(s.payload.to_bytes()))
        time.sleep(0.5)
        for i in range(5):
            a.put("gsm/v1/test/router", f"m{i}".encode())
        t_end = time.monotonic() + 5
        while len(got) < 5 and time.monotonic() < t_end:
            time.sleep(0.05)
        sub.undeclare()
    assert got == [f"m{i}".encode() for i in range(5)]

    router.send_signal(signal.SIGTERM)
    assert router.wait(timeout=15) == 0


def test_router_refuses_a_missing_config(tmp_path):
    r = subprocess.run([sys.executable, "-m", "services.cli", "router", "--config", str(tmp_path / "none.json5")],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no config file" in r.stderr
