"""The ROS 2 adapter as its own process on a real Zenoh link: this test is the robot, publishing CDR
(``rosbags``' serializer) on rmw_zenoh keys (with attachments, ``/tf_static`` from an advanced
publisher's cache before the adapter starts) or zenoh-bridge-ros2dds keys; the adapter yields our
frames with the interpolated TF poses, counts the bad inputs, and turns our velocity commands into
Twist on the robot's ``cmd_vel``."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
import zenoh
import zenoh.ext

from services.ros import layout
from shared import codec, keys
from shared.geometry import BODY_FROM_OPTICAL, make_se3
from shared.messages import Empty, HealthStatus, RgbdFrame, RobotState, VelocityCommand
from shared.ros import encode, msgs
from shared.runtime import encoding_of, query
from shared.settings import CommonSettings, zenoh_config

CAM = "camera_color_optical_frame"
W, H = 64, 48
K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
T0 = 1_700_000_000_000_000_000
PERIOD = 100_000_000  # 10 Hz frames


def base_pose(t_ns: int) -> np.ndarray:
    """odom -> base_link: driving along x at 0.5 m/s, turning at 0.2 rad/s (interpolation is exact
    at midpoints for this motion: linear position, constant-rate yaw)."""
    s = (t_ns - T0) / 1e9
    yaw = 0.2 * s
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    return make_se3(R, [0.5 * s, 0.1 * s, 0.0])


MAP_ODOM = make_se3(np.eye(3), [1.0, -2.0, 0.0])
BASE_LINK_CAM = make_se3(np.eye(3), [0.2, 0.0, 0.6])
LINK_OPTICAL = make_se3(BODY_FROM_OPTICAL, [0, 0, 0])


def expected_camera(t_ns: int) -> np.ndarray:
    return MAP_ODOM @ base_pose(t_ns) @ BASE_LINK_CAM @ LINK_OPTICAL


def images(i: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(i)
    return rng.integers(0, 255, (H, W, 3), dtype=np.uint8), rng.integers(300, 4000, (H, W), dtype=np.uint16)


class Robot:
    """The robot side of the link: a Zenoh session publishing ROS 2 topics on one layout."""

    TOPICS = {"colour": ("/camera/color/image_raw", msgs.IMAGE), "depth": ("/camera/aligned_depth_to_color/image_raw", msgs.IMAGE),
              "camera_info": ("/camera/color/camera_info", msgs.CAMERA_INFO), "tf": ("/tf", msgs.TF_MESSAGE),
              "tf_static": ("/tf_static", msgs.TF_MESSAGE)}

    def __init__(self, listen: str, kind: str, domain: int = 7, bridge_ns: str = "bot1"):
        conf = zenoh_config(CommonSettings(zenoh_listen=[listen], zenoh_timestamping=True))
        self.s = zenoh.open(conf)
        self.kind, self.domain, self.bridge_ns = kind, domain, bridge_ns
        self.gid = {r: os.urandom(16) for r in self.TOPICS}  # one GID and sequence per publisher
        self.seq = {r: 0 for r in self.TOPICS}
        self.pubs = {}
        for role, (topic, ty) in self.TOPICS.items():
            if kind == "rmw_zenoh":
                k = layout.rmw_key(domain, topic, ty)
                self.pubs[role] = (zenoh.ext.declare_advanced_publisher(self.s, k, cache=zenoh.ext.CacheConfig(max_samples=1))
                                   if role == "tf_static" else self.s.declare_publisher(k))
            else:
                self.pubs[role] = self.s.declare_publisher(layout.bridge_key(bridge_ns, topic))
        if kind == "bridge":  # the bridge serves the latched topic's last sample to a query
            self._static = None
            self.q = self.s.declare_queryable(layout.bridge_key(bridge_ns, "/tf_static"), self._on_query)

    def _on_query(self, q):
        if self._static is not None:
            q.reply(q.key_expr, self._static)

    def put(self, role: str, msg) -> None:
        raw = msgs.serialize(msg)
        if self.kind == "rmw_zenoh":
            self.seq[role] += 1
            self.pubs[role].put(raw, attachment=layout.Attachment(self.seq[role], time.time_ns(), self.gid[role]).encode())
        else:
            if role == "tf_static":
                self._static = raw
            self.pubs[role].put(raw)

    def statics(self) -> None:
        self.put("tf_static", encode.tf_message([("base_link", "camera_link", T0, BASE_LINK_CAM),
                                                 ("camera_link", CAM, T0, LINK_OPTICAL)]))

    def frame(self, i: int) -> int:
        """Frame i: images first, TF around the stamp after (the pair waits for its transform)."""
        t = T0 + (i + 1) * PERIOD
        rgb, dep = images(i)
        self.put("camera_info", encode.camera_info_msg(K, W, H, t, CAM))
        self.put("colour", encode.image_msg(np.ascontiguousarray(rgb[:, :, ::-1]), t, CAM, encoding="bgr8"))
        self.put("depth", encode.image_msg(dep, t, CAM))
        for tt in (t - PERIOD // 2, t + PERIOD // 2):
            self.put("tf", encode.tf_message([("map", "odom", tt, MAP_ODOM), ("odom", "base_link", tt, base_pose(tt))]))
        return t

    def close(self) -> None:
        self.s.close()


@pytest.mark.parametrize("kind", ["rmw_zenoh", "bridge"])
def test_adapter_turns_ros_topics_into_frames_and_commands_into_twist(kind, ports, spawn):
    robot_port, _ = ports(2)
    ep = f"tcp/127.0.0.1:{robot_port}"
    robot = Robot(ep, kind)
    robot.statics()  # latched before the adapter exists: it must fetch it
    got: dict[str, list] = {"frames": [], "states": [], "twists": []}
    sub_f = robot.s.declare_subscriber(keys.key("robot.rgbd", robot_id="bot1"),
                                       lambda s: got["frames"].append(codec.decode(s.payload.to_bytes(), RgbdFrame)))
    sub_s = robot.s.declare_subscriber(keys.key("robot.state", robot_id="bot1"),
                                       lambda s: got["states"].append(codec.decode(s.payload.to_bytes(), RobotState)))
    twist_key = (layout.rmw_key(7, "/cmd_vel", msgs.TWIST, "*") if kind == "rmw_zenoh"
                 else layout.bridge_key("bot1", "/cmd_vel"))
    sub_t = robot.s.declare_subscriber(twist_key, lambda s: got["twists"].append(
        msgs.deserialize(s.payload.to_bytes(), msgs.TWIST)))
    env = {"GSM_ZENOH_CONNECT": ep, "GSM_ROBOT_ID": "bot1", "GSM_ROS_LAYOUT": kind, "GSM_ROS_DOMAIN_ID": "7",
           "GSM_ROS_BRIDGE_NAMESPACE": "bot1", "GSM_ROS_STALE_AFTER_S": "1", "GSM_LOG_FORMAT": "text"}
    proc = spawn("-m", "services.cli", "node", "ros", env=env)
    try:
        health_key = keys.key("service.health", service="ros", instance="*")
        deadline = time.monotonic() + 60
        h = None
        while time.monotonic() < deadline:
            assert proc.poll() is None, "the adapter exited"
            try:
                h = query(robot.s, health_key, Empty(), HealthStatus, timeout=1.0)
                if CAM in h.detail["ros"]["frames_known"] and any("no colour" in m for m in h.detail["ros"]["missing"]):
                    break
            except Exception:  # noqa: BLE001 - not up yet
                pass
            time.sleep(0.2)
        assert h is not None and CAM in h.detail["ros"]["frames_known"], h and h.detail
        if kind == "rmw_zenoh":  # the adapter's liveliness tokens (what `ros2 topic list` sees)
            toks = [str(r.ok.key_expr) for r in robot.s.liveliness().get("@ros2_lv/7/**", timeout=2.0) if r.ok]
            assert any("/MP/" in t and "%cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_" in t for t in toks), toks
            assert any("/MS/" in t and "%tf_static/" in t and t.endswith(layout.QOS_TRANSIENT_LOCAL) for t in toks)
        # health names the silent inputs
        assert any(m.startswith("no colour on /camera/color/image_raw for") for m in h.detail["ros"]["missing"]), h.detail["ros"]["missing"]
        stamps = [robot.frame(i) for i in range(5)]
        # bad input: a colour encoding we do not read, then a garbage payload; neither stops the stream
        bad = encode.image_msg(np.zeros((H, W, 3), np.uint8), stamps[-1] + PERIOD, CAM, encoding="yuv422")
        robot.put("colour", bad)
        robot.pubs["depth"].put(b"\x00\x01\x00\x00garbage")
        stamps.append(robot.frame(5))
        robot.put("tf", encode.tf_message([("odom", "base_link", stamps[-1] + PERIOD, base_pose(stamps[-1] + PERIOD))]))
        deadline = time.monotonic() + 30
        while len(got["frames"]) < 5 and time.monotonic() < deadline:
            time.sleep(0.1)
        frames = got["frames"]
        assert [f.stamp_ns for f in frames] == stamps[:5], [f.stamp_ns for f in frames]
        for i, f in enumerate(frames):
            rgb, dep = images(i)
            assert np.array_equal(f.rgb, rgb)
            assert np.allclose(f.depth_m(), dep * 0.001, atol=1e-7)
            assert np.allclose(f.world_from_camera.matrix(), expected_camera(f.stamp_ns), atol=1e-6)
            assert f.intrinsics.K_matrix().tolist() == K.tolist() and f.robot_id == "bot1" and f.frame_id == CAM
        st = {s.stamp_ns: s for s in got["states"]}
        s0 = st[stamps[0]]
        assert np.allclose(s0.world_from_base.matrix(), MAP_ODOM @ base_pose(stamps[0]), atol=1e-6)
        assert abs(s0.camera_pitch_rad) < 1e-9

        # our velocity command comes out as a Twist on the robot's cmd_vel
        pub = robot.s.declare_publisher(keys.key("robot.cmd_vel", robot_id="bot1"), encoding=encoding_of(VelocityCommand))
        deadline = time.monotonic() + 10
        while not got["twists"] and time.monotonic() < deadline:
            pub.put(codec.encode(VelocityCommand(stamp_ns=time.time_ns(), robot_id="bot1", linear_mps=0.25,
                                                 angular_radps=-0.5, duration_s=0.3)))
            time.sleep(0.5)
        assert got["twists"], "no Twist on cmd_vel"
        tw = got["twists"][0]
        assert (tw.linear.x, tw.angular.z) == (0.25, -0.5)
        time.sleep(0.6)
        assert got["twists"][-1].linear.x == 0.0 and got["twists"][-1].angular.z == 0.0  # stopped after 0.3 s

        h = query(robot.s, health_key, Empty(), HealthStatus, timeout=5.0)
        rej = h.detail["ros"]["rejected"]
        assert rej.get("frame.unsupported_encoding", 0) + rej.get("pairing.colour_unpaired", 0) >= 1, rej
        assert rej.get("depth.malformed_cdr") == 1, rej
        if kind == "rmw_zenoh":
            assert h.counters.get("in.depth.no_attachment") == 1  # the garbage sample had none
            assert not any(k.endswith(".lost") for k in h.counters), h.counters
    finally:
        for x in (sub_f, sub_s, sub_t):
            x.undeclare()
        proc.terminate()
        proc.wait(timeout=20)
        robot.close()


def test_a_second_adapter_of_one_robot_id_is_refused_with_the_reason(port):
    from services.ros.config import RosConfig
    from services.ros.node import RosNode
    from shared.robotid import RobotIdTaken

    ep = f"tcp/127.0.0.1:{port}"
    first = RosNode(RosConfig(), CommonSettings(zenoh_listen=[ep]))
    first.start()
    try:
        second = RosNode(RosConfig(), CommonSettings(zenoh_connect=[ep]))
        with pytest.raises(RobotIdTaken, match="robot0.*already claimed"):
            second.start()
        assert second.service.session is None  # it shut down without publishing
        other = RosNode(RosConfig(), CommonSettings(zenoh_connect=[ep], robot_id="robot9"))
        other.start()
        other.service.shutdown()
    finally:
        first.service.shutdown()
