"""Goals without a category (Instance ImageNav): every category's regions and attention-peak regions
compete in one sparse-ray pass (``OpenCategoryConfig``), so a wrong top guess of the classifier does
not decide the object."""

from __future__ import annotations

import numpy as np
import pytest

from services.localization.errors import InvalidInputError
from services.localization.methods import make_localizer
from services.localization.mapstate import MapContext
from services.localization.open_category import attention_peaks, ball_region_ids, combined_scores, excess_weights
from shared.encoders.base import Classification
from shared.encoders.oracle import OracleEncoder

HFOV = 75.0


# ------------------------------------------------------------------------------------------ pure parts
def test_attention_peaks_finds_separate_objects_best_first():
    rng = np.random.default_rng(0)
    a = rng.normal([1.0, 1.0, 0.5], 0.1, (300, 3))
    b = rng.normal([4.0, 3.0, 0.5], 0.1, (300, 3))
    bg = rng.uniform([0, 0, 0], [5, 4, 2], (600, 3))
    P = np.concatenate([a, b, bg])
    w = np.concatenate([np.full(300, 1.0), np.full(300, 0.5), np.full(600, 0.01)])
    pk = attention_peaks(P, w, cell=0.5, count=3, min_separation=1.2)
    assert len(pk) == 3
    assert np.linalg.norm(pk[0][:2] - [1.0, 1.0]) < 0.2  # the heavier object first
    assert np.linalg.norm(pk[1][:2] - [4.0, 3.0]) < 0.2
    for i in range(3):  # never two peaks closer than the separation
        for j in range(i):
            assert np.linalg.norm(pk[i][:2] - pk[j][:2]) >= 1.2 - 0.75  # cell centres apart; means within a cell
    assert abs(pk[0][2] - 0.5) < 0.15  # the height is the points' (weighted) mean
    assert attention_peaks(P, np.zeros(len(P)), 0.5, 3, 1.2) == []
    assert attention_peaks(P, w, 0.5, 0, 1.2) == []
    with pytest.raises(InvalidInputError):
        attention_peaks(P, -w, 0.5, 3, 1.2)
    with pytest.raises(InvalidInputError):
        attention_peaks(P[:, :2], w, 0.5, 3, 1.2)
    with pytest.raises(InvalidInputError):
        attention_peaks(P, w, 0.0, 3, 1.2)


def test_excess_weights_let_a_small_well_matched_object_outpeak_a_big_surface():
    rng = np.random.default_rng(1)
    wall = rng.uniform([0, 0, 0.2], [1, 4, 2.0], (2000, 3))  # many average rays
    obj = rng.normal([3.0, 2.0, 0.4], 0.05, (20, 3))  # a few good ones
    P = np.concatenate([wall, obj])
    s = np.concatenate([rng.uniform(0.4, 0.6, 2000), np.full(20, 0.9)])
    plain = attention_peaks(P, excess_weights(s, 0.0), 0.5, 1, 1.2)
    top = attention_peaks(P, excess_weights(s, 0.95), 0.5, 1, 1.2)
    assert plain[0][0] < 1.5  # the summed plain scores peak on the wall
    assert np.linalg.norm(top[0][:2] - [3.0, 2.0]) < 0.1  # above the 95th percentile only the object counts
    w = excess_weights(s, 0.95)
    assert np.all(w >= 0) and np.count_nonzero(w) <= 0.05 * len(s) + 1
    assert np.array_equal(excess_weights(np.array([-1.0, 2.0]), 0.0), [0.0, 2.0])  # 0: the plain scores, clipped
    assert excess_weights(np.zeros(0), 0.95).size == 0
    for bad in (1.0, -0.1):
        with pytest.raises(InvalidInputError):
            excess_weights(s, bad)
    with pytest.raises(InvalidInputError):
        excess_weights(np.array([np.nan]), 0.5)


