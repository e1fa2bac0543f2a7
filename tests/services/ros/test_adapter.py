"""The adapter's logic without the bus: frames from CDR, every kind of bad input counted with its
reason (never raised), health naming what is missing, odometry as the pose source."""

from __future__ import annotations

import numpy as np
import pytest

from services.ros.adapter import RosAdapter, goal_msgs, path_of, twist_of
from services.ros.config import RosConfig
from shared.geometry import make_se3
from shared.messages import PlannedPath, Pose, TargetEstimate, VelocityCommand
from shared.ros import encode, msgs
from shared.ros.msgs import RosDecodeError

CAM = "cam_optical"
W, H = 32, 24
K = np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])


def cdr(m):
    return msgs.serialize(m)


def feed_frame(ad, t, rgb=None, depth=None, info=True, tf=True, colour_enc=None):
    out = []
    rgb = np.full((H, W, 3), 100, np.uint8) if rgb is None else rgb
    depth = np.full((H, W), 1500, np.uint16) if depth is None else depth
    if info:
        out += ad.on_sample("camera_info", cdr(encode.camera_info_msg(K, W, H, t, CAM)))
    out += ad.on_sample("colour", cdr(encode.image_msg(rgb, t, CAM, encoding=colour_enc)))
    out += ad.on_sample("depth", cdr(encode.image_msg(depth, t, CAM)))
    if tf:
        out += ad.on_sample("tf", cdr(encode.tf_message([("map", "base_link", t, make_se3(np.eye(3), [t * 1e-9, 0, 0]))])))
    return out


def adapter(**kw):
    ad = RosAdapter(RosConfig(**kw), "r1")
    ad.on_sample("tf_static", cdr(encode.tf_message([("base_link", CAM, 0, make_se3(np.eye(3), [0, 0, 1]))])))
    return ad


def test_frames_and_states():
    ad = adapter()
    out = feed_frame(ad, 10**9)
    assert len(out) == 1
    f, s = out[0].frame, out[0].state
    assert f.stamp_ns == 10**9 and f.depth.dtype == np.uint16 and np.allclose(f.depth_m(), 1.5)
    assert np.allclose(f.world_from_camera.matrix()[:3, 3], [1.0, 0, 1.0]) and f.intrinsics.depth_scale == 0.001
    assert np.allclose(s.world_from_base.matrix()[:3, 3], [1.0, 0, 0])


