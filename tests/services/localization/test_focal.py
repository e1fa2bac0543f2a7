"""Goal images of unknown field of view: the focal length from 2-D/3-D correspondences with outliers, and
through the localizer (no hfov given: a first pass, the focal length from its correspondences, a second)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.localization.errors import InvalidInputError
from services.localization.focal import estimate_focal, focal_of_hfov
from services.localization.focal_search import localize_with_fov

W, H = 640, 480


def _scene(f: float, n: int, noise_px: float, outliers: float, seed: int):
    """World points seen by a known camera of focal ``f`` (px), pixels with noise, a share of them replaced
    by random pixels (wrong correspondences)."""
    rng = np.random.default_rng(seed)
    uv = np.stack([rng.uniform(0, W, n), rng.uniform(0, H, n)], 1)
    z = rng.uniform(1.0, 4.0, n)
    Xc = np.stack([(uv[:, 0] - (W - 1) / 2) / f * z, (uv[:, 1] - (H - 1) / 2) / f * z, z], 1)
    R = Rotation.from_euler("xyz", rng.uniform(-1, 1, 3)).as_matrix()
    C = rng.uniform(-2, 2, 3)
    Xw = Xc @ R.T + C
    px = uv + rng.normal(0, noise_px, (n, 2))
    k = int(outliers * n)
    px[:k] = np.stack([rng.uniform(0, W, k), rng.uniform(0, H, k)], 1)
    return Xw, px, C


@pytest.mark.parametrize("hfov,noise,outliers,seed", [(57.4, 1.0, 0.3, 0), (40.0, 2.0, 0.4, 1), (95.0, 1.0, 0.3, 2),
                                                      (70.0, 4.0, 0.5, 3)])
def test_focal_search_recovers_a_known_focal_within_2_percent(hfov, noise, outliers, seed):
    f = focal_of_hfov(W, hfov)
    X, px, C = _scene(f, 250, noise, outliers, seed)
    est = estimate_focal(X, px, W, H, threshold_px=max(4.0, 3 * noise), seed=seed)
    assert est is not None
    assert abs(est.focal_px / f - 1) < 0.02, (est.focal_px, f)
    assert abs(est.hfov_deg - hfov) < 1.0
    assert np.linalg.norm(est.T[:3, 3] - C) < 0.1  # the pose comes with it
    assert est.inliers >= 0.8 * (1 - outliers) * 250


def test_no_support_is_none_and_bad_input_is_typed():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(100, 3)) + [0, 0, 4]
    px = np.stack([rng.uniform(0, W, 100), rng.uniform(0, H, 100)], 1)  # no relation to X
    assert estimate_focal(X, px, W, H, threshold_px=2.0, min_inliers=30) is None
    assert estimate_focal(X[:4], px[:4], W, H) is None
    with pytest.raises(InvalidInputError):
        estimate_focal(X, px[:50], W, H)
    with pytest.raises(InvalidInputError):
        estimate_focal(X, px, W, H, hfov_range=(120.0, 30.0))


def test_the_localizer_estimates_an_unknown_focal(sr, room_map, oracle, backbone, goal_views):
    from services.localization.config import FocalConfig
    from services.localization.methods import make_localizer
    from services.localization.mapstate import MapContext

    HFOV = sr.HFOV
    ctx = MapContext(room_map.path, room_map.settings)
    loc = make_localizer("gauscoremap", ctx, oracle, backbone, room_map.settings)
    _, T = goal_views[1][0]
    w = 320  # twice the keyframes' size: more goal patches
    rgb = sr.render_view(room_map.room.gmap, T, w, 240, HFOV)[0]
    given = localize_with_fov(loc, rgb, "chair", None, HFOV)
    assert given.details["focal"] == {"source": "caller", "hfov_deg": HFOV}
    cfg = FocalConfig(prior_hfov_deg=50.0, max_passes=3)  # 25 deg off the truth
    est = localize_with_fov(loc, rgb, "chair", None, None, None, cfg, gmap=ctx.gmap)
    foc = est.details["focal"]
    assert foc["source"] == "pose" and foc["prior_hfov_deg"] == 50.0 and foc["passes"]
    f_true = focal_of_hfov(w, HFOV)
    assert abs(focal_of_hfov(w, foc["hfov_deg"]) / f_true - 1) < 0.02, foc
    assert est.compute["localize_passes"] >= 2 and est.timings_ms["earlier_passes"] > 0
    e_given = np.linalg.norm(given.world_from_camera[:3, 3] - T[:3, 3])
    e_unknown = np.linalg.norm(est.world_from_camera[:3, 3] - T[:3, 3])
    assert e_unknown <= 1.5 * e_given + 0.05, (e_unknown, e_given)
    off = localize_with_fov(loc, rgb, "chair", None, None, None, FocalConfig(enabled=False))
    assert off.details["focal"]["source"] == "prior" and off.details["focal"]["hfov_deg"] == 60.0


def test_the_focal_search_runs_the_keyframe_stage_once_on_the_last_pass(room_map, oracle, backbone, goal_views):
    """The search's passes are the bare scorer method's; the keyframe stage (and ``+refine``) run once,
    at the chosen focal length."""
    from services.localization.config import FocalConfig
    from services.localization.keyframe_pose import KeyframePosedLocalizer
    from services.localization.methods import make_localizer
    from services.localization.mapstate import MapContext

    s = room_map.settings.model_copy(deep=True)
    s.keyframe_pose.enabled = True
    s.keyframe_pose.min_matching_pairs = 0.0  # the stage itself, not its gate (the room's keyframes barely match)
    ctx = MapContext(room_map.path, s)
    loc = make_localizer("gauscoremap+refine", ctx, oracle, backbone, s)
    assert isinstance(loc, KeyframePosedLocalizer)
    calls = []

    class Counting(KeyframePosedLocalizer):  # the real stage, its calls counted
        def pose_estimate(self, est, goal_rgb, hfov_deg=None, free_focal=False):
            calls.append(hfov_deg)
            assert free_focal  # the field of view was estimated: the stage solves it with its pose
            return super().pose_estimate(est, goal_rgb, hfov_deg, free_focal)

    loc.__class__ = Counting
    rgb, _ = goal_views[1][0]
    est = localize_with_fov(loc, rgb, "chair", None, None, None, FocalConfig(prior_hfov_deg=60.0), gmap=ctx.gmap)
    foc = est.details["focal"]
    assert est.compute["localize_passes"] >= 2 and foc["source"] == "pose"
    assert len(calls) == 1 and calls[0] is not None and abs(calls[0] - foc["prior_hfov_deg"]) > 1e-6, calls
    assert est.method == "gauscoremap+refine" and "refine" in est.details and "keyframe_pose" in est.details
