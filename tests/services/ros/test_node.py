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
from tests.conftest import wait_until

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
        # a zero Twist stops the robot once the command's 0.3 s are over (a command repeated while the first
        # Twist was in flight gets its own stop, so wait for the last one rather than a fixed time)
        assert wait_until(lambda: got["twists"][-1].linear.x == 0.0 and got["twists"][-1].angular.z == 0.0, 5.0)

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


def test_every_goal_and_plan_on_the_robots_map_comes_out_as_pose_stamped_and_path(ports):
    """The map events (what localization publishes of each answered goal, planning of each path) come
    out on the robot's ``gsm/goal_camera``, ``gsm/target`` and ``gsm/plan`` as CDR in ``map``, stamped
    when answered: a goal from the ROS goal topic once, a REST goal's (an event only) too; another
    map's events and an unreachable path do not."""
    from services.ros.config import RosConfig
    from services.ros.node import RosNode
    from shared.events import announcing_goals
    from shared.messages import GoalLocalized, GoalQuery, PathPlanned, PlannedPath, Pose, TargetEstimate
    from shared.runtime import Service
    from tests.conftest import wait_until

    ep_robot, ep_ros = (f"tcp/127.0.0.1:{p}" for p in ports(2))
    robot = zenoh.open(zenoh_config(CommonSettings(zenoh_listen=[ep_robot])))
    out = {"goal_camera": msgs.POSE_STAMPED, "target": msgs.POSE_STAMPED, "plan": msgs.PATH}
    got: dict[str, list] = {n: [] for n in out}
    subs = [robot.declare_subscriber(layout.rmw_key(6, f"/gsm/{n}", ty, "*"),
                                     lambda s, n=n, ty=ty: got[n].append(msgs.deserialize(s.payload.to_bytes(), ty)))
            for n, ty in out.items()]
    goal_pub = robot.declare_publisher(layout.rmw_key(6, "/gsm/goal_image", msgs.IMAGE))
    # the goal camera looks along world +y (optical z), so the target faces +y: yaw pi/2
    cam = Pose.from_matrix(np.array([[1, 0, 0, 1.0], [0, 0, 1, 2.0], [0, -1, 0, 1.3], [0, 0, 0, 1]]))

    def answer(req: GoalQuery, ctx) -> TargetEstimate:  # a localizer's reply; announcing_goals publishes its event
        return TargetEstimate(request_id=req.request_id, map_id=req.map_id, method="gauscoremap", category="chair",
                              goal_camera=cam, target_position=[1.0, 3.5, 0.4], confidence=0.7)

    ros = RosNode(RosConfig(layout="rmw_zenoh", domain_id=6),
                  CommonSettings(zenoh_listen=[ep_ros], zenoh_connect=[ep_robot], map_id="home", robot_id="bot4"))
    ros.start()
    try:
        with Service("localization", CommonSettings(zenoh_connect=[ep_ros])) as loc, \
                Service("planning", CommonSettings(zenoh_connect=[ep_ros])) as plan:
            events: list[GoalLocalized] = []
            loc.subscribe(keys.key("map.localized", map_id="home"), GoalLocalized, events.append, name="localized")
            loc.queryable(keys.key("map.localize", map_id="*"), GoalQuery, announcing_goals(loc, answer), name="localize")

            def ready(svc, name):  # an answer travels behind its sender's earlier declarations
                h = svc.query(keys.key("service.health", service=name, instance="*"), Empty(), HealthStatus, timeout=5)
                return h.state == "ready" or name != "ros"

            assert wait_until(lambda: loc.alive("ros") and ready(loc, "ros") and ready(plan, "ros")
                              and ready(ros.service, "localization"))
            time.sleep(0.2)
            # a goal photo on the ROS goal topic: localized, its pose published once (through the event)
            rgb = np.random.default_rng(1).integers(0, 255, (24, 32, 3), dtype=np.uint8)
            goal_pub.put(msgs.serialize(encode.image_msg(rgb, T0, "goal_camera")))
            assert wait_until(lambda: got["goal_camera"] and got["target"] and events), got
            time.sleep(0.5)
            assert (len(got["goal_camera"]), len(got["target"])) == (1, 1), got
            assert ros.service.counters.get("goal.localized") == 1 and np.array_equal(events[0].image, rgb)
            c, t = got["goal_camera"][0], got["target"][0]
            assert c.header.frame_id == t.header.frame_id == "map"
            assert msgs.stamp_ns(c.header) == msgs.stamp_ns(t.header) == events[0].stamp_ns
            assert np.allclose(msgs.pose_matrix(c.pose), cam.matrix(), atol=1e-12)
            T = msgs.pose_matrix(t.pose)
            assert np.allclose(T[:3, 3], [1.0, 3.5, 0.4]) and np.allclose(T[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]])

            # a REST goal (or the evaluation's): only its event reaches the adapter
            est = TargetEstimate(request_id="rest1", map_id="home", method="gauscoremap", category="sofa",
                                 goal_camera=Pose(position=[-1.0, 0.5, 1.2]), target_position=[-2.0, 0.5, 0.3],
                                 confidence=0.6)
            pub_loc = {m: loc.publisher(keys.key("map.localized", map_id=m), GoalLocalized) for m in ("home", "other")}
            pub_plan = {m: plan.publisher(keys.key("map.planned", map_id=m), PathPlanned) for m in ("home", "other")}
            time.sleep(0.3)
            for m in ("other", "home"):  # another robot's map first: not ours
                pub_loc[m].put(GoalLocalized(stamp_ns=T0 + 5, map_id=m, request_id="rest1", image=rgb, estimate=est))
            path = PlannedPath(request_id="rest1", map_id="home", reachable=True, waypoints=[[0, 0], [-1.0, 0.0], [-1.5, 0.5]],
                               final_yaw_rad=np.pi)
            pub_plan["other"].put(PathPlanned(stamp_ns=T0 + 6, source="plan", start=[0, 0], goal=[-2, 0.5, 0.3], path=path))
            pub_plan["home"].put(PathPlanned(stamp_ns=T0 + 7, source="plan", start=[0, 0], goal=[9, 9, 0.3],
                                             path=PlannedPath(request_id="u", map_id="home", reachable=False,
                                                              reason="unreachable: walled")))
            pub_plan["home"].put(PathPlanned(stamp_ns=T0 + 8, source="navigate", start=[0, 0], goal=[-2, 0.5, 0.3],
                                             path=path))
            assert wait_until(lambda: len(got["goal_camera"]) >= 2 and got["plan"]), got
            time.sleep(0.5)
            assert [len(got[n]) for n in out] == [2, 2, 1], got
            c, t, p = got["goal_camera"][1], got["target"][1], got["plan"][0]
            assert msgs.stamp_ns(c.header) == msgs.stamp_ns(t.header) == T0 + 5
            assert np.allclose(msgs.pose_matrix(c.pose)[:3, 3], [-1.0, 0.5, 1.2])
            assert np.allclose(msgs.pose_matrix(t.pose)[:3, 3], [-2.0, 0.5, 0.3])
            assert p.header.frame_id == "map" and msgs.stamp_ns(p.header) == T0 + 8
            xy = [[q.pose.position.x, q.pose.position.y] for q in p.poses]
            assert np.allclose(xy, path.waypoints) and all(msgs.stamp_ns(q.header) == T0 + 8 for q in p.poses)
            assert np.allclose(msgs.pose_matrix(p.poses[-1].pose)[:2, :2], [[-1, 0], [0, -1]])  # final yaw pi
    finally:
        for s in subs:
            s.undeclare()
        ros.service.shutdown()
        robot.close()
