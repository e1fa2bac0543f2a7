"""The focal search of a goal image whose field of view is unknown (beyond the paper): passes of the
localizer, the focal length estimated between them from the pose's correspondences
(:mod:`services.localization.focal`), the keyframe stage and the refinement once on the last pass."""

from __future__ import annotations

import time

import numpy as np

from services.localization.focal import FOV_SOURCES, FocalEstimate, estimate_focal, focal_by_render, focal_of_hfov, hfov_of_focal

def _cell_px(pixels: np.ndarray) -> float:
    """The goal patches' grid spacing (px) from their pixel centres ``[P, 2]``."""
    xs = np.unique(np.round(np.asarray(pixels, np.float64)[:, 0], 3))
    return float(np.median(np.diff(xs))) if xs.size > 1 else 16.0


def focal_from_estimate(est, width: int, height: int, cfg, seed: int = 0) -> FocalEstimate | None:
    """:func:`estimate_focal` on the correspondences ``est`` (an ``Estimate``) was posed from, with the
    settings of ``cfg`` (``FocalConfig``); None without correspondences or support."""
    if est.correspondences is None:
        return None
    px, X, conf = est.correspondences
    return estimate_focal(X, px, width, height, hfov_range=tuple(cfg.hfov_range_deg), steps=cfg.steps,
                          threshold_px=cfg.threshold_cells * _cell_px(px), min_inliers=cfg.min_inliers, conf=conf,
                          min_conf_quantile=cfg.min_conf_quantile, seed=seed)


def _layers(loc):
    """(keyframe stage or None, refinement or None, the base localizer) of a localizer as
    ``localizer.make_localizer`` stacks them."""
    from services.localization.keyframe_pose import KeyframePosedLocalizer
    from services.localization.localizer import RefinedLocalizer

    kp = loc if isinstance(loc, KeyframePosedLocalizer) else None
    mid = loc.base if kp is not None else loc
    ref = mid if isinstance(mid, RefinedLocalizer) else None
    return kp, ref, (mid.base if ref is not None else mid)


def localize_with_fov(loc, goal_rgb, category=None, robot_pose=None, hfov_deg: float | None = None,
                      hfov_source: str | None = None, cfg=None, *, oracle_position=None, gmap=None):
    """``loc.localize`` (any ``Localizer``) of a goal image whose field of view may be unknown.

    ``hfov_deg`` given: it is used (``hfov_source``: ``caller`` by default, or ``exif``). Unknown
    (``None``) and ``cfg.enabled`` (``FocalConfig``) with a localizer that reports its correspondences
    (the scorer methods): the first pass of the base method (no refinement, no keyframe stage) at
    ``cfg.prior_hfov_deg``, the focal length estimated from its correspondences
    (:func:`focal_from_estimate`) and, with the map ``gmap`` and ``cfg.render_refine``, sharpened on
    the map rendered there (:func:`focal_by_render`), another pass with it and, while the estimate
    moves by more than ``cfg.rerun_change``, more, up to ``cfg.max_passes`` after the first. The
    refinement (``+refine``) and the keyframe stage run once, on the last pass, the stage solving the
    focal length with its pose (:func:`services.localization.focal.refine_focal` on the keyframes' matches; ``details["focal"]
    ["keyframe_hfov_deg"]``, the ``hfov_deg`` reported then). Otherwise the prior stands. Returns the
    estimate with ``details["focal"]``: ``source`` (one of :data:`FOV_SOURCES`), ``hfov_deg`` used and,
    for a search, each pass's estimate."""
    from services.localization.backbone import check_goal_rgb
    from services.localization.config import FocalConfig

    cfg = cfg or FocalConfig()
    if hfov_deg is not None:
        est = loc.localize(goal_rgb, category, robot_pose, hfov_deg, oracle_position=oracle_position)
        est.details["focal"] = {"source": hfov_source or "caller", "hfov_deg": float(hfov_deg)}
        return est
    rgb = check_goal_rgb(goal_rgb)
    H, W = rgb.shape[:2]
    kp, ref, inner = _layers(loc)
    hf = float(cfg.prior_hfov_deg)
    est = inner.localize(rgb, category, robot_pose, hf, oracle_position=oracle_position)
    info: dict = {"source": "prior", "prior_hfov_deg": hf, "passes": []}
    earlier_ms, search_ms, passes = 0.0, 0.0, 1
    if not cfg.enabled:
        info["why"] = "the focal search is off (FocalConfig.enabled)"
    elif est.correspondences is None:
        info["why"] = f"method {est.method} reports no correspondences to estimate the focal length from"
    else:
        f_cur = focal_of_hfov(W, hf)
        for k in range(cfg.max_passes):
            t = time.perf_counter()
            fe = focal_from_estimate(est, W, H, cfg, seed=k)
            search_ms += (time.perf_counter() - t) * 1e3
            if fe is None:
                info.setdefault("why", "too little support for a focal length (FocalConfig.min_inliers)")
                break
            row = fe.to_dict()
            if cfg.render_refine and gmap is not None:
                t = time.perf_counter()
                fr = focal_by_render(gmap, rgb, fe, cfg)
                search_ms += (time.perf_counter() - t) * 1e3
                row["render"] = None if fr is None else fr.to_dict()
                if fr is not None:
                    fe = fr
            info["passes"].append(row)
            if k > 0 and abs(fe.focal_px - f_cur) / f_cur < cfg.rerun_change:
                break
            earlier_ms += est.timings_ms.get("total", 0.0)
            est = inner.localize(rgb, category, robot_pose, fe.hfov_deg, oracle_position=oracle_position)
            hf, f_cur, passes = fe.hfov_deg, fe.focal_px, passes + 1
            info["source"] = "pose"
    # every pass's work counts
    est.timings_ms["focal_search"] = search_ms
    est.timings_ms["earlier_passes"] = earlier_ms
    est.timings_ms["total"] = est.timings_ms.get("total", 0.0) + earlier_ms + search_ms
    est.compute["localize_passes"] = passes
    info["hfov_deg"] = float(hf)
    est.details["focal"] = info
    if ref is not None:
        est = ref.refine_estimate(est, rgb, hf)
    if kp is not None:
        est = kp.pose_estimate(est, rgb, hf, free_focal=info["source"] == "pose")
        m = kp.last_matches
        if info["source"] == "pose" and m is not None:  # the keyframes' matches pinned the focal length
            info["keyframe_hfov_deg"] = round(hfov_of_focal(W, float(m.K[0, 0])), 3)
            info["hfov_deg"] = hfov_of_focal(W, float(m.K[0, 0]))
    return est


__all__ = ["focal_from_estimate", "localize_with_fov"]
