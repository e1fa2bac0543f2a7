"""`gsm up`: services as their own processes on loopback, shown alive, stopped cleanly on Ctrl-C."""

import signal
import subprocess
import time

import httpx

from services.up import GRACE_S, free_base_port


def _up_gateway(spawn, ports, tmp_path):
    """``gsm up`` of the gateway alone (output on its stdout): the process and the gateway's HTTP port."""
    http, = ports(1)
    base = free_base_port(1, avoid=(http,))  # the gateway listens on base + 1
    p = spawn("-m", "services.cli", "up", "--services", "gateway", "--base-port", str(base),
              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
              env={"GSM_DATA_DIR": str(tmp_path), "GSM_GATEWAY_PORT": str(http), "GSM_LOG_FORMAT": "text"})
    return p, http


def test_up_starts_shows_alive_and_stops_on_ctrl_c(spawn, ports, tmp_path):
    p, http = _up_gateway(spawn, ports, tmp_path)
    lines = []
    end = time.monotonic() + 60
    while time.monotonic() < end:
        line = p.stdout.readline()
        lines.append(line)
        if line.startswith("alive:") and "gateway" in line:
            break
    assert any("alive: gateway" in l for l in lines), "".join(lines)
    assert sum("warning: the bus is open" in l for l in lines) == 1, "".join(lines)
    # alive = on the bus (its liveliness token); uvicorn binds the HTTP port a moment later
    end = time.monotonic() + 30
    while True:
        try:
            r = httpx.get(f"http://127.0.0.1:{http}/healthz", timeout=5)
            break
        except httpx.ConnectError:
            if time.monotonic() > end:
                raise
            time.sleep(0.2)
    assert r.json() == {"status": "ok"}
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=30)
    assert p.returncode == 0, out
    assert "stopped: gateway exit 0" in out
    with_key = httpx.Client(timeout=1)
    try:
        with_key.get(f"http://127.0.0.1:{http}/healthz")
        raise AssertionError("gateway still serving after gsm up stopped")
    except httpx.ConnectError:
        pass


def test_free_base_port_gives_a_whole_free_block():
    import socket

    base = free_base_port(4)
    socks = [socket.socket() for _ in range(5)]
    try:
        for k, s in enumerate(socks):
            s.bind(("127.0.0.1", base + k))  # every port of the block binds
    finally:
        for s in socks:
            s.close()
    held = socket.socket()
    held.bind(("127.0.0.1", 0))
    try:
        b = free_base_port(3, avoid=(held.getsockname()[1],))
        assert not b <= held.getsockname()[1] <= b + 3
    finally:
        held.close()


def test_up_refuses_unknown_service(spawn):
    p = spawn("-m", "services.cli", "up", "--services", "teleporter", stdout=subprocess.PIPE,
              stderr=subprocess.PIPE, text=True)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 2 and "no node for teleporter" in err


def test_services_die_with_a_killed_launcher(spawn, ports, tmp_path):
    import os

    p, http = _up_gateway(spawn, ports, tmp_path)
    line = p.stdout.readline()
    while line and "started gateway (pid" not in line:  # a warning (the open bus) may come first
        line = p.stdout.readline()
    assert "started gateway (pid" in line, line
    child = int(line.split("(pid ")[1].split(")")[0])
    p.kill()  # no chance to forward SIGTERM
    p.wait()
    def running(pid: int) -> bool:  # a zombie (no reaper in some containers) has exited too
        try:
            with open(f"/proc/{pid}/stat") as f:
                return f.read().rsplit(")", 1)[1].split()[0] != "Z"
        except FileNotFoundError:
            return False

    end = time.monotonic() + 20
    while time.monotonic() < end:
        if not running(child):
            break
        time.sleep(0.1)
    else:
        os.kill(child, signal.SIGKILL)
        raise AssertionError("the gateway outlived its killed launcher")


def test_ctrl_c_under_load_every_service_finishes_and_exits_0(spawn, ports, tmp_path):
    """Exploring (sim renders, mapping fuses, planning drives) with HTTP requests in flight, then Ctrl-C:
    every service finishes and exits 0, nothing is SIGKILLed, and the keyframes mapping accepted are on
    disk in a map that loads (once: ``sim exit 1, mapping exit -9``)."""
    import threading

    from shared.mapdir import MapDir

    http, = ports(1)
    key = "k-up"
    base = free_base_port(4, avoid=(http,))
    p = spawn("-m", "services.cli", "up", "--services", "sim,mapping,planning,gateway", "--base-port", str(base),
              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
              env={"GSM_DATA_DIR": str(tmp_path), "GSM_GATEWAY_PORT": str(http), "GSM_LOG_FORMAT": "text",
                   "GSM_GATEWAY_API_KEYS": key})
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(p.stdout.readline, "")), daemon=True)
    reader.start()
    c = httpx.Client(base_url=f"http://127.0.0.1:{http}", headers={"X-API-Key": key}, timeout=30)
    end = time.monotonic() + 180
    while True:
        assert time.monotonic() < end and p.poll() is None, "".join(lines)
        try:
            if c.get("/v1/maps/default").status_code == 200:
                break
        except httpx.TransportError:
            pass
        time.sleep(0.5)
    r = c.post("/v1/robots/robot0/explore", json={"robot_id": "robot0", "action": "start"})
    assert r.status_code == 200 and r.json()["running"], r.text
    seen = 0
    while seen < 4:  # mapping is fusing keyframes while the robot drives
        assert time.monotonic() < end, "".join(lines)
        seen = c.get("/v1/maps/default").json()["n_keyframes"]
        time.sleep(0.5)
    codes: list[int] = []

    def client_load() -> None:  # map reads in flight when the stop begins: answered, or refused cleanly
        while p.poll() is None:
            try:
                codes.append(c.get("/v1/maps/default").status_code)
            except httpx.TransportError:
                return

    load = threading.Thread(target=client_load, daemon=True)
    load.start()
    time.sleep(1.0)
    seen = max(seen, c.get("/v1/maps/default").json()["n_keyframes"])
    t0 = time.monotonic()
    p.send_signal(signal.SIGINT)
    p.wait(timeout=60)
    took = time.monotonic() - t0
    reader.join(timeout=5)
    load.join(timeout=5)
    out = "".join(lines)
    print(f"stopped in {took:.1f} s; {len(codes)} requests during the stop: {sorted(set(codes))}")
    print("".join(line for line in lines if "stopp" in line))  # when each service began and ended its stop
    assert p.returncode == 0, out
    assert "stopped: sim exit 0, mapping exit 0, planning exit 0, gateway exit 0" in out, out
    assert "killed" not in out and took < GRACE_S + 5
    assert set(codes) <= {200, 503}, codes
    md = MapDir.open(tmp_path / "maps" / "default")
    assert len(md.keyframe_ids()) >= seen
    assert len(md.load_gaussians()) > 0