def test_bad_inputs_are_counted_not_raised():
    ad = adapter(tf_wait_s=0.2)
    t = 10**9
    assert feed_frame(ad, t, colour_enc="yuv422") == []  # wrong encoding
    t += 10**8
    assert feed_frame(ad, t, depth=np.zeros((H // 2, W), np.uint16)) == []  # depth of another size
    t += 10**8
    d = np.full((H, W), 1.5, np.float32)
    d[0, 0] = np.nan
    out = feed_frame(ad, t, depth=d)  # NaN depth becomes invalid (0), counted
    assert len(out) == 1 and out[0].frame.depth[0, 0] == 0 and out[0].frame.depth.dtype == np.float32
    assert feed_frame(ad, t - 5 * 10**7) == []  # out of order (older than the last colour / depth)
    assert ad.on_sample("colour", b"\x00\x01\x00\x00\x07") == []  # garbage CDR
    ad.on_sample("camera_info", cdr(encode.camera_info_msg(np.zeros((3, 3)), W, H, t, CAM)))  # uncalibrated
    bad_tf = encode.tf_message([("map", "base_link", t, np.eye(4))])
    bad_tf.transforms[0].transform.rotation.w = float("nan")
    ad.on_sample("tf", cdr(bad_tf))  # NaN TF
    # TF stops: the next pairs wait for it, then are dropped as stale once images run ahead
    assert feed_frame(ad, t + 10**8, tf=False) == [] and feed_frame(ad, t + 5 * 10**8, tf=False) == []
    rej = ad.stats()["rejected"]
    for reason in ("frame.unsupported_encoding", "frame.size_mismatch", "depth.invalid_pixels_zeroed",
                   "pairing.colour_out_of_order", "pairing.depth_out_of_order", "colour.malformed_cdr",
                   "camera_info.bad_camera_info", "tf.bad_transform", "pose.tf_future"):
        assert rej.get(reason, 0) >= 1, (reason, rej)


def test_health_names_missing_inputs():
    ad = adapter(stale_after_s=5.0)
    now = ad._t0 + 6.0
    miss = ad.missing(now)
    assert "no camera_info on /camera/color/camera_info for 6 s" in miss
    assert not any("tf_static" in m for m in miss)  # latched and heard once: enough
    ad.on_sample("camera_info", cdr(encode.camera_info_msg(K, W, H, 1, CAM)), now=now)
    assert not any("camera_info" in m for m in ad.missing(now + 1.0))
    assert "no camera_info on /camera/color/camera_info for 5 s" in ad.missing(now + 5.0)
    ns = RosAdapter(RosConfig(namespace="/bot2"), "r1")
    assert ns.topic("colour") == "/bot2/camera/color/image_raw" and ns.topic("tf") == "/tf"


def test_odometry_as_pose_source():
    ad = RosAdapter(RosConfig(pose_source="odometry", world_frames=["map", "odom"]), "r1")
    assert "odom" in ad.types
    ad.on_sample("tf_static", cdr(encode.tf_message([("base_link", CAM, 0, np.eye(4))])))
    t = 2 * 10**9
    for tt in (t - 10**7, t + 10**7):
        ad.on_sample("odom", cdr(encode.odometry_msg(make_se3(np.eye(3), [tt * 1e-9, 2.0, 0]), tt)))
    out = feed_frame(ad, t, tf=False)
    assert len(out) == 1 and np.allclose(out[0].frame.world_from_camera.matrix()[:3, 3], [2.0, 2.0, 0.0])


def test_goal_and_outputs():
    ad = adapter()
    q = ad.goal_query(cdr(encode.image_msg(np.full((40, 50, 3), 7, np.uint8), 1, "g")), msgs.IMAGE, "m", None)
    assert q.image.shape == (40, 50, 3) and q.map_id == "m" and q.robot_pose is None
    with pytest.raises(RosDecodeError) as e:
        ad.goal_query(cdr(encode.image_msg(np.zeros((4, 4, 3), np.uint8), 1, "g")), msgs.IMAGE, "m", None)
    assert e.value.reason == "bad_goal_image"
    tw = twist_of(VelocityCommand(stamp_ns=1, linear_mps=0.2, angular_radps=0.4))
    assert (tw.linear.x, tw.angular.z) == (0.2, 0.4)
    assert twist_of(VelocityCommand(stamp_ns=1, linear_mps=0.2, stop=True)).linear.x == 0.0
    cam = make_se3(np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]]).T.T, [1, 2, 1.3])  # optical axis along world x
    est = TargetEstimate(request_id="r", map_id="m", method="x", category="chair", goal_camera=Pose.from_matrix(cam),
                         target_position=[3.0, 2.0, 0.5], confidence=0.5)
    c, t = goal_msgs(est, 5)
    assert msgs.stamp_ns(c.header) == 5 and c.header.frame_id == "map" and np.allclose(msgs.pose_matrix(c.pose), cam)
    assert np.allclose(msgs.pose_matrix(t.pose)[:3, 3], [3.0, 2.0, 0.5]) and np.isclose(t.pose.orientation.w, 1.0)
    p = path_of(PlannedPath(request_id="r", map_id="m", reachable=True, waypoints=[[0, 0], [1, 0]], final_yaw_rad=1.0), 5)
    assert len(p.poses) == 2 and p.poses[1].pose.position.x == 1.0
