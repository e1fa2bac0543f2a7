"""The GaussNav-style peer and the retrieval floor on the synthetic room's map."""

from __future__ import annotations

import numpy as np
import pytest

from services.localization.methods import make_localizer
from services.localization.mapstate import MapContext
from services.localization.peers import detect, match, pnp_pose
from shared.geometry import look_at, rotation_angle_deg

HFOV = 75.0


@pytest.fixture(scope="module")
def ctx(room_map):
    return MapContext(room_map.path, room_map.settings)


def _inside(p, lo, hi, m=0.2):
    return bool(np.all(p >= np.asarray(lo) - m) and np.all(p <= np.asarray(hi) + m))


def test_feature_matching_and_pnp_recover_a_nearby_pose(sr, room_map):
    g = room_map.room.gmap
    T_view = look_at([2.0, 2.0, 1.3], [4.5, 2.8, 0.6])
    T_goal = look_at([2.3, 1.7, 1.2], [4.5, 2.8, 0.5])
    rgb_v, depth_v, K = sr.render_view(g, T_view, 160, 120, HFOV)
    rgb_g, _, _ = sr.render_view(g, T_goal, 160, 120, HFOV)
    fg, fv = detect(rgb_g, "sift", 320), detect(rgb_v, "sift", 320)
    pa, pb, n_ratio = match(fg, fv, 0.8, 4.0)
    assert len(pa) >= 12 and n_ratio >= len(pa)
    T, n_in = pnp_pose(pa, pb, depth_v, K, T_view, K, ransac_px=4.0)
    assert T is not None and n_in >= 12
    assert np.linalg.norm(T[:3, 3] - T_goal[:3, 3]) < 0.1
    assert rotation_angle_deg(T[:3, :3], T_goal[:3, :3]) < 3.0
    # an unrelated image (noise) gives no geometrically consistent matches
    noise = np.random.default_rng(0).integers(0, 255, rgb_g.shape, dtype=np.uint8)
    pa2, _, _ = match(detect(noise, "sift", 320), fv, 0.8, 4.0)
    assert len(pa2) < 8


def test_gaussnav_picks_the_matching_instance_with_a_sane_pose(ctx, oracle, goal_views, room_map):
    room = room_map.room
    loc = make_localizer("gaussnav", ctx, oracle, None)
    correct = 0
    for label in (1, 2):
        for rgb, T_true in goal_views[label]:
            e = loc.localize(rgb, "chair", hfov_deg=HFOV)
            assert e.method == "gaussnav" and len(e.candidates) == 2
            assert e.compute["views_matched"] >= 2 and e.timings_ms["match"] > 0
            win = next(c for c in e.candidates if c.region_id == e.region_id)
            correct += _inside(np.asarray(win.centroid), *room.objects[label])
            # sane: a rotation, inside the room, at a plausible height, the target on the winning region
            R = e.world_from_camera[:3, :3]
            assert np.allclose(R @ R.T, np.eye(3), atol=1e-6)
            p = e.world_from_camera[:3, 3]
            assert -0.5 < p[0] < 6.5 and -0.5 < p[1] < 4.5 and 0.0 < p[2] < 2.6
            assert np.linalg.norm(e.target_position - np.asarray(win.centroid)) < 0.8
    assert correct >= 3, f"GaussNav matched the right chair for {correct} of 4 novel goal views"


def test_retrieval_returns_the_nearest_keyframe_pose(sr, ctx, oracle, backbone, room_map):
    loc = make_localizer("retrieval", ctx, oracle, backbone)
    infos = ctx.keyframe_infos
    hits = 0
    for k in (2, 9, 15):
        kf = ctx.md.keyframe(infos[k].id)
        e = loc.localize(kf.rgb, "chair", hfov_deg=HFOV)
        hits += int(e.details["keyframe"] == kf.id)
        assert e.compute["descriptor_comparisons"] == len(infos)
    assert hits == 3  # a keyframe's own image retrieves itself
    # a goal 15 cm beside keyframe 9 (same view direction) retrieves a pose close to it
    T9 = infos[9].world_from_camera.copy()
    T = T9.copy()
    T[:3, 3] += 0.15 * T9[:3, 0]
    rgb, _, _ = sr.render_view(room_map.room.gmap, T, 160, 120, HFOV)
    e = loc.localize(rgb, "chair", hfov_deg=HFOV)
    assert np.linalg.norm(e.world_from_camera[:3, 3] - T[:3, 3]) < 1.0
    assert rotation_angle_deg(e.world_from_camera[:3, :3], T[:3, :3]) < 30.0
    assert 0.0 <= e.confidence <= 1.0 and np.all(np.isfinite(e.target_position))
