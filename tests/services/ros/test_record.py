"""``gsm record`` as its own process records what crosses the bus as ROS 2 messages in one MCAP file
that rosbags reads back (and so Foxglove and Rerun); the recorder writes every output type; the
recording draws as a picture."""

from __future__ import annotations

import subprocess
import time

import numpy as np
from rosbags.rosbag2 import Reader

from services.ros.record import McapRecorder, draw
from shared import codec, keys
from shared.messages import (CameraIntrinsics, GoalLocalized, OccupancyGrid, PathPlanned, PlannedPath, Pose, RgbdFrame,
                             RobotState, TargetEstimate, VelocityCommand)
from shared.ros import decode, msgs
from shared.runtime import encoding_of
from shared.settings import CommonSettings, zenoh_config


def frame(i: int) -> RgbdFrame:
    rng = np.random.default_rng(i)
    return RgbdFrame(stamp_ns=10**9 * (i + 1), seq=i, robot_id="rec0", rgb=rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
                     depth=rng.uniform(0.5, 3, (24, 32)).astype(np.float32),
                     world_from_camera=Pose(position=[0.1 * i, 0, 1.2]),
                     intrinsics=CameraIntrinsics(width=32, height=24, K=[[30, 0, 16], [0, 30, 12], [0, 0, 1]]))


def read(path):
    out: dict[str, list] = {}
    with Reader(path) as r:
        for c, t, raw in r.messages():
            out.setdefault(c.topic, []).append((c.msgtype, t, msgs.deserialize(raw, c.msgtype)))
    return out


def test_gsm_record_process_records_the_bus(tmp_path, port, spawn):
    import zenoh

    ep = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "run.mcap"
    p = spawn("-m", "services.cli", "record", "--out", str(out), "--for", "6",
              env={"GSM_ZENOH_CONNECT": ep, "GSM_ROBOT_ID": "rec0", "GSM_MAP_ID": "recmap", "GSM_LOG_FORMAT": "text"},
              stdout=subprocess.PIPE)
    with zenoh.open(zenoh_config(CommonSettings(zenoh_listen=[ep]))) as s:
        deadline = time.monotonic() + 30
        while not list(s.liveliness().get(keys.key("service.alive", service="record", instance="*"), timeout=1)):
            assert time.monotonic() < deadline
        time.sleep(0.5)
        pf = s.declare_publisher(keys.key("robot.rgbd", robot_id="rec0"), encoding=encoding_of(RgbdFrame))
        ps = s.declare_publisher(keys.key("robot.state", robot_id="rec0"), encoding=encoding_of(RobotState))
        pc = s.declare_publisher(keys.key("robot.cmd_vel", robot_id="rec0"), encoding=encoding_of(VelocityCommand))
        for i in range(3):
            pf.put(codec.encode(frame(i)))
            ps.put(codec.encode(RobotState(stamp_ns=10**9 * (i + 1), robot_id="rec0", world_from_base=Pose(position=[0.1 * i, 0, 0]))))
            pc.put(codec.encode(VelocityCommand(stamp_ns=10**9 * (i + 1), robot_id="rec0", linear_mps=0.2)))
        # what localization and planning publish of their answers (their own tests show they do)
        est = TargetEstimate(request_id="g", map_id="recmap", method="gauscoremap", category="chair",
                             goal_camera=Pose(position=[1, 1, 1.2]), target_position=[2.0, 1.0, 0.5], confidence=0.8)
        path = PlannedPath(request_id="g", map_id="recmap", reachable=True, waypoints=[[0, 0], [1.5, 1.0]])
        for ev in (GoalLocalized(stamp_ns=4 * 10**9, map_id="recmap", request_id="g", image=frame(3).rgb, estimate=est),
                   PathPlanned(stamp_ns=4 * 10**9, source="plan", start=[0, 0], goal=[2, 1, 0.5], path=path),
                   OccupancyGrid(stamp_ns=4 * 10**9, map_id="recmap", resolution_m=0.1, origin_xy=[0, 0],
                                 cells=np.zeros((3, 4), np.int8))):
            k = {"GoalLocalized": "map.localized", "PathPlanned": "map.planned", "OccupancyGrid": "map.occupancy"}
            s.put(keys.key(k[ev.msg_type], map_id="recmap"), codec.encode(ev), encoding=encoding_of(type(ev)))
        assert p.wait(timeout=60) == 0
    assert "recorded" in p.stdout.read().decode()
    got = read(out)
    assert len(got["/camera/color/image_raw"]) == 3 and len(got["/cmd_vel"]) == 3
    ty, t, img = got["/camera/color/image_raw"][1]
    assert ty == msgs.IMAGE and t == 2 * 10**9 and np.array_equal(decode.decode_colour(img), frame(1).rgb)
    d, _ = decode.decode_depth(got["/camera/depth/image_raw"][1][2])
    assert np.array_equal(d, frame(1).depth)
    assert got["/camera/color/camera_info"][0][2].k.reshape(3, 3)[0, 0] == 30
    tfs = [(m.transforms[0].header.frame_id, m.transforms[0].child_frame_id) for _, _, m in got["/tf"]]
    assert ("map", "camera_optical") in tfs and ("map", "base_link") in tfs
    assert got["/robot/path"][-1][2].header.frame_id == "map" and len(got["/robot/path"][-1][2].poses) == 3
    for topic in ("/gsm/goal_image", "/gsm/goal_camera", "/gsm/target", "/gsm/plan", "/gsm/occupancy"):
        assert [t for _, t, _ in got[topic]] == [4 * 10**9], topic


