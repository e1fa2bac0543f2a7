"""``gsm eval mapgap``'s evidence: which keyframes of a map see a goal object, and the cause it names."""

from __future__ import annotations

import numpy as np

from services.eval.mapgap import candidate_rows, failure_cause, object_views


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
    assert failure_cause(0.0, 5, True, 0, winner_on_goal=True) == "target"


def test_candidate_rows_rank_by_selection_score_and_mark_the_goal_and_the_winner():
    from services.localization.interface import CandidateScore, Estimate
    from services.sim import HomeConfig, generate_home, sample_episodes

    scene = generate_home(11, HomeConfig(rooms=2, area_m2=30.0))
    ep = sample_episodes(scene, count=1, seed=11).episodes[0]
    obj = next(o for o in scene.objects if str(o.id) == str(ep.goal_object_id))
    on = (np.asarray(obj.bbox_min) + np.asarray(obj.bbox_max)) / 2
    off = on + np.array([5.0, 5.0, 0.0])
    cands = [CandidateScore(region_id=i, centroid=c, extent=np.ones(3), n_gaussians=10 * (i + 1), semantic_score=0.5,
                            geometric_score=s, category="chair", kind="semantic")
             for i, (c, s) in enumerate([(off, 0.2), (on, 0.5), (off, 0.3)])]
    est = Estimate(method="gauscoremap", category="chair", world_from_camera=np.eye(4), target_position=off,
                   confidence=0.5, region_id=1, candidates=cands)
    rows = candidate_rows(scene, ep, est)
    assert [r["id"] for r in rows] == [1, 2, 0]  # best selection score first
    assert [r["on_goal"] for r in rows] == [True, False, False]
    assert [r["winner"] for r in rows] == [True, False, False]
