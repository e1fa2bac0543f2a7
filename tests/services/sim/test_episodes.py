"""Episodes: solvable, goal images show their object, Habitat JSON in and out."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from services.sim.episodes import (
    EpisodeConfig,
    EpisodeError,
    EpisodeSet,
    camera_rotation_from_habitat,
    camera_rotation_to_habitat,
    goal_distance_field,
    measure_coverage,
    sample_episodes,
)
from services.sim.metrics import evaluate_trajectory
from services.sim.robot import Robot, RobotConfig
from services.sim.scene import Scene
from shared.geometry import camera_pose_from_base, look_at


def test_every_episode_is_solvable_and_non_trivial(small_home, small_episodes):
    cfg = EpisodeConfig()
    assert len(small_episodes.episodes) == 6
    fs = small_home.free_space(radius=cfg.robot_radius)
    for ep in small_episodes.episodes:
        goal = small_episodes.goal_of(ep)
        assert goal.object_category in cfg.categories and goal.view_points and goal.image_goals
        assert 0 <= ep.goal_image_id < len(goal.image_goals)
        assert fs.is_free(ep.start_xy)
        field = goal_distance_field(small_home, goal)
        d = field.at(ep.start_xy)
        assert math.isfinite(d) and d >= cfg.start_distance_range[0] - 1e-6
        assert d == pytest.approx(ep.geodesic_distance, abs=1e-4)
        path = field.path_from(ep.start_xy)
        assert fs.segment_free(path[0], path[1])
        # following the path to its end is a success with SPL close to 1
        traj = np.vstack([path, path[-1:]])
        m = evaluate_trajectory(field.at, traj, stopped=True)
        assert m["success"] == 1.0 and m["spl"] > 0.9


def test_goal_images_show_their_object(small_home, small_episodes):
    cfg = EpisodeConfig()
    for goal in small_episodes.goals.values():
        obj = small_home.object(int(goal.object_id))
        for k, ig in enumerate(goal.image_goals):
            assert (ig.width, ig.height) == (512, 512)
            assert cfg.hfov_range[0] <= ig.hfov <= cfg.hfov_range[1]
            T = ig.world_from_camera()
            assert cfg.camera_height_range[0] - 1e-6 <= T[2, 3] <= cfg.camera_height_range[1] + 1e-6
            assert cfg.distance_range[0] - 0.05 <= math.hypot(*(T[:2, 3] - np.asarray(obj.center[:2]))) <= cfg.distance_range[1] + 0.05
            # full resolution ids (colour for the first image only: it is the slow part)
            r = small_home.render(ig.K(), ig.width, ig.height, T, rgb=(k == 0), ids=True)
            mask = r.instance == obj.id
            assert mask.mean() >= cfg.min_frame_coverage * 0.9
            assert ig.frame_coverage >= cfg.min_frame_coverage and ig.object_coverage >= cfg.min_object_coverage
            if k == 0:
                assert r.rgb[mask].std() > 3  # textured, not a flat blob
        # view points see the object (iou as habitat-lab defines it, > 0 means in the centre box)
        assert all(v.iou is not None and 0 <= v.iou <= 1 for v in goal.view_points)


def test_object_coverage_counts_occlusion_and_truncation():
    from services.sim.mesh import MeshBuilder
    from services.sim.textures import Material

    b = MeshBuilder()
    b.box((0.4, 0.4, 0.4), (3.0, 0.0, 1.0), Material("plain"), instance=1, semantic=1)
    b.box((0.05, 0.2, 1.0), (2.0, 0.1, 1.0), Material("plain"), instance=2, semantic=2)  # covers the box's left half
    a = b.arrays()
    scene = Scene(a["vertices"], a["triangles"], a["vertex_uv"], a["tri_material"], a["tri_instance"], a["tri_semantic"], b.table.materials)
    from shared.geometry import intrinsics_from_hfov

    K = intrinsics_from_hfov(200, 200, 40.0)
    T = look_at([0.0, 0.0, 1.0], [3.0, 0.0, 1.0])
    fc, oc = measure_coverage(scene, 1, K, 200, 200, T, [2.8, -0.2, 0.8], [3.2, 0.2, 1.2])
    assert 0.3 < oc < 0.7  # half of it hidden behind the board
    assert fc == pytest.approx(oc * scene.render_object_mask(1, K, 200, 200, T).mean(), rel=1e-6)
    # looking to the side: the box leaves the frame, coverage drops although nothing occludes it
    T2 = look_at([0.0, -0.6, 1.0], [3.0, -1.6, 1.0])
    fc2, oc2 = measure_coverage(scene, 1, K, 200, 200, T2, [2.8, -0.2, 0.8], [3.2, 0.2, 1.2])
    assert oc2 < 0.9
    assert measure_coverage(scene, 1, K, 200, 200, look_at([3.0, 0.0, 1.0], [5.0, 0.0, 1.0]), [2.8, -0.2, 0.8], [3.2, 0.2, 1.2]) is None


def test_habitat_json_round_trip(small_episodes, tmp_path):
    for name in ("eps.json", "eps.json.gz"):
        p = small_episodes.save(tmp_path / name)
        back = EpisodeSet.load(p)
        assert [e.episode_id for e in back.episodes] == [e.episode_id for e in small_episodes.episodes]
        for a, b in zip(small_episodes.episodes, back.episodes):
            assert np.allclose(a.start_position, b.start_position, atol=1e-9)
            assert math.isclose(math.cos(a.start_yaw - b.start_yaw), 1.0, abs_tol=1e-9)
            assert (a.goal_key, a.goal_image_id, a.object_category) == (b.goal_key, b.goal_image_id, b.object_category)
        for k, g in small_episodes.goals.items():
            h = back.goals[k]
            for x, y in zip(g.image_goals, h.image_goals):
                assert np.allclose(x.world_from_camera(), y.world_from_camera(), atol=1e-9)
            assert len(g.view_points) == len(h.view_points)
    raw = json.loads((tmp_path / "eps.json").read_text())
    ep = raw["episodes"][0]
    # habitat's frame is y-up: the start lies on the floor (y = 0); the goal key is <scene>_<object id>
    assert ep["start_position"][1] == pytest.approx(0.0)
    assert f"{ep['scene_id']}_{ep['goal_object_id']}" in raw["goals"]
    assert set(ep) >= {"episode_id", "scene_id", "start_position", "start_rotation", "info", "goal_object_id", "goal_image_id"}
    g = raw["goals"][f"{ep['scene_id']}_{ep['goal_object_id']}"]
    assert set(g["image_goals"][0]) == {"position", "rotation", "hfov", "image_dimensions", "frame_coverage", "object_coverage"}
    assert set(g["view_points"][0]) == {"agent_state", "iou"}


def test_a_habitat_file_written_by_hand_parses_into_our_frame(tmp_path):
    # Habitat: agent at (1, 0, -2) with identity rotation faces -z, i.e. REP-103 (2, -1, 0) facing +x
    # a goal camera at height 1.2 with identity rotation looks along -z (REP +x) with y up.
    doc = {
        "episodes": [{"episode_id": 7, "scene_id": "hm3d/val/00800-TEEsavR23oF/TEEsavR23oF.basis.glb",
                      "start_position": [1.0, 0.0, -2.0], "start_rotation": [0.0, 0.0, 0.0, 1.0],
                      "info": {"geodesic_distance": 4.5}, "goal_object_id": 42, "goal_image_id": 0,
                      "object_category": "chair"}],
        "goals": {"TEEsavR23oF_42": {
            "position": [3.0, 0.4, -2.0], "object_id": 42, "object_category": "chair",
            "view_points": [{"agent_state": {"position": [2.0, 0.0, -2.0], "rotation": [0.0, 0.7071068, 0.0, 0.7071068]}, "iou": 0.1}],
            "image_goals": [{"position": [1.0, 1.2, -2.0], "rotation": [0.0, 0.0, 0.0, 1.0], "hfov": 90,
                             "image_dimensions": [512, 512], "frame_coverage": 0.1, "object_coverage": 0.9}]}},
    }
    p = tmp_path / "hab.json"
    p.write_text(json.dumps(doc))
    eps = EpisodeSet.load(p)
    e = eps.episodes[0]
    assert np.allclose(e.start_position, [2.0, -1.0, 0.0]) and abs(e.start_yaw) < 1e-9
    assert e.goal_key == "TEEsavR23oF_42" and e.geodesic_distance == 4.5
    g = eps.goal_of(e)
    # +90 deg about Habitat's y (up) turns the agent left: REP yaw +90 deg
    assert g.view_points[0].yaw == pytest.approx(math.pi / 2, abs=1e-6)
    T = g.image_goals[0].world_from_camera()
    assert np.allclose(T, camera_pose_from_base(2.0, -1.0, 0.0, 1.2), atol=1e-6)
    assert np.allclose(camera_rotation_from_habitat(camera_rotation_to_habitat([0.1, 0.2, 0.3, 0.927])),
                       np.array([0.1, 0.2, 0.3, 0.927]) / np.linalg.norm([0.1, 0.2, 0.3, 0.927]), atol=1e-9)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"episodes": [{"episode_id": 1}]}))
    with pytest.raises(EpisodeError):
        EpisodeSet.load(bad)
    with pytest.raises(EpisodeError):
        EpisodeSet.load(tmp_path / "missing.json")


def test_scan_scene_gets_image_goal_episodes(replica_dir):
    scene = Scene.from_mesh(replica_dir / "office0_mesh.ply")
    eps = sample_episodes(scene, 3, seed=0, config=EpisodeConfig(start_distance_range=(1.5, 30.0)))
    assert len(eps.episodes) == 3
    for e in eps.episodes:
        g = eps.goal_of(e)
        assert g.object_category is None and len(g.view_points) == 1
        ig = g.image_goals[0]
        assert np.allclose(g.view_points[0].position[:2], ig.position[:2])
        assert e.geodesic_distance >= 1.5
        d = ig.render(scene).depth
        assert (d > 0).mean() > 0.9


def test_robot_driving_an_episode_scores_success(small_home, small_episodes):
    """A scripted agent (follows the geodesic path with the robot's own moves) then STOPs."""
    ep = small_episodes.episodes[0]
    goal = small_episodes.goal_of(ep)
    field = goal_distance_field(small_home, goal)
    robot = Robot(small_home, RobotConfig(image_width=32, image_height=24), start=(*ep.start_xy, ep.start_yaw))
    traj = [ep.start_xy.copy()]
    for target in field.path_from(ep.start_xy)[1:]:
        while True:
            d = target - np.array([robot.state.x, robot.state.y])
            dist = float(np.hypot(*d))
            if dist < 1e-3:
                break
            turn = math.atan2(math.sin(math.atan2(d[1], d[0]) - robot.state.yaw), math.cos(math.atan2(d[1], d[0]) - robot.state.yaw))
            robot.move(min(dist, 0.35), turn)
            traj.append(np.array([robot.state.x, robot.state.y]))
    robot.stop()
    traj.append(traj[-1])
    m = evaluate_trajectory(field.at, np.array(traj), stopped=True)
    assert m["success"] == 1.0 and 0.5 < m["spl"] <= 1.0 and m["num_steps"] == robot.steps
