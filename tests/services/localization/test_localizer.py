"""The Localizer interface: method switches, typed errors, the target-position rule, the estimate's format."""

from __future__ import annotations

import numpy as np
import pytest

from services.localization.errors import InvalidInputError, UnknownCategoryError, UnreadableImageError
from services.localization.candidates import category_scores, global_regions
from services.localization.config import METHOD_NAMES
from services.localization.goal import goal_intrinsics
from services.localization.interface import Timer, UnknownMethodError
from services.localization.localizer import RefinedLocalizer
from services.localization.mapstate import MapContext
from services.localization.methods import METHODS, make_localizer, methods_needing, split_method
from services.localization.pose_stages import NO_LOCAL_DISTANCE_M, NO_LOCAL_HEIGHT_M
from services.localization.selection import Goal

HFOV = 75.0


@pytest.fixture(scope="module")
def ctx(room_map):
    return MapContext(room_map.path, room_map.settings)


def _box(room, label, margin=0.0):
    lo, hi = (np.asarray(v, float) for v in room.objects[label])
    return lo - margin, hi + margin


def _inside(p, box):
    return bool(np.all(p >= box[0]) and np.all(p <= box[1]))


def _region_of(est, room, label):
    """The candidate whose centroid lies in the object's box (None if none)."""
    box = _box(room, label, 0.2)
    hits = [c.region_id for c in est.candidates if _inside(np.asarray(c.centroid), box)]
    return hits[0] if hits else None


def test_unknown_method_and_bad_inputs_are_typed_errors(ctx, oracle, backbone, goal_views):
    with pytest.raises(UnknownMethodError) as ei:
        make_localizer("sixdgs-magic", ctx, oracle, backbone)
    assert "gauscoremap" in str(ei.value) and ei.value.code == "unknown_method"
    with pytest.raises(UnknownMethodError):
        methods_needing("nope")
    loc = make_localizer("gauscoremap", ctx, oracle, backbone)
    rgb, _ = goal_views[1][0]
    with pytest.raises(UnreadableImageError):
        loc.localize(rgb.astype(np.float32), "chair")
    with pytest.raises(UnreadableImageError):
        loc.localize(rgb[:8, :8], "chair")
    with pytest.raises(UnknownCategoryError):
        loc.localize(rgb, "spaceship")
    with pytest.raises(InvalidInputError):
        loc.localize(rgb, "chair", hfov_deg=190.0)
    with pytest.raises(InvalidInputError):  # the oracle cannot classify an RGB image: the caller must say
        loc.localize(rgb, None, hfov_deg=HFOV)
    with pytest.raises(InvalidInputError):  # gt_region without its oracle
        make_localizer("gt_region", ctx, oracle, backbone).localize(rgb, "chair", hfov_deg=HFOV)
    assert set(METHODS) >= {"gauscoremap", "no_global", "no_local", "no_finetune", "gt_region", "gaussnav", "retrieval"}
    assert tuple(METHODS) == METHOD_NAMES  # the user-facing names (config) are the table's


