"""The keyframe-matching pose stage (beyond the paper): the goal camera as precise as the map's real images allow.

The ray stage's pose (PnP on the scorer's attention, patch-sized correspondences) is a few centimetres
and degrees off on real recordings; the keyframes the map was built from are real images with real
depth. This stage, run last on the scorer methods (``KeyframePoseConfig``, on by default):

0. **the map's gate** (once per map version, :meth:`KeyframePoser.matchable`): where the keyframes do not
   match their neighbours (fewer than ``min_matching_pairs`` of the pairs share ``min_inliers`` matches
   consistent with their poses: a simulator's surfaces), no goal can verify against them and the stage
   stops before the goal's SIFT;
1. **candidate places**: the previous stage's pose, and the poses of the ``retrieval_seeds`` keyframes
   nearest to the goal image by the backbone's global descriptor (the retrieval floor's), so a goal
   the ray scoring put in the wrong room is still posed where retrieval would place it;
2. per place, the **keyframes that see what that camera sees** (:func:`covisible_keyframes`: the map's
   Gaussians the camera sees, ``refine.visible_gaussians``, tested against each keyframe's frustum
   and depth; the ``keyframes`` most co-visible, each seeing at least ``min_covisible`` of them);
3. the goal image **matched** against their images (OpenCV SIFT, Lowe's ratio and a mutual check,
   :func:`mutual_matches`), the keyframe keypoints **lifted** to world points with the keyframe's
   depth where it is smooth (:func:`lift_keypoints`);
4. one **PnP-RANSAC + Levenberg-Marquardt** over all the place's keyframes at once (:func:`solve_pose`),
   ``rounds`` times (each further selection from the last solved pose);
5. **verification**: a pose counts only with ``min_inliers`` inliers, ``min_inlier_ratio`` of the
   lifted matches, a median reprojection error under ``max_median_px``, inliers spread over
   ``min_spread`` of the image, and within ``max_move_m`` / ``max_turn_deg`` of its place's pose;
   the verified pose with most inliers wins, else the previous pose stands.

``details["keyframe_pose"]`` says what happened (per place: keyframes, matches, inliers, error, the
reason a pose was refused).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Sequence

import cv2
import numpy as np

from services.localization.config import KeyframePoseConfig
from services.localization.localizer import Estimate, Localizer, goal_intrinsics
from services.localization.rays import CameraView, visible_mask
from services.localization.sift_matching import mutual_matches, sift
from shared.geometry import make_se3, rotation_angle_deg


# --------------------------------------------------------------------------------------- pure pieces
@dataclass
class KeyframeFeatures:
    """A keyframe's SIFT keypoints that have a world point: pixels ``uv [n, 2]`` (keyframe pixels),
    descriptors ``desc [n, 128]`` uint8, world points ``X [n, 3]`` (m, float64)."""

    keyframe_id: int
    uv: np.ndarray
    desc: np.ndarray
    X: np.ndarray


@dataclass
class PoseMatches:
    """The 2D-3D matches a verified pose came from: goal pixels ``uv [M, 2]``, world points ``X [M, 3]``
    (m), the final ``inliers`` (indices into them) and the goal intrinsics ``K`` it was verified with."""

    uv: np.ndarray
    X: np.ndarray
    inliers: np.ndarray
    K: np.ndarray


def lift_keypoints(uv: np.ndarray, depth: np.ndarray, K: np.ndarray, world_from_camera: np.ndarray,
                   max_depth_step: float, edge_px: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """World points (m) of keyframe pixels ``uv [n, 2]`` from its z-depth ``depth [H, W]`` (m, 0 =
    none), bilinear between the four neighbouring pixels; only where all four are valid and differ by
    less than ``max_depth_step`` of their mean, and (``edge_px`` > 0) where the depth within
    ``edge_px`` pixels is all valid and spans less than ``max_depth_step`` per ``edge_px`` pixels
    of it (no depth edge nearby: colour and depth of real sensors are offset by pixels). Returns
    ``(X [m, 3], kept [n] bool)``."""
    H, W = depth.shape
    depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    u0 = np.floor(uv[:, 0]).astype(np.int64)
    v0 = np.floor(uv[:, 1]).astype(np.int64)
    inside = (u0 >= 0) & (v0 >= 0) & (u0 < W - 1) & (v0 < H - 1)
    u0c, v0c = np.clip(u0, 0, W - 2), np.clip(v0, 0, H - 2)
    d = np.stack([depth[v0c, u0c], depth[v0c, u0c + 1], depth[v0c + 1, u0c], depth[v0c + 1, u0c + 1]], 1).astype(np.float64)
    valid = inside & np.all(np.isfinite(d) & (d > 0.05), axis=1)
    mean = d.mean(1)
    valid &= (d.max(1) - d.min(1)) < max_depth_step * np.maximum(mean, 1e-6)
    if edge_px > 0:
        ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * edge_px + 1, 2 * edge_px + 1))
        lo, hi = cv2.erode(depth, ker)[v0c, u0c], cv2.dilate(depth, ker)[v0c, u0c]
        valid &= (lo > 0.05) & ((hi - lo) < 2.0 * max_depth_step * np.maximum(mean, 1e-6))
    fu, fv = uv[:, 0] - u0c, uv[:, 1] - v0c
    z = (d[:, 0] * (1 - fu) * (1 - fv) + d[:, 1] * fu * (1 - fv) + d[:, 2] * (1 - fu) * fv + d[:, 3] * fu * fv)
    uv_k, z_k = uv[valid], z[valid]
    pc = np.stack([(uv_k[:, 0] - K[0, 2]) / K[0, 0] * z_k, (uv_k[:, 1] - K[1, 2]) / K[1, 1] * z_k, z_k], 1)
    T = np.asarray(world_from_camera, np.float64)
    return pc @ T[:3, :3].T + T[:3, 3], valid


def keyframe_features(kf, cfg: KeyframePoseConfig) -> KeyframeFeatures:
    """SIFT of a stored keyframe (``shared.mapdir.Keyframe``) with its keypoints lifted to the world."""
    uv, desc = sift(kf.rgb, cfg.max_features, cfg.long_side)
    X, ok = lift_keypoints(uv, kf.depth, kf.K, kf.world_from_camera, cfg.max_depth_step,
                           int(round(cfg.edge_px * kf.depth.shape[1] / 640.0)))
    return KeyframeFeatures(int(kf.id), uv[ok], np.clip(desc[ok], 0, 255).astype(np.uint8), X)


def solve_pose(uv: np.ndarray, X: np.ndarray, K: np.ndarray, image_size: tuple[int, int], cfg: KeyframePoseConfig,
               seed: int = 0, out: dict | None = None, free_focal: bool = False) -> tuple[np.ndarray | None, dict]:
    """:func:`solve_once` ``cfg.ransac_restarts`` times, the matches in another (seeded) order each time
    after the first: the verified pose with most inliers (ties: the smaller median error), else the
    first attempt's refusal. Why: one RANSAC's consensus can settle on a pose centimetres off whose
    support is nearly as large as the right one's (7-Scenes frame 90: 6.4 or 0.25 cm by the order of
    the keypoints alone). Arguments as :func:`solve_once`."""
    best, first = None, None
    n = len(uv)
    for r in range(int(cfg.ransac_restarts)):
        o = np.arange(n) if r == 0 else np.random.default_rng([int(seed), r]).permutation(n)
        got: dict = {}
        T, info = solve_once(uv[o], X[o], K, image_size, cfg, seed, got, free_focal)
        first = first or (T, info, got)
        if T is not None and (best is None or (info["inliers"], -info["median_px"]) >
                              (best[1]["inliers"], -best[1]["median_px"])):
            best = (T, info, got)
    T, info, got = best or first
    if out is not None and "matches" in got:
        out["matches"] = got["matches"]
    return T, info


def solve_once(uv: np.ndarray, X: np.ndarray, K: np.ndarray, image_size: tuple[int, int], cfg: KeyframePoseConfig,
               seed: int = 0, out: dict | None = None, free_focal: bool = False) -> tuple[np.ndarray | None, dict]:
    """The goal camera's ``world_from_camera`` (optical) from 2D-3D matches: goal pixels ``uv [M, 2]``,
    world points ``X [M, 3]`` (m), intrinsics ``K``, image ``(W, H)``. PnP-RANSAC (EPnP minimal sets,
    ``ransac_px`` scaled to the image), then Levenberg-Marquardt on the inliers, the inliers re-found at
    the refined pose and LM once more. ``free_focal`` (a focal length that was only estimated): the
    RANSAC threshold doubled, and the first fits solve the focal length with the pose
    (:func:`services.localization.focal.refine_focal`; ``info["focal_px"]``), the verification at it.
    Returns (pose or None when it is not well supported, info); a verified pose's matches go to
    ``out["matches"]`` (:class:`PoseMatches`) when ``out`` is given."""
    W, H = image_size
    px = cfg.ransac_px * max(W, H) / cfg.long_side
    info: dict[str, Any] = {"matches": int(len(uv))}
    if len(uv) < max(6, cfg.min_inliers):
        return None, {**info, "result": "too few matches"}
    K = np.asarray(K, np.float64)
    cv2.setRNGSeed(int(seed))
    ok, rvec, tvec, inl = cv2.solvePnPRansac(np.ascontiguousarray(X, np.float64), np.ascontiguousarray(uv, np.float64),
                                             K, None, reprojectionError=px * (2.0 if free_focal else 1.0),
                                             iterationsCount=cfg.ransac_iterations, confidence=0.9999,
                                             flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < 6:
        return None, {**info, "result": "PnP-RANSAC found no pose"}
    idx = inl.ravel()
    if free_focal:
        from services.localization.focal import refine_focal

        R, _ = cv2.Rodrigues(rvec)
        fe = refine_focal(X, uv, idx, make_se3(R.T, -R.T @ tvec.ravel()), float(K[0, 0]), W, H, 2.0 * px, 6)
        if fe is None:
            return None, {**info, "result": "the focal length with the pose found no support"}
        K = np.array([[fe.focal_px, 0.0, K[0, 2]], [0.0, fe.focal_px, K[1, 2]], [0.0, 0.0, 1.0]])
        Rcw = fe.T[:3, :3].T
        rvec, tvec = cv2.Rodrigues(Rcw)[0], (-Rcw @ fe.T[:3, 3]).reshape(3, 1)
        idx = np.arange(len(uv))[np.linalg.norm(cv2.projectPoints(X, rvec, tvec, K, None)[0].reshape(-1, 2) - uv, axis=1) < px]
        info["focal_px"] = round(float(fe.focal_px), 3)
        if idx.size < 6:
            return None, {**info, "result": "PnP pose lost its inliers"}
    # LM on the inliers, the inliers again at the refined pose, the threshold narrowing to
    # final_px: the last fit uses the matches that agree to a fraction of a pixel-scale noise
    for thr in np.geomspace(px, max(px * cfg.final_px / cfg.ransac_px, 1e-3), 3):
        if free_focal:  # pose and focal length together
            R, _ = cv2.Rodrigues(rvec)
            fe = refine_focal(X, uv, idx, make_se3(R.T, -R.T @ tvec.ravel()), float(K[0, 0]), W, H, thr, 6)
            if fe is not None:
                K = np.array([[fe.focal_px, 0.0, K[0, 2]], [0.0, fe.focal_px, K[1, 2]], [0.0, 0.0, 1.0]])
                info["focal_px"] = round(float(fe.focal_px), 3)
                info["focal_rel_sigma"] = round(fe.rel_sigma, 5)
        rvec, tvec = cv2.solvePnPRefineLM(X[idx], uv[idx], K, None, rvec, tvec)
        proj, _ = cv2.projectPoints(X, rvec, tvec, K, None)
        err = np.linalg.norm(proj.reshape(-1, 2) - uv, axis=1)
        R, _ = cv2.Rodrigues(rvec)
        front = (X @ R.T + tvec.reshape(1, 3))[:, 2] > 0.02
        idx = np.flatnonzero((err < thr) & front)
        if idx.size < 6:
            return None, {**info, "inliers": int(idx.size), "result": "PnP pose lost its inliers"}
    rvec, tvec = cv2.solvePnPRefineLM(X[idx], uv[idx], K, None, rvec, tvec)
    proj, _ = cv2.projectPoints(X, rvec, tvec, K, None)
    err = np.linalg.norm(proj.reshape(-1, 2) - uv, axis=1)
    R, _ = cv2.Rodrigues(rvec)
    T = make_se3(R.T, -R.T @ tvec.ravel())
    med = float(np.median(err[idx])) * cfg.long_side / max(W, H)
    lo, hi = uv[idx].min(0), uv[idx].max(0)
    spread = float(np.prod(np.maximum(hi - lo, 0.0)) / (W * H))
    info.update(inliers=int(idx.size), inlier_ratio=round(idx.size / len(uv), 3), median_px=round(med, 3),
                spread=round(spread, 3))
    why = None
    if not np.all(np.isfinite(T)):
        why = "not finite"
    elif idx.size < cfg.min_inliers:
        why = f"{idx.size} inliers < {cfg.min_inliers}"
    elif idx.size / len(uv) < cfg.min_inlier_ratio:
        why = f"inlier ratio {idx.size / len(uv):.2f} < {cfg.min_inlier_ratio}"
    elif med > cfg.max_median_px:
        why = f"median reprojection {med:.2f} px > {cfg.max_median_px}"
    elif spread < cfg.min_spread:
        why = f"inliers cover {spread:.3f} of the image < {cfg.min_spread}"
    if why is not None:
        return None, {**info, "result": f"refused: {why}"}
    if out is not None:
        out["matches"] = PoseMatches(uv, X, idx, K)
    return T, {**info, "result": "verified"}


def pose_from_keyframes(goal: tuple[np.ndarray, np.ndarray], feats: Sequence[KeyframeFeatures], K: np.ndarray,
                        image_size: tuple[int, int], cfg: KeyframePoseConfig, matched: dict | None = None,
                        out: dict | None = None, free_focal: bool = False) -> tuple[np.ndarray | None, dict]:
    """The goal camera from its SIFT ``(uv [n, 2], desc [n, 128])`` matched against the lifted
    keypoints of several keyframes at once (:func:`mutual_matches` per keyframe, one
    :func:`solve_pose` over all). ``matched`` (keyframe id -> index pairs) keeps matches between
    calls. Returns (verified pose or None, info with the matches per keyframe); ``out`` and
    ``free_focal`` as in :func:`solve_pose`."""
    matched = {} if matched is None else matched
    uv, X, per_kf = [np.zeros((0, 2))], [np.zeros((0, 3))], {}
    for f in feats:
        if f.keyframe_id not in matched:
            matched[f.keyframe_id] = mutual_matches(goal[1], f.desc, cfg.ratio)
        ia, ib = matched[f.keyframe_id]
        uv.append(goal[0][ia])
        X.append(f.X[ib])
        per_kf[str(f.keyframe_id)] = int(len(ia))
    T, info = solve_pose(np.concatenate(uv), np.concatenate(X), K, image_size, cfg, out=out, free_focal=free_focal)
    return T, {"matches_per_keyframe": per_kf, **info}


def covisible_keyframes(points: np.ndarray, cameras: Sequence[tuple[int, CameraView]], n: int,
                        min_share: float) -> list[tuple[int, float]]:
    """The ``n`` keyframes (``(id, small camera with depth)``) that see most of ``points [P, 3]``
    (world, m; inside their image and not behind their depth), each seeing at least ``min_share`` of
    them: ``[(id, share)]``, most first."""
    if len(points) == 0:
        return []
    share = np.array([float(visible_mask(points, cam, max_depth=8.0).mean()) for _, cam in cameras])
    order = np.argsort(-share, kind="stable")
    return [(int(cameras[i][0]), float(share[i])) for i in order[:n] if share[i] >= max(min_share, 1e-9)]


def consistent(T: np.ndarray, T_ref: np.ndarray, cfg: KeyframePoseConfig) -> str | None:
    """None when ``T`` lies within ``max_move_m`` / ``max_turn_deg`` of ``T_ref``, else why not."""
    d = float(np.linalg.norm(T[:3, 3] - T_ref[:3, 3]))
    a = float(rotation_angle_deg(T[:3, :3], T_ref[:3, :3]))
    if d > cfg.max_move_m:
        return f"moved {d:.2f} m > {cfg.max_move_m} from its place"
    if a > cfg.max_turn_deg:
        return f"turned {a:.1f} deg > {cfg.max_turn_deg} from its place"
    return None


# ------------------------------------------------------------------------------------- on a map
def small_keyframe_cameras(ctx) -> list[tuple[int, CameraView]]:
    """Every keyframe of the map ``ctx`` as a camera with its depth at ~80 px wide (cached per map
    version): co-visibility tests against all keyframes stay cheap."""
    def make():
        out = []
        for info in ctx.keyframe_infos:
            kf = info.load()
            f = max(1, int(kf.width) // 80)
            d = np.ascontiguousarray(kf.depth[::f, ::f])
            K = kf.K.copy()
            K[0, :] /= f
            K[1, :] /= f
            out.append((kf.id, CameraView(kf.world_from_camera, K, d.shape[1], d.shape[0], d)))
        return out

    return ctx.cached("gaussnav:small_cameras", make)


class KeyframePoser:
    """The stage on one map (``ctx``: :class:`~services.localization.mapstate.MapContext`)."""

    def __init__(self, ctx, cfg: KeyframePoseConfig):
        self.ctx, self.cfg = ctx, cfg
        #: the matches of the last :meth:`run`'s verified pose (None when none verified)
        self.last_matches: PoseMatches | None = None

    def features(self, kf_id: int) -> KeyframeFeatures:
        """The lifted SIFT of keyframe ``kf_id`` (cached per map version)."""
        c = self.cfg
        return self.ctx.cached(f"kfpose:{c.max_features}:{c.long_side}:{c.max_depth_step}:{c.edge_px}:{kf_id}",
                               lambda: keyframe_features(self.ctx.md.keyframe(kf_id), c))

    def prepare(self) -> int:
        """The lifted SIFT of every keyframe now (kept per map version): no goal pays for them. Returns
        how many keyframes."""
        infos = list(self.ctx.keyframe_infos)
        for info in infos:
            self.features(int(info.id))
        small_keyframe_cameras(self.ctx)
        self.matchable()
        return len(infos)

    def _pairs(self):
        """Matches between neighbouring keyframes (``colour_model.keyframe_pair_matches``, every pair
        kept), cached per map version."""
        from services.localization.colour_model import keyframe_pair_matches

        def make():
            infos = list(self.ctx.keyframe_infos)
            return keyframe_pair_matches([self.features(int(i.id)) for i in infos],
                                         {int(i.id): i.world_from_camera for i in infos}, ratio=self.cfg.ratio,
                                         min_matches=0)

        return self.ctx.cached(f"kfpose:pairs:{self.cfg.max_features}:{self.cfg.long_side}:{self.cfg.ratio}", make)

    def matchable(self) -> tuple[bool, float]:
        """(whether the stage can verify a goal on this map, the share of neighbouring keyframe pairs that
        share ``min_inliers`` matches consistent with their poses): a map whose keyframes do not match
        each other gives a goal image nothing to verify against (a generated home's surfaces: 0.04 of
        the pairs; 7-Scenes: 0.78), so the stage stops there before the goal's SIFT. A map of one
        keyframe has no pairs and is not gated."""
        from services.localization.colour_model import matching_pair_share

        infos = list(self.ctx.keyframe_infos)
        if not infos:
            return False, float("nan")
        share = self.ctx.cached(f"kfpose:pair_share:{self.cfg.max_features}:{self.cfg.long_side}:{self.cfg.ratio}:"
                                f"{self.cfg.ransac_px}:{self.cfg.min_inliers}",
                                lambda: matching_pair_share(self._pairs(), infos[0].K,
                                                            self.cfg.ransac_px * max(infos[0].width, infos[0].height)
                                                            / self.cfg.long_side, self.cfg.min_inliers))
        return bool(not np.isfinite(share) or share >= self.cfg.min_matching_pairs), share

    def colour_model(self):
        """How well the keyframes' colour images agree with their poses and intrinsics
        (:func:`services.localization.colour_model.calibrate_colour_camera` over neighbouring keyframes'
        matches, pairs with 30 or more; cached per map version), or None without such pairs. A diagnosis
        of what limits the stage's precision on a recording (module ``colour_model``), not used to pose."""
        from services.localization.colour_model import calibrate_colour_camera

        def make():
            pairs = [p for p in self._pairs() if len(p.uv_a) >= 30]
            return calibrate_colour_camera(pairs, next(iter(self.ctx.keyframe_infos)).K) if pairs else None

        return self.ctx.cached(f"kfpose:colour_model:{self.cfg.max_features}:{self.cfg.long_side}:{self.cfg.ratio}", make)

    def _seen_points(self, T: np.ndarray, K: np.ndarray, W: int, H: int, n: int = 600) -> np.ndarray:
        from services.localization.refine import visible_gaussians

        ids = visible_gaussians(self.ctx.gmap, T, K, W, H, long_side=64)
        if ids.size > n:
            ids = ids[np.linspace(0, ids.size - 1, n).astype(np.int64)]
        return np.asarray(self.ctx.means[ids], np.float64)

    def _keyframe_points(self, kf_id: int, n: int = 600) -> np.ndarray | None:
        """World points of a keyframe's own (80 px) depth: what a camera at its pose sees, without a render."""
        cam = next((c for k, c in small_keyframe_cameras(self.ctx) if k == kf_id), None)
        if cam is None or cam.depth is None:
            return None
        v, u = np.nonzero(np.isfinite(cam.depth) & (cam.depth > 0.05))
        if v.size == 0:
            return None
        pick = np.linspace(0, v.size - 1, min(n, v.size)).astype(np.int64)
        z = cam.depth[v[pick], u[pick]].astype(np.float64)
        pc = np.stack([(u[pick] - cam.K[0, 2]) / cam.K[0, 0] * z, (v[pick] - cam.K[1, 2]) / cam.K[1, 1] * z, z], 1)
        T = np.asarray(cam.world_from_camera, np.float64)
        return pc @ T[:3, :3].T + T[:3, 3]

    def pose_place(self, goal: tuple[np.ndarray, np.ndarray], K: np.ndarray, size: tuple[int, int], T_place: np.ndarray,
                   matched: dict, compute: dict, seen: np.ndarray | None = None, free_focal: bool = False
                   ) -> tuple[np.ndarray | None, dict]:
        """Pose the goal (its SIFT ``(uv, desc)``) at one candidate place ``T_place``: ``rounds`` of
        keyframe selection (the first from ``seen``, world points the place's camera sees, when given)
        -> matching (``matched``: keyframe id -> (goal idx, keyframe idx), shared by the places of one
        goal) -> PnP over the selected keyframes; the verified round with most inliers that is
        consistent with the place, or None."""
        c = self.cfg
        W, H = size
        cams = small_keyframe_cameras(self.ctx)
        T_from, best, rows = np.asarray(T_place, np.float64), None, []
        used: list[int] = []
        for rnd in range(c.rounds):
            pts = seen if rnd == 0 and seen is not None else self._seen_points(T_from, K, W, H)
            sel = covisible_keyframes(pts, cams, c.keyframes, c.min_covisible)
            new = [k for k, _ in sel if k not in used]
            if rnd > 0 and not new:
                break  # the same keyframes: the same pose
            used += new
            n0 = len(matched)
            out: dict = {}
            T, info = pose_from_keyframes(goal, [self.features(k) for k in used], K, (W, H), c, matched, out,
                                          free_focal)
            compute["keyframes_matched"] = compute.get("keyframes_matched", 0) + len(matched) - n0
            info = {"round": rnd, "keyframes": {str(k): s for k, s in sel}, **info}
            if T is not None:
                why = consistent(T, T_place, c)
                if why is not None:
                    T, info["result"] = None, f"refused: {why}"
            rows.append(info)
            if T is None:
                break
            if best is None or info["inliers"] >= best[1]["inliers"]:  # a round that loses support is not kept
                best = (T, info, out["matches"])
            T_from = T
        self._place_matches = None if best is None else best[2]
        return (None if best is None else best[0]), {"rounds": rows, "inliers": 0 if best is None else best[1]["inliers"]}

    def places(self, T_ray: np.ndarray, goal_descriptor: np.ndarray | None, descriptors,
               extra: Sequence[tuple[str, np.ndarray]] = ()) -> list[tuple[str, np.ndarray]]:
        """The candidate places: ("ray", the ray stage's pose), ``extra`` (e.g. ("refined", the
        render-and-match refinement's pose)) and ("retrieval:<keyframe>", its pose) of the
        ``retrieval_seeds`` keyframes nearest by the global descriptor."""
        out = [("ray", np.asarray(T_ray, np.float64))] + [(n, np.asarray(T, np.float64)) for n, T in extra]
        if self.cfg.retrieval_seeds and goal_descriptor is not None and descriptors is not None:
            ids, D = descriptors
            order = np.argsort(-(D @ goal_descriptor), kind="stable")[: self.cfg.retrieval_seeds]
            poses = {int(i.id): i.world_from_camera for i in self.ctx.keyframe_infos}
            out += [(f"retrieval:{int(ids[j])}", np.asarray(poses[int(ids[j])], np.float64)) for j in order
                    if int(ids[j]) in poses]
        return out

    def run(self, goal_rgb: np.ndarray, K: np.ndarray, T_ray: np.ndarray, goal_descriptor=None, descriptors=None,
            compute: dict | None = None, extra_places: Sequence[tuple[str, np.ndarray]] = (), free_focal: bool = False
            ) -> tuple[np.ndarray | None, str | None, dict]:
        """(the verified pose with most inliers or None, its place, what happened); places as in
        :meth:`places`; ``free_focal``: the focal length of ``K`` is solved with each pose
        (:func:`solve_pose`; the winner's in :attr:`last_matches`)."""
        compute = {} if compute is None else compute
        H, W = goal_rgb.shape[:2]
        t0 = time.perf_counter()
        self.last_matches = None
        ok, share = self.matchable()
        if not ok:
            return None, None, {"result": f"skipped: {share:.2f} of the map's neighbouring keyframe pairs match each "
                                          f"other (< {self.cfg.min_matching_pairs}): nothing to verify a goal against",
                                "places": {}, "ms": round((time.perf_counter() - t0) * 1e3, 1)}
        goal = sift(goal_rgb, self.cfg.max_features, self.cfg.long_side)
        compute["goal_sift"] = int(len(goal[0]))
        matched: dict = {}
        self.last_matches = None
        results, best = {}, (None, None, 0)
        covered: set[str] = set()
        for name, Tp in self.places(T_ray, goal_descriptor, descriptors, extra_places):
            if name.split(":")[-1] in covered:  # a retrieval place among the keyframes already posed from
                results[name] = {"result": "skipped: its keyframe was matched at an earlier place", "inliers": 0}
                continue
            kf = int(name.split(":")[1]) if name.startswith("retrieval:") else None
            T, info = self.pose_place(goal, K, (W, H), Tp, matched, compute,
                                      None if kf is None else self._keyframe_points(kf), free_focal)
            results[name] = info
            covered |= {k for r in info["rounds"] for k in r.get("keyframes", {})}
            if T is not None and info["inliers"] > best[2]:
                best = (T, name, info["inliers"])
                self.last_matches = self._place_matches
        info = {"places": results, "ms": round((time.perf_counter() - t0) * 1e3, 1)}
        if best[0] is None:
            info["result"] = "kept the previous pose (no verified keyframe pose)"
        else:
            info.update(result="accepted", place=best[1], inliers=best[2],
                        moved_m=round(float(np.linalg.norm(best[0][:3, 3] - T_ray[:3, 3])), 4),
                        turned_deg=round(float(rotation_angle_deg(best[0][:3, :3], T_ray[:3, :3])), 3))
        return best[0], best[1], info


