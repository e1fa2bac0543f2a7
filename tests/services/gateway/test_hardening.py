"""Hostile and clumsy clients against a real gateway process and real services over Zenoh:
decompression bombs, oversized and endless bodies, odd keys, unknown maps, leaked paths, dead workers."""

import concurrent.futures as cf
import json
import os
import socket
import struct
import subprocess
import time
import zlib
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from services.gateway.app import create_app
from services.gateway.bus import ZenohBus
from services.gateway.config import GatewaySettings
from services.gateway.uploads import DecodeSlots, UploadError, decode_goal_image, image_size
from shared import keys
from shared.messages import MapInfo, MapRequest
from shared.runtime import RemoteError, Service
from shared.settings import CommonSettings

KEY = "k-hardening"
MAX_BODY = 3_000_000


def png_bomb(w: int, h: int) -> bytes:
    """A valid 1-bit greyscale PNG of w x h black pixels: about 1/1000 of its raw size, 3 bytes a pixel
    once decoded to RGB (32000x32000: 124 KB on the wire, 3 GB decoded)."""
    row = b"\0" * (1 + (w + 7) // 8)  # filter byte + packed pixels
    z = zlib.compressobj(9)
    idat = b"".join(z.compress(row) for _ in range(h)) + z.flush()

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 1, 0, 0, 0, 0))
            + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


def jpeg_header(w: int, h: int) -> bytes:
    """The start of a baseline JPEG (SOI, APP0, SOF0) declaring w x h pixels."""
    app0 = b"\xff\xe0" + struct.pack(">H", 16) + b"JFIF\0\x01\x01\0\0\x01\0\x01\0\0"
    sof0 = b"\xff\xc0" + struct.pack(">HBHHB", 17, 8, h, w, 3) + b"\x01\x22\x00\x02\x11\x01\x03\x11\x01"
    return b"\xff\xd8" + app0 + sof0 + b"\xff\xd9"


def peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM")


def read_to_close(s: socket.socket) -> bytes:
    """Everything the server sends until it closes the connection (it says ``connection: close``)."""
    out = b""
    try:
        while chunk := s.recv(65536):
            out += chunk
    except (ConnectionResetError, socket.timeout):
        pass
    return out


@pytest.fixture(scope="module")
def bomb() -> bytes:
    return png_bomb(32000, 32000)


@pytest.fixture
def gateway(spawn, ports, tmp_path):
    http, zport = ports(2)
    log = open(tmp_path / "gateway.log", "wb")
    p = spawn("-m", "services.cli", "node", "gateway", stdout=log, stderr=subprocess.STDOUT, env={
        "GSM_GATEWAY_PORT": str(http), "GSM_GATEWAY_API_KEYS": KEY, "GSM_GATEWAY_MAX_BODY_BYTES": str(MAX_BODY),
        "GSM_GATEWAY_MAX_IMAGE_BYTES": "2000000", "GSM_ZENOH_LISTEN": f"tcp/127.0.0.1:{zport}",
        "GSM_DATA_DIR": str(tmp_path / "data"), "GSM_LOG_FORMAT": "text", "GSM_GATEWAY_LOCALIZE_TIMEOUT_S": "1"})
    url = f"http://127.0.0.1:{http}"
    end = time.monotonic() + 60
    while True:
        try:
            httpx.get(url + "/healthz", timeout=2)
            break
        except httpx.TransportError:
            assert time.monotonic() < end and p.poll() is None, (tmp_path / "gateway.log").read_text()
            time.sleep(0.2)
    return p, url, http, tmp_path / "gateway.log"


def test_the_bomb_generator_makes_real_pngs(bomb):
    small = png_bomb(2000, 1500)
    assert cv2.imdecode(np.frombuffer(small, np.uint8), cv2.IMREAD_COLOR).shape == (1500, 2000, 3)
    assert image_size(bomb) == ("png", 32000, 32000) and len(bomb) < 200_000


def test_decompression_bombs_are_refused_from_the_header(gateway, bomb):
    p, url, _, log = gateway
    before = peak_rss_mb(p.pid)
    with httpx.Client(base_url=url, headers={"X-API-Key": KEY}, timeout=30) as c:
        for name, data, ctype, side in [("bomb.png", bomb, "image/png", 32000),
                                        ("bomb.jpg", jpeg_header(60000, 60000), "image/jpeg", 60000)]:
            t0 = time.monotonic()
            r = c.post("/v1/maps/home/goals", files={"image": (name, data, ctype)})
            took = time.monotonic() - t0
            print(f"{name}: {len(data)} bytes, {side}x{side} pixels -> {r.status_code} in {took * 1e3:.0f} ms")
            assert r.status_code == 413, r.text
            assert f"{side}x{side} pixels" in r.json()["error"]["reason"]
            assert took < 2.0  # today: 10 s and 6 GB for the PNG, a 500 for a 60000x60000 one
        # a JPEG whose decoded size differs from its header's is refused, not trusted
        r = c.post("/v1/maps/home/goals", files={"image": ("cut.jpg", jpeg_header(64, 64), "image/jpeg")})
        assert r.status_code == 422 and r.json()["error"]["code"] == "unreadable_image"
    grew = peak_rss_mb(p.pid) - before
    print(f"gateway peak RSS grew by {grew:.0f} MB")
    assert grew < 150, grew
    assert p.poll() is None and "Traceback" not in log.read_text()


