"""Every ROS 2 message type we read or write round-trips through rosbags' CDR serializer and our
decoders; bad images are refused with a reason."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from shared.geometry import make_se3, quat_xyzw_to_rotmat
from shared.ros import decode, encode, msgs
from shared.ros.msgs import RosDecodeError

RNG = np.random.default_rng(0)
RGB = RNG.integers(0, 255, (6, 7, 3), dtype=np.uint8)
T = make_se3(quat_xyzw_to_rotmat([0.1, -0.2, 0.3, 0.9]), [1.0, -2.0, 0.5])


def rt(msg):
    raw = msgs.serialize(msg)
    assert raw[:4] == b"\x00\x01\x00\x00"  # little-endian CDR encapsulation
    return msgs.deserialize(raw, msg.__msgtype__)


@pytest.mark.parametrize("enc,data", [("rgb8", RGB), ("bgr8", RGB[:, :, ::-1]),
                                      ("rgba8", np.dstack([RGB, np.full(RGB.shape[:2], 9, np.uint8)])),
                                      ("bgra8", np.dstack([RGB[:, :, ::-1], np.zeros(RGB.shape[:2], np.uint8)]))])
def test_colour_encodings(enc, data):
    m = rt(encode.image_msg(np.ascontiguousarray(data), 5, "cam", encoding=enc))
    assert m.encoding == enc and msgs.stamp_ns(m.header) == 5 and m.header.frame_id == "cam"
    assert np.array_equal(decode.decode_colour(m), RGB)


def test_mono8_and_row_padding():
    g = RGB[:, :, 0].copy()
    m = rt(encode.image_msg(g, 1, "cam", encoding="mono8"))
    assert np.array_equal(decode.decode_colour(m), np.dstack([g, g, g]))
    padded = np.zeros((6, 7 * 3 + 5), np.uint8)  # step 26 > 21: padding at each row's end
    padded[:, :21] = RGB.reshape(6, 21)
    m = encode.image_msg(RGB, 1, "cam")
    m.step, m.data = 26, padded.reshape(-1)
    assert np.array_equal(decode.decode_colour(rt(m)), RGB)


def test_depth_encodings():
    mm = RNG.integers(0, 5000, (6, 7), dtype=np.uint16)
    d, bad = decode.decode_depth(rt(encode.image_msg(mm, 1, "cam")))
    assert d.dtype == np.float32 and np.allclose(d, mm * 0.001) and bad == 0
    big = encode.image_msg(mm.byteswap(), 1, "cam")
    big.is_bigendian = 1
    assert np.allclose(decode.decode_depth(rt(big))[0], mm * 0.001)
    m = mm.astype(np.float32) / 1000
    m[0, 0], m[0, 1], m[0, 2] = np.nan, -1.0, np.inf
    d, bad = decode.decode_depth(rt(encode.image_msg(m, 1, "cam")))
    assert bad == 3 and (d[0, :3] == 0).all() and np.array_equal(d[1:], m[1:])


def test_compressed_colour_and_depth():
    assert np.array_equal(decode.decode_compressed_colour(rt(encode.compressed_msg(RGB, 1, "cam", "png"))), RGB)
    yy, xx = np.mgrid[0:32, 0:32]
    smooth = np.dstack([xx * 8, yy * 8, np.full_like(xx, 30)]).astype(np.uint8)  # channels tell RGB from BGR
    j = decode.decode_compressed_colour(rt(encode.compressed_msg(smooth, 1, "cam", "jpeg")))
    assert j.shape == smooth.shape and np.abs(j.astype(int) - smooth).mean() < 4
    mm = RNG.integers(1, 5000, (6, 7), dtype=np.uint16)
    png = cv2.imencode(".png", mm)[1].reshape(-1)
    ty = msgs.types()["sensor_msgs/msg/CompressedImage"]
    cd = ty(header=msgs.header(1, "cam"), format="16UC1; compressedDepth png",
            data=np.frombuffer(struct.pack("<iff", 0, 0.0, 0.0) + png.tobytes(), np.uint8))
    d, _ = decode.decode_compressed_depth(rt(cd))
    assert np.allclose(d, mm * 0.001)
    # 32FC1: inverse depth quantised as q = a / d + b
    a, b = 1000.0, -1.0
    depth = np.full((6, 7), 2.0, np.float32)
    q = np.round(a / depth + b).astype(np.uint16)
    q[0, 0] = 0
    cd.format, cd.data = "32FC1; compressedDepth png", np.frombuffer(
        struct.pack("<iff", 0, a, b) + cv2.imencode(".png", q)[1].tobytes(), np.uint8)
    d, _ = decode.decode_compressed_depth(rt(cd))
    assert d[0, 0] == 0 and np.allclose(d[1:], 2.0, atol=1e-3)


@pytest.mark.parametrize("enc", ["yuv422", "8UC3", "bayer_rggb8"])
def test_unknown_encoding_is_refused_with_a_reason(enc):
    with pytest.raises(RosDecodeError) as e:
        decode.decode_colour(rt(encode.image_msg(RGB, 1, "cam", encoding=enc)))
    assert e.value.reason == "unsupported_encoding" and enc in str(e.value)


def test_short_data_and_garbage():
    m = encode.image_msg(RGB, 1, "cam")
    m.height = 60
    with pytest.raises(RosDecodeError, match="needs") as e:
        decode.decode_colour(rt(m))
    assert e.value.reason == "bad_size"
    with pytest.raises(RosDecodeError) as e:
        msgs.deserialize(b"\x00\x01\x00\x00\xff", msgs.IMAGE)
    assert e.value.reason == "malformed_cdr"
    with pytest.raises(RosDecodeError) as e:
        decode.decode_compressed_colour(rt(encode.compressed_msg(RGB, 1, "cam")).__class__(
            header=msgs.header(1, "c"), format="png", data=np.zeros(10, np.uint8)))
    assert e.value.reason == "undecodable"


def test_camera_info_and_distortion():
    K = np.array([[300.0, 0, 160], [0, 310.0, 120], [0, 0, 1]])
    cam = decode.camera_model(rt(encode.camera_info_msg(K, 320, 240, 1, "cam")))
    assert np.array_equal(cam.K, K) and not cam.distorted and (cam.width, cam.height) == (320, 240)
    D = [0.1, -0.05, 0.001, 0.002, 0.0]
    info = rt(encode.camera_info_msg(K, 320, 240, 1, "cam", "plumb_bob", D))
    cam = decode.camera_model(info)
    # a dot seen through the lens lands, undistorted, where the pinhole K puts its ray
    ray = np.array([[0.4, 0.3, 1.0]])
    want = (K @ ray[0])[:2]
    seen = cv2.projectPoints(ray, np.zeros(3), np.zeros(3), K, np.array(D))[0].reshape(2)
    im = np.zeros((240, 320, 3), np.uint8)
    cv2.circle(im, (int(round(seen[0] * 16)), int(round(seen[1] * 16))), 3 * 16, (255, 255, 255), -1, cv2.LINE_AA, 4)
    out = cam.undistort(im)[:, :, 0].astype(float)
    yy, xx = np.mgrid[0:240, 0:320]
    got = np.array([(out * xx).sum(), (out * yy).sum()]) / out.sum()
    assert np.linalg.norm(seen - want) > 3 and np.linalg.norm(got - want) < 0.3, (seen, got, want)
    dep = RNG.integers(1, 9, (240, 320)).astype(np.float32)
    assert set(np.unique(cam.undistort(dep, nearest=True))) <= set(np.unique(dep)) | {0.0}  # no invented depth
    with pytest.raises(RosDecodeError) as e:
        decode.camera_model(info, allow_distortion=False)
    assert e.value.reason == "distorted"
    info.distortion_model = "equidistant"
    with pytest.raises(RosDecodeError) as e:
        decode.camera_model(info)
    assert e.value.reason == "unsupported_distortion"
    with pytest.raises(RosDecodeError) as e:
        decode.camera_model(rt(encode.camera_info_msg(np.zeros((3, 3)), 320, 240, 1, "cam")))
    assert e.value.reason == "bad_camera_info"


def test_geometry_messages_round_trip():
    tf = rt(encode.tf_message([("map", "base_link", 7, T)]))
    assert tf.transforms[0].child_frame_id == "base_link" and np.allclose(msgs.transform_matrix(tf.transforms[0].transform), T)
    od = rt(encode.odometry_msg(T, 9))
    assert od.header.frame_id == "odom" and np.allclose(msgs.pose_matrix(od.pose.pose), T)
    ps = rt(encode.pose_stamped_msg(T, 11))
    assert ps.header.frame_id == "map" and msgs.stamp_ns(ps.header) == 11 and np.allclose(msgs.pose_matrix(ps.pose), T)
    tw = rt(encode.twist_msg(0.3, -0.7))
    assert (tw.linear.x, tw.linear.y, tw.angular.z) == (0.3, 0.0, -0.7)
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]])
    p = rt(encode.path_msg(encode.waypoint_poses(xy, final_yaw=0.5), 13))
    got = np.array([msgs.pose_matrix(q.pose) for q in p.poses])
    assert np.allclose(got[:, :2, 3], xy) and np.isclose(np.arctan2(got[0, 1, 0], got[0, 0, 0]), 0.0)
    assert np.isclose(np.arctan2(got[1, 1, 0], got[1, 0, 0]), np.pi / 2) and np.isclose(np.arctan2(got[2, 1, 0], got[2, 0, 0]), 0.5)


def test_map_messages_round_trip():
    g = rt(encode.occupancy_msg(np.array([[100, 0, -1], [0, 0, 100]], np.int8), (-1.0, 2.0), 0.05, 3, origin_z=0.1))
    assert (g.info.width, g.info.height, g.info.resolution) == (3, 2, pytest.approx(0.05))
    assert g.data.reshape(2, 3).tolist() == [[100, 0, -1], [0, 0, 100]] and g.header.frame_id == "map"
    assert (g.info.origin.position.x, g.info.origin.position.y, g.info.origin.position.z) == (-1.0, 2.0, 0.1)
    xyz = RNG.normal(size=(5, 3)).astype(np.float32)
    col = RNG.integers(0, 255, (5, 3), dtype=np.uint8)
    pc = rt(encode.point_cloud_msg(xyz, col, 4))
    rec = np.frombuffer(pc.data.tobytes(), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
    assert [f.name for f in pc.fields] == ["x", "y", "z", "rgb"] and pc.width == 5 and pc.point_step == 16
    assert np.array_equal(np.stack([rec["x"], rec["y"], rec["z"]], 1), xyz)
    assert np.array_equal(np.stack([(rec["rgb"] >> 16) & 255, (rec["rgb"] >> 8) & 255, rec["rgb"] & 255], 1), col)
    ci = rt(encode.camera_info_msg(np.eye(3), 4, 5, 6, "c"))
    assert ci.p.reshape(3, 4)[:, :3].tolist() == np.eye(3).tolist()


def test_rmw_names():
    assert msgs.dds_type_name(msgs.IMAGE) == "sensor_msgs::msg::dds_::Image_"
    assert msgs.type_hash(msgs.TWIST).startswith("RIHS01_") and len(msgs.type_hash(msgs.TWIST)) == 7 + 64
