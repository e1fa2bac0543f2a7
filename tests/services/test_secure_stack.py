"""The services themselves on the secured bus: ``gsm router`` with the config of ``gsm security init``,
the mapping and gateway nodes as their own processes with their own credentials, a client over HTTP.
What the access-control rules allow is what the nodes really declare (liveliness with history,
replica queryables, health), not a list written beside them."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import httpx

from shared import security
from tests.conftest import REPO, free_port


def test_nodes_serve_through_the_secured_router(tmp_path, spawn):
    endpoint = f"tls/127.0.0.1:{free_port()}"
    gen = security.init(tmp_path / "bus", ["robot0"], listen=(endpoint,), connect=(endpoint,))
    base = {"GSM_DATA_DIR": str(tmp_path / "data"), "GSM_LOG_FORMAT": "text", "GSM_ZENOH_CONNECT": endpoint}
    http = free_port()
    spawn("-m", "services.cli", "router", "--config", str(gen.router_config), env=base)
    spawn("-m", "services.cli", "node", "mapping", env={**base, "GSM_ZENOH_CONFIG_FILE": str(gen.client_configs["mapping"])})
    spawn("-m", "services.cli", "node", "gateway",
          env={**base, "GSM_ZENOH_CONFIG_FILE": str(gen.client_configs["gateway"]), "GSM_GATEWAY_PORT": str(http),
               "GSM_GATEWAY_API_KEYS": "k", "GSM_GATEWAY_REQUIRED_SERVICES": "mapping"})
    client = httpx.Client(base_url=f"http://127.0.0.1:{http}", headers={"X-API-Key": "k"}, timeout=30)
    t_end = time.monotonic() + 180
    ready = None
    while time.monotonic() < t_end:
        try:
            ready = client.get("/readyz")
            if ready.status_code == 200:
                break
        except httpx.ConnectError:
            pass
        time.sleep(1.0)
    assert ready is not None and ready.status_code == 200, ready.text if ready is not None else "no gateway"
    assert "mapping" in ready.json()["alive"]  # liveliness through the router's rules
    info = client.get("/v1/maps/default")
    assert info.status_code == 200, info.text  # gateway query -> mapping queryable -> reply
    assert info.json()["map_id"] == "default"
    listed = client.get("/v1/maps")
    assert listed.status_code == 200 and "default" in [m["map_id"] for m in listed.json()["maps"]], listed.text
    h = subprocess.run([sys.executable, "-m", "services.cli", "health", "mapping"], cwd=REPO, capture_output=True,
                       text=True, timeout=60,
                       env={**os.environ, **base, "GSM_ZENOH_CONFIG_FILE": str(gen.client_configs["router"])})
    assert h.returncode == 0, h.stderr
    # the robot's credential cannot ask for a map, so gsm health with it finds no one either
    h = subprocess.run([sys.executable, "-m", "services.cli", "health", "mapping", "--timeout", "2"], cwd=REPO,
                       capture_output=True, text=True, timeout=60,
                       env={**os.environ, **base, "GSM_ZENOH_CONFIG_FILE": str(gen.client_configs["robot.robot0"])})
    assert h.returncode == 1 and "no instance answered" in h.stderr