def test_ball_region_and_combined_scores():
    P = np.array([[0, 0, 0.0], [0, 0, 0.5], [0.3, 0, 0.5], [2, 0, 0.5]])
    assert ball_region_ids(P, [0, 0, 0.4], 0.5).tolist() == [0, 1, 2]
    assert ball_region_ids(P, [0, 0, 0.4], 0.5, min_z=0.05).tolist() == [1, 2]  # the floor is left out
    assert ball_region_ids(P, [0, 0, 0.4], 0.5, valid=np.array([1, 0, 1, 1], bool)).tolist() == [0, 2]
    # the prior can overturn the shares, power 0 ignores it
    s = combined_scores(np.array([0.5, 0.3, 0.2]), np.array([0.1, 0.8, 0.1]), 1.0)
    assert int(np.argmax(s)) == 1 and abs(s.sum() - 1) < 1e-12
    s0 = combined_scores(np.array([0.5, 0.3, 0.2]), np.array([0.1, 0.8, 0.1]), 0.0)
    assert np.allclose(s0, [0.5, 0.3, 0.2])
    assert np.allclose(combined_scores(np.zeros(2), np.ones(2), 1.0), [0.5, 0.5])
    with pytest.raises(InvalidInputError):
        combined_scores(np.ones(2), np.ones(3), 1.0)


# --------------------------------------------------------------------------------- on the synthetic room
class WrongGuessOracle(OracleEncoder):
    """The oracle's map features and queries, with the classifier of a closed-vocabulary model that
    reads the chair in the goal image as a table (a fake of the classifier only: the map, the
    lifted field, the regions and the ray scorer are the real ones)."""

    def classify(self, rgb, *, semantic=None, vocabulary=None):
        return Classification(category="table", scores={"table": 0.6, "chair": 0.3, "wall": 0.1}, source="model")


@pytest.fixture(scope="module")
def wrong(oracle):
    enc = WrongGuessOracle(oracle.class_names)
    assert enc.identity == oracle.identity  # the same encoder for the lifted field
    return enc


def _settings(room_map, **open_cfg):
    s = room_map.settings.model_copy(deep=True)
    s.open_category.categories = ("chair", "table")
    for k, v in open_cfg.items():
        setattr(s.open_category, k, v)
    return s


def _box(room, label, margin):
    lo, hi = (np.asarray(v, float) for v in room.objects[label])
    return lo - margin, hi + margin


def _on(p, box):
    return bool(np.all(p[:2] >= box[0][:2]) and np.all(p[:2] <= box[1][:2]))


def test_wrong_top_guess_still_finds_the_right_chair(room_map, wrong, backbone, goal_views):
    ctx = MapContext(room_map.path, room_map.settings)
    room = room_map.room
    for label in (1, 2):
        rgb, _ = goal_views[label][0]
        # the paper's path bets on the classifier's top-1 ("table"): the table's region wins
        paper = make_localizer("gauscoremap", ctx, wrong, backbone, _settings(room_map, enabled=False)).localize(
            rgb, None, hfov_deg=HFOV)
        assert paper.category == "table" and paper.details["category_source"] == "model"
        assert _on(paper.target_position, _box(room, 3, 0.25))
        # every category's regions scored together (no peak regions here): the chair the image shows
        est = make_localizer("gauscoremap", ctx, wrong, backbone, _settings(room_map, peaks=0)).localize(
            rgb, None, hfov_deg=HFOV)
        assert est.category == "chair" and est.details["category_source"] == "regions"
        assert est.details["classifier_category"] == "table" and est.details["winner_kind"] == "semantic"
        assert _on(est.target_position, _box(room, label, 0.25))
        other = 3 - label
        assert not _on(est.target_position, _box(room, other, 0.0))
        # candidates of both categories, unique ids, combined scores summing to 1
        cats = {c.category for c in est.candidates}
        assert cats == {"chair", "table"}
        assert len({c.region_id for c in est.candidates}) == len(est.candidates)
        assert abs(sum(c.geometric_score for c in est.candidates) - 1.0) < 1e-6
        assert est.region_id in {c.region_id for c in est.candidates}
        assert est.compute["regions"] == len(est.candidates) and est.compute["regions_peak"] == 0
        assert "fine_rays" not in est.timings_ms  # the coarse pass decides by default
        # with the fine pass (the best candidates scored again with more rays) the same chair
        fine = make_localizer("gauscoremap", ctx, wrong, backbone, _settings(room_map, peaks=0, fine_candidates=2)
                              ).localize(rgb, None, hfov_deg=HFOV)
        assert "fine_rays" in fine.timings_ms and _on(fine.target_position, _box(room, label, 0.25))
        assert abs(sum(c.geometric_score for c in fine.candidates) - 1.0) < 1e-6
        # the caller's category keeps the paper's path (no open selection)
        given = make_localizer("gauscoremap", ctx, wrong, backbone, _settings(room_map)).localize(
            rgb, "chair", hfov_deg=HFOV)
        assert given.details["category_source"] == "caller" and "winner_kind" not in given.details
        assert all(c.category is None for c in given.candidates)


