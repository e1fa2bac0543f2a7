"""Optional pose refinement (beyond the paper): render the map at the estimated goal camera, match the
goal image to the render with local features, lift the render's keypoints to 3-D with the rendered
depth, and solve PnP-RANSAC for a corrected pose; repeat a few times.

Only the Gaussians inside the estimate's (widened) frustum are rendered, so one iteration costs one
small render plus two feature extractions. A correction is accepted only with enough inliers and when
it moves the camera less than ``max_correction_m`` and when it explains the goal image's keypoints
clearly better than the current pose (median reprojection error of the inliers below
``min_improvement`` x the current pose's); otherwise the previous pose stands (the info says why).
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from services.localization.config import RefineConfig
from services.localization.errors import InvalidInputError
from services.localization.rays import project_to_camera
from shared.geometry import make_se3, rotation_angle_deg


def _detector(kind: str):
    if kind == "sift":
        return cv2.SIFT_create(nfeatures=1500), cv2.NORM_L2
    if kind == "orb":
        return cv2.ORB_create(nfeatures=1500), cv2.NORM_HAMMING
    raise InvalidInputError(f"unknown feature kind {kind!r} (sift | orb)")


def _gray(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


def _match(da, db, norm, ratio: float):
    if da is None or db is None or len(da) < 2 or len(db) < 2:
        return []
    m = cv2.BFMatcher(norm).knnMatch(da, db, k=2)
    return [p[0] for p in m if len(p) == 2 and p[0].distance < ratio * p[1].distance]


def frustum_subset(gmap, world_from_camera: np.ndarray, K: np.ndarray, width: int, height: int,
                   margin: float = 0.25, max_depth: float = 10.0) -> np.ndarray:
    """Indices of the Gaussians whose centres project within the image widened by ``margin`` (a
    fraction of its size on each side), in front of the camera and nearer than ``max_depth``."""
    uv, z, _ = project_to_camera(gmap.means, world_from_camera, K, width, height, min_depth=0.02)
    mw, mh = margin * width, margin * height
    ok = (z > 0.02) & (z < max_depth) & (uv[:, 0] > -mw) & (uv[:, 0] < width + mw) & (uv[:, 1] > -mh) & (uv[:, 1] < height + mh)
    return np.flatnonzero(ok)


def refine_pose(gmap, goal_rgb: np.ndarray, K: np.ndarray, T0: np.ndarray, cfg: RefineConfig | None = None,
                *, render=None) -> tuple[np.ndarray, dict]:
    """Refined world_from_camera of the goal image (see the module docstring) and what happened.

    ``render(gmap, T, K, w, h) -> (rgb float [0,1], depth m)`` defaults to the mapping renderer."""
    cfg = cfg or RefineConfig()
    if render is None:
        from shared.render.api import render_numpy

        def render(g, T, Kr, w, h):
            rgb, depth, _ = render_numpy(g, T, Kr, w, h)
            return rgb, depth
    T = np.asarray(T0, np.float64).copy()
    H, W = goal_rgb.shape[:2]
    s = cfg.render_long_side / max(H, W)
    w, h = max(16, int(round(W * s))), max(16, int(round(H * s)))
    Ks = np.asarray(K, np.float64).copy()
    Ks[0, :] *= w / W
    Ks[1, :] *= h / H
    Ks[0, 2] = (K[0, 2] + 0.5) * w / W - 0.5
    Ks[1, 2] = (K[1, 2] + 0.5) * h / H - 0.5
    goal = cv2.resize(goal_rgb, (w, h), interpolation=cv2.INTER_AREA)
    det, norm = _detector(cfg.features)
    kg, dg = det.detectAndCompute(_gray(goal), None)
    info: dict = {"iterations": [], "accepted": 0}
    t0 = time.perf_counter()
    for it in range(cfg.iterations):
        ids = frustum_subset(gmap, T, Ks, w, h)
        if ids.size < 50:
            info["stopped"] = "the estimate sees almost no Gaussians"
            break
        rgb_r, depth_r = render(gmap.subset(ids), T, Ks, w, h)
        img_r = (np.clip(rgb_r, 0, 1) * 255).astype(np.uint8)
        kr, dr = det.detectAndCompute(_gray(img_r), None)
        m = _match(dg, dr, norm, cfg.ratio)
        step = {"matches": len(m)}
        if len(m) < cfg.min_inliers:
            step["result"] = "too few matches"
            info["iterations"].append(step)
            break
        pg = np.float64([kg[x.queryIdx].pt for x in m])
        pr = np.float64([kr[x.trainIdx].pt for x in m])
        ui = np.clip(np.rint(pr[:, 0]).astype(int), 0, w - 1)
        vi = np.clip(np.rint(pr[:, 1]).astype(int), 0, h - 1)
        z = depth_r[vi, ui].astype(np.float64)
        ok = z > 0.05
        if ok.sum() < cfg.min_inliers:
            step["result"] = "matches without rendered depth"
            info["iterations"].append(step)
            break
        pc = np.stack([(pr[ok, 0] - Ks[0, 2]) / Ks[0, 0] * z[ok], (pr[ok, 1] - Ks[1, 2]) / Ks[1, 1] * z[ok], z[ok]], 1)
        Xw = pc @ T[:3, :3].T + T[:3, 3]
        good, rvec, tvec, inl = cv2.solvePnPRansac(Xw, pg[ok], Ks, None, reprojectionError=cfg.ransac_px,
                                                   iterationsCount=500, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
        n_in = 0 if inl is None else len(inl)
        step["inliers"] = int(n_in)
        if not good or n_in < cfg.min_inliers:
            step["result"] = "PnP failed"
            info["iterations"].append(step)
            break
        inl = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(Xw[inl], pg[ok][inl], Ks, None, rvec, tvec)
        R, _ = cv2.Rodrigues(rvec)
        T1 = make_se3(R.T, -R.T @ tvec.ravel())
        dt = float(np.linalg.norm(T1[:3, 3] - T[:3, 3]))
        step["moved_m"] = round(dt, 4)
        step["turned_deg"] = round(rotation_angle_deg(T1[:3, :3], T[:3, :3]), 3)
        if not np.all(np.isfinite(T1)) or dt > cfg.max_correction_m:
            step["result"] = "correction rejected (too large)"
            info["iterations"].append(step)
            break
        # the current pose reprojects the inliers' 3-D points onto the render's keypoints: its error
        # is the match displacement. A correction must explain the goal's keypoints clearly better,
        # else the pose already agrees with the image and the move only fits noise and bias (the
        # render's blur, colour / depth misregistration of real sensors)
        e_old = float(np.median(np.linalg.norm(pr[ok][inl] - pg[ok][inl], axis=1)))
        uv1, _ = cv2.projectPoints(Xw[inl], rvec, tvec, Ks, None)
        e_new = float(np.median(np.linalg.norm(uv1.reshape(-1, 2) - pg[ok][inl], axis=1)))
        step["reproj_px_before"], step["reproj_px_after"] = round(e_old, 3), round(e_new, 3)
        if e_old > 0 and e_new > cfg.min_improvement * e_old:
            step["result"] = "correction rejected (no clear improvement)"
            info["iterations"].append(step)
            break
        T = T1
        info["accepted"] += 1
        step["result"] = "accepted"
        info["iterations"].append(step)
        if dt < 0.005 and step["turned_deg"] < 0.2:
            break
    info["ms"] = round((time.perf_counter() - t0) * 1000.0, 1)
    return T, info
