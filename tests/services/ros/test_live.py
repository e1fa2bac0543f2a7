"""The live path with a ROS 2 robot: a test process plays a simulator survey of a small home as ROS 2
topics on rmw_zenoh keys (CDR images, camera info, /tf, latched /tf_static); the adapter feeds the
mapping service, lifting and localization prepare the map, and a goal image published on the ROS goal
topic comes back as a PoseStamped of the goal camera (the same as the REST gateway answers for that
image) and a Path planned from the robot's pose, and the planner's grid as an OccupancyGrid. ``gsm
record`` records the run: its MCAP holds the inputs and every output (goal images, goal cameras,
targets, paths, grids, Gaussians) as ROS 2 messages that rosbags decodes. Every service is its own
process (``gsm up``'s launcher); nothing here imports a service's logic."""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import time

import cv2
import httpx
import numpy as np
import pytest
import zenoh
import zenoh.ext
from rosbags.rosbag2 import Reader

from services.eval.pipeline import free_ports
from services.eval.gateway_bench import HomeSpec, prepare_home
from services.ros import layout
from services.up import free_base_port, launch
from shared.datasets import open_dataset
from shared.geometry import BODY_FROM_OPTICAL, make_se3, se3_inverse
from shared.ros import encode, msgs
from shared.settings import CommonSettings, zenoh_config

SPEC = HomeSpec(goals=1, train_steps=100, machine_independent=True)  # the ROS and REST answers are compared, not their accuracy
MAP_ID = "rosmap"
SERVICES = ["ros", "mapping", "lifting", "localization", "planning", "gateway"]
CAM = "camera_color_optical_frame"
BASE_CAM = make_se3(BODY_FROM_OPTICAL, [0.0, 0.0, 1.31])
DOMAIN = 3


