"""Optional pose refinement (beyond the paper): render the map at the estimated goal camera, find
correspondences between the goal image and the render (dense optical flow by default, or local
features), lift the render's pixels to 3-D with the rendered depth, and solve PnP-RANSAC for a
corrected pose; repeat a few times.

Only the Gaussians inside the estimate's (widened) frustum are rendered, so one iteration costs one
small render plus the flow (or two feature extractions). A correction is accepted only with enough
inliers and when it moves the camera less than ``max_correction_m`` and when it explains the goal
image's pixels clearly better than the current pose (median reprojection error of the inliers below
``min_improvement`` x the current pose's); otherwise the previous pose stands (the info says why).
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from services.localization.config import RefineConfig
from services.localization.errors import InvalidInputError
from services.localization.rays import CameraView, project_to_camera, visible_mask
from shared.geometry import make_se3, rotation_angle_deg


def _detector(kind: str):
    if kind == "sift":
        return cv2.SIFT_create(nfeatures=1500), cv2.NORM_L2
    if kind == "orb":
        return cv2.ORB_create(nfeatures=1500), cv2.NORM_HAMMING
    raise InvalidInputError(f"unknown feature kind {kind!r} (sift | orb)")


def gray(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


def _match(da, db, norm, ratio: float):
    if da is None or db is None or len(da) < 2 or len(db) < 2:
        return []
    m = cv2.BFMatcher(norm).knnMatch(da, db, k=2)
    return [p[0] for p in m if len(p) == 2 and p[0].distance < ratio * p[1].distance]


def render_at(gmap, T: np.ndarray, K: np.ndarray, w: int, h: int):
    """(rgb float [0, 1] [h, w, 3], z-depth m [h, w]) of ``gmap`` seen by world_from_camera ``T``."""
    from shared.render.api import render_numpy

    rgb, depth, _ = render_numpy(gmap, T, K, w, h)
    return rgb, depth


def _standardize(gray: np.ndarray) -> np.ndarray:
    """uint8 image with mean 128 and standard deviation 40 (clipped)."""
    a = gray.astype(np.float32)
    return np.clip((a - a.mean()) / max(float(a.std()), 1.0) * 40.0 + 128.0, 0, 255).astype(np.uint8)


def flow_matches(goal_gray: np.ndarray, render_gray: np.ndarray, step: int = 6, max_fb_px: float = 1.0,
                 blur_sigma_px: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Dense correspondences goal -> render (uint8 grey images of one size) by DIS optical flow
    (OpenCV), on a grid every ``step`` pixels, kept where the backward flow returns within
    ``max_fb_px`` (forward-backward check) and the goal image has texture; the goal image is blurred
    by ``blur_sigma_px`` and both are standardised first. Returns pixel arrays
    ``(goal [M, 2], render [M, 2])``.

    Why: SIFT on a Gaussian render finds few repeatable corners on soft or repetitive surfaces (a
    potted plant's leaves: 12-29 matches and no PnP consensus on all 3 bench-home-0 goals), while the
    flow uses every textured pixel around them (the pot, the floor, the wall behind)."""
    # the render is softer and differently exposed than the photo; DIS assumes constant brightness
    g_in = cv2.GaussianBlur(goal_gray, (0, 0), blur_sigma_px) if blur_sigma_px > 0 else goal_gray
    g_in, r_in = _standardize(g_in), _standardize(render_gray)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    fwd = dis.calc(g_in, r_in, None)
    bwd = dis.calc(r_in, g_in, None)
    h, w = goal_gray.shape
    ys, xs = np.mgrid[step // 2:h:step, step // 2:w:step]
    pg = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    f = fwd[ys.ravel(), xs.ravel()].astype(np.float64)
    pr = pg + f
    inside = (pr[:, 0] >= 0) & (pr[:, 0] <= w - 1) & (pr[:, 1] >= 0) & (pr[:, 1] <= h - 1)
    ri = np.clip(np.rint(pr[:, 1]).astype(int), 0, h - 1)
    ci = np.clip(np.rint(pr[:, 0]).astype(int), 0, w - 1)
    back = bwd[ri, ci].astype(np.float64)
    fb = np.linalg.norm(f + back, axis=1)
    gx = cv2.Sobel(goal_gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(goal_gray, cv2.CV_32F, 0, 1, ksize=3)
    tex = np.hypot(gx, gy)[ys.ravel(), xs.ravel()] > 8.0
    keep = inside & (fb < max_fb_px) & tex
    return pg[keep], pr[keep]


def render_similarity(gmap, goal_rgb: np.ndarray, K: np.ndarray, world_from_camera: np.ndarray,
                      long_side: int = 160, *, render=None) -> float:
    """How much the map rendered at ``world_from_camera`` (optical, intrinsics ``K`` of the goal image)
    looks like the goal image: normalised cross-correlation in [-1, 1] of the two grey images at
    ``long_side`` pixels (the goal blurred by 1.5 px toward the render's softness); -1 when the pose
    sees almost nothing of the map. ``render`` as in :func:`refine_pose`."""
    render = render or render_at
    w, h, Ks = render_frame(goal_rgb, K, long_side)
    ids = frustum_subset(gmap, world_from_camera, Ks, w, h, margin=0.1)
    if ids.size < 50:
        return -1.0
    rgb_r, _ = render(gmap.subset(ids), np.asarray(world_from_camera, np.float64), Ks, w, h)
    a = cv2.GaussianBlur(gray(cv2.resize(goal_rgb, (w, h), interpolation=cv2.INTER_AREA)), (0, 0), 1.5)
    b = gray((np.clip(rgb_r, 0, 1) * 255).astype(np.uint8))
    a, b = a.astype(np.float64), b.astype(np.float64)
    a, b = (a - a.mean()) / max(a.std(), 1.0), (b - b.mean()) / max(b.std(), 1.0)
    return float(np.clip((a * b).mean(), -1.0, 1.0))


def render_frame(goal_rgb: np.ndarray, K: np.ndarray, long_side: int) -> tuple[int, int, np.ndarray]:
    """(w, h, K) of renders compared with the goal image (intrinsics ``K``): its size scaled to
    ``long_side`` pixels on the longer side (16 at least), pixel centres kept."""
    H, W = goal_rgb.shape[:2]
    return _scaled_frame(W, H, K, long_side)


def _scaled_frame(W: int, H: int, K: np.ndarray, long_side: int) -> tuple[int, int, np.ndarray]:
    """(w, h, K) of a ``W`` x ``H`` camera with intrinsics ``K`` scaled to ``long_side`` pixels on
    its longer side (16 at least), pixel centres kept."""
    s = long_side / max(H, W)
    w, h = max(16, int(round(W * s))), max(16, int(round(H * s)))
    Ks = np.asarray(K, np.float64).copy()
    Ks[0, :] *= w / W
    Ks[1, :] *= h / H
    Ks[0, 2] = (K[0, 2] + 0.5) * w / W - 0.5
    Ks[1, 2] = (K[1, 2] + 0.5) * h / H - 0.5
    return w, h, Ks


def frustum_subset(gmap, world_from_camera: np.ndarray, K: np.ndarray, width: int, height: int,
                   margin: float = 0.25, max_depth: float = 10.0) -> np.ndarray:
    """Indices of the Gaussians whose centres project within the image widened by ``margin`` (a
    fraction of its size on each side), in front of the camera and nearer than ``max_depth``."""
    uv, z, _ = project_to_camera(gmap.means, world_from_camera, K, width, height, min_depth=0.02)
    return np.flatnonzero(_in_frustum(uv, z, width, height, margin, max_depth))


def _in_frustum(uv: np.ndarray, z: np.ndarray, width: int, height: int, margin: float, max_depth: float) -> np.ndarray:
    """Mask of projected points (pixels ``uv[N, 2]``, depths ``z[N]`` m) inside the image widened by
    ``margin`` (a fraction of its size on each side), in front of the camera and nearer than ``max_depth``."""
    mw, mh = margin * width, margin * height
    return (z > 0.02) & (z < max_depth) & (uv[:, 0] > -mw) & (uv[:, 0] < width + mw) & (uv[:, 1] > -mh) & \
        (uv[:, 1] < height + mh)


def visible_gaussians(gmap, world_from_camera: np.ndarray, K: np.ndarray, width: int, height: int, *,
                      max_depth: float = 8.0, long_side: int = 64, depth_tol: float = 0.15) -> np.ndarray:
    """Sorted indices of the Gaussians that the camera ``world_from_camera`` (optical frame,
    intrinsics ``K`` for ``width`` x ``height`` pixels) sees: centres inside its image, nearer than
    ``max_depth`` (m) and not hidden behind the map's surface, by a depth render at ``long_side``
    pixels on the longer side (a centre more than ``depth_tol`` m (+3 %) behind the rendered depth is
    hidden; pixels the render leaves empty hide nothing)."""
    from shared.render.api import render_numpy

    T = np.asarray(world_from_camera, np.float64)
    # one projection for both sets: the rendered ones (image widened by 10 %) and those tested
    uv, z, _ = project_to_camera(gmap.means, T, K, width, height, min_depth=0.02)
    near = np.flatnonzero(_in_frustum(uv, z, width, height, 0.1, max_depth))
    ids = near[_in_frustum(uv[near], z[near], width, height, 0.0, max_depth)]
    if ids.size == 0:
        return ids
    w, h, Ks = _scaled_frame(int(width), int(height), np.asarray(K, np.float64), long_side)
    _, depth, alpha = render_numpy(gmap.subset(near), T, Ks, w, h)
    depth = np.where(alpha >= 0.5, depth, 0.0).astype(np.float32)
    seen = visible_mask(gmap.means[ids], CameraView(T, Ks, w, h, depth), depth_tol=depth_tol)
    return ids[seen]


def centre_surface_point(gmap, world_from_camera: np.ndarray, K: np.ndarray, width: int, height: int,
                         window: float = 0.1, px: int = 16) -> np.ndarray | None:
    """The map's surface at the centre of the image of ``world_from_camera`` (optical frame,
    intrinsics ``K`` for ``width`` x ``height`` pixels): world ``[3]`` metres, or None when the
    central window shows nothing of the map.

    Only the central ``window`` x ``window`` share of the image is rendered, at ``px`` x ``px``
    pixels, from the Gaussians in (and around) that narrow frustum; the point is the median of its
    opaque pixels' (alpha >= 0.5) expected depths, back-projected at the median of their pixels
    (about 10 ms on a 240k-Gaussian map)."""
    from shared.render.api import render_numpy

    T = np.asarray(world_from_camera, np.float64)
    s_x, s_y = px / (window * width), px / (window * height)
    Kc = np.array([[K[0, 0] * s_x, 0.0, (px - 1) / 2.0], [0.0, K[1, 1] * s_y, (px - 1) / 2.0], [0.0, 0.0, 1.0]])
    ids = frustum_subset(gmap, T, Kc, px, px, margin=0.5)
    if ids.size == 0:
        return None
    _, depth, alpha = render_numpy(gmap.subset(ids), T, Kc, px, px)
    v, u = np.nonzero((alpha >= 0.5) & (depth > 0))
    if v.size == 0:
        return None
    z = float(np.median(depth[v, u]))
    pc = np.array([(np.median(u) - Kc[0, 2]) / Kc[0, 0] * z, (np.median(v) - Kc[1, 2]) / Kc[1, 1] * z, z])
    return T[:3, :3] @ pc + T[:3, 3]


def _correct(T: np.ndarray, pg: np.ndarray, pr: np.ndarray, depth_r: np.ndarray, Ks: np.ndarray,
             cfg: RefineConfig) -> tuple[np.ndarray | None, dict]:
    """One correction of the world_from_camera ``T`` from pixel correspondences goal ``pg [M, 2]`` ->
    render ``pr [M, 2]`` (the render at ``T`` with intrinsics ``Ks`` and z-depth ``depth_r``, m):
    lift the render's pixels with its depth, PnP-RANSAC against the goal's pixels, accept by the
    rules of the module docstring. Returns (corrected pose or None, what happened)."""
    h, w = depth_r.shape
    step: dict = {"matches": int(len(pg))}
    if len(pg) < cfg.min_inliers:
        return None, {**step, "result": "too few matches"}
    ui = np.clip(np.rint(pr[:, 0]).astype(int), 0, w - 1)
    vi = np.clip(np.rint(pr[:, 1]).astype(int), 0, h - 1)
    z = depth_r[vi, ui].astype(np.float64)
    ok = z > 0.05
    if ok.sum() < cfg.min_inliers:
        return None, {**step, "result": "matches without rendered depth"}
    pg, pr, z = pg[ok], pr[ok], z[ok]
    pc = np.stack([(pr[:, 0] - Ks[0, 2]) / Ks[0, 0] * z, (pr[:, 1] - Ks[1, 2]) / Ks[1, 1] * z, z], 1)
    Xw = pc @ T[:3, :3].T + T[:3, 3]
    good, rvec, tvec, inl = cv2.solvePnPRansac(Xw, pg, Ks, None, reprojectionError=cfg.ransac_px,
                                               iterationsCount=500, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    n_in = 0 if inl is None else len(inl)
    step["inliers"] = int(n_in)
    if not good or n_in < cfg.min_inliers:
        return None, {**step, "result": "PnP failed"}
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(Xw[inl], pg[inl], Ks, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    T1 = make_se3(R.T, -R.T @ tvec.ravel())
    dt = float(np.linalg.norm(T1[:3, 3] - T[:3, 3]))
    step["moved_m"] = round(dt, 4)
    step["turned_deg"] = round(rotation_angle_deg(T1[:3, :3], T[:3, :3]), 3)
    if not np.all(np.isfinite(T1)) or dt > cfg.max_correction_m:
        return None, {**step, "result": "correction rejected (too large)"}
    # the current pose reprojects the inliers' 3-D points onto the render's pixels: its error is
    # the correspondence displacement. A correction must explain the goal's pixels clearly better,
    # else the pose already agrees with the image and the move only fits noise and bias (the
    # render's blur, colour / depth misregistration of real sensors)
    e_old = float(np.median(np.linalg.norm(pr[inl] - pg[inl], axis=1)))
    uv1, _ = cv2.projectPoints(Xw[inl], rvec, tvec, Ks, None)
    e_new = float(np.median(np.linalg.norm(uv1.reshape(-1, 2) - pg[inl], axis=1)))
    step["reproj_px_before"], step["reproj_px_after"] = round(e_old, 3), round(e_new, 3)
    if e_old > 0 and e_new > cfg.min_improvement * e_old:
        return None, {**step, "result": "correction rejected (no clear improvement)"}
    return T1, {**step, "result": "accepted"}


def refine_pose(gmap, goal_rgb: np.ndarray, K: np.ndarray, T0: np.ndarray, cfg: RefineConfig | None = None,
                *, render=None) -> tuple[np.ndarray, dict]:
    """Refined world_from_camera of the goal image (see the module docstring) and what happened.

    ``render(gmap, T, K, w, h) -> (rgb float [0,1], depth m)`` defaults to the mapping renderer."""
    cfg = cfg or RefineConfig()
    render = render or render_at
    T = np.asarray(T0, np.float64).copy()
    w, h, Ks = render_frame(goal_rgb, K, cfg.render_long_side)
    goal = cv2.resize(goal_rgb, (w, h), interpolation=cv2.INTER_AREA)
    goal_g = gray(goal)
    kinds = cfg.features.split("+")  # "sift+flow": the flow when the features find no correction
    dets = {k: _detector(k) for k in kinds if k != "flow"}
    kps = {k: d.detectAndCompute(goal_g, None) for k, (d, _) in dets.items()}
    info: dict = {"iterations": [], "accepted": 0}
    t0 = time.perf_counter()
    for it in range(cfg.iterations):
        ids = frustum_subset(gmap, T, Ks, w, h)
        if ids.size < 50:
            info["stopped"] = "the estimate sees almost no Gaussians"
            break
        rgb_r, depth_r = render(gmap.subset(ids), T, Ks, w, h)
        img_g = gray((np.clip(rgb_r, 0, 1) * 255).astype(np.uint8))
        for kind in kinds:
            if kind == "flow":
                pg, pr = flow_matches(goal_g, img_g, cfg.flow_step_px, blur_sigma_px=cfg.flow_blur_sigma_px)
            else:
                (det, norm), (kg, dg) = dets[kind], kps[kind]
                kr, dr = det.detectAndCompute(img_g, None)
                m = _match(dg, dr, norm, cfg.ratio)
                pg = np.float64([kg[x.queryIdx].pt for x in m]).reshape(-1, 2)
                pr = np.float64([kr[x.trainIdx].pt for x in m]).reshape(-1, 2)
            T1, step = _correct(T, pg, pr, depth_r, Ks, cfg)
            step = {"correspondences": kind, **step}
            if T1 is not None:
                break
        info["iterations"].append(step)
        if T1 is None:
            break
        T = T1
        info["accepted"] += 1
        if step["moved_m"] < 0.005 and step["turned_deg"] < 0.2:
            break
    info["ms"] = round((time.perf_counter() - t0) * 1000.0, 1)
    return T, info