def test_recorder_writes_every_output_and_draws(tmp_path):
    rec = McapRecorder(tmp_path / "run.mcap")
    rec.frame(frame(0))
    rec.state(RobotState(stamp_ns=10**9, world_from_base=Pose(position=[0, 0, 0])))
    cam = Pose.from_matrix(np.array([[0, 0, 1, 1], [-1, 0, 0, 1], [0, -1, 0, 1.3], [0, 0, 0, 1.0]]))
    est = TargetEstimate(request_id="r", map_id="m", method="gauscoremap", category="chair", goal_camera=cam,
                         target_position=[2.0, 1.0, 0.5], confidence=0.8)
    rec.goal(GoalLocalized(stamp_ns=2 * 10**9, map_id="m", request_id="r", image=frame(1).rgb, estimate=est))
    path = PlannedPath(request_id="r", map_id="m", reachable=True, waypoints=[[0, 0], [1.5, 1.0]])
    rec.plan(PathPlanned(stamp_ns=2 * 10**9, source="plan", start=[0, 0], goal=[2.0, 1.0, 0.5], path=path))
    rec.plan(PathPlanned(stamp_ns=2 * 10**9, source="plan", start=[0, 0], goal=[9.0, 1.0, 0.5],
                         path=PlannedPath(request_id="u", map_id="m", reachable=False, reason="unreachable: walled")))
    cells = np.full((40, 60), -1, np.int8)
    cells[5:35, 5:55], cells[20, 30:40] = 0, 100
    rec.occupancy(OccupancyGrid(stamp_ns=2 * 10**9, map_id="m", resolution_m=0.05, origin_xy=[-0.5, -0.5], floor_z=0.0,
                                cells=cells))
    rng = np.random.default_rng(0)
    rec.gaussians(rng.normal(size=(500, 3)).astype(np.float32), rng.normal(size=(500, 3)).astype(np.float32))
    path = rec.close()
    got = read(path)
    types = {k: v[0][0] for k, v in got.items()}
    assert types == {"/tf": msgs.TF_MESSAGE, "/camera/color/camera_info": msgs.CAMERA_INFO,
                     "/camera/color/image_raw": msgs.IMAGE, "/camera/depth/image_raw": msgs.IMAGE,
                     "/gsm/goal_image": msgs.IMAGE, "/gsm/goal_camera": msgs.POSE_STAMPED, "/gsm/target": msgs.POSE_STAMPED,
                     "/gsm/plan": msgs.PATH, "/gsm/occupancy": msgs.OCCUPANCY_GRID, "/gsm/gaussians": msgs.POINT_CLOUD2,
                     "/robot/path": msgs.PATH}
    assert got["/gsm/gaussians"][0][2].width == 500 and len(got["/gsm/plan"]) == 1  # the unreachable one is no path
    assert np.array_equal(decode.decode_colour(got["/gsm/goal_image"][0][2]), frame(1).rgb)
    assert np.allclose(msgs.pose_matrix(got["/gsm/goal_camera"][0][2].pose), cam.matrix())
    g = got["/gsm/occupancy"][0][2]
    assert (g.info.width, g.info.height) == (60, 40) and np.array_equal(np.asarray(g.data), cells.reshape(-1))
    pic = draw(path, tmp_path / "run.png")
    assert pic.stat().st_size > 10_000


def test_the_record_role_lets_through_what_the_recorder_reads():
    from services.ros.node import RECORDED
    from shared import acl

    role = acl.ROLES["record"]
    assert sorted(role.subscribe) == sorted(name for name, _, _ in RECORDED) and role.query == ("map.gaussians",)
    assert not (role.publish or role.serve or role.token)  # a recorder sends nothing