def test_oversized_bodies_are_refused_before_they_are_read(gateway):
    p, _, port, _ = gateway
    before = peak_rss_mb(p.pid)
    head = (f"POST /v1/maps/home/goals HTTP/1.1\r\nHost: x\r\nX-API-Key: {KEY}\r\n"
            "Content-Type: multipart/form-data; boundary=b\r\n")
    # 1. a declared length over the limit: the answer comes before a byte of the body is sent
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall((head + "Content-Length: 500000000\r\n\r\n").encode())
        reply = read_to_close(s).decode()
    assert reply.startswith("HTTP/1.1 413") and "exceeds the limit of 3000000 bytes" in reply, reply
    # 2. a chunked body with no length: cut off once it passes the limit, not read to its end
    sent, reply = 0, b""
    chunk = b"\0" * (256 * 1024)
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall((head + "Transfer-Encoding: chunked\r\n\r\n").encode())
        s.settimeout(0.5)
        try:
            while sent < 200_000_000:
                s.sendall(b"%x\r\n" % len(chunk) + chunk + b"\r\n")
                sent += len(chunk)
                try:
                    reply = s.recv(65536)
                    if reply:
                        break
                except socket.timeout:
                    pass
        except (BrokenPipeError, ConnectionResetError, socket.timeout):
            pass
        s.settimeout(5)
        reply += read_to_close(s)
    print(f"chunked body: refused after {sent / 1e6:.1f} MB sent (limit {MAX_BODY / 1e6:.1f} MB)")
    assert reply.startswith(b"HTTP/1.1 413") and b"exceeds the limit" in reply, reply[:300]
    assert sent < 40_000_000  # the limit plus what the sockets' buffers took, never the 200 MB
    assert peak_rss_mb(p.pid) - before < 50
    # the gateway goes on serving
    assert httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=5).status_code == 200


def test_non_ascii_api_key_is_401_without_a_traceback(gateway):
    p, url, _, log = gateway
    for value in ("ключ".encode(), b"\xff\xfe", KEY.encode() + "é".encode()):
        r = httpx.get(url + "/v1/maps", headers={b"X-API-Key": value}, timeout=10)
        assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized", r.text
        r = httpx.get(url + "/v1/maps", headers={b"Authorization": b"Bearer " + value}, timeout=10)
        assert r.status_code == 401
    assert "Traceback" not in log.read_text()


def test_decodes_at_once_are_bounded():
    slots = DecodeSlots(1, wait_s=0.2)
    png = cv2.imencode(".png", np.zeros((64, 64, 3), np.uint8))[1].tobytes()
    assert decode_goal_image(png, 10**6, slots).shape == (64, 64, 3)
    with slots:  # the one slot is taken: the next decode waits, then gets 503
        t0 = time.monotonic()
        with pytest.raises(UploadError) as e:
            decode_goal_image(png, 10**6, slots)
        assert e.value.status == 503 and time.monotonic() - t0 >= 0.2
    # N parallel uploads: never more than the slots decoding at once
    slots, busy, most = DecodeSlots(2, wait_s=30), [0], [0]
    big = cv2.imencode(".png", np.random.default_rng(0).integers(0, 255, (1200, 1600, 3), np.uint8))[1].tobytes()

    def one(_):
        with slots:
            busy[0] += 1
            most[0] = max(most[0], busy[0])
            out = cv2.imdecode(np.frombuffer(big, np.uint8), cv2.IMREAD_COLOR)
            busy[0] -= 1
        return out.shape

    with cf.ThreadPoolExecutor(6) as pool:
        assert set(pool.map(one, range(12))) == {(1200, 1600, 3)}
    assert most[0] == 2


