"""Goal images of unknown field of view (beyond the paper): the focal length estimated with the pose.

A caller who gives no ``hfov_deg`` and whose photo carries no EXIF focal length (``shared.exif``, read at
the edges: CLI, gateway, encoded bytes) still gets the goal camera: the focal search
(:func:`services.localization.focal_search.localize_with_fov`) runs the localizer once at
``FocalConfig.prior_hfov_deg``, takes the 2-D/3-D correspondences its pose came from (each goal patch's
pixel and the attended surface point, ``Estimate.correspondences``), estimates the focal length from them
with the solvers here (:func:`estimate_focal`: PnP-RANSAC over a grid of fields of view, the best by
support, then Levenberg-Marquardt of pose and focal together on its inliers) and localizes again with
it. ``details["focal"]`` says where the field of view came from (``caller``, ``exif``, ``pose`` or
``prior`` when the search found too little support) and what it is.

Why two passes: the goal patches' bearings, which the scorer reads, and the PnP both depend on the
intrinsics, so the pose with a wrong focal length is wrong at both places; the correspondences are
mostly right all the same (a patch attends to the surface it shows, which does not depend on the
focal length), so they pin the focal length.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.localization.errors import InvalidInputError

#: where a goal image's field of view came from
FOV_SOURCES = ("caller", "exif", "pose", "prior")


@dataclass(frozen=True)
class FocalEstimate:
    """A focal length found with the pose: ``focal_px`` (fx = fy, pixels of the goal image), its
    ``hfov_deg``, the PnP ``inliers`` of the ``n`` correspondences, their median reprojection error
    ``reproj_px`` and the world_from_camera ``T`` (4x4) it came with."""

    focal_px: float
    hfov_deg: float
    inliers: int
    n: int
    reproj_px: float
    T: np.ndarray
    #: the focal length's standard deviation over it, from the fit's Gauss-Newton covariance (nan: not computed)
    rel_sigma: float = math.nan

    def to_dict(self) -> dict:
        return {"focal_px": round(self.focal_px, 2), "hfov_deg": round(self.hfov_deg, 3), "inliers": int(self.inliers),
                "correspondences": int(self.n), "reproj_px": round(self.reproj_px, 3),
                **({} if math.isnan(self.rel_sigma) else {"rel_sigma": round(self.rel_sigma, 5)})}


def focal_of_hfov(width: int, hfov_deg: float) -> float:
    """fx (px) of a ``width``-pixel image with horizontal field of view ``hfov_deg``."""
    return (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)


def hfov_of_focal(width: int, focal_px: float) -> float:
    return math.degrees(2.0 * math.atan(width / (2.0 * focal_px)))


def _K(f: float, width: int, height: int) -> np.ndarray:
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def _ransac_at(X: np.ndarray, px: np.ndarray, K: np.ndarray, thr_px: float, iterations: int, seed: int):
    """(rvec, tvec, inlier indices) of one PnP-RANSAC (OpenCV, AP3P minimal solver: ~1 ms at 250
    correspondences, where USAC with local optimisation took 16; OpenCV's generator seeded with
    ``seed``), or None."""
    import cv2

    cv2.setRNGSeed(int(seed))
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(X, px, K, None, reprojectionError=float(thr_px),
                                                 iterationsCount=int(iterations), confidence=0.999,
                                                 flags=cv2.SOLVEPNP_AP3P)
    except cv2.error:
        return None
    if not ok or inl is None:
        return None
    return rvec, tvec, inl.ravel()


def _residuals(params: np.ndarray, X: np.ndarray, px: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Reprojection residuals ``[2N]`` (px) of pose (rvec, tvec) and log focal ``params[6]``."""
    import cv2

    f = math.exp(params[6])
    K = np.array([[f, 0.0, c[0]], [0.0, f, c[1]], [0.0, 0.0, 1.0]])
    proj, _ = cv2.projectPoints(X, params[:3], params[3:6], K, None)
    return (proj.reshape(-1, 2) - px).ravel()


