"""Level goal cameras (services/localization/upright.py)."""

import math

import numpy as np
import pytest

from services.localization.errors import InvalidInputError
from services.localization.rays import project_to_camera
from services.localization.upright import (
    UprightRule, choose_pose, roll_deg, upright_refine, upright_rotation, yaw_pitch_of,
)
from shared.geometry import rotation_angle_deg

K = np.array([[120.0, 0, 80.0], [0, 120.0, 60.0], [0, 0, 1]])


def _rolled(R: np.ndarray, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return R @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])  # about the optical axis


def test_upright_rotation_is_a_level_optical_camera_looking_along_yaw_and_pitch():
    for yaw, pitch in [(0.0, 0.0), (1.2, -0.4), (-2.5, 0.3)]:
        R = upright_rotation(yaw, pitch)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
        assert abs(roll_deg(R)) < 1e-9 and R[2, 1] <= 0  # image down points down (or level)
        assert np.allclose(yaw_pitch_of(R), (yaw, pitch))
    assert np.allclose(upright_rotation(0.0, 0.0)[:, 2], [1, 0, 0])  # looks along world +x
    assert math.isclose(roll_deg(_rolled(upright_rotation(0.3, -0.2), 20.0)), 20.0, abs_tol=1e-6)


def test_upright_refine_recovers_a_level_camera_from_a_rolled_start_despite_outliers():
    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, :3] = upright_rotation(0.7, -0.35)
    T[:3, 3] = [1.0, -0.5, 1.2]
    pc = np.stack([rng.uniform(-1.5, 1.5, 80), rng.uniform(-1, 1, 80), rng.uniform(1.5, 4.0, 80)], axis=1)
    X = pc @ T[:3, :3].T + T[:3, 3]
    px, _, _ = project_to_camera(X, T, K, 160, 120)
    px += rng.normal(scale=0.7, size=px.shape)
    px[:12] = rng.uniform([0, 0], [160, 120], size=(12, 2))  # wrong correspondences
    T0 = T.copy()
    T0[:3, :3] = _rolled(upright_rotation(0.78, -0.3), 15.0)
    T0[:3, 3] += [0.2, -0.15, 0.1]
    Tu, inl = upright_refine(T0, X, px, K, scale_px=4.0)
    assert abs(roll_deg(Tu[:3, :3])) < 1e-9
    assert np.linalg.norm(Tu[:3, 3] - T[:3, 3]) < 0.05
    assert rotation_angle_deg(Tu[:3, :3], T[:3, :3]) < 1.0
    assert set(range(12, 80)) <= set(inl.tolist()) and len(set(range(12)) & set(inl.tolist())) <= 2


def test_upright_refine_refuses_too_few_points():
    with pytest.raises(InvalidInputError):
        upright_refine(np.eye(4), np.zeros((2, 3)), np.zeros((2, 2)), K, scale_px=2.0)


def test_choose_pose_keeps_a_rolled_camera_only_when_the_level_one_explains_much_less():
    rule = UprightRule(min_support=0.8, max_free_roll_deg=25.0)
    level = upright_rotation(0.2, -0.1)
    T = np.eye(4)
    T[:3, :3] = _rolled(level, 10.0)  # a handheld camera may roll this much
    assert choose_pose(T, 100, 90, 8, rule) == "upright"  # nearly as good: the photo is level
    assert choose_pose(T, 100, 40, 8, rule) == "free"  # the roll is real (7-Scenes-like)
    T[:3, :3] = _rolled(level, 40.0)  # implausible for a photo: fitted to wrong correspondences
    assert choose_pose(T, 100, 20, 8, rule) == "upright"
    assert choose_pose(T, 100, 5, 8, rule) == "neither"