# ------------------------------------------------------------------------- real services on the bus
def test_unknown_maps_are_404_and_no_reply_names_the_data_dir(spawn, ports, tmp_path):
    gw, a, b = ports(3)
    data = tmp_path / "srv-data"
    env = {"GSM_DATA_DIR": str(data), "GSM_ENCODER_NAME": "oracle", "GSM_ENCODER_ORACLE_ALLOWED": "true",
           "GSM_LOG_FORMAT": "text", "GSM_MAP_ID": "home", "GSM_ZENOH_CONNECT": f"tcp/127.0.0.1:{gw}"}
    for svc, p in (("mapping", a), ("localization", b)):
        spawn("-m", "services.cli", "node", svc, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
              env={**env, "GSM_ZENOH_LISTEN": f"tcp/127.0.0.1:{p}"})
    with Service("gateway", CommonSettings(zenoh_listen=[f"tcp/127.0.0.1:{gw}"])) as svc:
        bus = ZenohBus(svc)
        end = time.monotonic() + 120
        while {"mapping", "localization"} - {s for s, _ in bus.alive()}:
            assert time.monotonic() < end
            time.sleep(0.2)
        bus.query(keys.key("map.info", map_id="home"), MapRequest(map_id="home"), MapInfo, timeout=10)
        # the gateway runs with the services' data dir (one deployment, one GSM_DATA_DIR)
        c = TestClient(create_app(GatewaySettings(api_keys=[KEY], required_services=["mapping", "localization"]),
                                  bus, data), headers={"X-API-Key": KEY})
        assert c.get("/v1/maps/home").json()["map_id"] == "home"
        for url in ("/v1/maps/attic", "/v1/maps/attic/gaussians.ply"):
            t0 = time.monotonic()
            r = c.get(url)
            assert r.status_code == 404 and r.json()["error"]["code"] == "not_found", (url, r.text)
            assert "attic" in r.json()["error"]["reason"] and time.monotonic() - t0 < 3
        assert c.post("/v1/maps/attic/finalize").status_code == 404
        png = cv2.imencode(".png", np.zeros((32, 32, 3), np.uint8))[1].tobytes()
        r = c.post("/v1/maps/attic/goals", files={"image": ("g.png", png, "image/png")})
        assert r.status_code == 404, r.text
        body = r.text
        assert str(data) not in body and str(tmp_path) not in body and "<data_dir>" in body, body
        with pytest.raises(RemoteError) as e:  # the bus itself still tells services the whole story
            bus.query(keys.key("map.localize", map_id="attic"), _goal("attic"), MapInfo, timeout=10)
        assert str(data) in e.value.reply.reason


def _goal(map_id):
    from shared.messages import GoalQuery
    return GoalQuery(request_id="r", map_id=map_id, image=np.zeros((32, 32, 3), np.uint8))


def test_readyz_says_which_service_is_unhealthy_and_why(spawn, ports, tmp_path):
    gw, h = ports(2)
    proc = spawn("tests/shared/nodes/harness_node.py", stdout=subprocess.PIPE, text=True, env={
        "GSM_ZENOH_LISTEN": f"tcp/127.0.0.1:{h}", "GSM_ZENOH_CONNECT": f"tcp/127.0.0.1:{gw}",
        "HARNESS_STATE": str(tmp_path / "state.json"), "GSM_LOG_FORMAT": "text", "GSM_WORKER_RECOVERY_S": "3"})
    assert proc.stdout.readline().strip() == "READY"
    with Service("gateway", CommonSettings(zenoh_listen=[f"tcp/127.0.0.1:{gw}"])) as svc:
        bus = ZenohBus(svc)
        c = TestClient(create_app(GatewaySettings(api_keys=[KEY], required_services=["harness"]), bus, tmp_path))
        end = time.monotonic() + 30
        while c.get("/readyz").status_code != 200:
            assert time.monotonic() < end, c.get("/readyz").json()
            time.sleep(0.2)
        with pytest.raises(RemoteError):  # SystemExit in the handler ends its worker
            bus.query(keys.key("map.info", map_id="exit"), MapRequest(map_id="exit"), MapInfo, timeout=5)
        end = time.monotonic() + 5
        while (r := c.get("/readyz")).status_code != 503:
            assert time.monotonic() < end, r.json()
            time.sleep(0.05)
        body = r.json()
        assert body["ready"] is False and body["missing"] == [] and "harness" in body["alive"]
        (inst, reason), = body["unhealthy"].items()
        assert inst.startswith("harness/") and "died (SystemExit: 3)" in reason
        # restarted meanwhile: the harness answers, and is ready again once it has run 3 s without dying
        assert bus.query(keys.key("map.info", map_id="m"), MapRequest(map_id="m"), MapInfo, timeout=5).map_id == "m"
        end = time.monotonic() + 15
        while (r := c.get("/readyz")).status_code != 200:
            assert time.monotonic() < end, r.json()
            time.sleep(0.2)
        assert r.json()["unhealthy"] == {}
