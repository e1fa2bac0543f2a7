"""The gateway on a real Zenoh bus: absent services give 503 within the timeout, never a hang."""

import time

import cv2
import numpy as np
from fastapi.testclient import TestClient

from services.gateway.app import create_app
from services.gateway.bus import ZenohBus
from services.gateway.config import GatewaySettings
from shared import keys
from shared.messages import Pose, RobotState
from shared.runtime import Service
from shared.settings import CommonSettings


def test_services_down_answer_503_within_timeout(port, tmp_path):
    common = CommonSettings(zenoh_listen=[f"tcp/127.0.0.1:{port}"])
    with Service("gateway", common) as svc:
        bus = ZenohBus(svc)
        app = create_app(GatewaySettings(api_keys=["k"], localize_timeout_s=1.0, info_timeout_s=0.5), bus, tmp_path)
        c = TestClient(app, headers={"X-API-Key": "k"})
        ready = c.get("/readyz")
        assert ready.status_code == 503
        assert set(ready.json()["missing"]) == {"mapping", "lifting", "localization", "planning"}
        assert "gateway" in ready.json()["alive"]
        png = cv2.imencode(".png", np.zeros((32, 32, 3), np.uint8))[1].tobytes()
        t0 = time.monotonic()
        r = c.post("/v1/maps/home/goals", files={"image": ("g.png", png, "image/png")})
        took = time.monotonic() - t0
        assert r.status_code == 503 and "did not answer within 1.0 s" in r.json()["error"]["reason"]
        assert took < 3.0
        t0 = time.monotonic()
        assert c.get("/v1/maps").status_code == 503 and time.monotonic() - t0 < 2.0


def test_robot_state_arrives_over_the_bus(ports, tmp_path):
    a, b = ports(2)
    with Service("gateway", CommonSettings(zenoh_listen=[f"tcp/127.0.0.1:{a}"])) as gw, \
         Service("robot", CommonSettings(zenoh_connect=[f"tcp/127.0.0.1:{a}"])) as robot:
        bus = ZenohBus(gw)
        time.sleep(0.5)
        pub = robot.publisher(keys.key("robot.state", robot_id="r7"), RobotState)
        pub.put(RobotState(stamp_ns=5, robot_id="r7", world_from_base=Pose(position=[1, 2, 0])))
        end = time.monotonic() + 5
        while bus.robot_state("r7") is None and time.monotonic() < end:
            time.sleep(0.05)
        c = TestClient(create_app(GatewaySettings(api_keys=["k"]), bus, tmp_path), headers={"X-API-Key": "k"})
        assert c.get("/v1/robots/r7/state").json()["world_from_base"]["position"] == [1.0, 2.0, 0.0]


def test_localize_queries_are_spread_over_the_live_replicas(ports):
    from shared.messages import Empty

    a, b, c = ports(3)
    served = {"r1": 0, "r2": 0}

    def serve(name):
        def handler(req, ctx):
            time.sleep(0.05)
            served[name] += 1
            return Empty()
        return handler

    gw = Service("gateway", CommonSettings(zenoh_listen=[f"tcp/127.0.0.1:{a}"])).open()
    reps = {}
    for name, p in (("r1", b), ("r2", c)):
        s = Service("localization", CommonSettings(zenoh_listen=[f"tcp/127.0.0.1:{p}"],
                                                   zenoh_connect=[f"tcp/127.0.0.1:{a}"]), instance=name).open()
        s.queryable(keys.key("map.localize", map_id="*"), Empty, serve(name))
        reps[name] = s
    try:
        bus = ZenohBus(gw)
        end = time.monotonic() + 10
        while bus.replicas("localization") != ["r1", "r2"] and time.monotonic() < end:
            time.sleep(0.05)
        assert bus.replicas("localization") == ["r1", "r2"]
        key = keys.key("map.localize", map_id="home")
        for _ in range(10):
            bus.query(key, Empty(), Empty, timeout=5)
        assert served == {"r1": 5, "r2": 5}  # round-robin, not Zenoh's one best match
        reps.pop("r1").shutdown()
        end = time.monotonic() + 10
        while bus.replicas("localization") != ["r2"] and time.monotonic() < end:
            time.sleep(0.05)
        for _ in range(4):  # the one left answers everything
            bus.query(key, Empty(), Empty, timeout=5)
        assert served == {"r1": 5, "r2": 9}
    finally:
        for s in reps.values():
            s.shutdown()
        gw.shutdown()