# ------------------------------------------------------------------------------- as a final stage

class KeyframePosedLocalizer(Localizer):
    """A scorer method's localizer followed by the keyframe-matching stage (module docstring): its
    pose is replaced by the stage's verified one; ``details["keyframe_pose"]`` says what happened,
    the timings get a ``keyframe_pose`` stage. When a place other than the ray stage's wins and the
    camera moved more than ``RETARGET_M``, the target becomes the surface at the new image's centre.
    After the render-and-match refinement (``+refine``) the refined pose is one more place and, when no
    place verifies, the unrefined pose stands (on the 7-Scenes stretch protocol the refinement moved 10
    of 15 far goals' ray poses further from the truth, and the render's similarity did not tell which)."""

    #: a camera moved this far (m) to another place no longer looks at the ray stage's target
    RETARGET_M = 0.5

    def __init__(self, base: Localizer, ctx, backbone, settings, method: str | None = None):
        self.base, self.ctx, self.backbone, self.settings = base, ctx, backbone, settings
        self.method = method or base.method
        self.last_matches: PoseMatches | None = None

    def _descriptors(self):
        from services.localization.retrieval import RetrievalLocalizer

        if not self.settings.keyframe_pose.retrieval_seeds:
            return None
        return RetrievalLocalizer(self.ctx, None, self.backbone, self.settings).descriptors()

    def localize(self, goal_rgb, category=None, robot_pose=None, hfov_deg=None, *, oracle_position=None) -> Estimate:
        est = self.base.localize(goal_rgb, category, robot_pose, hfov_deg, oracle_position=oracle_position)
        return self.pose_estimate(est, goal_rgb, hfov_deg)

    def pose_estimate(self, est: Estimate, goal_rgb, hfov_deg=None, free_focal: bool = False) -> Estimate:
        """``est`` (the base localizer's estimate of ``goal_rgb``) posed by the stage in place; the
        verified pose's matches (and intrinsics: ``free_focal`` solves the focal length with the pose,
        for a field of view that was only estimated) stay in :attr:`last_matches`."""
        from services.localization.backbone import check_goal_rgb
        from services.localization.refine import centre_surface_point

        t = time.perf_counter()
        rgb = check_goal_rgb(goal_rgb)
        K = goal_intrinsics(rgb, hfov_deg)
        H, W = rgb.shape[:2]
        desc = est.goal_descriptor
        if desc is None and self.settings.keyframe_pose.retrieval_seeds:
            desc = self.backbone.patches(rgb, K, self.settings.scorer.goal_long_side).descriptor()
        # after the render-and-match refinement its pose is one more place, and the ray stage's pose
        # stands when nothing verifies: a refinement counts only as far as the keyframes confirm it
        T0 = est.details.get("unrefined_world_from_camera")
        extra = [] if T0 is None else [("refined", est.world_from_camera)]
        T_ray = est.world_from_camera if T0 is None else np.asarray(T0, np.float64)
        poser = KeyframePoser(self.ctx, self.settings.keyframe_pose)
        T, place, info = poser.run(rgb, K, T_ray, desc, self._descriptors(), est.compute, extra, free_focal)
        self.last_matches = poser.last_matches
        if T is None and T0 is not None:
            est.world_from_camera = T_ray
            info["refine"] = "not confirmed: the ray stage's pose stands"
        if T is not None:
            info["previous_world_from_camera"] = np.asarray(est.world_from_camera, float).round(6).tolist()
            if place != "ray" and info["moved_m"] > self.RETARGET_M:
                p = centre_surface_point(self.ctx.gmap, T, K, W, H)
                if p is not None:
                    est.target_position = np.asarray(p, float)
                    est.details["target_rule"] = "image_centre (keyframe pose at another place)"
            est.world_from_camera = T
        est.compute["keyframe_pose_accepted"] = int(T is not None)
        est.details["keyframe_pose"] = info
        ms = (time.perf_counter() - t) * 1e3
        est.timings_ms["keyframe_pose"] = ms
        est.timings_ms["total"] = est.timings_ms.get("total", 0.0) + ms
        est.method = self.method
        return est


__all__ = ["KeyframeFeatures", "PoseMatches", "KeyframePoser", "KeyframePosedLocalizer", "lift_keypoints", "keyframe_features",
           "solve_pose", "solve_once", "pose_from_keyframes", "covisible_keyframes", "consistent", "small_keyframe_cameras"]
