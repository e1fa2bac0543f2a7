"""A stand-in bus for the gateway's route tests (the real bus is tested in test_gateway_bus.py)."""

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from services.gateway.app import create_app
from services.gateway.config import GatewaySettings
from shared import keys
from shared.messages import (
    ErrorCode, ErrorReply, ExploreStatus, GaussianSet, ImageReply, MapInfo, MapList, NavigateStatus, PlannedPath, Pose,
    RobotState, TargetEstimate,
)
from shared.runtime import RemoteError

KEY = "test-key-123"


class FakeBus:
    """Answers like the services would for one known map, ``home``; other maps are not found."""

    def __init__(self):
        self.calls = []
        self.states = {"robot0": RobotState(stamp_ns=1, world_from_base=Pose(position=[1.0, 2.0, 0.0]))}

    def query(self, key_expr, request, reply_type, timeout):
        self.calls.append((key_expr, request))
        map_id = getattr(request, "map_id", None)
        if map_id is not None and map_id != "home":
            raise RemoteError(ErrorReply(code=ErrorCode.not_found, reason=f"no map {map_id}", service="mapping"))
        if reply_type is MapList:
            return MapList(maps=[MapInfo(map_id="home", n_gaussians=10)])
        if reply_type is MapInfo:
            return MapInfo(map_id="home", n_gaussians=10)
        if reply_type is TargetEstimate:
            if request.category == "unicorn":
                raise RemoteError(ErrorReply(code=ErrorCode.unknown_category, reason="unicorn", service="localization"))
            return TargetEstimate(request_id=request.request_id, map_id=map_id, method=request.method,
                                  category=request.category or "chair", goal_camera=Pose(position=[3, 1, 1.2]),
                                  target_position=[4, 1, 0.5], confidence=0.9)
        if reply_type is PlannedPath:
            return PlannedPath(request_id=request.request_id, map_id=map_id, reachable=True,
                               waypoints=[request.start, [3.0, 1.0]], length_m=2.2)
        if reply_type is GaussianSet:
            n = 4
            return GaussianSet(map_id="home", means=np.zeros((n, 3), np.float32),
                               quats_xyzw=np.tile(np.float32([0, 0, 0, 1]), (n, 1)),
                               log_scales=np.full((n, 3), -3, np.float32), opacity_logits=np.zeros(n, np.float32),
                               sh_dc=np.zeros((n, 3), np.float32))
        if reply_type is ImageReply:
            return ImageReply(png=b"\x89PNG\r\n\x1a\nfake", width=1, height=1)
        if reply_type is NavigateStatus:
            return NavigateStatus(robot_id=request.robot_id, map_id=map_id, state="driving" if request.action == "go"
                                  else "idle")
        if reply_type is ExploreStatus:
            return ExploreStatus(robot_id=request.robot_id, running=request.action == "start", steps=0)
        raise AssertionError(f"unexpected query {key_expr}")

    def alive(self):
        return [(s, "i1") for s in ("mapping", "lifting", "localization", "planning")]

    def health(self):
        return []

    def robot_state(self, robot_id):
        return self.states.get(robot_id)


@pytest.fixture
def api_key():
    return KEY


@pytest.fixture
def bus():
    return FakeBus()


@pytest.fixture
def client(bus, tmp_path):
    app = create_app(GatewaySettings(api_keys=[KEY], max_image_bytes=200_000), bus, tmp_path)
    with TestClient(app, headers={"X-API-Key": KEY}) as c:
        yield c
