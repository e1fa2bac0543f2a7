"""The issue's poisoned bus message against real service processes: each keeps answering afterwards."""

import json
import subprocess
import time

import numpy as np
import pytest
import zenoh

from shared import codec, keys
from shared.messages import (
    CameraIntrinsics, Empty, ErrorCode, ErrorReply, GoalQuery, HealthStatus, MapInfo, MapRequest, Pose, RgbdFrame,
    TargetEstimate,
)
from shared.runtime import RemoteError, alive, encoding_of, query
from shared.settings import CommonSettings, zenoh_config

POISON = {"type": "GoalQuery", "v": 1, "body": {"x": {"$f": [1]}}, "arrays": []}


def forge(header: dict) -> bytes:
    h = json.dumps(header).encode()
    return codec.MAGIC + len(h).to_bytes(4, "little") + h


def frame(seq: int) -> RgbdFrame:
    w, h = 64, 48
    return RgbdFrame(stamp_ns=time.time_ns(), seq=seq, rgb=np.full((h, w, 3), 90, np.uint8),
                     depth=np.full((h, w), 1.5, np.float32), world_from_camera=Pose(position=[0, 0, 1.3]),
                     intrinsics=CameraIntrinsics(width=w, height=h, K=[[50, 0, 32], [0, 50, 24], [0, 0, 1]]))


def test_localization_and_mapping_keep_serving_after_a_poisoned_message(spawn, ports, tmp_path):
    a, b = ports(2)
    env = {"GSM_DATA_DIR": str(tmp_path), "GSM_ENCODER_NAME": "oracle", "GSM_ENCODER_ORACLE_ALLOWED": "true",
           "GSM_LOG_FORMAT": "text", "GSM_MAP_ID": "home"}
    for svc, p in (("localization", a), ("mapping", b)):
        spawn("-m", "services.cli", "node", svc, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
              env={**env, "GSM_ZENOH_LISTEN": f"tcp/127.0.0.1:{p}"})
    with zenoh.open(zenoh_config(CommonSettings(zenoh_connect=[f"tcp/127.0.0.1:{a}", f"tcp/127.0.0.1:{b}"]))) as s:
        end = time.monotonic() + 120
        while {n for n, _ in alive(s)} != {"localization", "mapping"}:
            assert time.monotonic() < end, alive(s)
            time.sleep(0.2)
        loc = keys.key("map.localize", map_id="home")
        for _ in range(3):
            r, = s.get(loc, payload=forge(POISON), encoding=encoding_of(GoalQuery), timeout=10)
            err = codec.decode(r.err.payload.to_bytes(), ErrorReply)
            assert err.code == ErrorCode.malformed and "$f" in err.reason
        goal = GoalQuery(request_id="r1", map_id="nowhere", image=np.zeros((32, 32, 3), np.uint8))
        t0 = time.monotonic()
        with pytest.raises(RemoteError) as e:  # a correct query gets its correct answer, at once
            query(s, keys.key("map.localize", map_id="nowhere"), goal, TargetEstimate, timeout=20)
        assert e.value.reply.code == ErrorCode.not_found and time.monotonic() - t0 < 5

        # mapping's camera subscription: the poisoned frame is counted, the next frame still handled
        rgbd = keys.key("robot.rgbd", robot_id="robot0")
        s.put(rgbd, forge({**POISON, "type": "RgbdFrame"}), encoding=encoding_of(RgbdFrame))
        s.put(rgbd, bytes(codec.encode(frame(1))), encoding=encoding_of(RgbdFrame))
        end = time.monotonic() + 30
        while True:
            h = query(s, keys.key("service.health", service="mapping", instance="*"), Empty(), HealthStatus)
            if h.counters.get("sub.rgbd.handled", 0) >= 1:
                break
            assert time.monotonic() < end, h.counters
            time.sleep(0.2)
        assert h.counters["sub.rgbd.malformed"] == 1 and h.state == "ready"
        info = query(s, keys.key("map.info", map_id="home"), MapRequest(map_id="home"), MapInfo, timeout=10)
        assert info.frames_received == 2 and info.frames_rejected >= 1
        for svc in ("localization", "mapping"):
            h = query(s, keys.key("service.health", service=svc, instance="*"), Empty(), HealthStatus)
            assert h.state == "ready" and h.counters.get("workers.died", 0) == 0, h
