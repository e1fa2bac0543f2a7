"""The simulated robot and the replay over Zenoh (two peers on loopback)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from services.sim.config import ReplaySettings, SimSettings
from services.sim.mesh import MeshBuilder
from services.sim.node import ReplayNode, SimNode
from services.sim.scene import Scene
from services.sim.textures import Material
from shared import keys
from shared.messages import RgbdFrame, RobotState, VelocityCommand
from shared.runtime import Service
from shared.settings import CommonSettings
from tests.conftest import wait_until


def _room() -> Scene:
    b = MeshBuilder()
    b.box((8, 8, 0.1), (0, 0, -0.05), Material("tiles", (0.7, 0.7, 0.7), (0.3, 0.3, 0.3), 0.3, p1=0.01), semantic=12)
    for c, s in (((4, 0, 1.2), (0.2, 8, 2.4)), ((-4, 0, 1.2), (0.2, 8, 2.4)), ((0, 4, 1.2), (8, 0.2, 2.4)), ((0, -4, 1.2), (8, 0.2, 2.4))):
        b.box(s, c, Material("brick", (0.6, 0.3, 0.2), (0.8, 0.8, 0.8), 0.07), semantic=11)
    a = b.arrays()
    return Scene(a["vertices"], a["triangles"], a["vertex_uv"], a["tri_material"], a["tri_instance"], a["tri_semantic"],
                 b.table.materials, meta={"name": "room"})


def test_sim_robot_publishes_frames_and_obeys_velocity_commands(port):
    ep = f"tcp/127.0.0.1:{port}"
    node = SimNode(SimSettings(width=32, height=24, hfov_deg=79.0, idle_rate_hz=0.0, start_x=0.0, start_y=0.0),
                   CommonSettings(zenoh_listen=[ep]), scene=_room())
    frames: list[RgbdFrame] = []
    states: list[RobotState] = []
    node.open()
    try:
        with Service("tester", CommonSettings(zenoh_connect=[ep])) as cli:
            cli.subscribe(keys.key("robot.rgbd", robot_id="robot0"), RgbdFrame, frames.append, queue_size=64)
            cli.subscribe(keys.key("robot.state", robot_id="robot0"), RobotState, states.append, queue_size=64)
            pub = cli.publisher(keys.key("robot.cmd_vel", robot_id="robot0"), VelocityCommand)
            def link_up() -> bool:  # zero commands (the robot does not move) until frames come back
                pub.put(VelocityCommand(stamp_ns=time.time_ns()))
                time.sleep(0.1)
                return len(frames) > 0

            assert wait_until(link_up)
            time.sleep(0.5)  # the zero commands still in flight land
            x0 = frames[-1].world_from_camera.position[0]
            assert x0 == pytest.approx(0.0, abs=0.05)
            pub.put(VelocityCommand(stamp_ns=time.time_ns(), linear_mps=0.3, angular_radps=0.0, duration_s=1.0))
            moved = lambda: [f for f in frames if abs(f.world_from_camera.position[0] - x0) > 1e-3]  # noqa: E731
            assert wait_until(lambda: len(moved()) > 0)
            f = moved()[0]
            assert f.rgb.shape == (24, 32, 3) and f.intrinsics.width == 32 and f.robot_id == "robot0"
            assert f.world_from_camera.position[0] == pytest.approx(x0 + 0.3, abs=1e-6)
            assert f.world_from_camera.position[2] == pytest.approx(1.31)
            assert abs(f.stamp_ns - time.time_ns()) < 5e9
            # limits: a 2 m/s command for 1 s moves 0.35 m at most; 10 rad/s turns 60 deg at most
            n1 = len(frames)
            pub.put(VelocityCommand(stamp_ns=time.time_ns(), linear_mps=2.0, angular_radps=10.0, duration_s=1.0))
            assert wait_until(lambda: len(frames) > n1)
            assert node.robot.state.yaw == pytest.approx(np.radians(60))
            assert np.hypot(node.robot.state.x - (x0 + 0.3), node.robot.state.y) <= 0.35 + 1e-9
            # other robots' commands are ignored; STOP is a step
            steps = node.robot.steps
            pub.put(VelocityCommand(stamp_ns=time.time_ns(), stop=True))
            assert wait_until(lambda: node.robot.stopped)
            assert node.robot.steps == steps + 1
            assert wait_until(lambda: len(states) > 0 and states[-1].step == node.robot.steps)
            assert states[-1].world_from_base.position[2] == pytest.approx(0.0)
    finally:
        node.close()


def test_idle_frames_send_the_last_render_again_and_a_command_renders_anew(port):
    ep = f"tcp/127.0.0.1:{port}"
    node = SimNode(SimSettings(width=32, height=24, hfov_deg=79.0, idle_rate_hz=20.0, start_x=0.0, start_y=0.0),
                   CommonSettings(zenoh_listen=[ep]), scene=_room())
    frames: list[RgbdFrame] = []
    node.open()
    try:
        with Service("tester", CommonSettings(zenoh_connect=[ep])) as cli:
            cli.subscribe(keys.key("robot.rgbd", robot_id="robot0"), RgbdFrame, frames.append, queue_size=64)
            assert wait_until(lambda: len(frames) >= 4)
            idle = list(frames)
            assert node.renders == 1  # the frame of the start, sent again while the robot stands
            assert all(np.array_equal(f.rgb, idle[0].rgb) and np.array_equal(f.depth, idle[0].depth) for f in idle)
            assert all(b.stamp_ns > a.stamp_ns and b.seq > a.seq for a, b in zip(idle, idle[1:]))
            pub = cli.publisher(keys.key("robot.cmd_vel", robot_id="robot0"), VelocityCommand)
            pub.put(VelocityCommand(stamp_ns=time.time_ns(), angular_radps=1.0, duration_s=1.0))
            assert wait_until(lambda: node.renders == 2)
            n = len(frames)
            assert wait_until(lambda: len(frames) >= n + 3)
            turned = frames[-1]
            assert node.renders == 2 and not np.array_equal(turned.rgb, idle[0].rgb)
            assert turned.world_from_camera.orientation != idle[0].world_from_camera.orientation
    finally:
        node.close()


def test_replay_publishes_the_recorded_frames_with_their_poses(port, shelf):
    nyu = shelf("nyu-dining-5")
    from shared.datasets import open_dataset

    ep = f"tcp/127.0.0.1:{port}"
    got: list[RgbdFrame] = []
    with Service("listener", CommonSettings(zenoh_listen=[ep])) as cli:
        cli.subscribe(keys.key("robot.rgbd", robot_id="*"), RgbdFrame, got.append, queue_size=64)
        node = ReplayNode(ReplaySettings(path=nyu, format="nyu", rate_hz=20.0, loop=True), CommonSettings(zenoh_connect=[ep]))
        t = threading.Thread(target=node.run, kwargs={"install_signals": False}, daemon=True)
        t.start()
        try:
            assert wait_until(lambda: len(got) >= 7, timeout_s=20)
        finally:
            node.service.request_stop()
            t.join(timeout=10)
    assert not t.is_alive()
    ds = open_dataset(nyu, "nyu")
    for f in got[:7]:
        k = f.seq % len(ds)
        assert np.allclose(f.world_from_camera.matrix(), ds.poses[k], atol=1e-6)
        assert f.rgb.shape == (480, 640, 3) and f.depth.dtype == np.float32
    assert np.allclose(got[0].intrinsics.K_matrix(), ds.K)


def test_sim_reset_puts_the_robot_at_an_episode_start(port):
    from shared.geometry import quat_xyzw_from_yaw, yaw_from_quat_xyzw
    from shared.messages import ErrorCode, Pose
    from shared.runtime import RemoteError

    ep = f"tcp/127.0.0.1:{port}"
    node = SimNode(SimSettings(width=32, height=24, idle_rate_hz=0.0, start_x=0.0, start_y=0.0),
                   CommonSettings(zenoh_listen=[ep]), scene=_room())
    node.open()
    try:
        with Service("tester", CommonSettings(zenoh_connect=[ep])) as cli:
            key = keys.key("sim.reset", robot_id="robot0")
            assert wait_until(lambda: bool(cli.alive("sim")))
            st = cli.query(key, Pose(position=[1.5, -1.0, 0.0], orientation=quat_xyzw_from_yaw(0.5).tolist()),
                           RobotState, timeout=10)
            assert st.world_from_base.position[:2] == pytest.approx([1.5, -1.0])
            assert yaw_from_quat_xyzw(st.world_from_base.orientation) == pytest.approx(0.5)
            assert node.robot.steps == 0 and node.robot.path_length == 0.0
            with pytest.raises(RemoteError) as ei:  # inside a wall
                cli.query(key, Pose(position=[4.0, 0.0, 0.0]), RobotState, timeout=10)
            assert ei.value.reply.code == ErrorCode.bad_request and "not free" in ei.value.reply.reason
    finally:
        node.close()


def test_a_second_simulator_of_one_robot_id_is_refused_with_the_reason(port):
    from shared.robotid import RobotIdTaken

    ep = f"tcp/127.0.0.1:{port}"
    sim = SimSettings(width=32, height=24, idle_rate_hz=0.0, start_x=0.0, start_y=0.0)
    first = SimNode(sim, CommonSettings(zenoh_listen=[ep]), scene=_room()).open()
    try:
        second = SimNode(sim, CommonSettings(zenoh_connect=[ep]), scene=_room())
        with pytest.raises(RobotIdTaken, match="robot0.*already claimed"):
            second.open()
        assert second.service.session is None  # it shut down without publishing
        other = SimNode(sim, CommonSettings(zenoh_connect=[ep], robot_id="robot9"), scene=_room()).open()
        other.close()
    finally:
        first.close()
