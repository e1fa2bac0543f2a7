"""``gsm eval mapgap``'s evidence: which keyframes of a map see a goal object, and the cause it names."""

from __future__ import annotations

import numpy as np

from services.eval.mapgap import failure_cause, object_views


def test_object_views_count_the_keyframes_that_see_the_goal_and_from_how_far(tmp_path):
    from services.sim import HomeConfig, generate_home, sample_episodes
    from shared.mapdir import MapDir

    scene = generate_home(11, HomeConfig(rooms=2, area_m2=30.0))
    eps = sample_episodes(scene, count=1, seed=11)
    ep = eps.episodes[0]
    ig = eps.image_goal_of(ep)
    T = ig.world_from_camera()
    back = T.copy()
    turn = np.array([[-1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]])  # half a turn about the world's z
    back[:3, :3] = turn @ T[:3, :3]
    md = MapDir.create(tmp_path / "map", map_id="m")
    w = h = 256
    K = ig.K().copy()
    K[:2] *= w / ig.width
    for i, pose in enumerate([T, back, T]):
        md.add_keyframe(np.zeros((h, w, 3), np.uint8), np.ones((h, w), np.float32), K, pose, stamp_ns=i + 1)
    gid = str(ep.goal_object_id)
    v = object_views(scene, tmp_path / "map", [gid])[gid]
    assert v["keyframes"] == 2  # the two that look at it, not the one turned away
    cam = T[:3, 3]
    obj = next(o for o in scene.objects if str(o.id) == gid)
    d = float(np.linalg.norm((np.asarray(obj.bbox_min) + np.asarray(obj.bbox_max)) / 2 - cam))
    assert abs(v["dist_m_min"] - d) < 1e-6 and 0 < v["max_px_share"] <= 1


def test_the_cause_of_a_lost_instance():
    assert failure_cause(1.0, 0, False, None) == "ok"
    assert failure_cause(0.0, 0, True, None) == "not seen"
    assert failure_cause(0.0, 5, False, None) == "category"
    assert failure_cause(0.0, 5, True, None) == "no region"
    assert failure_cause(0.0, 5, True, 2) == "ranked"
