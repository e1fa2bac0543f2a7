"""The service runtime between real processes over real Zenoh sessions on loopback."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from shared import codec, keys
from shared.messages import CameraIntrinsics, Empty, ErrorCode, ErrorReply, HealthStatus, MapInfo, MapRequest, Pose, RgbdFrame
from shared.runtime import BoundedQueue, RemoteError, Service, ServiceTimeout, encoding_of, query
from shared.settings import CommonSettings, zenoh_config


def make_frame(seq: int, w: int = 640, h: int = 480) -> RgbdFrame:
    return RgbdFrame(
        stamp_ns=time.time_ns(), seq=seq, rgb=np.full((h, w, 3), seq % 256, np.uint8),
        depth=np.full((h, w), 1.0 + seq * 1e-3, np.float32), world_from_camera=Pose(position=[seq * 0.01, 0, 1.31]),
        intrinsics=CameraIntrinsics(width=w, height=h, K=[[500, 0, w / 2], [0, 500, h / 2], [0, 0, 1]]),
    )


def test_bounded_queue_drops_oldest_and_says_so():
    q = BoundedQueue(2)
    assert q.put(1) and q.put(2)
    assert not q.put(3)
    assert q.get(0) == 2 and q.get(0) == 3 and q.get(0.01) is None


def test_300_vga_frames_at_30hz_none_lost_order_kept(spawn, port):
    endpoint = f"tcp/127.0.0.1:{port}"
    with Service("sender", CommonSettings(zenoh_listen=[endpoint])) as svc:
        rx = spawn("-m", "shared.busbench", "--receiver", "gsm", "300", endpoint, stdout=subprocess.PIPE, text=True)
        assert rx.stdout.readline().strip() == "READY"
        time.sleep(1.0)
        pub = svc.publisher(keys.key("robot.rgbd", robot_id="bench"), RgbdFrame)
        frame = make_frame(0)
        t0 = time.monotonic()
        for i in range(300):
            time.sleep(max(0.0, t0 + i / 30 - time.monotonic()))
            frame.seq, frame.stamp_ns = i, time.time_ns()
            pub.put(frame)
        out, _ = rx.communicate(timeout=60)
    res = json.loads(out.strip().splitlines()[-1])
    assert res["seqs"] == list(range(300))


@pytest.fixture
def harness(spawn, port, tmp_path):
    def start(delay: float = 0.0, max_bytes: int = 8 * 1024 * 1024, env: dict | None = None):
        state = tmp_path / "state.json"
        p = spawn("tests/shared/nodes/harness_node.py", stdout=subprocess.PIPE, text=True, env={
            "GSM_ZENOH_LISTEN": f"tcp/127.0.0.1:{port}", "HARNESS_STATE": str(state),
            "HARNESS_DELAY_S": str(delay), "GSM_MAX_MESSAGE_BYTES": str(max_bytes), "GSM_LOG_FORMAT": "text",
            **(env or {}),
        })
        assert p.stdout.readline().strip() == "READY"
        return p, state, f"tcp/127.0.0.1:{port}"
    return start


def wait_alive(session, service: str, timeout: float = 10.0) -> None:
    from shared.runtime import alive
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if any(s == service for s, _ in alive(session)):
            return
        time.sleep(0.1)
    raise AssertionError(f"{service} never came alive")


def raw_get(session, key, payload, encoding=None):
    replies = list(session.get(key, payload=payload, encoding=encoding, timeout=5))
    assert len(replies) == 1
    r = replies[0]
    assert r.ok is None, "expected an error reply"
    return codec.decode(r.err.payload.to_bytes(), ErrorReply)


def test_malformed_inputs_answered_or_counted_and_service_keeps_serving(harness):
    proc, _, endpoint = harness(max_bytes=100_000)
    info_key = keys.key("map.info", map_id="m1")
    with zenoh.open(zenoh_config(CommonSettings(zenoh_connect=[endpoint]))) as s:
        wait_alive(s, "harness")
        assert query(s, info_key, MapRequest(map_id="m1"), MapInfo).map_id == "m1"
        err = raw_get(s, info_key, b"garbage payload", encoding_of(MapRequest))
        assert err.code == ErrorCode.malformed and "magic" in err.reason
        err = raw_get(s, info_key, bytes(codec.encode(MapRequest(map_id="m1"))), zenoh.Encoding.TEXT_PLAIN)
        assert err.code == ErrorCode.unsupported_encoding
        err = raw_get(s, info_key, bytes(codec.encode(Pose(position=[0, 0, 0]))), encoding_of(Pose))
        assert err.code == ErrorCode.unsupported_encoding
        err = raw_get(s, info_key, b"\0" * 200_000, encoding_of(MapRequest))
        assert err.code == ErrorCode.too_large
        with pytest.raises(RemoteError) as e:
            query(s, keys.key("map.info", map_id="missing"), MapRequest(map_id="missing"), MapInfo)
        assert e.value.reply.code == ErrorCode.not_found and e.value.reply.service == "harness"
        with pytest.raises(RemoteError) as e:
            query(s, keys.key("map.info", map_id="crash"), MapRequest(map_id="crash"), MapInfo)
        assert e.value.reply.code == ErrorCode.internal and "boom" in e.value.reply.reason
        # Subscriptions: garbage, a wrong type, and an oversized frame are counted, never fatal.
        rgbd = keys.key("robot.rgbd", robot_id="r0")
        s.put(rgbd, b"not a frame", encoding=encoding_of(RgbdFrame))
        s.put(rgbd, bytes(codec.encode(Pose(position=[0, 0, 0]))), encoding=encoding_of(Pose))
        s.put(rgbd, bytes(codec.encode(make_frame(1))), encoding=encoding_of(RgbdFrame))  # 2 MB > 100 kB limit
        s.put(rgbd, bytes(codec.encode(make_frame(2, 32, 24))), encoding=encoding_of(RgbdFrame))
        time.sleep(1.0)
        health = query(s, keys.key("service.health", service="harness", instance="*"), Empty(), HealthStatus)
        c = health.counters
        assert c["sub.rgbd.received"] == 4 and c["sub.rgbd.malformed"] == 3 and c["sub.rgbd.handled"] == 1
        assert c["query.info.malformed"] == 4 and c["query.info.errors"] == 1 and c["query.info.internal_errors"] == 1
        assert query(s, info_key, MapRequest(map_id="m1"), MapInfo).n_keyframes == 1
        assert proc.poll() is None


def test_sigterm_finishes_in_flight_work_and_flushes_state(harness):
    proc, state, endpoint = harness(delay=0.15)
    with Service("feeder", CommonSettings(zenoh_connect=[endpoint])) as svc:
        wait_alive(svc.session, "harness")
        pub = svc.publisher(keys.key("robot.rgbd", robot_id="r0"), RgbdFrame)
        for i in range(12):
            pub.put(make_frame(i, 64, 48))
        time.sleep(0.5)  # a few handled, the rest queued
        proc.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        rc = proc.wait(timeout=10)
        took = time.monotonic() - t0
    assert rc == 0 and took < 5.0
    saved = json.loads(state.read_text())
    assert saved["handled"] == list(range(12))
    assert saved["counters"]["sub.rgbd.received"] == 12


def test_query_nobody_serves_times_out(port):
    with Service("lonely", CommonSettings(zenoh_listen=[f"tcp/127.0.0.1:{port}"])) as svc:
        t0 = time.monotonic()
        with pytest.raises(ServiceTimeout):
            svc.query(keys.key("map.plan", map_id="x"), MapRequest(map_id="x"), MapInfo, timeout=0.5)
        assert time.monotonic() - t0 < 3.0


def test_slow_queryable_is_a_timeout_not_a_garbled_reply(ports):
    a, b = ports(2)
    with Service("slow", CommonSettings(zenoh_listen=[f"tcp/127.0.0.1:{a}"])) as slow, \
         Service("asker", CommonSettings(zenoh_connect=[f"tcp/127.0.0.1:{a}"])) as asker:
        slow.queryable(keys.key("map.info", map_id="*"), MapRequest,
                       lambda r, c: (time.sleep(2.0), MapInfo(map_id=r.map_id))[1])
        end = time.monotonic() + 10
        while not asker.alive("slow") and time.monotonic() < end:
            time.sleep(0.1)
        with pytest.raises(ServiceTimeout):
            asker.query(keys.key("map.info", map_id="m"), MapRequest(map_id="m"), MapInfo, timeout=0.5)


def forge(header: dict) -> bytes:
    h = json.dumps(header).encode()
    return codec.MAGIC + len(h).to_bytes(4, "little") + h


def health_of(s, service: str = "harness") -> HealthStatus:
    return query(s, keys.key("service.health", service=service, instance="*"), Empty(), HealthStatus)


def wait_health(s, state: str, timeout: float = 5.0) -> HealthStatus:
    end = time.monotonic() + timeout
    while (h := health_of(s)).state != state:
        assert time.monotonic() < end, h
        time.sleep(0.05)
    return h


def wait_handled(s, info_key: str, n: int, why: str, timeout: float = 10.0) -> None:
    """Until the harness says it handled ``n`` frames (its map info counts them)."""
    end = time.monotonic() + timeout
    while query(s, info_key, MapRequest(map_id="m1"), MapInfo, timeout=5).n_keyframes < n:
        assert time.monotonic() < end, why
        time.sleep(0.1)


def test_a_poisoned_message_leaves_every_worker_serving(harness):
    """The issue's message (a bad "$f" marker in a well-formed header) once ended the worker thread: the
    service then never answered again while its health still said ready."""
    proc, _, endpoint = harness()
    info_key, rgbd = keys.key("map.info", map_id="m1"), keys.key("robot.rgbd", robot_id="r0")
    with zenoh.open(zenoh_config(CommonSettings(zenoh_connect=[endpoint]))) as s:
        wait_alive(s, "harness")
        for body in ({"map_id": {"$f": [1]}}, {"map_id": "m1", "x": {"$f": {"$f": None}}}):
            err = raw_get(s, info_key, forge({"type": "MapRequest", "v": 1, "body": body, "arrays": []}),
                          encoding_of(MapRequest))
            assert err.code == ErrorCode.malformed and "$f" in err.reason
        s.put(rgbd, forge({"type": "RgbdFrame", "v": 1, "body": {"x": {"$f": [1]}}, "arrays": []}),
              encoding=encoding_of(RgbdFrame))
        s.put(rgbd, bytes(codec.encode(make_frame(3, 32, 24))), encoding=encoding_of(RgbdFrame))
        wait_handled(s, info_key, 1, "the frame after the poisoned one was never handled")
        h = health_of(s)
        assert h.state == "ready" and h.counters["sub.rgbd.malformed"] == 1 and h.counters["query.info.malformed"] == 2
        # A handler that returns something that is not a message: an internal error, the worker goes on.
        with pytest.raises(RemoteError) as e:
            query(s, keys.key("map.info", map_id="wrongtype"), MapRequest(map_id="wrongtype"), MapInfo, timeout=5)
        assert e.value.reply.code == ErrorCode.internal and "not a message" in e.value.reply.reason
        assert query(s, info_key, MapRequest(map_id="m1"), MapInfo, timeout=5).n_keyframes == 1
        assert proc.poll() is None


def test_a_dead_worker_makes_the_service_unhealthy_and_is_restarted(harness):
    proc, _, endpoint = harness(env={"GSM_WORKER_RECOVERY_S": "10"})
    info_key, rgbd = keys.key("map.info", map_id="m1"), keys.key("robot.rgbd", robot_id="r0")
    with zenoh.open(zenoh_config(CommonSettings(zenoh_connect=[endpoint]))) as s:
        wait_alive(s, "harness")
        with pytest.raises(RemoteError) as e:  # SystemExit in the handler: answered, then the worker ends
            query(s, keys.key("map.info", map_id="exit"), MapRequest(map_id="exit"), MapInfo, timeout=5)
        assert e.value.reply.code == ErrorCode.internal and "SystemExit" in e.value.reply.reason
        h = wait_health(s, "unhealthy")  # the worker ends just after its reply went out
        assert "harness-query-info-0 died (SystemExit: 3)" in h.reason, h
        # restarted: correct queries are answered at once, while health still says what happened
        assert query(s, info_key, MapRequest(map_id="m1"), MapInfo, timeout=5).map_id == "m1"
        s.put(rgbd, bytes(codec.encode(make_frame(999, 32, 24))), encoding=encoding_of(RgbdFrame))
        s.put(rgbd, bytes(codec.encode(make_frame(5, 32, 24))), encoding=encoding_of(RgbdFrame))
        wait_handled(s, info_key, 1, "the subscription worker was not restarted")
        h = health_of(s)
        assert h.state == "unhealthy" and "harness-sub-rgbd died" in h.reason
        assert h.counters["workers.died"] == 2 and h.counters["workers.restarted"] == 2
        rc = subprocess.run([sys.executable, "-m", "services.cli", "health", "harness"], capture_output=True,
                            text=True, timeout=60, env={**os.environ, "GSM_ZENOH_CONNECT": endpoint})
        assert rc.returncode == 1 and "died" in rc.stdout, rc
        assert wait_health(s, "ready", 25).reason is None  # healthy again once the restarted workers ran 10 s
        assert proc.poll() is None