def estimate_focal(X: np.ndarray, px: np.ndarray, width: int, height: int, *, hfov_range=(30.0, 120.0),
                   steps: int = 16, threshold_px: float = 8.0, iterations: int = 300,
                   min_inliers: int = 12, conf: np.ndarray | None = None,
                   min_conf_quantile: float = 0.0, seed: int = 0) -> FocalEstimate | None:
    """The focal length of a pinhole camera (principal point at the image centre, square pixels) from
    2-D/3-D correspondences with outliers: world points ``X [N, 3]`` seen at pixels ``px [N, 2]`` of a
    ``width`` x ``height`` image.

    PnP-RANSAC (``threshold_px``) at ``steps`` fields of view spread evenly in log focal over
    ``hfov_range`` (deg); the one with the most inliers (ties: the smaller median reprojection error)
    starts a robust Levenberg-Marquardt of pose and log focal on its inliers, whose inliers are
    re-selected at the threshold and solved again. ``conf [N]`` with ``min_conf_quantile``: the least
    confident correspondences are left out first; ``seed``: the RANSAC's. None with fewer than ``min_inliers`` inliers."""

    X = np.ascontiguousarray(X, np.float64).reshape(-1, 3)
    px = np.ascontiguousarray(px, np.float64).reshape(-1, 2)
    if X.shape[0] != px.shape[0]:
        raise InvalidInputError(f"{X.shape[0]} points for {px.shape[0]} pixels")
    if not (0.0 < hfov_range[0] < hfov_range[1] < 180.0):
        raise InvalidInputError(f"hfov_range must lie in (0, 180) and increase, got {hfov_range}")
    ok = np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(px), axis=1)
    if conf is not None and min_conf_quantile > 0 and ok.any():
        c = np.asarray(conf, np.float64).reshape(-1)
        ok &= c >= np.quantile(c[ok], min_conf_quantile)
    X, px = X[ok], px[ok]
    n = int(X.shape[0])
    if n < max(6, min_inliers):
        return None
    f_lo, f_hi = focal_of_hfov(width, hfov_range[1]), focal_of_hfov(width, hfov_range[0])
    best = None
    for f in np.exp(np.linspace(math.log(f_lo), math.log(f_hi), int(steps))):
        K = _K(float(f), width, height)
        got = _ransac_at(X, px, K, threshold_px, iterations, seed)
        if got is None:
            continue
        rvec, tvec, inl = got
        err = _reproj(X[inl], px[inl], K, rvec, tvec)
        key = (len(inl), -float(np.median(err)))
        if best is None or key > best[0]:
            best = (key, float(f), rvec, tvec, inl)
    if best is None or best[0][0] < min_inliers:
        return None
    _, f, rvec, tvec, inl = best
    c = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    p = np.concatenate([np.ravel(rvec), np.ravel(tvec), [math.log(f)]])
    p = _solve_twice(p, X, px, c, inl, threshold_px, min_inliers, max_nfev=200)[0]
    f = math.exp(p[6])
    if not (f_lo / 1.5 <= f <= f_hi * 1.5):  # the least squares ran off: keep the grid's focal
        f = best[1]
        p = np.concatenate([np.ravel(best[2]), np.ravel(best[3]), [math.log(f)]])
    e = np.linalg.norm(_residuals(p, X, px, c).reshape(-1, 2), axis=1)
    inl = np.flatnonzero(e < threshold_px)
    return FocalEstimate(f, hfov_of_focal(width, f), int(inl.size), n, float(np.median(e[inl])) if inl.size else math.inf,
                         _world_from_camera(p[:3], p[3:6]))


def _solve_twice(p: np.ndarray, X: np.ndarray, px: np.ndarray, c: np.ndarray, inl: np.ndarray, threshold_px: float,
                 min_inliers: int, max_nfev: int) -> tuple[np.ndarray, Any, np.ndarray, np.ndarray]:
    """Robust Levenberg-Marquardt (soft L1) of rotation vector, translation and log focal ``p [7]``
    (principal point ``c [2]``) on the matches ``inl`` of ``X [N, 3]`` / ``px [N, 2]``; the inliers
    re-selected among all N at ``threshold_px`` and solved again. Stops early where fewer than
    ``min_inliers`` are re-selected. Returns (p, the last least-squares result, the last re-selected
    inliers, the reprojection errors [N] in px)."""
    from scipy.optimize import least_squares

    for _ in range(2):
        r = least_squares(_residuals, p, args=(X[inl], px[inl], c), loss="soft_l1", f_scale=threshold_px / 2.0,
                          method="trf", max_nfev=max_nfev)
        p = r.x
        e = np.linalg.norm(_residuals(p, X, px, c).reshape(-1, 2), axis=1)
        inl = np.flatnonzero(e < threshold_px)
        if inl.size < min_inliers:
            break
    return p, r, inl, e


def _reproj(X, px, K, rvec, tvec) -> np.ndarray:
    import cv2

    proj, _ = cv2.projectPoints(X, rvec, tvec, K, None)
    return np.linalg.norm(proj.reshape(-1, 2) - px, axis=1)


def _world_from_camera(rvec, tvec) -> np.ndarray:
    import cv2

    Rcw, _ = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))
    T = np.eye(4)
    T[:3, :3] = Rcw.T
    T[:3, 3] = -Rcw.T @ np.asarray(tvec, np.float64).ravel()
    return T


