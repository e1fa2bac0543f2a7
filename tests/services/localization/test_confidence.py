"""The calibrated confidence: reliability bins, expected calibration error and the logistic fit on hand-built
cases, the model file, and what an estimate gets."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.localization.confidence import (
    FEATURES, LOW_CONFIDENCE, MODEL_PATH, ConfidenceModel, expected_calibration_error, fit_logistic, reliability,
)
from services.localization.errors import InvalidInputError


def test_reliability_and_ece_by_hand():
    p = np.array([0.1] * 5 + [0.9] * 5)
    y = np.array([0, 0, 0, 0, 1, 1, 1, 1, 1, 0])
    rows = reliability(p, y, bins=5)
    assert [r["n"] for r in rows] == [5, 5]  # empty bins are left out
    assert rows[0]["bin"] == [0.0, 0.2] and rows[0]["mean_confidence"] == pytest.approx(0.1)
    assert rows[0]["observed"] == pytest.approx(0.2) and rows[1]["observed"] == pytest.approx(0.8)
    assert expected_calibration_error(p, y, 5) == pytest.approx(0.1)
    # perfectly calibrated, and 1.0 falls in the last (closed) bin
    assert expected_calibration_error(np.array([0.0, 0.0, 1.0, 1.0]), np.array([0, 0, 1, 1]), 5) == 0.0
    assert reliability(np.array([1.0]), np.array([1]), 5)[0]["bin"] == [0.8, 1.0]
    # always 0.5 on a 50 % outcome is calibrated (and useless: that is what the table's bins show)
    assert expected_calibration_error(np.full(4, 0.5), np.array([0, 1, 0, 1])) == 0.0
    with pytest.raises(InvalidInputError):
        reliability(np.zeros(3), np.zeros(2))


def test_the_fit_recovers_a_known_logistic_model_and_is_calibrated():
    rng = np.random.default_rng(0)
    n = 4000
    X = rng.normal(size=(n, len(FEATURES))) * 2.0 + 1.0
    w = np.array([1.0, -0.5, 0.0, 0.0, 0.8, 0.0, 0.3])
    y = (rng.uniform(size=n) < 1 / (1 + np.exp(-(X - 1.0) @ w - 0.4))).astype(float)
    m = fit_logistic(X, y, l2=1.0)
    assert np.allclose(m.coef / m.scale, w, atol=0.1), m.coef / m.scale  # coefficients of the raw features
    p = m.predict(X)
    assert expected_calibration_error(p, y, 10) < 0.03
    # a round trip through the JSON file keeps the predictions
    m2 = ConfidenceModel.from_dict(json.loads(json.dumps(m.to_dict())))
    assert np.allclose(m2.predict(X), p)
    with pytest.raises(InvalidInputError):
        fit_logistic(X, np.ones(n))  # one class only
    with pytest.raises(InvalidInputError):
        fit_logistic(X[:, :3], y)


def test_the_shipped_model_is_fitted_and_sane():
    m = ConfidenceModel.load(MODEL_PATH)
    assert m.features == FEATURES and m.meta["fitted_at_commit"] and m.meta["n"] > 20
    assert m.meta["ece_leave_one_home_out"] < 0.2
    i = {f: k for k, f in enumerate(m.features)}
    # more agreeing patches and a render that looks like the goal raise the confidence
    assert m.coef[i["render_ncc"]] > 0 and m.coef[i["inliers"]] + m.coef[i["inlier_share"]] > 0


def test_an_estimate_gets_the_probability_and_a_reason_when_low(sr, room_map, oracle, backbone, goal_views):
    from services.localization.confidence import apply_confidence, confidence_features
    from services.localization.methods import make_localizer
    from services.localization.mapstate import MapContext
    from shared.geometry import intrinsics_from_hfov

    HFOV = sr.HFOV
    ctx = MapContext(room_map.path, room_map.settings)
    loc = make_localizer("gauscoremap", ctx, oracle, backbone, room_map.settings)
    rgb, T = goal_views[1][0]
    est = loc.localize(rgb, "chair", None, HFOV)
    K = intrinsics_from_hfov(rgb.shape[1], rgb.shape[0], HFOV)
    f = confidence_features(est, K, rgb.shape[1], rgb.shape[0], ctx.gmap, rgb)
    assert set(f) == set(FEATURES) and all(np.isfinite(v) for v in f.values())
    assert 0 < f["inlier_share"] <= 1 and -1 <= f["render_ncc"] <= 1
    # a model that finds every estimate doubtful: the reason names what lowered it
    doubt = ConfidenceModel(np.ones(len(FEATURES)), -20.0, np.zeros(len(FEATURES)), np.ones(len(FEATURES)),
                            meta={"fitted_at_commit": "test"})
    heur = est.confidence
    apply_confidence(est, K, rgb, ctx.gmap, doubt)
    c = est.details["confidence"]
    assert est.confidence < LOW_CONFIDENCE and c["heuristic"] == heur and "keep exploring" in c["reason"]
    # the peer methods report no correspondences: their heuristic stands, the details say so
    peer = make_localizer("retrieval", ctx, oracle, backbone, room_map.settings).localize(rgb, "chair", None, HFOV)
    before = peer.confidence
    apply_confidence(peer, K, rgb, ctx.gmap, doubt)
    assert peer.confidence == before and peer.details["confidence"]["model"] is None
