"""The localizers GauScoreMap is compared with, behind the same :class:`~services.localization.interface.Localizer`
interface.

* :class:`GaussNavLocalizer` (GaussNav-style, Lei et al.; method digest §3): for every candidate instance
  of the goal's category (the same global-scoring regions GauScoreMap starts from), fetch the map
  keyframes that see it (``view_source="keyframes"``: the region's Gaussians inside the keyframe's
  image and not behind its depth) or render views around it with ``shared.render``
  (``view_source="render"``); match the goal image against each view with OpenCV features (SIFT or
  ORB, Lowe's ratio test, RANSAC on the fundamental matrix). The instance whose best view has most
  inliers wins. The goal pose is the best view's pose, refined by PnP on the inlier matches lifted to
  3-D with the view's depth when ``pnp`` is on and enough of them agree. GaussNav matches with
  DISK + LightGlue; SIFT stands in for them (no learned matcher ships with the project).
* the retrieval floor every localizer must clear: :mod:`services.localization.retrieval`.

Both count their work per goal in ``Estimate.compute`` (views matched, features, descriptor
comparisons) next to the per-stage timings, so the evaluation can compare compute per goal.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from services.localization.backbone import check_goal_rgb
from services.localization.candidates import candidate_list, global_regions
from services.localization.config import LocalizationSettings
from services.localization.errors import InvalidInputError, NoCandidatesError
from services.localization.global_scoring import region_from_ids
from services.localization.goal import goal_category, goal_intrinsics
from services.localization.interface import Estimate, Localizer, Timer
from services.localization.pose import target_from_region
from services.localization.rays import CameraView, visible_mask
from shared.geometry import look_at, se3_inverse

# ------------------------------------------------------------------------------------------- features
@dataclass
class ImageFeatures:
    pts: np.ndarray  # [n, 2] keypoints in the ORIGINAL image's pixels
    desc: np.ndarray | None  # [n, d]
    norm: int  # cv2.NORM_L2 / NORM_HAMMING


def _detector(kind: str, nfeatures: int = 2000):
    if kind == "sift":
        return cv2.SIFT_create(nfeatures=nfeatures), cv2.NORM_L2
    if kind == "orb":
        return cv2.ORB_create(nfeatures=nfeatures), cv2.NORM_HAMMING
    raise InvalidInputError(f"unknown feature type {kind!r} (sift | orb)")


def detect(rgb: np.ndarray, kind: str = "sift", long_side: int = 320) -> ImageFeatures:
    """Keypoints and descriptors of ``rgb`` resized to ``long_side`` (coordinates mapped back)."""
    det, norm = _detector(kind)
    H, W = rgb.shape[:2]
    s = min(1.0, float(long_side) / max(H, W))
    img = rgb if s >= 1.0 else cv2.resize(rgb, (max(8, int(round(W * s))), max(8, int(round(H * s)))),
                                          interpolation=cv2.INTER_AREA)
    gray = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    kps, desc = det.detectAndCompute(gray, None)
    pts = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
    pts = (pts + 0.5) / s - 0.5
    return ImageFeatures(pts, desc, norm)


def match(a: ImageFeatures, b: ImageFeatures, ratio: float = 0.8, ransac_px: float = 4.0
          ) -> tuple[np.ndarray, np.ndarray, int]:
    """Ratio-test matches of ``a`` to ``b``, filtered by RANSAC on the fundamental matrix.
    Returns (pts_a [m, 2], pts_b [m, 2]) of the inliers and the number of ratio-test matches."""
    empty = (np.zeros((0, 2)), np.zeros((0, 2)), 0)
    if a.desc is None or b.desc is None or len(a.pts) < 8 or len(b.pts) < 8:
        return empty
    bf = cv2.BFMatcher(a.norm)
    knn = bf.knnMatch(a.desc, b.desc, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if len(good) < 8:
        return np.zeros((0, 2)), np.zeros((0, 2)), len(good)
    pa = np.float64([a.pts[m.queryIdx] for m in good])
    pb = np.float64([b.pts[m.trainIdx] for m in good])
    F, mask = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, ransac_px, 0.999)
    if F is None or mask is None:
        return np.zeros((0, 2)), np.zeros((0, 2)), len(good)
    inl = mask.ravel().astype(bool)
    return pa[inl], pb[inl], len(good)


def pnp_pose(goal_pts: np.ndarray, view_pts: np.ndarray, view_depth: np.ndarray, view_K: np.ndarray,
             view_T: np.ndarray, goal_K: np.ndarray, *, ransac_px: float = 4.0, min_inliers: int = 12
             ) -> tuple[np.ndarray | None, int]:
    """Goal ``world_from_camera`` by PnP on matches whose view pixel has a valid depth (3-D point from
    the view's depth and pose), or None when fewer than ``min_inliers`` agree."""
    H, W = view_depth.shape
    u = np.clip(np.rint(view_pts[:, 0]).astype(int), 0, W - 1)
    v = np.clip(np.rint(view_pts[:, 1]).astype(int), 0, H - 1)
    z = view_depth[v, u].astype(np.float64)
    ok = np.isfinite(z) & (z > 0.05)
    if ok.sum() < max(6, min_inliers):
        return None, int(ok.sum())
    x = (view_pts[ok, 0] - view_K[0, 2]) / view_K[0, 0] * z[ok]
    y = (view_pts[ok, 1] - view_K[1, 2]) / view_K[1, 1] * z[ok]
    pc = np.stack([x, y, z[ok]], axis=1)
    pw = pc @ view_T[:3, :3].T + view_T[:3, 3]
    okp, rvec, tvec, inl = cv2.solvePnPRansac(pw.astype(np.float64), goal_pts[ok].astype(np.float64),
                                              np.asarray(goal_K, np.float64), None, reprojectionError=ransac_px,
                                              iterationsCount=300, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    n_in = 0 if inl is None else len(inl)
    if not okp or n_in < min_inliers:
        return None, n_in
    idx = inl.ravel()
    okr, rvec, tvec = cv2.solvePnP(pw[idx], goal_pts[ok][idx], np.asarray(goal_K, np.float64), None, rvec, tvec,
                                   useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    R, _ = cv2.Rodrigues(rvec)
    cam_from_world = np.eye(4)
    cam_from_world[:3, :3] = R
    cam_from_world[:3, 3] = tvec.ravel()
    T = se3_inverse(cam_from_world)
    if not np.all(np.isfinite(T)):
        return None, n_in
    return T, n_in


# --------------------------------------------------------------------------------------------- GaussNav
@dataclass
class View:
    name: str
    rgb: np.ndarray
    depth: np.ndarray | None
    K: np.ndarray
    world_from_camera: np.ndarray
    keyframe_id: int | None = None


def peer_global_scoring(settings: LocalizationSettings):
    """The global scoring config of the GaussNav-style peer's candidate instances (its own link factor)."""
    gs = settings.global_scoring
    lf = settings.gaussnav.region_link_factor
    return gs if lf is None else gs.model_copy(update={"link_factor": float(lf)})


class GaussNavLocalizer(Localizer):
    method = "gaussnav"

    def __init__(self, ctx, text_encoder, settings: LocalizationSettings | None = None):
        self.ctx = ctx
        self.encoder = text_encoder
        self.settings = settings or ctx.settings
        self.cfg = self.settings.gaussnav

    # -- views of a region
    def _small_cameras(self) -> list[tuple[int, CameraView]]:
        """Every keyframe as a camera with its depth at ~80 px wide (cached per map)."""
        from services.localization.keyframe_pose import small_keyframe_cameras

        return small_keyframe_cameras(self.ctx)

    def _keyframe_views(self, region, compute: dict) -> list[View]:
        """The ``views_per_instance`` keyframes that see most of the region (inside the image and not
        behind the keyframe's depth); when none does, those that have it in their frustum."""
        ids = np.asarray(region.gaussian_ids)
        rng = np.random.default_rng(0)
        if ids.size > 400:
            ids = rng.choice(ids, 400, replace=False)
        P = self.ctx.means[ids]
        cams = self._small_cameras()
        seen = np.array([int(visible_mask(P, cam, max_depth=8.0).sum()) for _, cam in cams])
        compute["visibility_checks"] = compute.get("visibility_checks", 0) + len(cams)
        need = max(3, int(0.05 * len(P)))
        order = [i for i in np.argsort(-seen, kind="stable") if seen[i] >= need]
        if not order:
            frustum = np.array([int(visible_mask(P, CameraView(c.world_from_camera, c.K, c.width, c.height),
                                                 max_depth=8.0).sum()) for _, c in cams])
            order = [i for i in np.argsort(-frustum, kind="stable") if frustum[i] > 0]
        out = []
        for i in order[: self.cfg.views_per_instance]:
            kf = self._keyframe(cams[i][0])
            out.append(View(f"kf{kf.id}", kf.rgb, kf.depth, kf.K, kf.world_from_camera, kf.id))
        return out

    def _keyframe(self, kf_id: int):
        return self.ctx.md.keyframe(kf_id)  # not cached: a map's keyframes can exceed the memory

    def _render_views(self, region, compute: dict) -> list[View]:
        from shared.render import render_numpy

        c = region.centroid
        r = float(max(1.2, 0.75 * np.linalg.norm(region.extent[:2]) + 0.8))
        w, h = self.cfg.long_side, int(round(self.cfg.long_side * 0.75))
        K = np.array([[w / 2 / np.tan(np.radians(40)), 0, (w - 1) / 2], [0, w / 2 / np.tan(np.radians(40)), (h - 1) / 2],
                      [0, 0, 1.0]])
        out = []
        for k in range(self.cfg.views_per_instance):
            a = 2 * np.pi * k / self.cfg.views_per_instance
            eye = np.array([c[0] + r * np.cos(a), c[1] + r * np.sin(a), 1.2])
            T = look_at(eye, c)
            rgb, depth, alpha = render_numpy(self.ctx.gmap, T, K, w, h)
            if float(alpha.mean()) < 0.5:
                continue  # looking at the map from outside its walls / into the void
            out.append(View(f"render{k}", (np.clip(rgb, 0, 1) * 255).astype(np.uint8), depth, K, T))
        compute["views_rendered"] = compute.get("views_rendered", 0) + self.cfg.views_per_instance
        return out

    def _features(self, view: View) -> ImageFeatures:
        if view.keyframe_id is not None:
            return self.ctx.cached(f"feat:{self.cfg.features}:{self.cfg.long_side}:{view.keyframe_id}",
                                   lambda: detect(view.rgb, self.cfg.features, self.cfg.long_side))
        return detect(view.rgb, self.cfg.features, self.cfg.long_side)

    def localize(self, goal_rgb, category=None, robot_pose=None, hfov_deg=None, *, oracle_position=None) -> Estimate:
        timer = Timer()
        rgb = check_goal_rgb(goal_rgb)
        K = goal_intrinsics(rgb, hfov_deg)
        H, W = rgb.shape[:2]
        compute: dict[str, float] = {}
        with timer.stage("category"):
            cat, cat_src = goal_category(self.encoder, rgb, category)
        s, gres = global_regions(self.ctx, self.encoder, cat, peer_global_scoring(self.settings), timer)
        regions = gres.regions
        details: dict[str, Any] = {"category_source": cat_src, "features": self.cfg.features,
                                   "view_source": self.cfg.view_source}
        search = regions
        if not search:
            details["fallback"] = "no candidate region: the whole map is one instance"
            search = [region_from_ids(0, np.arange(len(self.ctx.means)), self.ctx.means, s)]
        with timer.stage("goal_features"):
            gf = detect(rgb, self.cfg.features, self.cfg.long_side)
        compute["goal_features"] = len(gf.pts)
        best_per_region: dict[int, tuple[int, View | None, np.ndarray, np.ndarray]] = {}
        n_views = 0
        for r in search:
            with timer.stage("views"):
                views = self._keyframe_views(r, compute) if self.cfg.view_source == "keyframes" \
                    else self._render_views(r, compute)
            best = (0, None, np.zeros((0, 2)), np.zeros((0, 2)))
            for v in views:
                with timer.stage("match"):
                    vf = self._features(v)
                    pa, pb, _ = match(gf, vf, self.cfg.ratio, self.cfg.ransac_px)
                n_views += 1
                if len(pa) > best[0]:
                    best = (len(pa), v, pa, pb)
            best_per_region[r.id] = best
        compute["views_matched"] = n_views
        win = max(search, key=lambda r: best_per_region[r.id][0])
        n_in, view, pa, pb = best_per_region[win.id]
        with timer.stage("pose"):
            how = "best_view"
            if view is None:
                # nothing matched anywhere: the keyframe that sees the winning region best, else the first
                views = self._keyframe_views(win, compute)
                if not views:
                    raise NoCandidatesError(f"no keyframe of map {self.ctx.map_id!r} sees a {cat!r} candidate")
                view = views[0]
                how = "no_match"
            T = np.asarray(view.world_from_camera, float)
            if self.cfg.pnp and view.depth is not None and len(pa) >= 12:
                Tp, n_pnp = pnp_pose(pa, pb, view.depth, view.K, view.world_from_camera, K,
                                     ransac_px=self.cfg.ransac_px)
                compute["pnp_inliers"] = n_pnp
                if Tp is not None and np.linalg.norm(Tp[:3, 3] - T[:3, 3]) < 5.0:
                    T, how = Tp, "pnp"
        with timer.stage("target"):
            tgt, rule = target_from_region(self.ctx.means, self.ctx.opacities, win.gaussian_ids, T, K, W, H)
        tot = sum(b[0] for b in best_per_region.values())
        conf = 0.0 if tot == 0 else (n_in / tot) * min(1.0, n_in / 50.0)
        details.update({"pose_rule": how, "best_view": view.name, "inliers": n_in, "target_rule": rule})
        geo = {rid: float(b[0]) for rid, b in best_per_region.items()} if regions else None
        return Estimate(method=self.method, category=cat, world_from_camera=T, target_position=np.asarray(tgt, float),
                        confidence=float(np.clip(conf, 0, 1)), region_id=int(win.id) if regions else None,
                        candidates=candidate_list(regions, geo), timings_ms=timer.total(), compute=compute,
                        details=details, semantic_scores=s)


__all__ = ["GaussNavLocalizer", "detect", "match", "pnp_pose"]