def test_ablation_switches_select_different_paths(ctx, oracle, backbone, goal_views, room_map):
    rgb, T_true = goal_views[2][0]
    room = room_map.room
    out = {m: make_localizer(m, ctx, oracle, backbone).localize(rgb, "chair", hfov_deg=HFOV,
                                                                  robot_pose=np.array([3.0, 2.0, 0.0]),
                                                                  oracle_position=np.mean(_box(room, 2), axis=0))
           for m in ("gauscoremap", "no_global", "no_local", "no_finetune", "gt_region")}
    for m, e in out.items():
        assert e.method == m and e.category == "chair"
        assert np.allclose(e.world_from_camera[:3, :3] @ e.world_from_camera[:3, :3].T, np.eye(3), atol=1e-6)
        assert 0.0 <= e.confidence <= 1.0 and np.all(np.isfinite(e.target_position))
    g = out["gauscoremap"]
    # two chair regions found by global scoring, each scored by the sparse ray pass
    assert len(g.candidates) == 2 and all(c.geometric_score is not None for c in g.candidates)
    assert abs(sum(c.geometric_score for c in g.candidates) - 1.0) < 1e-6
    assert g.region_id in {c.region_id for c in g.candidates}
    assert {"patches", "sparse_rays", "dense_rays"} <= set(g.timings_ms)
    # the category's regions are computed once per map and category, then cached
    assert {"semantic_scores", "global_scoring"} <= set(g.timings_ms) or "global_cached" in g.timings_ms
    assert "global_cached" in out["gt_region"].timings_ms
    assert "pnp" in g.timings_ms or "triangulate" in g.timings_ms
    # without global scoring: no regions, rays over the whole map, the target is where the image looks
    ng = out["no_global"]
    assert ng.region_id is None and ng.candidates == [] and "sparse_rays" not in ng.timings_ms
    assert "semantic_scores" not in ng.timings_ms and "global_cached" not in ng.timings_ms
    assert ng.details["target_rule"] == "gaze_point"
    # without local scoring: no network at all; the best semantic region, seen from the robot's side
    nl = out["no_local"]
    assert "patches" not in nl.timings_ms and "dense_rays" not in nl.timings_ms
    # the best semantic region: global scoring's first candidate (ranked by GlobalScoringConfig.rank_regions_by)
    assert nl.region_id == g.candidates[0].region_id
    eye = nl.world_from_camera[:3, 3]
    assert eye[2] == pytest.approx(NO_LOCAL_HEIGHT_M)
    assert np.linalg.norm(eye[:2] - nl.target_position[:2]) == pytest.approx(NO_LOCAL_DISTANCE_M)
    to_robot = np.array([3.0, 2.0]) - nl.target_position[:2]
    assert np.dot(eye[:2] - nl.target_position[:2], to_robot) > 0  # on the robot's side
    view = nl.target_position - eye
    assert np.dot(nl.world_from_camera[:3, 2], view / np.linalg.norm(view)) > 0.999  # optical axis at the target
    # without fine-tuning: the same stages with the initial weights -> other ray scores
    nf = out["no_finetune"]
    shared = {"semantic_scores", "graph", "global_scoring", "global_cached"}
    assert set(nf.timings_ms) - shared == set(g.timings_ms) - shared
    assert not np.allclose(nf.geometric_scores, g.geometric_scores)
    assert [c.geometric_score for c in nf.candidates] != [c.geometric_score for c in g.candidates]
    # the oracle region: the candidate that holds the oracle position, whatever the network says
    gt = out["gt_region"]
    assert gt.region_id == _region_of(g, room, 2)
    assert "sparse_rays" not in gt.timings_ms
    # a region's pose depends on the region alone: the selection's sparse pass (which gt_region skips)
    # does not move the dense pass's rays
    assert gt.region_id == g.region_id and np.array_equal(gt.world_from_camera, g.world_from_camera)


def test_target_position_rule(ctx, oracle, backbone, goal_views, room_map):
    """The target is the opacity-weighted centroid of the winning region's Gaussians inside the
    estimated camera's image (the part of the object the goal image shows); the region's centroid
    when the camera sees too few of them."""
    from services.localization.global_scoring import global_scoring
    from services.localization.rays import project_to_camera

    room = room_map.room
    for label in (1, 2):
        rgb, T_true = goal_views[label][1]
        e = make_localizer("gt_region", ctx, oracle, backbone).localize(
            rgb, "chair", hfov_deg=HFOV, oracle_position=np.mean(_box(room, label), axis=0))
        regions = global_scoring(category_scores(ctx, oracle, "chair", "cosine"), ctx.graph(),
                                 room_map.settings.global_scoring).regions
        r = next(r for r in regions if r.id == e.region_id)
        P = ctx.means[r.gaussian_ids]
        w = ctx.opacities[r.gaussian_ids]
        K = goal_intrinsics(rgb, HFOV)
        _, _, inside = project_to_camera(P, e.world_from_camera, K, rgb.shape[1], rgb.shape[0])
        if inside.sum() >= 10:
            expect, rule = np.average(P[inside], axis=0, weights=w[inside]), "region_in_view"
        else:
            expect, rule = np.average(P, axis=0, weights=w), "region"
        assert e.details["target_rule"] == rule
        assert np.allclose(e.target_position, expect, atol=1e-9)
        # either way the target lies on the goal object (its box, a few cm of Gaussian offsets)
        assert _inside(e.target_position, _box(room, label, 0.1))
        # and the estimate of the camera that saw it exactly would give the in-view rule
        _, _, seen = project_to_camera(P, T_true, K, rgb.shape[1], rgb.shape[0])
        assert seen.sum() >= 10