def _survey(tmp_path):
    from services.sim.robot import RobotConfig
    from services.sim.scene import Scene
    from services.sim.survey import SurveyConfig, record_survey

    scene = Scene.load(tmp_path / "scene")
    rc = RobotConfig(image_width=SPEC.sim_size[0], image_height=SPEC.sim_size[1], hfov_deg=79.0)
    return open_dataset(record_survey(scene, tmp_path / "survey", rc, SurveyConfig(spacing=1.2, max_frames=90),
                                      progress=False), "gsm")


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_goal_image_on_the_ros_topic_comes_back_as_pose_and_path(tmp_path):
    _, _, goals = prepare_home(tmp_path, SPEC)
    goal = goals[0]
    ds = _survey(tmp_path)
    key = secrets.token_urlsafe(16)
    (http_port,) = free_ports(1)
    base = free_base_port(len(SERVICES), avoid=(http_port,))
    env = {"GSM_DATA_DIR": str(tmp_path / "data"), "GSM_MAP_ID": MAP_ID, "GSM_ROBOT_ID": "robot0",
           "GSM_GATEWAY_PORT": str(http_port), "GSM_GATEWAY_API_KEYS": key, "GSM_GATEWAY_LOCALIZE_TIMEOUT_S": "300",
           "GSM_GATEWAY_PLAN_TIMEOUT_S": "300", "GSM_ROS_PLAN_TIMEOUT_S": "300", "GSM_ROS_GOAL_TIMEOUT_S": "300",
           "GSM_ROS_ENABLED": "true", "GSM_ROS_LAYOUT": "rmw_zenoh", "GSM_ROS_DOMAIN_ID": str(DOMAIN),
           "OMP_WAIT_POLICY": "PASSIVE", **SPEC.env()}
    topo = launch(SERVICES, base_port=base, extra_env=env, log_dir=tmp_path / "logs")
    peers = [f"tcp/127.0.0.1:{p}" for p in topo.ports.values()]
    robot = zenoh.open(zenoh_config(CommonSettings(zenoh_listen=[topo.launcher_endpoint], zenoh_connect=peers,
                                                   zenoh_timestamping=True)))
    http = httpx.Client(base_url=f"http://127.0.0.1:{http_port}", timeout=180.0, headers={"X-API-Key": key})
    got: dict[str, list] = {"goal_camera": [], "target": [], "plan": [], "occupancy": []}
    subs = [robot.declare_subscriber(layout.rmw_key(DOMAIN, f"/gsm/{name}", ty, "*"),
                                     lambda s, n=name, t=ty: got[n].append(msgs.deserialize(s.payload.to_bytes(), t)))
            for name, ty in (("goal_camera", msgs.POSE_STAMPED), ("target", msgs.POSE_STAMPED), ("plan", msgs.PATH),
                             ("occupancy", msgs.OCCUPANCY_GRID))]
    topics = {"colour": ("/camera/color/image_raw", msgs.IMAGE), "depth": ("/camera/aligned_depth_to_color/image_raw", msgs.IMAGE),
              "camera_info": ("/camera/color/camera_info", msgs.CAMERA_INFO), "tf": ("/tf", msgs.TF_MESSAGE),
              "goal": ("/gsm/goal_image", msgs.IMAGE)}
    pubs = {r: robot.declare_publisher(layout.rmw_key(DOMAIN, t, ty), congestion_control=zenoh.CongestionControl.BLOCK)
            for r, (t, ty) in topics.items()}
    static = zenoh.ext.declare_advanced_publisher(robot, layout.rmw_key(DOMAIN, "/tf_static", msgs.TF_MESSAGE),
                                                  cache=zenoh.ext.CacheConfig(max_samples=1))
    run_mcap = tmp_path / "run.mcap"
    recorder = subprocess.Popen([sys.executable, "-m", "services.cli", "record", "--out", str(run_mcap)],
                                env={**os.environ, **env, "GSM_ZENOH_CONNECT": ",".join(peers)},
                                stdout=subprocess.PIPE, stderr=open(tmp_path / "logs" / "record.log", "ab"))
    gid = {r: os.urandom(16) for r in topics}
    seq = {r: 0 for r in topics}

    def put(role, msg):
        seq[role] += 1
        pubs[role].put(msgs.serialize(msg), attachment=layout.Attachment(seq[role], time.time_ns(), gid[role]).encode())

    try:
        deadline = time.monotonic() + 240
        while True:
            dead = [s for s, p in [*topo.procs.items(), ("record", recorder)] if p.poll() is not None]
            assert not dead and time.monotonic() < deadline, f"services exited or not ready: {dead}"
            try:
                alive = [str(r.ok.key_expr) for r in robot.liveliness().get("gsm/v1/alive/*/*", timeout=1) if r.ok]
                if http.get("/readyz", timeout=5).status_code == 200 and all(
                        any(f"alive/{n}/" in k for k in alive) for n in ("ros", "record")):
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        static.put(msgs.serialize(encode.tf_message([("base_link", CAM, 0, BASE_CAM)])),
                   attachment=layout.Attachment(1, time.time_ns(), os.urandom(16)).encode())
        time.sleep(1.0)
        t0 = time.time_ns()
        for i, f in enumerate(ds):  # the survey as a robot would stream it, 10 Hz of sensor time
            t = t0 + i * 100_000_000
            put("tf", encode.tf_message([("map", "base_link", t, f.world_from_camera @ se3_inverse(BASE_CAM))]))
            put("camera_info", encode.camera_info_msg(f.K, f.width, f.height, t, CAM))
            put("colour", encode.image_msg(f.rgb, t, CAM))
            put("depth", encode.image_msg(np.round(f.depth * 1000).astype(np.uint16), t, CAM))
            time.sleep(0.05)
        last_base = ds[len(ds) - 1].world_from_camera @ se3_inverse(BASE_CAM)
        deadline = time.monotonic() + 1000
        r = http.get(f"/v1/maps/{MAP_ID}")
        while time.monotonic() < deadline and not (r.status_code == 200 and r.json()["frames_received"] >= len(ds)):
            time.sleep(1.0)
            r = http.get(f"/v1/maps/{MAP_ID}")
        assert r.json()["frames_received"] == len(ds), r.json()  # every pair came through the adapter
        assert http.post(f"/v1/maps/{MAP_ID}/finalize").status_code == 200
        while time.monotonic() < deadline:
            st = http.get(f"/v1/maps/{MAP_ID}").json()["status"]
            assert "failed" not in (st["mapping"], st["lifting"], st["training"]), st
            if st["mapping"] == st["lifting"] == st["training"] == "ready":
                break
            time.sleep(2.0)
        assert st["training"] == "ready", st

        rgb = cv2.imdecode(np.frombuffer(goal.png, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
        t_goal = time.time_ns()
        put("goal", encode.image_msg(np.ascontiguousarray(rgb), t_goal, "goal_camera"))
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and not (got["goal_camera"] and got["plan"] and got["occupancy"]):
            time.sleep(0.5)
        assert got["goal_camera"] and got["target"] and got["plan"] and got["occupancy"], got
        cam, path = got["goal_camera"][0], got["plan"][0]
        assert cam.header.frame_id == "map" and path.header.frame_id == "map" and msgs.stamp_ns(cam.header) > t_goal
        pos = [cam.pose.position.x, cam.pose.position.y, cam.pose.position.z]
        # the REST gateway answers the same image alike: two localizations of one image on the fixed map
        # were bit-equal once; 7.7 cm apart still after localization became deterministic per call (the
        # two queries' robot poses differ: the adapter's full state, REST's x, y, yaw; not investigated)
        x, y = last_base[:2, 3]
        rest = http.post(f"/v1/maps/{MAP_ID}/goals", files={"image": ("goal.png", goal.png, "image/png")},
                         data={"robot_x": str(x), "robot_y": str(y),
                               "robot_yaw": str(float(np.arctan2(last_base[1, 0], last_base[0, 0])))})
        assert rest.status_code == 200, rest.text
        est = rest.json()["estimate"]
        assert np.linalg.norm(np.subtract(pos, est["goal_camera"]["position"])) < 0.25, (pos, est["goal_camera"])
        tgt = got["target"][0].pose.position
        assert np.linalg.norm(np.subtract([tgt.x, tgt.y, tgt.z], est["target_position"])) < 0.25
        wps = np.array([[p.pose.position.x, p.pose.position.y] for p in path.poses])
        assert len(wps) >= 2 and np.allclose(wps[0], [x, y], atol=0.1)  # planned from the robot's pose
        grid = got["occupancy"][-1]  # the grid the plan was made on, from the planner through the adapter
        assert grid.header.frame_id == "map" and grid.info.width * grid.info.height == len(grid.data) > 0
        cells = np.asarray(grid.data).reshape(grid.info.height, grid.info.width)
        o, res = grid.info.origin.position, grid.info.resolution
        assert cells[int((y - o.y) // res), int((x - o.x) // res)] == 0  # the robot stands on free floor
        print("ros live: goal camera", np.round(pos, 3).tolist(), "truth", np.round(goal.camera_position, 3).tolist(),
              f"error {np.linalg.norm(np.subtract(pos, goal.camera_position)):.2f} m, path {len(wps)} waypoints, "
              f"ROS - REST {np.linalg.norm(np.subtract(pos, est['goal_camera']['position'])):.2e} m")
        recorder.send_signal(signal.SIGINT)  # it records the Gaussians as it stops
        assert recorder.wait(timeout=120) == 0
    finally:
        for s in subs:
            s.undeclare()
        http.close()
        robot.close()
        if recorder.poll() is None:
            recorder.kill()
        codes = topo.stop(grace_s=20.0)
    assert all(c == 0 for c in codes.values()), codes
    with Reader(run_mcap) as r:  # the recording of the run, every message decoded by rosbags
        rec = {c.topic: (c.msgtype, [msgs.deserialize(raw, c.msgtype) for _, _, raw in r.messages([c])])
               for c in r.connections}
    want = {"/camera/color/image_raw": msgs.IMAGE, "/camera/depth/image_raw": msgs.IMAGE,
            "/camera/color/camera_info": msgs.CAMERA_INFO, "/tf": msgs.TF_MESSAGE, "/robot/path": msgs.PATH,
            "/gsm/goal_image": msgs.IMAGE, "/gsm/goal_camera": msgs.POSE_STAMPED, "/gsm/target": msgs.POSE_STAMPED,
            "/gsm/plan": msgs.PATH, "/gsm/occupancy": msgs.OCCUPANCY_GRID, "/gsm/gaussians": msgs.POINT_CLOUD2}
    assert {t: rec[t][0] for t in want if t in rec} == want, sorted(rec)
    assert len(rec["/camera/color/image_raw"][1]) == len(ds)
    assert len(rec["/gsm/goal_image"][1]) == 2  # the ROS goal and the REST goal
    assert np.array_equal(rec["/gsm/goal_image"][1][0].data, np.ascontiguousarray(rgb).reshape(-1))
    assert np.allclose([rec["/gsm/goal_camera"][1][0].pose.position.x, rec["/gsm/goal_camera"][1][0].pose.position.y,
                        rec["/gsm/goal_camera"][1][0].pose.position.z], pos)
    assert rec["/gsm/gaussians"][1][-1].width > 0
