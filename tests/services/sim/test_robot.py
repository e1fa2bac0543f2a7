"""The robot: action spaces, collisions, sensing, noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.mesh import MeshBuilder
from services.sim.robot import DepthNoise, PoseNoise, Robot, RobotConfig, RobotError
from services.sim.scene import Scene
from services.sim.textures import Material
from shared.geometry import camera_pose_from_base


@pytest.fixture(scope="module")
def room():
    """A 6 x 4 m walled room, walls' inner faces at x = +-3, y = +-2."""
    b = MeshBuilder()
    b.box((6.4, 4.4, 0.1), (0, 0, -0.05), Material("tiles", (0.7, 0.7, 0.7), (0.3, 0.3, 0.3), 0.3, p1=0.01), semantic=12)
    wall = Material("brick", (0.6, 0.3, 0.2), (0.8, 0.8, 0.8), 0.07)
    for c, s in (((3.1, 0, 1.25), (0.2, 4.4, 2.5)), ((-3.1, 0, 1.25), (0.2, 4.4, 2.5)),
                 ((0, 2.1, 1.25), (6.4, 0.2, 2.5)), ((0, -2.1, 1.25), (6.4, 0.2, 2.5))):
        b.box(s, c, wall, semantic=11)
    a = b.arrays()
    return Scene(a["vertices"], a["triangles"], a["vertex_uv"], a["tri_material"], a["tri_instance"], a["tri_semantic"],
                 b.table.materials, meta={"name": "room"})


def small_cfg(**kw) -> RobotConfig:
    return RobotConfig(image_width=64, image_height=48, hfov_deg=79.0, **kw)


def test_discrete_actions_move_and_turn_by_their_sizes(room):
    r = Robot(room, small_cfg(), start=(0.0, 0.0, 0.0))
    res = r.step_discrete("move_forward")
    assert res.moved_m == pytest.approx(0.25, abs=1e-9) and not res.collided
    assert (r.state.x, r.state.y) == pytest.approx((0.25, 0.0))
    r.step_discrete("turn_left")
    assert r.state.yaw == pytest.approx(math.radians(30))
    r.step_discrete("move_forward")
    assert (r.state.x, r.state.y) == pytest.approx((0.25 + 0.25 * math.cos(math.radians(30)), 0.25 * math.sin(math.radians(30))))
    r.step_discrete("turn_right")
    r.step_discrete("turn_right")
    assert r.state.yaw == pytest.approx(math.radians(-30))
    r.step_discrete("look_down")
    assert r.state.pitch == pytest.approx(math.radians(-30))
    r.step_discrete("look_up")
    assert r.state.pitch == pytest.approx(0.0)
    assert r.steps == 7 and r.path_length == pytest.approx(0.5)
    res = r.step_discrete("stop")
    assert res.stopped and r.stopped
    with pytest.raises(RobotError):
        r.step_discrete("move_forward")
    with pytest.raises(RobotError):
        Robot(room, small_cfg(), start=(0, 0, 0)).step_discrete("jump")


def test_continuous_actions_map_like_habitat(room):
    r = Robot(room, small_cfg(), start=(0.0, 0.0, 0.0))
    r.step_continuous(1.0, 0.0)  # full speed, angular 0 -> midpoint of [-60, 60] = 0
    assert r.state.x == pytest.approx(0.35) and r.state.yaw == pytest.approx(0.0)
    r.step_continuous(-1.0, 1.0)  # linear -1 -> 0 m; angular +1 -> +60 deg
    assert r.state.x == pytest.approx(0.35) and r.state.yaw == pytest.approx(math.radians(60))
    r.step_continuous(-1.0, -1.0, camera_pitch=-1.0)
    assert r.state.yaw == pytest.approx(0.0) and r.state.pitch == pytest.approx(math.radians(-30))
    x = r.state.x
    r.step_continuous(-0.9, 0.01)  # 0.0175 m and 0.6 deg: below the minimum speeds -> no motion
    assert r.state.x == pytest.approx(x) and r.state.yaw == pytest.approx(0.0)
    assert r.step_continuous(0.0, 0.0, 0.0, stop=0.5).stopped
    with pytest.raises(RobotError):
        Robot(room, small_cfg(), start=(0, 0, 0)).step_continuous(float("nan"), 0.0)


