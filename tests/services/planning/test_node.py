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
    from services.planning.node import PlanningNode
    from shared import keys
    from shared.messages import ErrorCode, ImageReply, ImageRequest, MapUpdated, PlannedPath, PlanRequest
    from shared.runtime import RemoteError, Service
    from shared.settings import CommonSettings

    box_map_factory(tmp_path / "maps" / "home")
    ep = f"tcp/127.0.0.1:{port}"
    node = PlanningNode(PlanningSettings(), CommonSettings(zenoh_listen=[ep], maps_dir=tmp_path / "maps"))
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
            img = cli.query(keys.key("map.image", map_id="home", kind="topdown"), ImageRequest(map_id="home"),
                            ImageReply, timeout=30)
            assert img.png[:8] == b"\x89PNG\r\n\x1a\n" and img.width > 50
            with pytest.raises(RemoteError) as ei:  # a request whose kind disagrees with its key
                cli.query(keys.key("map.image", map_id="home", kind="topdown"),
                          ImageRequest(map_id="home", kind="scores"), ImageReply, timeout=30)
            assert ei.value.reply.code == ErrorCode.bad_request
            # an update marks the cached occupancy stale; the next plan still answers
            pub = cli.publisher(keys.key("map.updated", map_id="home"), MapUpdated)
            pub.put(MapUpdated(map_id="home", stamp_ns=1, n_gaussians=1, n_keyframes=18))
            deadline = time.monotonic() + 5
            while not node.is_stale("home") and time.monotonic() < deadline:
                time.sleep(0.05)
            assert node.is_stale("home")
            p = cli.query(key, PlanRequest(request_id="r5", map_id="home", start=[-1.2, 0.0], goal=[0.77, 0.0, 0.3]),
                          PlannedPath, timeout=30)
            assert p.reachable
    finally:
        node.close()


@pytest.mark.slow
def test_node_explores_the_simulated_robot_over_zenoh(tmp_path, ports):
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
    planner = PlanningNode(PlanningSettings(),
                           CommonSettings(zenoh_listen=[ep_plan], zenoh_connect=[ep_sim], maps_dir=tmp_path / "maps"))
    sim.open()
    planner.start()
    try:
        with Service("client", CommonSettings(zenoh_connect=[ep_plan, ep_sim])) as cli:
            _wait_alive(cli, "planning")
            _wait_alive(cli, "sim")
            key = keys.key("robot.explore", robot_id="robot0")
            st = cli.query(key, ExploreCommand(action="start", budget_steps=1500), ExploreStatus, timeout=30)
            assert st.robot_id == "robot0"
            # poll fast, pictures too: these read the map while the explore loop writes it (a status
            # query that landed while the grid was being allocated used to fail with AttributeError)
            deadline = time.monotonic() + 120
            img_key = keys.key("map.image", map_id="default", kind="topdown")
            while time.monotonic() < deadline:
                st = cli.query(key, ExploreCommand(action="status"), ExploreStatus, timeout=30)
                if st.steps >= 25 or not st.running:
                    break
                if st.steps >= 5 and st.coverage_m2 > 0 and st.steps % 2:
                    cli.query(img_key, ImageRequest(map_id="default"), ImageReply, timeout=30)
                time.sleep(0.02)
            assert st.steps >= 25 or st.done_reason == "explored", st
            assert sim.robot.path_length > 0.5  # the simulated robot obeyed the commands
            assert st.coverage_m2 > 3.0
            img = cli.query(keys.key("map.image", map_id="default", kind="topdown"), ImageRequest(map_id="default"),
                            ImageReply,
                            timeout=30)
            assert img.png[:4] == b"\x89PNG"
            st = cli.query(key, ExploreCommand(action="stop"), ExploreStatus, timeout=30)
            assert not st.running and st.done_reason in ("stopped", "explored")
    finally:
        planner.close()
        sim.close()