def test_a_well_supported_camera_takes_the_target_from_its_image_centre(ctx, oracle, backbone, goal_views, room_map):
    """With enough PnP inliers the target is the map's surface at the estimated camera's image centre
    (an image goal is taken of its object) and the region the chair candidate there; a weakly
    supported camera, or the setting off, leaves the selected region's rule."""

    room = room_map.room
    loc = make_localizer("gauscoremap", ctx, oracle, backbone)
    reach = room_map.settings.model_copy(deep=True)
    reach.rays.target_centre_snap_m = 0.3  # the chair regions hold the boxes' tops, the centre may see a side
    far = make_localizer("gauscoremap", ctx, oracle, backbone, reach)
    regions = global_regions(ctx, oracle, "chair", room_map.settings.global_scoring)[1].regions
    need = room_map.settings.rays.target_centre_min_inliers
    for label in (1, 2):
        rgb, T_true = goal_views[label][0]
        K = goal_intrinsics(rgb, HFOV)
        p, region = loc.target.centred(T_true, K, rgb.shape[1], rgb.shape[0], need, regions)
        assert _inside(p, _box(room, label, 0.1))
        assert region is None or _inside(region.centroid, _box(room, label, 0.2))
        p2, region = far.target.centred(T_true, K, rgb.shape[1], rgb.shape[0], need, regions)
        assert np.allclose(p2, p) and region is not None and _inside(region.centroid, _box(room, label, 0.2))
        assert loc.target.centred(T_true, K, rgb.shape[1], rgb.shape[0], need - 1, regions) is None
        assert loc.target.centred(T_true, K, rgb.shape[1], rgb.shape[0], None, regions) is None
        # through the pipeline: the rule follows the pose's support
        e = loc.localize(rgb, "chair", hfov_deg=HFOV)
        assert e.details["target_rule"] == ("image_centre" if e.details.get("pnp_inliers", 0) >= need
                                            else "region_in_view")
    off = room_map.settings.model_copy(deep=True)
    off.rays.target_centre_min_inliers = None
    e = make_localizer("gauscoremap", ctx, oracle, backbone, off).localize(goal_views[1][0][0], "chair", hfov_deg=HFOV)
    assert e.details["target_rule"] in ("region_in_view", "region")


def test_the_view_pass_reposes_on_what_the_region_pose_sees(ctx, oracle, backbone, goal_views, room_map):
    """After the region's PnP pose, one round of PnP on rays from the Gaussians that pose sees replaces
    it (RayConfig.view_passes); off, the region's pose stands and is the round's starting point."""
    from services.localization.refine import visible_gaussians

    rgb, _ = goal_views[1][0]
    on = make_localizer("gauscoremap", ctx, oracle, backbone).localize(rgb, "chair", hfov_deg=HFOV)
    off_s = room_map.settings.model_copy(deep=True)
    off_s.rays.view_passes = 0
    off = make_localizer("gauscoremap", ctx, oracle, backbone, off_s).localize(rgb, "chair", hfov_deg=HFOV)
    assert off.details["pose_solver"] == on.details["pose_solver"] == "pnp"
    assert "view_passes" not in off.details and "view_pass" not in off.timings_ms
    (row,) = on.details["view_passes"]
    assert "view_pass" in on.timings_ms and on.details["pnp_inliers_region"] == off.details["pnp_inliers"]
    K = goal_intrinsics(rgb, HFOV)
    rc = room_map.settings.rays
    assert row["gaussians"] == len(visible_gaussians(ctx.gmap, off.world_from_camera, K, rgb.shape[1], rgb.shape[0],
                                                     max_depth=rc.view_max_depth_m, long_side=rc.view_render_px,
                                                     depth_tol=rc.view_depth_tol_m))
    if "inliers" in row:  # the round's PnP found a pose: it replaced the region's
        assert on.details["pnp_inliers"] == row["inliers"]
        moved = np.linalg.norm(on.world_from_camera[:3, 3] - off.world_from_camera[:3, 3])
        assert moved == pytest.approx(row["moved_m"], abs=1e-3)
    else:
        assert row["result"].startswith(("kept", "too few")) and np.array_equal(on.world_from_camera,
                                                                                  off.world_from_camera)


def test_pnp_retries_other_thresholds_before_the_ray_intersection(ctx, oracle, backbone, goal_views, room_map):
    """A RANSAC threshold too tight for any consensus: the retry thresholds give the PnP pose; without
    them the ray intersection takes over and says why."""
    rgb, _ = goal_views[1][0]
    s = room_map.settings.model_copy(deep=True)
    s.rays.pnp_threshold_cells = (0.001,)
    s.rays.pnp_retry_threshold_cells = (1.5,)
    s.rays.view_passes = 0
    e = make_localizer("gauscoremap", ctx, oracle, backbone, s).localize(rgb, "chair", hfov_deg=HFOV)
    assert e.details["pose_solver"] == "pnp" and e.details["pnp_threshold_cells"] == 1.5
    s.rays.pnp_retry_threshold_cells = ()
    e = make_localizer("gauscoremap", ctx, oracle, backbone, s).localize(rgb, "chair", hfov_deg=HFOV)
    assert e.details["pose_solver"] == "rays" and "inliers" in e.details["pnp_fallback"]


