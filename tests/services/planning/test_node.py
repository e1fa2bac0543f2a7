"""The planning node on a loopback Zenoh peer pair: plan / image queries, exploration against the sim node."""

from __future__ import annotations

import time

import numpy as np
import pytest

from services.planning.config import PlanningSettings


def _wait_alive(cli, name, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not cli.alive(name) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert cli.alive(name), f"{name} did not come up"


def test_node_plans_draws_and_answers_typed_errors(tmp_path, box_map_factory, port):
    pytest.importorskip("zenoh")
    from services.planning.node import PlanningNode
    from shared import keys
    from shared.messages import ErrorCode, ImageReply, ImageRequest, MapUpdated, PlannedPath, PlanRequest
    from shared.runtime import RemoteError, Service
    from shared.settings import CommonSettings

    box_map_factory(tmp_path / "maps" / "home")
    ep = f"tcp/127.0.0.1:{port}"
    node = PlanningNode(PlanningSettings(maps_dir=str(tmp_path / "maps")), CommonSettings(zenoh_listen=[ep]))
    node.start()
    try:
        with Service("client", CommonSettings(zenoh_connect=[ep])) as cli:
            _wait_alive(cli, "planning")
            key = keys.key("map.plan", map_id="home")
            p = cli.query(key, PlanRequest(request_id="r1", map_id="home", start=[-1.2, 0.0], goal=[0.77, 0.0, 0.3]),
                          PlannedPath, timeout=30)
            assert p.reachable and p.request_id == "r1" and len(p.waypoints) >= 2
            assert np.allclose(p.waypoints[0], [-1.2, 0.0])
            assert np.linalg.norm(np.array(p.waypoints[-1]) - [0.77, 0.0]) <= 1.0 + 1e-9
            assert p.final_yaw_rad is not None and p.length_m > 0
            # no path is a typed answer, not an error
            q = cli.query(key, PlanRequest(request_id="r2", map_id="home", start=[-1.2, 0.0], goal=[2.7, 0.0, 0.0],
                                           goal_is_object=False), PlannedPath, timeout=30)
            assert q.reachable is False and q.reason.startswith(("goal_in_obstacle", "unreachable", "goal_unknown"))
            with pytest.raises(RemoteError) as ei:
                cli.query(keys.key("map.plan", map_id="nowhere"),
                          PlanRequest(request_id="r3", map_id="nowhere", start=[0, 0], goal=[1, 1, 0]), PlannedPath,
                          timeout=30)
            assert ei.value.reply.code == ErrorCode.not_found
            with pytest.raises(RemoteError) as ei:
                cli.query(key, PlanRequest(request_id="r4", map_id="Bad/Id", start=[0, 0], goal=[1, 1, 0]),
                          PlannedPath, timeout=30)
            assert ei.value.reply.code == ErrorCode.bad_request
            img = cli.query(keys.key("map.image", map_id="home"), ImageRequest(map_id="home"), ImageReply, timeout=30)
            assert img.png[:8] == b"\x89PNG\r\n\x1a\n" and img.width > 50
            with pytest.raises(RemoteError) as ei:
                cli.query(keys.key("map.image", map_id="home"), ImageRequest(map_id="home", kind="scores"), ImageReply,
                          timeout=30)
            assert ei.value.reply.code == ErrorCode.bad_request
            # an update marks the cached occupancy stale; the next plan still answers
            pub = cli.publisher(keys.key("map.updated", map_id="home"), MapUpdated)
            pub.put(MapUpdated(map_id="home", stamp_ns=1, n_gaussians=1, n_keyframes=18))
            deadline = time.monotonic() + 5
            while not node._maps["home"].dirty and time.monotonic() < deadline:
                time.sleep(0.05)
            assert node._maps["home"].dirty
            p = cli.query(key, PlanRequest(request_id="r5", map_id="home", start=[-1.2, 0.0], goal=[0.77, 0.0, 0.3]),
                          PlannedPath, timeout=30)
            assert p.reachable
    finally:
        node.close()


@pytest.mark.slow
def test_node_explores_the_simulated_robot_over_zenoh(tmp_path, ports):
    pytest.importorskip("zenoh")
    pytest.importorskip("services.sim.node")
    from services.planning.node import PlanningNode
    from services.sim.config import SimSettings
    from services.sim.home import HomeConfig, generate_home
    from services.sim.node import SimNode
    from shared import keys
    from shared.messages import ExploreCommand, ExploreStatus, ImageReply, ImageRequest
    from shared.runtime import Service
    from shared.settings import CommonSettings

    p_sim, p_plan = ports(2)
    ep_sim, ep_plan = f"tcp/127.0.0.1:{p_sim}", f"tcp/127.0.0.1:{p_plan}"
    scene = generate_home(0, HomeConfig(rooms=2, area_m2=35.0))
    sim = SimNode(SimSettings(width=160, height=90, idle_rate_hz=1.0), CommonSettings(zenoh_listen=[ep_sim]),
                  scene=scene)
    planner = PlanningNode(PlanningSettings(maps_dir=str(tmp_path / "maps")),
                           CommonSettings(zenoh_listen=[ep_plan], zenoh_connect=[ep_sim]))
    sim.open()
    planner.start()
    try:
        with Service("client", CommonSettings(zenoh_connect=[ep_plan, ep_sim])) as cli:
            _wait_alive(cli, "planning")
            _wait_alive(cli, "sim")
            key = keys.key("robot.explore", robot_id="robot0")
            st = cli.query(key, ExploreCommand(action="start", budget_steps=1500), ExploreStatus, timeout=30)
            assert st.robot_id == "robot0"
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                st = cli.query(key, ExploreCommand(action="status"), ExploreStatus, timeout=30)
                if st.steps >= 25 or not st.running:
                    break
                time.sleep(0.5)
            assert st.steps >= 25 or st.done_reason == "explored", st
            assert sim.robot.path_length > 0.5  # the simulated robot obeyed the commands
            assert st.coverage_m2 > 3.0
            img = cli.query(keys.key("map.image", map_id="default"), ImageRequest(map_id="default"), ImageReply,
                            timeout=30)
            assert img.png[:4] == b"\x89PNG"
            st = cli.query(key, ExploreCommand(action="stop"), ExploreStatus, timeout=30)
            assert not st.running and st.done_reason in ("stopped", "explored")
    finally:
        planner.close()
        sim.close()