def test_default_open_selection_with_peak_regions(room_map, wrong, backbone, goal_views):
    ctx = MapContext(room_map.path, room_map.settings)
    room = room_map.room
    rgb, _ = goal_views[2][1]
    est = make_localizer("gauscoremap", ctx, wrong, backbone, _settings(room_map)).localize(rgb, None, hfov_deg=HFOV)
    assert est.compute["regions_peak"] >= 1 and "peak_rays" in est.timings_ms
    kinds = {c.kind for c in est.candidates}
    assert kinds == {"semantic", "peak"}
    assert _on(est.target_position, _box(room, 2, 0.25))
    # the goal's category: the winning region's, else (a peak won) the classifier's
    assert est.category == ("chair" if est.details["winner_kind"] == "semantic" else "table")
    # a well-supported camera's target is its image centre's surface; else a peak region's is where the
    # image looks, a semantic region's the visible part of the region
    if est.details.get("pnp_inliers", 0) >= room_map.settings.rays.target_centre_min_inliers:
        assert est.details["target_rule"] == "image_centre"
    else:
        assert est.details["target_rule"] in ({"gaze_point"} if est.details["winner_kind"] == "peak"
                                              else {"region_in_view", "region"})
    assert est.to_dict()["candidates"][0]["kind"] in ("semantic", "peak")


def test_candidates_keep_their_category_and_kind_on_the_bus(room_map, wrong, backbone, goal_views):
    from services.localization.node import estimate_message
    from shared import codec
    from shared.messages import GoalQuery, TargetEstimate

    ctx = MapContext(room_map.path, room_map.settings)
    rgb, _ = goal_views[2][1]
    est = make_localizer("gauscoremap", ctx, wrong, backbone, _settings(room_map)).localize(rgb, None, hfov_deg=HFOV)
    msg = codec.decode(codec.encode(estimate_message(GoalQuery(request_id="r", map_id="m", image=rgb), est)),
                       TargetEstimate)
    assert [(c.category, c.kind) for c in msg.candidates] == [(c.category, c.kind) for c in est.candidates]
    assert {c.kind for c in msg.candidates} == {"semantic", "peak"}


def test_ball_region_ids_from_a_tree_equal_the_scan():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(2)
    P = rng.uniform(-2, 2, size=(5000, 3))
    valid = rng.random(5000) > 0.1
    tree = cKDTree(P)
    for c in rng.uniform(-1, 1, size=(10, 3)) + [0, 0, 0.5]:
        for kw in ({}, {"min_z": 0.0}, {"valid": valid}):
            a = ball_region_ids(P, c, 0.7, **kw)
            assert a.size > 0 and np.array_equal(a, ball_region_ids(P, c, 0.7, tree=tree, **kw))
