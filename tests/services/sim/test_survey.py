"""Coverage surveys recorded in the gsm format."""

from __future__ import annotations

import math

import numpy as np

from services.sim.robot import PoseNoise, Robot, RobotConfig
from services.sim.survey import SurveyConfig, record_survey, survey
from shared.datasets import open_dataset
from shared.geometry import rotation_angle_deg


def test_survey_covers_the_free_space_with_small_steps(small_home):
    robot = Robot(small_home, RobotConfig(image_width=16, image_height=12, hfov_deg=79))
    poses = [obs.true_world_from_camera for obs in survey(robot, SurveyConfig(spacing=1.4, ids=False))]
    P = np.asarray(poses)
    steps = np.linalg.norm(np.diff(P[:, :2, 3], axis=0), axis=1)
    assert steps.max() <= 0.25 + 1e-9
    turns = [rotation_angle_deg(a[:3, :3], b[:3, :3]) for a, b in zip(P[:-1], P[1:])]
    assert max(turns) <= 30.0 + 1e-6
    fs = robot.free
    assert all(fs.is_free(p[:2, 3]) for p in P[::5])
    assert robot.collisions == 0
    # every reachable free cell is within 1.5 m of a recorded position
    region = fs.largest_component()
    cells = fs.cells_xy(region)[::7]
    d = np.sqrt(((cells[:, None, :] - P[None, ::3, :2, 3]) ** 2).sum(-1)).min(1)
    assert (d <= 1.5).mean() > 0.97


def test_record_writes_a_readable_gsm_recording(small_home, tmp_path):
    rc = RobotConfig(image_width=32, image_height=24, hfov_deg=79, pose_noise=PoseNoise(), seed=2)
    out = record_survey(small_home, tmp_path / "rec", rc, SurveyConfig(max_frames=40), progress=False)
    ds = open_dataset(out)  # auto-detected
    assert ds.fmt == "gsm" and len(ds) == 40
    assert ds.meta["scene"] == small_home.name and ds.meta["complete"] is True
    assert ds.true_poses is not None and ds.true_poses.shape == (40, 4, 4)
    f = ds[20]
    assert f.rgb.shape == (24, 32, 3) and f.instance is not None and f.semantic is not None
    assert np.allclose(f.K, rc.K)
    # ids match a fresh render from the true pose
    r = small_home.render(rc.K, 32, 24, ds.true_poses[20], rgb=False, min_depth=rc.min_depth, max_depth=rc.max_depth)
    assert (r.instance == f.instance).mean() > 0.99
    assert np.abs(r.depth - f.depth).max() <= 0.0005 + 1e-6  # millimetre PNGs
    # reported poses drift away from the truth with pose noise on
    assert np.linalg.norm(ds.poses[-1][:3, 3] - ds.true_poses[-1][:3, 3]) > 0
    stamps = ds.stamps_ns
    assert (np.diff(stamps) >= 0).all() and math.isclose((stamps[-1] - stamps[0]) / 1e9, 39.0, abs_tol=1.0)