def render_correspondences(gmap, goal_rgb: np.ndarray, K: np.ndarray, T: np.ndarray, long_side: int = 320,
                           flow_step_px: int = 6, blur_sigma_px: float = 2.0):
    """Pixel-accurate 2-D/3-D correspondences of a goal image near a pose: the map rendered at
    world_from_camera ``T`` with intrinsics ``K`` (at ``long_side`` px), dense flow goal -> render
    (``refine.flow_matches``), the render's pixels lifted with its depth. Returns (goal pixels
    ``[M, 2]`` of the full-size image, world points ``[M, 3]``), or None when the pose sees almost
    nothing of the map."""
    import cv2

    from services.localization.refine import flow_matches, frustum_subset
    from services.localization.refine import gray as _gray, render_at as _render, render_frame as _render_frame

    Hg, Wg = goal_rgb.shape[:2]
    w, h, Ks = _render_frame(goal_rgb, K, long_side)
    ids = frustum_subset(gmap, T, Ks, w, h)
    if ids.size < 50:
        return None
    rgb_r, depth_r = _render(gmap.subset(ids), np.asarray(T, np.float64), Ks, w, h)
    goal_g = _gray(cv2.resize(goal_rgb, (w, h), interpolation=cv2.INTER_AREA))
    pg, pr = flow_matches(goal_g, _gray((np.clip(rgb_r, 0, 1) * 255).astype(np.uint8)), flow_step_px,
                          blur_sigma_px=blur_sigma_px)
    ui = np.clip(np.rint(pr[:, 0]).astype(int), 0, w - 1)
    vi = np.clip(np.rint(pr[:, 1]).astype(int), 0, h - 1)
    z = depth_r[vi, ui].astype(np.float64)
    ok = z > 0.05
    pg, pr, z = pg[ok], pr[ok], z[ok]
    pc = np.stack([(pr[:, 0] - Ks[0, 2]) / Ks[0, 0] * z, (pr[:, 1] - Ks[1, 2]) / Ks[1, 1] * z, z], 1)
    Xw = pc @ np.asarray(T, np.float64)[:3, :3].T + np.asarray(T, np.float64)[:3, 3]
    # render pixel centres -> the goal image's (the inverse of _render_frame's scaling)
    px = np.stack([(pg[:, 0] + 0.5) * Wg / w - 0.5, (pg[:, 1] + 0.5) * Hg / h - 0.5], 1)
    return px, Xw


def focal_by_render(gmap, goal_rgb: np.ndarray, fe: FocalEstimate, cfg) -> FocalEstimate | None:
    """The focal estimate ``fe`` (its focal and pose) sharpened on :func:`render_correspondences` at it:
    :func:`estimate_focal` within ``FocalConfig.render_range`` of it, threshold ``render_threshold_px``
    (render pixels). None without support (fewer than ``FocalConfig.render_min_inliers`` inliers or a
    share below ``render_min_share``: the flow followed a wrong render)."""
    Hg, Wg = goal_rgb.shape[:2]
    K = _K(fe.focal_px, Wg, Hg)
    got = render_correspondences(gmap, goal_rgb, K, fe.T, cfg.render_long_side)
    if got is None:
        return None
    px, X = got
    scale = max(Wg, Hg) / float(cfg.render_long_side)
    lo, hi = fe.focal_px / cfg.render_range, fe.focal_px * cfg.render_range
    rng = (hfov_of_focal(Wg, hi), hfov_of_focal(Wg, lo))
    fr = estimate_focal(X, px, Wg, Hg, hfov_range=rng, steps=7, threshold_px=cfg.render_threshold_px * scale,
                        min_inliers=cfg.render_min_inliers)
    return fr if fr is not None and fr.inliers >= cfg.render_min_share * fr.n else None


def refine_focal(X: np.ndarray, px: np.ndarray, inliers: np.ndarray, T: np.ndarray, focal_px: float, width: int,
                 height: int, threshold_px: float, min_inliers: int = 40) -> FocalEstimate | None:
    """Pose and focal length together by Levenberg-Marquardt (robust, soft L1) on precise 2-D/3-D
    matches: world points ``X [N, 3]`` (m) at goal pixels ``px [N, 2]`` of a ``width`` x ``height``
    image, starting from world_from_camera ``T`` and ``focal_px`` on the matches ``inliers`` (indices);
    the inliers re-selected among all ``N`` at ``threshold_px`` and solved again. None when fewer than
    ``min_inliers`` stay or the focal runs off by more than 1.5x. ``rel_sigma`` of the result: how well
    the matches pin the focal length (a shallow scene trades focal length for distance)."""
    import cv2

    X = np.ascontiguousarray(X, np.float64).reshape(-1, 3)
    px = np.ascontiguousarray(px, np.float64).reshape(-1, 2)
    inl = np.asarray(inliers, np.int64).ravel()
    if inl.size < min_inliers:
        return None
    Rcw = np.asarray(T, np.float64)[:3, :3].T
    rvec, _ = cv2.Rodrigues(Rcw)
    tvec = -Rcw @ np.asarray(T, np.float64)[:3, 3]
    c = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    p = np.concatenate([rvec.ravel(), tvec, [math.log(focal_px)]])
    p, r, inl, e = _solve_twice(p, X, px, c, inl, threshold_px, min_inliers, max_nfev=100)
    if inl.size < min_inliers:
        return None
    f = math.exp(p[6])
    if not (focal_px / 1.5 <= f <= focal_px * 1.5):
        return None
    dof = max(r.fun.size - p.size, 1)
    try:
        cov = np.linalg.inv(r.jac.T @ r.jac) * (2.0 * r.cost / dof)
        rel = float(math.sqrt(max(cov[6, 6], 0.0)))  # sigma of log f = relative sigma of f
    except np.linalg.LinAlgError:
        rel = math.inf
    return FocalEstimate(f, hfov_of_focal(width, f), int(inl.size), int(len(X)), float(np.median(e[inl])),
                         _world_from_camera(p[:3], p[3:6]), rel)
