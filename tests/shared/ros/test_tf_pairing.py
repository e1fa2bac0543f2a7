"""The TF buffer (chains, interpolation, refusals) and the approximate-time pairer."""

from __future__ import annotations

import numpy as np
import pytest

from shared.geometry import make_se3, se3_inverse
from shared.ros.msgs import RosDecodeError
from shared.ros.pairing import ApproxTimePairer
from shared.ros.tf import TfBuffer, TfLookupError


def yaw(a, p=(0, 0, 0)):
    return make_se3([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]], p)


def test_chain_interpolation_and_refusals():
    tf = TfBuffer(max_gap_ns=10**9)
    tf.set_transform("base_link", "cam", 0, make_se3(np.eye(3), [0.1, 0, 0.5]), static=True)
    tf.set_transform("map", "odom", 0, yaw(0.0, (1, 0, 0)), static=True)
    tf.set_transform("odom", "base_link", 100, yaw(0.0, (0, 0, 0)))
    tf.set_transform("/odom", "/base_link", 200, yaw(1.0, (2, 0, 0)))  # leading slashes are ROS 1 style: same frames
    got = tf.lookup("map", "cam", 150)
    want = yaw(0.0, (1, 0, 0)) @ yaw(0.5, (1, 0, 0)) @ make_se3(np.eye(3), [0.1, 0, 0.5])
    assert np.allclose(got, want, atol=1e-12)
    assert np.allclose(tf.lookup("cam", "map", 150), se3_inverse(want))
    assert np.allclose(tf.lookup("map", "cam", 200), yaw(0.0, (1, 0, 0)) @ yaw(1.0, (2, 0, 0)) @ make_se3(np.eye(3), [0.1, 0, 0.5]))
    for stamp, reason in ((250, "tf_future"), (50, "tf_past")):
        with pytest.raises(TfLookupError) as e:
            tf.lookup("map", "cam", stamp)
        assert e.value.reason == reason
    with pytest.raises(TfLookupError) as e:
        tf.lookup("map", "gripper", 150)
    assert e.value.reason == "tf_missing" and "known frames" in str(e.value)
    tf.set_transform("odom", "base_link", 5 * 10**9, yaw(1.0))
    with pytest.raises(TfLookupError) as e:
        tf.lookup("map", "cam", 10**9)
    assert e.value.reason == "tf_gap"


def test_bad_transforms_are_refused():
    tf = TfBuffer()
    tf.set_transform("odom", "base_link", 100, np.eye(4))
    for args, reason in ((("odom", "base_link", 50, np.eye(4)), "out_of_order"),
                         (("map", "base_link", 200, np.eye(4)), "tf_reparent"),
                         (("odom", "odom", 200, np.eye(4)), "bad_transform"),
                         (("odom", "x", 200, np.full((4, 4), np.nan)), "bad_transform")):
        with pytest.raises(RosDecodeError) as e:
            tf.set_transform(*args)
        assert e.value.reason == reason


def test_tolerance_allows_small_extrapolation():
    tf = TfBuffer(tolerance_ns=10)
    tf.set_transform("odom", "base_link", 100, yaw(0.3))
    assert np.allclose(tf.lookup("odom", "base_link", 105), yaw(0.3))


def test_pairing_nearest_within_slop():
    p = ApproxTimePairer(slop_ns=10)
    out = []
    for stream, t in [("colour", 100), ("depth", 95), ("depth", 101), ("colour", 200), ("depth", 230), ("depth", 300),
                      ("colour", 302), ("colour", 400), ("depth", 404)]:
        out += [(c.stamp_ns, d.stamp_ns) for c, d in p.push(stream, t, t)]
    # 100 takes 101 (not 95); 200 has no depth within 10; 302 takes 300; 400 waits: 404 may yet be beaten
    assert out == [(100, 101), (302, 300)]
    assert p.dropped["depth_unpaired"] == 2 and p.dropped["colour_unpaired"] == 1
    out = [(c.stamp_ns, d.stamp_ns) for c, d in p.push("colour", 500, 500)]
    assert out == [(400, 404)]


def test_pairing_equal_stamps_are_immediate_and_out_of_order_counted():
    p = ApproxTimePairer(slop_ns=0)
    assert p.push("colour", 10, "c") == []
    (c, d), = p.push("depth", 10, "d")
    assert (c.item, d.item) == ("c", "d")
    assert p.push("colour", 5, "late") == [] and p.dropped["colour_out_of_order"] == 1