def test_navigate_drives_a_robot_to_the_object_over_the_bus(tmp_path, box_map_factory, ports):
    """``robot/<id>/navigate``: go, status until arrived; the robot is a kinematic stand-in that obeys cmd_vel."""
    import threading

    from services.planning.node import PlanningNode
    from shared import geometry, keys
    from shared.messages import (ErrorCode, NavigateCommand, NavigateStatus, OccupancyGrid, PathPlanned, Pose, RobotState,
                                 VelocityCommand, now_ns)
    from shared.runtime import RemoteError, Service
    from shared.settings import CommonSettings

    box_map_factory(tmp_path / "maps" / "home")
    p_plan, p_bot = ports(2)
    node = PlanningNode(PlanningSettings(),
                        CommonSettings(zenoh_listen=[f"tcp/127.0.0.1:{p_plan}"], maps_dir=tmp_path / "maps"))
    node.start()
    robot = Service("robot", CommonSettings(zenoh_listen=[f"tcp/127.0.0.1:{p_bot}"],
                                            zenoh_connect=[f"tcp/127.0.0.1:{p_plan}"])).open()
    pose = {"x": -1.5, "y": 0.3, "yaw": 0.0, "step": 0, "stopped": False}
    lock = threading.Lock()
    state_pub = robot.publisher(keys.key("robot.state", robot_id="robot0"), RobotState)

    def publish():
        with lock:
            q = geometry.quat_xyzw_from_yaw(pose["yaw"]).tolist()
            msg = RobotState(stamp_ns=now_ns(), world_from_base=Pose(position=[pose["x"], pose["y"], 0.0], orientation=q),
                             step=pose["step"])
        state_pub.put(msg)

    def on_cmd(c: VelocityCommand):
        with lock:
            pose["yaw"] += c.angular_radps * c.duration_s
            pose["x"] += np.cos(pose["yaw"]) * c.linear_mps * c.duration_s
            pose["y"] += np.sin(pose["yaw"]) * c.linear_mps * c.duration_s
            pose["step"] += 1
            pose["stopped"] = c.stop
        publish()

    robot.subscribe(keys.key("robot.cmd_vel", robot_id="robot0"), VelocityCommand, on_cmd)
    try:
        with Service("client", CommonSettings(zenoh_connect=[f"tcp/127.0.0.1:{p_plan}"])) as cli:
            _wait_alive(cli, "planning")
            paths, grids = [], []  # the drive's plans and grid are on the bus for recorders
            cli.subscribe(keys.key("map.planned", map_id="home"), PathPlanned, paths.append, name="planned")
            cli.subscribe(keys.key("map.occupancy", map_id="home"), OccupancyGrid, grids.append, name="grid")
            key = keys.key("robot.navigate", robot_id="robot0")
            with pytest.raises(RemoteError) as ei:
                cli.query(key, NavigateCommand(map_id="attic", action="go", goal=[0, 0, 0]), NavigateStatus, timeout=30)
            assert ei.value.reply.code == ErrorCode.not_found
            assert cli.query(key, NavigateCommand(map_id="home", action="status"), NavigateStatus).state == "idle"
            st = cli.query(key, NavigateCommand(map_id="home", action="go", goal=[0.77, 0.0, 0.3], request_id="g1"),
                           NavigateStatus, timeout=30)
            assert st.state == "driving" and st.request_id == "g1"
            deadline = time.monotonic() + 90
            while time.monotonic() < deadline:
                publish()  # a real robot reports its state on its own, too
                st = cli.query(key, NavigateCommand(map_id="home", action="status"), NavigateStatus, timeout=30)
                if st.state != "driving":
                    break
                time.sleep(0.3)
            assert st.state == "arrived", st
            assert pose["stopped"] and st.steps > 0 and st.path_length_m > 0.3
            assert np.hypot(pose["x"] - 0.77, pose["y"] - 0.0) <= 1.0 + 0.1
            assert paths and all(p.source == "navigate" and p.path.request_id == "g1" for p in paths), paths
            assert np.allclose(paths[0].start, [-1.5, 0.3]) and paths[0].goal == [0.77, 0.0, 0.3]
            assert len(grids) == 1 and grids[0].map_id == "home"  # the map did not change during the drive
    finally:
        robot.shutdown()
        node.close()


def test_a_state_that_arrives_before_its_frame_waits_for_it(tmp_path):
    """Frame and state come on two keys: the loop must pair a state with the frame taken with it, not with
    the previous step's (that made the explored route, and so the map, depend on thread timing)."""
    import threading

    from services.planning.node import PlanningNode
    from services.sim.node import rgbd_message
    from shared.messages import Pose, RobotState
    from shared.settings import CommonSettings

    node = PlanningNode(PlanningSettings(frame_wait_s=5.0), CommonSettings(maps_dir=tmp_path / "maps"))
    K = np.array([[10.0, 0, 4], [0, 10.0, 3], [0, 0, 1]])

    def frame(stamp):
        return rgbd_message(np.zeros((6, 8, 3), np.uint8), np.ones((6, 8), np.float32), K, np.eye(4), stamp, 0,
                            node.robot_id)

    node.on_frame(frame(100))  # step 0's frame
    node.on_state(RobotState(stamp_ns=200, robot_id=node.robot_id, world_from_base=Pose.from_matrix(np.eye(4)),
                              step=1))
    late = threading.Timer(0.3, node.on_frame, args=(frame(200),))
    late.start()
    t0 = time.monotonic()
    s, f = node.next_observation(0, 100)
    late.join()
    assert s.step == 1 and f is not None and f.stamp_ns == 200
    assert time.monotonic() - t0 < 4.0  # returned when the frame came, not at the deadline