def test_collisions_stop_at_the_wall_and_slide_along_it(room):
    cfg = small_cfg(allow_sliding=False)
    r = Robot(room, cfg, start=(2.0, 0.0, 0.0))
    hit = False
    for _ in range(10):
        res = r.step_discrete("move_forward")
        hit |= res.collided
        assert r.free.is_free([r.state.x, r.state.y])
    assert hit and r.collisions > 0
    # the inner wall face is at x = 3: the robot's centre stops a radius (plus at most two cells) before it
    assert 3.0 - 0.17 - 0.1 <= r.state.x <= 3.0 - 0.17
    # heading 45 deg into the wall: without sliding it stays put, with sliding it moves along y
    r.reset(r.state.x, 0.0, math.radians(45))
    y0 = r.state.y
    r.move(0.3, 0.0)
    assert r.state.y - y0 < 0.01
    s = Robot(room, small_cfg(allow_sliding=True), start=(r.state.x, 0.0, math.radians(45)))
    res = s.move(0.3, 0.0)
    assert res.collided and s.state.y > 0.15


def test_observation_pose_intrinsics_and_depth_range(room):
    cfg = small_cfg(min_depth=0.5, max_depth=3.0)
    r = Robot(room, cfg, start=(-1.0, 0.5, 0.3))
    obs = r.observe()
    assert obs.rgb.shape == (48, 64, 3) and obs.depth.dtype == np.float32
    assert np.allclose(obs.world_from_camera, camera_pose_from_base(-1.0, 0.5, 0.3, 1.31, 0.0))
    assert np.array_equal(obs.world_from_camera, obs.true_world_from_camera)
    assert np.allclose(obs.K, cfg.K)
    valid = obs.depth[obs.depth > 0]
    assert valid.min() >= 0.5 and valid.max() <= 3.0 and (obs.depth == 0).any()
    assert obs.seq == 0 and r.observe().seq == 1
    r.step_discrete("move_forward")
    assert r.observe().stamp_ns - obs.stamp_ns == 1_000_000_000


def test_depth_noise_grows_with_depth_and_drops_pixels():
    rng = np.random.default_rng(0)
    near = np.full((100, 100), 1.0, np.float32)
    far = np.full((100, 100), 4.0, np.float32)
    dn = DepthNoise(dropout=0.05, edge_jump_m=0.0, quantize_m=0.0)
    a, b = dn.apply(near, rng), dn.apply(far, rng)
    sa, sb = a[a > 0].std(), b[b > 0].std()
    assert sb > 5 * sa
    assert abs(sa - (0.0012 + 0.0019 * 0.36)) < 0.5e-3
    assert 0.03 < (a == 0).mean() < 0.07
    step = np.ones((10, 10), np.float32)
    step[:, 5:] = 3.0
    e = DepthNoise(dropout=0, sigma_base=0, sigma_quad=0).apply(step, rng)
    assert (e[:, 5] == 0).all() and (e[:, 2] > 0).all()


def test_pose_noise_drifts_the_reported_pose_only(room):
    r = Robot(room, small_cfg(pose_noise=PoseNoise(trans_per_m=0.1, rot_per_rad=0.1), seed=3), start=(-2.0, 0.0, 0.0))
    for _ in range(8):
        r.step_discrete("move_forward")
        r.step_discrete("turn_left")
    obs = r.observe()
    truth = camera_pose_from_base(r.state.x, r.state.y, r.state.yaw, 1.31)
    assert np.allclose(obs.true_world_from_camera, truth)
    err = np.linalg.norm(obs.world_from_camera[:3, 3] - truth[:3, 3])
    assert 1e-3 < err < 1.0
    with pytest.raises(RobotError):
        r.reset(10.0, 10.0)