def test_estimate_serialises_with_xyzw_quaternion(ctx, oracle, backbone, goal_views):
    from shared.geometry import quat_xyzw_to_rotmat

    rgb, _ = goal_views[1][0]
    e = make_localizer("gauscoremap", ctx, oracle, backbone).localize(rgb, "chair", hfov_deg=HFOV)
    d = e.to_dict()
    q = np.asarray(d["goal_camera"]["orientation_xyzw"])
    assert abs(np.linalg.norm(q) - 1) < 1e-9 and q[3] >= 0
    assert np.allclose(quat_xyzw_to_rotmat(q), e.world_from_camera[:3, :3], atol=1e-9)
    assert np.allclose(d["goal_camera"]["position"], e.world_from_camera[:3, 3])
    assert np.allclose(d["goal_camera"]["world_from_camera"], e.world_from_camera)
    assert d["region_id"] == e.region_id and len(d["candidates"]) == len(e.candidates)
    assert d["timings_ms"]["total"] > 0 and d["compute"]["rays_scored"] > 0
    import json

    json.dumps(d)


def test_refinement_is_a_method_suffix_and_a_setting(ctx, oracle, backbone, goal_views, room_map):
    """``<method>+refine`` wraps the method's estimate in the render-and-match refinement (its info in
    the details, a ``refine`` timing, the unrefined pose kept); ``RefineConfig.enabled`` refines the
    scorer methods without the suffix; the refined pose of a goal is no worse than the unrefined one."""
    from shared.geometry import rotation_angle_deg

    assert split_method("gauscoremap+refine") == ("gauscoremap", True) and split_method("gaussnav") == ("gaussnav", False)
    assert methods_needing("gauscoremap+refine") == methods_needing("gauscoremap")
    with pytest.raises(UnknownMethodError):
        make_localizer("magic+refine", ctx, oracle, backbone)
    rgb, T = goal_views[1][0]
    base = make_localizer("gauscoremap", ctx, oracle, backbone).localize(rgb, "chair", hfov_deg=HFOV)
    loc = make_localizer("gauscoremap+refine", ctx, oracle, backbone)
    assert isinstance(loc, RefinedLocalizer)
    e = loc.localize(rgb, "chair", hfov_deg=HFOV)
    assert e.method == "gauscoremap+refine" and "refine" in e.timings_ms and "iterations" in e.details["refine"]
    assert np.allclose(e.details["unrefined_world_from_camera"], base.world_from_camera)
    assert np.allclose(e.target_position, base.target_position)
    err = lambda M: np.linalg.norm(M[:3, 3] - T[:3, 3])  # noqa: E731
    if e.details["refine"]["accepted"]:
        assert err(e.world_from_camera) < err(base.world_from_camera) + 0.05
    else:
        assert np.array_equal(e.world_from_camera, base.world_from_camera)
    assert rotation_angle_deg(e.world_from_camera[:3, :3], T[:3, :3]) < 180
    s = room_map.settings.model_copy(deep=True)
    s.refine.enabled = True
    on = make_localizer("gauscoremap", ctx, oracle, backbone, s)
    assert isinstance(on, RefinedLocalizer) and on.method == "gauscoremap"
    assert not isinstance(make_localizer("retrieval", ctx, oracle, backbone, s), RefinedLocalizer)
    assert make_localizer("retrieval+refine", ctx, oracle, backbone, s).method == "retrieval+refine"


def test_the_map_floor_bounds_the_plausible_goal_cameras(ctx, oracle, backbone):
    assert abs(ctx.floor_z) < 0.03  # the synthetic room's floor is z = 0
    loc = make_localizer("gauscoremap", ctx, oracle, backbone, ctx.settings.model_copy(deep=True))
    lo, hi = loc.settings.rays.camera_height_range_m
    assert np.allclose(loc.pose.height_band(), (ctx.floor_z + lo, ctx.floor_z + hi))
    loc.settings.rays.camera_height_range_m = None
    assert loc.pose.height_band() is None


