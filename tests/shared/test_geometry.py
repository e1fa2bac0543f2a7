import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared import geometry as g

finite = st.floats(-1e3, 1e3, allow_nan=False)
quat = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 1e-3)


@given(quat)
def test_quaternion_matrix_round_trip(q):
    q = np.asarray(q) / np.linalg.norm(q)
    R = g.quat_xyzw_to_rotmat(q)
    assert g.is_rotation(R, atol=1e-9)
    q2 = g.rotmat_to_quat_xyzw(R)
    assert q2[3] >= 0
    assert np.allclose(g.quat_xyzw_to_rotmat(q2), R, atol=1e-9)
    assert np.isclose(abs(np.dot(q, q2)), 1.0, atol=1e-9)  # same rotation up to sign


@given(quat)
def test_wxyz_order_conversion_is_inverse(q):
    q = np.asarray(q)
    w = g.quat_xyzw_to_wxyz(q)
    assert w[0] == q[3] and np.array_equal(g.quat_wxyz_to_xyzw(w), q)


@given(quat, st.lists(finite, min_size=3, max_size=3), st.lists(finite, min_size=3, max_size=3))
def test_se3_inverse_and_transform(q, t, p):
    T = g.pose_to_matrix(t, q)
    assert np.allclose(T @ g.se3_inverse(T), np.eye(4), atol=1e-6)
    back = g.transform_points(g.se3_inverse(T), g.transform_points(T, np.asarray([p])))
    assert np.allclose(back, [p], atol=1e-6)
    pos, q2 = g.matrix_to_pose(T)
    assert np.allclose(g.pose_to_matrix(pos, q2), T, atol=1e-9)


def test_known_quaternion():
    # 90 deg about z maps x to y.
    R = g.quat_xyzw_to_rotmat([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0])
    assert np.isclose(g.yaw_from_quat_xyzw(g.quat_xyzw_from_yaw(0.7)), 0.7)


def test_zero_quaternion_rejected():
    with pytest.raises(ValueError):
        g.quat_xyzw_to_rotmat([0, 0, 0, 0])


def test_is_rotation_rejects_reflections_and_scaling():
    assert not g.is_rotation(np.diag([1.0, 1.0, -1.0]))
    assert not g.is_rotation(np.eye(3) * 1.01)
    assert not g.is_rotation(np.full((3, 3), np.nan))
    assert g.is_rotation(g.orthonormalize(np.eye(3) + 1e-3))


def test_habitat_axes():
    # Habitat: x right, y up, -z forward.
    assert np.allclose(g.habitat_to_rep103_points([0, 0, -1]), [1, 0, 0])  # forward
    assert np.allclose(g.habitat_to_rep103_points([-1, 0, 0]), [0, 1, 0])  # left
    assert np.allclose(g.habitat_to_rep103_points([0, 1, 0]), [0, 0, 1])  # up
    assert np.allclose(g.REP103_FROM_HABITAT @ g.HABITAT_FROM_REP103, np.eye(3))


@given(quat, st.lists(finite, min_size=3, max_size=3))
def test_habitat_round_trips(q, p):
    q = np.asarray(q) / np.linalg.norm(q)
    assert np.allclose(g.rep103_to_habitat_points(g.habitat_to_rep103_points(p)), p, atol=1e-9)
    back = g.rep103_to_habitat_quat_xyzw(g.habitat_to_rep103_quat_xyzw(q))
    assert np.isclose(abs(np.dot(back, q)), 1.0, atol=1e-9)
    T = g.pose_to_matrix(p, q)
    assert np.allclose(g.rep103_to_habitat_matrix(g.habitat_to_rep103_matrix(T)), T, atol=1e-9)


@given(st.floats(-np.pi, np.pi))
def test_habitat_agent_heading(yaw_h):
    # A Habitat agent turned by yaw about +y (left turn) has the same left turn about +z in REP-103.
    qh = [0.0, np.sin(yaw_h / 2), 0.0, np.cos(yaw_h / 2)]
    yaw = g.yaw_from_quat_xyzw(g.habitat_to_rep103_quat_xyzw(qh))
    assert np.isclose(np.cos(yaw - yaw_h), 1.0, atol=1e-9)


def test_optical_camera_frame():
    T = g.camera_pose_from_base(1.0, 2.0, 0.0, 1.31)
    R = T[:3, :3]
    assert np.allclose(R[:, 2], [1, 0, 0])  # optical z = forward
    assert np.allclose(R[:, 0], [0, -1, 0])  # optical x = right = -left
    assert np.allclose(R[:, 1], [0, 0, -1])  # optical y = down
    assert np.allclose(T[:3, 3], [1, 2, 1.31])
    assert np.allclose(g.OPTICAL_FROM_BODY @ [1, 0, 0], [0, 0, 1])
    up = g.camera_pose_from_base(0, 0, np.pi / 2, 1.0, pitch=0.3)
    assert up[2, 2] > 0 and np.isclose(up[0, 2], 0, atol=1e-12) and up[1, 2] > 0  # looks up, along +y


@given(st.lists(finite, min_size=3, max_size=3), st.lists(finite, min_size=3, max_size=3))
def test_look_at_points_optical_axis_at_target(eye, target):
    eye, target = np.asarray(eye), np.asarray(target)
    d = target - eye
    if np.linalg.norm(d) < 1e-3 or np.linalg.norm(np.cross(d / np.linalg.norm(d), [0, 0, 1])) < 1e-3:
        return
    T = g.look_at(eye, target)
    assert g.is_rotation(T[:3, :3], atol=1e-9)
    p_cam = g.transform_points(g.se3_inverse(T), target[None])[0]
    assert np.allclose(p_cam[:2], 0, atol=1e-6 * max(1, np.linalg.norm(d))) and p_cam[2] > 0
    assert T[:3, 1] @ [0, 0, 1] <= 1e-9  # image y (down) never points up


@settings(max_examples=25)
@given(st.integers(8, 64), st.integers(8, 64), st.floats(30, 120))
def test_backproject_then_project(w, h, hfov):
    K = g.intrinsics_from_hfov(w, h, hfov)
    depth = np.random.default_rng(0).uniform(0.5, 5, (h, w))
    depth[0, 0] = 0.0
    pts = g.backproject_depth(depth, K)
    assert np.isnan(pts[0, 0]).all()
    uv, z = g.project_points(K, pts.reshape(-1, 3)[1:])
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    assert np.allclose(uv, np.stack([u, v], -1).reshape(-1, 2)[1:], atol=1e-6)
    assert np.allclose(z, depth.reshape(-1)[1:])
    assert np.isclose(2 * np.degrees(np.arctan(w / 2 / K[0, 0])), hfov)


def test_cross3_is_the_cross_product():
    from shared.geometry import cross3

    rng = np.random.default_rng(3)
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        assert np.allclose(cross3(a, b), np.cross(a, b))
    assert np.allclose(cross3([1.0, 0, 0], [0, 1.0, 0]), [0, 0, 1.0])
