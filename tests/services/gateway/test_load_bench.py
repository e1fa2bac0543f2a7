"""The load benchmark's own machinery: concurrent clients over real HTTP (uvicorn on loopback, the
gateway app over the stand-in bus of conftest.py), its statistics, its memory sampler, its CLI."""

import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest
import uvicorn

from services.cli import main as gsm
from services.gateway.app import create_app
from services.eval.gateway_bench import GoalImage, HomeSpec, MemorySampler, Sample, run_level, summarize
from services.gateway.config import GatewaySettings


def _goal(eid: str) -> GoalImage:
    rgb = np.random.default_rng(int(eid)).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    return GoalImage(episode_id=eid, category="chair", png=cv2.imencode(".png", rgb)[1].tobytes(), hfov_deg=79.0,
                     start_xyyaw=(0.5, -1.0, 0.2), camera_position=[3, 1, 1.2], target_position=[4, 1, 0.5])


@pytest.fixture
def server(bus, api_key, tmp_path, port):
    app = create_app(GatewaySettings(api_keys=[api_key]), bus, tmp_path)
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_config=None, access_log=False))
    t = threading.Thread(target=srv.run, daemon=True)
    t.start()
    end = time.monotonic() + 20
    while not srv.started and time.monotonic() < end:
        time.sleep(0.05)
    assert srv.started
    yield f"http://127.0.0.1:{port}"
    srv.should_exit = True
    t.join(timeout=10)


def test_every_client_sends_its_requests_and_each_is_counted(server, api_key, bus):
    goals = [_goal(str(i)) for i in range(3)]
    samples, wall = run_level(server, api_key, "home", goals, clients=4, per_client=2, with_category=True,
                              method="gauscoremap", timeout_s=30)
    assert len(samples) == 8 and sorted({s.client for s in samples}) == [0, 1, 2, 3]
    assert all(s.status == 200 and s.code is None for s in samples)
    assert all(s.server_ms["total_ms"] > 0 and s.latency_s > 0 for s in samples)
    # the goals go round-robin, with the robot pose, the HFOV and the category of each
    assert sorted(s.goal for s in samples) == ["0", "0", "0", "1", "1", "1", "2", "2"]
    sent = [req for k, req in bus.calls if k.endswith("/localize")]
    assert len(sent) == 8 and {r.category for r in sent} == {"chair"} and {r.hfov_deg for r in sent} == {79.0}
    assert {tuple(r.robot_pose.position[:2]) for r in sent} == {(0.5, -1.0)}
    s = summarize(samples, wall)
    assert s["requests"] == 8 and s["ok"] == 8 and s["errors"] == 0
    assert s["throughput_rps"] == pytest.approx(8 / wall)
    assert 0 < s["p50_s"] <= s["p95_s"] <= s["max_s"] <= wall


def test_errors_are_counted_by_status_and_code(server, api_key):
    samples, wall = run_level(server, api_key, "attic", [_goal("0")], clients=2, per_client=1, with_category=False,
                              method="gauscoremap", timeout_s=30)
    s = summarize(samples, wall)
    assert s["ok"] == 0 and s["errors"] == 2 and s["error_kinds"] == {"404 not_found": 2}
    assert s["p50_s"] is None and s["throughput_rps"] == 0.0
    samples, wall = run_level(server, "wrong-key", "home", [_goal("0")], clients=1, per_client=1,
                              with_category=False, method="gauscoremap", timeout_s=30)
    assert summarize(samples, wall)["error_kinds"] == {"401 unauthorized": 1}


def test_percentiles_of_known_latencies():
    samples = [Sample(0, "g", 200, None, float(v)) for v in range(1, 21)] + [Sample(0, "g", 503, "unavailable", 99.0)]
    s = summarize(samples, wall_s=10.0)
    assert s["p50_s"] == pytest.approx(10.5) and s["p95_s"] == pytest.approx(19.05) and s["max_s"] == 20.0
    assert s["errors"] == 1 and s["throughput_rps"] == pytest.approx(2.0)  # failed requests are not throughput


def test_memory_sampler_reports_named_children_apart():
    child = subprocess.Popen([sys.executable, "-c", "import time; b = b'x' * (60 * 2**20); time.sleep(30)"])
    try:
        time.sleep(1.0)
        import os

        with MemorySampler({"me": os.getpid(), "child": child.pid}, period_s=0.05) as mem:
            time.sleep(0.3)
        assert mem.peak["child"] > 60 * 2**20
        with MemorySampler({"me": os.getpid()}, period_s=0.05) as alone:  # an unnamed child counts with its parent
            time.sleep(0.3)
        assert alone.peak["me"] >= mem.peak["me"] + 50 * 2**20
        assert set(mem.cpu_seconds()) == {"me", "child"}
    finally:
        child.kill()
        child.wait()


def test_cli_rejects_bad_arguments(capsys):
    assert gsm(["gateway", "bench", "--replicas", "0"]) == 2
    assert "--replicas must be >= 1" in capsys.readouterr().err
    assert gsm(["gateway", "bench", "--clients", "0,4"]) == 2


def test_home_spec_key_names_the_cache():
    assert HomeSpec().key() == HomeSpec().key() and HomeSpec(seed=8).key() != HomeSpec().key()
    assert HomeSpec(train_budget_s=41).key() != HomeSpec().key()