def test_verification_prefers_the_region_whose_pose_renders_like_the_goal(ctx, oracle, backbone, goal_views,
                                                                          room_map, monkeypatch):
    from services.localization.refine import render_similarity

    rgb, T_true = goal_views[1][0]
    _, T_other = goal_views[2][0]  # a view of the other chair: what a wrong region's pose shows
    settings = ctx.settings.model_copy(deep=True)
    settings.rays.verify_regions = 2
    loc = make_localizer("gauscoremap", ctx, oracle, backbone, settings)
    K = goal_intrinsics(rgb, HFOV)
    regions = global_regions(ctx, oracle, "chair", settings.global_scoring)[1].regions
    right, wrong = _region_of_regions(regions, room_map.room, 1), _region_of_regions(regions, room_map.room, 2)
    assert render_similarity(ctx.gmap, rgb, K, T_true) > render_similarity(ctx.gmap, rgb, K, T_other)

    def pose(timer, net, q, patches, pool, rng, compute, must_see=None, image_size=None, n_rays=None, quick=False):
        assert quick and n_rays == settings.rays.verify_dense_rays
        return (T_true if np.allclose(must_see, right.centroid) else T_other), None, {}

    monkeypatch.setattr(loc.pose, "pose", pose)
    net = loc.scoring.net()
    patches, q = loc.scoring.goal_patches(Timer(), net, rgb, K, {})
    stage = loc.selection.category  # the paper's selection among the category's regions

    def goal():
        return Goal(rgb, K, None, "chair", None, None, np.random.default_rng(0), Timer(), scoring=loc.scoring)

    g = goal()
    # the wrong chair's region has the (slightly) better share: verification overturns it
    score = {r.id: 0.01 for r in regions} | {wrong.id: 0.32, right.id: 0.30}
    got = stage.verify(g, net, q, patches, regions, score, loc.scoring.dense_pool)
    details, compute = g.details, g.compute
    assert got.id == right.id and compute["regions_verified"] == 2
    assert [d["region_id"] for d in details["verified"]] == [wrong.id, right.id]
    # a clear winner by share is not verified
    score = {r.id: 0.01 for r in regions} | {wrong.id: 0.6, right.id: 0.3}
    g = goal()
    assert stage.verify(g, net, q, patches, regions, score, loc.scoring.dense_pool).id == wrong.id
    assert g.details["verified"] == "skipped (clear winner)"


def _region_of_regions(regions, room, label):
    box = _box(room, label, 0.2)
    hits = [r for r in regions if _inside(np.asarray(r.centroid), box)]
    assert hits, f"no region on object {label}"
    return hits[0]


def test_the_dense_pool_is_the_grown_box_and_the_region(ctx, oracle, backbone):
    loc = make_localizer("gauscoremap", ctx, oracle, backbone, ctx.settings.model_copy(deep=True))
    P, m = ctx.means, loc.settings.rays.dense_margin
    regions = global_regions(ctx, oracle, "chair", loc.settings.global_scoring)[1].regions
    assert regions
    for r in regions:
        inside = np.all((P >= r.bbox_min - m) & (P <= r.bbox_max + m), axis=1)
        want = np.union1d(np.flatnonzero(inside), r.gaussian_ids)
        assert np.array_equal(loc.scoring.dense_pool(r), want)


def test_the_paper_preset_runs_the_papers_stages(ctx, oracle, backbone, goal_views, room_map):
    """The ``paper`` preset on the same map: the category's regions by share alone, the 6DGS line
    intersection for the pose, the region's part in view for the target, no final stages."""
    from services.localization.config import PRESETS

    s = room_map.settings.model_copy(deep=True)
    for section, values in PRESETS["paper"].items():
        for k, v in values.items():
            setattr(getattr(s, section), k, v)
    loc = make_localizer("gauscoremap", ctx, oracle, backbone, s)
    assert not isinstance(loc, RefinedLocalizer) and loc.method == "gauscoremap"
    rgb, _ = goal_views[2][0]
    e = loc.localize(rgb, "chair", hfov_deg=HFOV)
    assert e.details["pose_solver"] == "rays" and e.details["orientation"] == "mean_direction"
    assert "view_passes" not in e.details and "recast" not in e.timings_ms and "pnp" not in e.timings_ms
    assert e.details["target_rule"] in ("region_in_view", "region") and "winner_kind" not in e.details
    assert e.region_id in {c.region_id for c in e.candidates} and all(c.kind == "semantic" for c in e.candidates)
