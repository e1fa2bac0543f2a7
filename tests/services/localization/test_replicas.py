"""Scale-out: two localization processes serve the same maps; the gateway's goal requests reach one that
is alive; one replica is killed mid-load and every request is still answered."""

import concurrent.futures as cf
import signal
import subprocess
import time

import cv2
import numpy as np
from fastapi.testclient import TestClient

from services.gateway.app import create_app
from services.gateway.bus import ZenohBus
from services.gateway.config import GatewaySettings
from shared.runtime import Service
from shared.settings import CommonSettings


def test_killing_a_replica_mid_load_loses_no_request(room_map, goal_views, spawn, ports, tmp_path):
    gw_port, *rep_ports = ports(3)
    env = {"GSM_DATA_DIR": str(room_map.root.parent), "GSM_MAPS_DIR": str(room_map.root),
           "GSM_ENCODER_NAME": "oracle", "GSM_ENCODER_ORACLE_ALLOWED": "true", "GSM_ENCODER_PATCH_ENCODER": "efficientnet-lite0", "GSM_LOG_FORMAT": "text",
           "GSM_ZENOH_CONNECT": f"tcp/127.0.0.1:{gw_port}", "OMP_WAIT_POLICY": "PASSIVE"}
    replicas = [spawn("-m", "services.cli", "node", "localization", stdout=subprocess.DEVNULL,
                      stderr=subprocess.DEVNULL, env={**env, "GSM_ZENOH_LISTEN": f"tcp/127.0.0.1:{p}"})
                for p in rep_ports]
    rgb = goal_views[1][0][0]
    png = cv2.imencode(".png", rgb[:, :, ::-1])[1].tobytes()
    with Service("gateway", CommonSettings(zenoh_listen=[f"tcp/127.0.0.1:{gw_port}"])) as svc:
        bus = ZenohBus(svc)
        end = time.monotonic() + 120
        while len([s for s, _ in bus.alive() if s == "localization"]) < 2 and time.monotonic() < end:
            time.sleep(0.2)
        assert len([s for s, _ in bus.alive() if s == "localization"]) == 2
        app = create_app(GatewaySettings(api_keys=["k"], localize_timeout_s=60.0,
                                         required_services=["localization"]), bus, tmp_path)
        client = TestClient(app, headers={"X-API-Key": "k"})

        def ask(i: int) -> int:
            r = client.post(f"/v1/maps/{room_map.path.name}/goals", files={"image": ("g.png", png, "image/png")},
                            data={"category": "chair", "method": "retrieval" if i % 2 else "no_local"})
            return r.status_code, r.text[:300]

        with cf.ThreadPoolExecutor(4) as pool:
            futures = [pool.submit(ask, i) for i in range(24)]
            time.sleep(1.0)
            replicas[0].send_signal(signal.SIGKILL)  # no goodbye: its in-flight queries just vanish
            codes = [f.result(timeout=120) for f in futures]
        assert [c for c, _ in codes] == [200] * 24, codes
        assert replicas[0].wait(timeout=10) != 0 and replicas[1].poll() is None
