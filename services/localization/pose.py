"""From ray scores to a camera pose and a target position (paper §3.4, 6DGS inference).

* :func:`score_rays`: attention of the goal image's patches over a ray set; ray scores.
* :func:`top_rays`: the ``k`` best rays, at most one per Gaussian (duplicate origins dropped).
* :func:`camera_centre`: robust least-squares intersection of the top rays, weighted by score.
* :func:`orientation_from_correspondences`: each patch's attended rays give the 3-D point it sees;
  with the camera centre, bearings of patches vs directions to those points (plus the predicted
  gravity direction) give the rotation by weighted Kabsch with Cauchy re-weighting.
* :func:`orientation_from_mean_direction`: 6DGS's rule, view direction = score-weighted mean direction
  from the centre to the top rays' origins in front of it, plus the up vector.
* :func:`target_from_region`: the target object's position from the winning region.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from services.localization.errors import DegenerateRaysError, InvalidInputError
from services.localization.rays import RaySet, project_to_camera, triangulate_robust
from services.localization.scorer import Keys, Queries, RayImageScorer
from services.localization.upright import UprightRule, choose_pose, upright_refine, upright_rotation
from shared.geometry import look_at, make_se3


@dataclass
class ScoredRays:
    rays: RaySet
    scores: np.ndarray  # [R]
    attention: np.ndarray | None = None  # [P, R]
    # each patch's most attended rays, (values [P, m], ray indices [P, m]) in decreasing order:
    # computed once (attention_top) for PnP, the orientation and the gaze point alike
    _top: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False, compare=False)


@torch.no_grad()
def encode_keys(net: RayImageScorer, rays: RaySet, gaussian_features: np.ndarray | None, chunk: int = 65536) -> Keys:
    ks, fs = [], []
    for s in range(0, len(rays), chunk):
        r = rays.subset(slice(s, s + chunk))
        f = None if gaussian_features is None else torch.from_numpy(gaussian_features[r.gaussian_ids])
        kk = net.encode_rays(torch.from_numpy(r.origins), torch.from_numpy(r.directions), torch.from_numpy(r.colours), f)
        ks.append(kk.k)
        fs.append(kk.f)
    if not ks:
        return Keys(torch.zeros((0, net.cfg.dim)), None)
    return Keys(torch.cat(ks), None if fs[0] is None else torch.cat(fs))


class GaussianKeys:
    """Per-Gaussian ray keys of one scorer on one map, computed once per Gaussian and kept.

    A ray's key reads its origin and direction only with ``ScorerConfig.ray_origin`` /
    ``ray_direction`` (off by default) and its colour, which depends on the direction only through
    view-dependent SH (none in a degree-0 map); otherwise every ray of a Gaussian has that Gaussian's
    key (its colour and lifted feature), and encoding each drawn ray again -- ~0.1 s of CPU per goal
    for a 24576-ray dense pass -- recomputes the same numbers. :meth:`applies` says whether
    that holds; :meth:`keys` encodes the Gaussians not seen before and gathers. ``[N, dim]`` float32 at
    most (123 MB for 240k Gaussians at dim 128), filled only where asked (:meth:`fill` for all); a scorer
    that reads the lifted features keeps them beside the keys, ``[N, dim + feature_dim]`` (184 MB at
    240k), so one gather gives both and the logits take one product (``Keys.kf``).
    """

    def __init__(self, net: RayImageScorer, source, gaussian_features: np.ndarray | None):
        import threading

        if not self.applies(net, source):
            raise InvalidInputError("this scorer's ray keys depend on more than the ray's Gaussian")
        self.net, self.source, self.features = net, source, gaussian_features
        self._k: torch.Tensor | None = None
        self._have = np.zeros(len(source), dtype=bool)
        self._lock = threading.Lock()

    @staticmethod
    def applies(net: RayImageScorer, source) -> bool:
        """Whether the keys of ``net`` on rays of ``source`` (a :class:`~services.localization.rays.RaySource`)
        are a function of the ray's Gaussian alone."""
        view_dependent = source.sh_rest is not None and source.sh_rest.shape[1] > 0
        return not (net.cfg.ray_origin or net.cfg.ray_direction or view_dependent)

    @property
    def filled(self) -> int:
        return int(self._have.sum())

    def fill(self, gaussian_ids: np.ndarray | None = None, chunk: int = 65536) -> None:
        """Encode the Gaussians ``gaussian_ids`` (all of the source's valid ones by default) not yet encoded."""
        from services.localization.rays import eval_sh_colour

        ids = np.flatnonzero(self.source.valid) if gaussian_ids is None else np.unique(np.asarray(gaussian_ids, np.int64))
        with self._lock:
            todo = ids[~self._have[ids]]
            if todo.size == 0:
                return
            d = self.net.cfg.dim
            if self._k is None:
                self._k = torch.empty((len(self.source), d + (self.features.shape[1] if self._joint else 0)),
                                      dtype=torch.float32)
            for s in range(0, todo.size, chunk):
                g = todo[s:s + chunk]
                # the colour exactly as sample_rays computes it (degree 0: the direction does not enter)
                col = eval_sh_colour(self.source.sh_dc[g], None, np.zeros((g.size, 3))).astype(np.float32)
                rays = RaySet(np.zeros((g.size, 3), np.float32), np.zeros((g.size, 3), np.float32), col, g)
                gt = torch.from_numpy(g)
                self._k[gt, :d] = encode_keys(self.net, rays, self.features).k
                if self._joint:
                    self._k[gt, d:] = torch.from_numpy(np.asarray(self.features[g], np.float32))
            self._have[todo] = True

    @property
    def _joint(self) -> bool:
        return self.features is not None and bool(self.net.cfg.ray_features)

    def keys(self, gaussian_ids: np.ndarray) -> Keys:
        """The keys of rays from ``gaussian_ids [R]`` (a ray set's ``gaussian_ids``)."""
        g = np.asarray(gaussian_ids, np.int64)
        d = self.net.cfg.dim
        if g.size == 0:
            f = torch.zeros((0, self.features.shape[1])) if self._joint else None
            return Keys(torch.zeros((0, d)), f)
        if not self._have[g].all():
            self.fill(g)
        # index_select: a fifth of the CPU of advanced indexing for 24k rows of 128 (one-off timing, one thread)
        kf = torch.index_select(self._k, 0, torch.from_numpy(g))
        if not self._joint:
            return Keys(kf, None)
        return Keys(kf[:, :d], kf[:, d:], kf)


@torch.no_grad()
def score_rays(net: RayImageScorer, q: Queries, rays: RaySet, gaussian_features: np.ndarray | None = None,
               keep_attention: bool = False, keys: Keys | None = None) -> ScoredRays:
    """Scores of ``rays`` for the image queries ``q`` (batch of 1; softmax over exactly these rays)."""
    if len(rays) == 0:
        raise DegenerateRaysError("no rays to score")
    k = encode_keys(net, rays, gaussian_features) if keys is None else keys
    att = net.attention(q, k)[0]  # [P, R]
    scores = att.sum(0).numpy().astype(np.float64)
    return ScoredRays(rays, scores, att.numpy() if keep_attention else None)


def top_rays(scores: np.ndarray, gaussian_ids: np.ndarray, k: int, unique: bool = True) -> np.ndarray:
    """Indices of the ``k`` best-scored rays; with ``unique`` at most one ray per Gaussian."""
    order = np.argsort(-np.asarray(scores), kind="stable")
    if not unique:
        return order[:k]
    g = np.asarray(gaussian_ids)[order]
    _, first = np.unique(g, return_index=True)
    keep = order[np.sort(first)]
    return keep[:k]


def camera_centre(sr: ScoredRays, k: int, robust_iters: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Robust score-weighted intersection of the top-``k`` rays; returns (centre, indices used)."""
    idx = top_rays(sr.scores, sr.rays.gaussian_ids, k)
    if idx.size < 2:
        raise DegenerateRaysError(f"only {idx.size} distinct rays to triangulate")
    w = np.maximum(sr.scores[idx], 1e-12)
    p = triangulate_robust(sr.rays.origins[idx], sr.rays.directions[idx], w / w.max(), iters=robust_iters)
    return p, idx


def kabsch(cam_vecs: np.ndarray, world_vecs: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Rotation ``R`` (world_from_camera) minimising ``sum w |R a - b|^2`` for unit vectors a (camera)
    and b (world)."""
    a = np.asarray(cam_vecs, np.float64)
    b = np.asarray(world_vecs, np.float64)
    w = np.asarray(weights, np.float64)
    H = (a * w[:, None]).T @ b
    U, S, Vt = np.linalg.svd(H)
    if S[1] < 1e-9 * max(S[0], 1e-300):
        raise DegenerateRaysError("rotation is not determined by the correspondences (collinear)")
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T


def _unit(v):
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def attention_top(sr: ScoredRays, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Each patch's ``m`` largest attention values ``[P, m]`` and their ray indices ``[P, m]``, largest
    first. Kept on ``sr`` (at least the top 8): a partial sort of ``[P, R]`` costs ~9 ms a pass at 256
    patches x 24k rays on one core, and PnP, the orientation and the gaze point each read it."""
    if sr.attention is None:
        raise InvalidInputError("the patches' top rays need the attention matrix (score_rays(keep_attention=True))")
    m = int(min(m, sr.attention.shape[1]))
    if sr._top is None or sr._top[0].shape[1] < m:
        k = int(min(max(m, 8), sr.attention.shape[1]))
        wt, it = torch.topk(torch.from_numpy(np.ascontiguousarray(sr.attention)), k, dim=1, sorted=True)
        sr._top = (wt.numpy(), it.numpy())
    return sr._top[0][:, :m], sr._top[1][:, :m]


def patch_points(sr: ScoredRays, top_m: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """For each patch, the attention-weighted origin of its ``top_m`` most attended rays ``[P, 3]`` and
    the attention mass on them ``[P]`` (how sure the patch is)."""
    w, idx = attention_top(sr, top_m)
    X = np.einsum("pm,pmc->pc", w, sr.rays.origins[idx].astype(np.float64)) / np.maximum(w.sum(1, keepdims=True), 1e-12)
    return X, w.sum(1)


def orientation_from_correspondences(centre: np.ndarray, sr: ScoredRays, bearings: np.ndarray,
                                     up_cam: np.ndarray | None, *, up_weight: float = 0.25, iters: int = 4,
                                     min_dist: float = 0.2) -> np.ndarray:
    """Rotation (world_from_camera) aligning patch bearings with the directions from ``centre`` to the
    points the patches attend to (weighted by attention mass), plus ``up_cam`` <-> world z."""
    X, conf = patch_points(sr)
    d = X - centre[None, :]
    dist = np.linalg.norm(d, axis=1)
    ok = dist > min_dist
    if ok.sum() < 3:
        raise DegenerateRaysError("fewer than 3 patches attend to points away from the camera centre")
    a = _unit(np.column_stack([bearings[ok, 0], bearings[ok, 1], np.ones(ok.sum())]))
    b = d[ok] / dist[ok, None]
    w = conf[ok].astype(np.float64)
    w = w / max(w.sum(), 1e-12)
    if up_cam is not None and up_weight > 0:
        a = np.vstack([a, _unit(np.asarray(up_cam, np.float64))[None]])
        b = np.vstack([b, [[0.0, 0.0, 1.0]]])
        w = np.append(w, up_weight)
    w0 = w.copy()
    R = kabsch(a, b, w)
    for _ in range(iters):
        r = np.linalg.norm(a @ R.T - b, axis=1)  # chord ~ angle
        c = max(1.5 * float(np.median(r[: ok.sum()])), np.radians(2.0))
        w = w0 / (1.0 + (r / c) ** 2)
        if up_cam is not None and up_weight > 0:
            w[-1] = w0[-1]
        R = kabsch(a, b, w)
    return R


def rotation_from_view_and_up(view_dir: np.ndarray, up_cam: np.ndarray | None) -> np.ndarray:
    """world_from_camera rotation with optical axis ``view_dir`` (world) and the world's up seen as
    ``up_cam`` in the camera (None: no roll)."""
    v = _unit(np.asarray(view_dir, np.float64))
    if up_cam is None:
        up = np.array([0.0, 0.0, 1.0])
        if abs(v @ up) > 0.999:
            up = np.array([1.0, 0.0, 0.0])
        return look_at(np.zeros(3), v, up=up)[:3, :3]
    a = np.array([[0.0, 0.0, 1.0], _unit(np.asarray(up_cam, np.float64))])
    b = np.array([v, [0.0, 0.0, 1.0]])
    return kabsch(a, b, np.array([1.0, 1.0]))


def orientation_from_mean_direction(centre: np.ndarray, sr: ScoredRays, idx: np.ndarray,
                                    up_cam: np.ndarray | None) -> np.ndarray:
    """6DGS: view direction = score-weighted mean of the unit directions from the centre to the top
    rays' origins that lie in front of it (the ray points back at the centre)."""
    o = sr.rays.origins[idx].astype(np.float64)
    dvec = o - centre[None]
    front = np.einsum("ij,ij->i", dvec, sr.rays.directions[idx]) < 0
    if not np.any(front):
        front = np.ones(len(idx), bool)
    v = np.sum(_unit(dvec[front]) * sr.scores[idx][front, None], axis=0)
    if np.linalg.norm(v) < 1e-9:
        raise DegenerateRaysError("the top rays' directions cancel out")
    return rotation_from_view_and_up(v, up_cam)


def pose_matrix(R: np.ndarray, centre: np.ndarray) -> np.ndarray:
    return make_se3(R, centre)


def target_from_region(means: np.ndarray, weights: np.ndarray | None, region_ids: np.ndarray,
                       world_from_camera: np.ndarray | None, K: np.ndarray | None, width: int, height: int,
                       min_in_view: int = 10) -> tuple[np.ndarray, str]:
    """The target object's position from the winning region.

    The region's Gaussians that the estimated goal camera sees (inside its image, in front of it) are
    what the goal image shows of the object; their ``weights``-weighted (opacity) centroid is the target.
    When the camera is unknown or sees fewer than ``min_in_view`` of them, the weighted centroid of the
    whole region. Returns (position, how)."""
    ids = np.asarray(region_ids, np.int64)
    if ids.size == 0:
        raise InvalidInputError("empty region")
    P = np.asarray(means, np.float64)[ids]
    w = np.ones(len(ids)) if weights is None else np.asarray(weights, np.float64)[ids]
    if world_from_camera is not None and K is not None:
        _, _, inside = project_to_camera(P, world_from_camera, K, width, height)
        if inside.sum() >= min_in_view:
            return np.average(P[inside], axis=0, weights=w[inside] + 1e-12), "region_in_view"
    return np.average(P, axis=0, weights=w + 1e-12), "region"


def nearest_region(point: np.ndarray, means: np.ndarray, id_lists, max_dist_m: float) -> int | None:
    """Index into ``id_lists`` (Gaussian ids of each region) of the region with a Gaussian centre
    (world ``means [N, 3]``) nearest to ``point`` ``[3]``, if that is within ``max_dist_m``; else None."""
    best, best_d = None, float(max_dist_m)
    p = np.asarray(point, np.float64)
    M = np.asarray(means)
    for i, ids in enumerate(id_lists):
        ids = np.asarray(ids, np.int64)
        if ids.size == 0:
            continue
        # gather the region's rows before the cast: a float32 map is not copied whole once per region
        d = float(np.sqrt(np.min(np.sum((M[ids].astype(np.float64) - p) ** 2, axis=1))))
        if d <= best_d:
            best, best_d = i, d
    return best


#: minimal solvers of the PnP-RANSAC (OpenCV flags): EPnP samples 5 correspondences, AP3P 4
RANSAC_SOLVERS = ("epnp", "ap3p")
RANSAC_KINDS = ("usac", "classic")


def _ransac(X, px, K, thr_px: float, iterations: int, solver: str, kind: str):
    """One OpenCV PnP-RANSAC on ``X [N, 3]`` <-> ``px [N, 2]`` at ``thr_px``: ``usac`` (OpenCV's USAC:
    PROSAC sampling -- the correspondences must come best first --, MSAC scoring, inner local
    optimisation; it stops once ``iterations`` or its confidence is reached) or ``classic``
    (``cv2.solvePnPRansac`` with the ``solver`` minimal solver, uniform sampling, drawing from
    OpenCV's global generator, ``cv2.setRNGSeed``). USAC keeps its own generator at its default state:
    the same correspondences give the same pose. Returns (ok, rvec, tvec, inliers or None)."""
    import cv2

    if kind not in RANSAC_KINDS:
        raise InvalidInputError(f"unknown PnP-RANSAC kind {kind!r}; known: {', '.join(RANSAC_KINDS)}")
    if kind == "classic":
        return cv2.solvePnPRansac(X, px, K, None, reprojectionError=float(thr_px), iterationsCount=int(iterations),
                                  confidence=0.999, flags=cv2.SOLVEPNP_EPNP if solver == "epnp" else cv2.SOLVEPNP_AP3P)
    p = cv2.UsacParams()
    p.threshold = float(thr_px)
    p.maxIterations = int(iterations)
    p.confidence = 0.999
    p.sampler = cv2.SAMPLING_PROSAC
    p.score = cv2.SCORE_METHOD_MSAC
    p.loMethod = cv2.LOCAL_OPTIM_INNER_LO
    p.loIterations = 10
    p.loSampleSize = 14
    ok, _, rvec, tvec, inl = cv2.solvePnPRansac(X, px, K, None, params=p)
    return ok, rvec, tvec, inl


def _polish(T: np.ndarray, X, px, K, inl: np.ndarray, thr_px: float, min_inliers: int, upright=None):
    """Levenberg-Marquardt on the inliers ``inl`` from the world_from_camera ``T``, inliers re-selected
    at half the RANSAC threshold ``thr_px`` (wrong correspondences that happen to land within the
    coarse threshold pull the least squares) and polished again, then the level pose where the
    ``upright`` rule says so. Returns (T, inliers) or None."""
    import cv2

    Rcw = T[:3, :3].T
    rvec, _ = cv2.Rodrigues(Rcw)
    tvec = -Rcw @ T[:3, 3]
    rvec, tvec = cv2.solvePnPRefineLM(X[inl], px[inl], K, None, rvec, tvec.reshape(3, 1))
    proj, _ = cv2.projectPoints(X, rvec, tvec, K, None)
    err = np.linalg.norm(proj.reshape(-1, 2) - px, axis=1)
    tight = np.flatnonzero(err < 0.5 * thr_px)
    if tight.size >= min_inliers:
        inl = tight
        rvec, tvec = cv2.solvePnPRefineLM(X[inl], px[inl], K, None, rvec, tvec)
    Rcw, _ = cv2.Rodrigues(rvec)
    T = make_se3(Rcw.T, -Rcw.T @ tvec.ravel())
    if not np.all(np.isfinite(T)):
        return None
    if upright is not None:
        Tu, inl_u = upright_refine(T, X, px, K, scale_px=0.5 * thr_px)
        pick = choose_pose(T, len(inl), inl_u.size, min_inliers, upright) if np.all(np.isfinite(Tu)) else "free"
        if pick == "neither":
            return None
        if pick == "upright":
            T, inl = Tu, inl_u
    return T, inl


def mirrored_pose(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """The world_from_camera seen from the other side of the plane fitted to the points ``X [N, 3]``
    (the camera centre and optical axis reflected in it; the camera's x axis stays horizontal).

    Why: the points a goal image's patches attend to are often nearly planar (a bed's top, a couch's
    seat, a tv's screen), and PnP on a plane has two minima, the true pose and its mirror image in
    the plane; on the bench homes poses below the floor, looking up, won 6 of 24 goals."""
    X = np.asarray(X, np.float64)
    c = X.mean(0)
    n = np.linalg.svd(X - c, full_matrices=False)[2][-1]
    C, f = T[:3, 3], T[:3, 2]
    C2 = C - 2.0 * float((C - c) @ n) * n
    f2 = f - 2.0 * float(f @ n) * n
    f2 = f2 / max(float(np.linalg.norm(f2)), 1e-12)
    yaw, pitch = math.atan2(f2[1], f2[0]), math.asin(float(np.clip(f2[2], -1.0, 1.0)))
    return make_se3(upright_rotation(yaw, pitch), C2)


def _pnp_once(X, px, K, thr_px, min_inliers, iterations, seed, upright=None, solver: str = "epnp",
              height_band: tuple[float, float] | None = None, ransac: str = "usac"):
    """The PnP-RANSAC hypothesis (:func:`_ransac`, of kind ``ransac``) at threshold ``thr_px``,
    polished (:func:`_polish`), and, when the polished camera lies outside ``height_band`` (world z,
    m), the unpolished RANSAC pose and the mirror of the polished one (:func:`mirrored_pose`), each
    held level, if they lie inside it. Returns a list of (T, inliers)."""
    import cv2

    if solver not in RANSAC_SOLVERS:
        raise InvalidInputError(f"unknown PnP-RANSAC solver {solver!r}; known: {', '.join(RANSAC_SOLVERS)}")
    cv2.setRNGSeed(int(seed))
    ok, rvec, tvec, inl = _ransac(X, px, K, thr_px, iterations, solver, ransac)
    n_in = 0 if inl is None else int(len(inl))
    if not ok or n_in < min_inliers:
        return []
    inl = inl.ravel()
    Rcw, _ = cv2.Rodrigues(rvec)
    T0 = make_se3(Rcw.T, -Rcw.T @ tvec.ravel())
    out = []
    h = _polish(T0, X, px, K, inl, thr_px, min_inliers, upright)
    if h is not None:
        out.append(h)
    if height_band is not None and (h is None or not in_height_band(h[0], height_band)):
        # the least squares can slide a plausible RANSAC pose into the mirror below the floor: the
        # RANSAC pose and the polished pose's mirror, each held level, stand as hypotheses if they
        # stay inside the band
        for Ts in (T0, mirrored_pose(T0 if h is None else h[0], X[inl])):
            if not in_height_band(Ts, height_band):
                continue
            if upright is not None:
                Ts, _ = upright_refine(Ts, X, px, K, scale_px=0.5 * thr_px)
            inl_s = np.flatnonzero(reprojected_within(X, px, K, Ts, thr_px))
            if np.all(np.isfinite(Ts)) and in_height_band(Ts, height_band) and inl_s.size >= min_inliers:
                out.append((Ts, inl_s))
    return out


def reprojected_within(X: np.ndarray, px: np.ndarray, K: np.ndarray, T: np.ndarray, thr_px: float) -> np.ndarray:
    """``[N]`` bool: the world points ``X [N, 3]`` lie in front of the camera world_from_camera ``T``
    (intrinsics ``K``) and project within ``thr_px`` pixels of ``px [N, 2]``."""
    uv, z, _ = project_to_camera(X, T, K, 1 << 30, 1 << 30)
    return (z > 0) & (np.linalg.norm(uv - px, axis=1) < thr_px)


def in_height_band(T: np.ndarray, band: tuple[float, float]) -> bool:
    """Whether the camera centre of world_from_camera ``T`` lies within ``band = (z_lo, z_hi)`` (world m)."""
    return bool(band[0] <= float(T[2, 3]) <= band[1])


def pnp_from_attention(sr: ScoredRays, pixels: np.ndarray, K: np.ndarray, *, cell_px: float,
                       threshold_cells: float | tuple[float, ...] = (1.0, 1.5, 2.5), min_inliers: int = 8,
                       top_m: int = 4, iterations: int = 1000, seed: int = 0, must_see: np.ndarray | None = None,
                       image_size: tuple[int, int] | None = None, min_conf_quantile: float = 0.2,
                       upright: UprightRule | None = None, solver: str = "epnp",
                       height_band: tuple[float, float] | None = None, ransac: str = "usac") -> tuple[np.ndarray, dict]:
    """Goal camera (world_from_camera) by PnP-RANSAC on the patch -> attended-origin correspondences.

    Each patch's 3-D point is the attention-weighted origin of its ``top_m`` most attended rays
    (:func:`patch_points`); ``pixels[P, 2]`` are the patch centres in the goal image with intrinsics
    ``K``; the least confident ``min_conf_quantile`` of the patches (attention mass on their top rays)
    are left out. One hypothesis per RANSAC threshold in ``threshold_cells`` (patch cells of ``cell_px``
    pixels): a RANSAC of kind ``ransac`` (:func:`_ransac`; for ``usac`` the correspondences are
    ordered by confidence, most confident first, which its PROSAC sampling draws from first),
    Levenberg-Marquardt on the inliers, inliers re-selected at half the threshold and polished again.
    With ``must_see`` (a world point, e.g. the winning region's centroid) and ``image_size`` (w, h), a
    hypothesis whose camera does not see that point is dropped. Hypotheses
    are compared by their support at one common scale (correspondences within the *smallest*
    threshold: a larger threshold always collects more inliers); :class:`DegenerateRaysError` when none
    has ``min_inliers``. ``upright``: each hypothesis is also re-solved with zero roll and the level
    pose replaces it where the rule says so (:mod:`services.localization.upright`). ``height_band``
    (world z range, m, of plausible goal cameras): a hypothesis whose camera lies outside it brings the
    RANSAC pose before the polish and the mirror image in the inliers' plane (:func:`mirrored_pose`) as
    further hypotheses (:func:`_pnp_once`), and hypotheses inside the band win over those outside it
    (which stand only when no hypothesis is inside).

    Why (beyond the 6DGS rule of intersecting the top rays): a ray's score mixes *which* surface point
    a patch sees -- appearance, which holds across viewpoints -- with *which direction* the camera lies
    in, which the network can only infer from the whole image like an absolute pose regressor and which
    fails on viewpoints far from the keyframes. On a generated home (24 goal images from the
    simulator's episodes, viewpoints no keyframe took) the top-ray intersection was 1.5-1.8 m off,
    PnP on the same attention 0.2-0.35 m (median); docs/localization.md.
    """
    X, conf = patch_points(sr, top_m=top_m)
    X = X.astype(np.float64)
    px = np.asarray(pixels, np.float64)
    Kd = np.asarray(K, np.float64)
    if X.shape[0] != px.shape[0]:
        raise InvalidInputError(f"{X.shape[0]} patch points for {px.shape[0]} pixels")
    if min_conf_quantile > 0:
        keep = conf >= np.quantile(conf, min_conf_quantile)
        X, px, conf = X[keep], px[keep], conf[keep]
    if X.shape[0] < max(4, min_inliers):
        raise DegenerateRaysError(f"only {X.shape[0]} patches")
    if ransac == "usac":
        order = np.argsort(-conf, kind="stable")
        X, px, conf = X[order], px[order], conf[order]
    thrs = (threshold_cells,) if np.isscalar(threshold_cells) else tuple(threshold_cells)
    common = min(thrs) * cell_px
    best, why = None, []
    for k, t in enumerate(thrs):
        hyps = _pnp_once(X, px, Kd, t * cell_px, min_inliers, iterations, seed + k, upright, solver, height_band,
                         ransac)
        if not hyps:
            why.append(f"{t:g} cells: < {min_inliers} inliers")
            continue
        for T, inl in hyps:
            if must_see is not None and image_size is not None:
                _, _, inside = project_to_camera(np.asarray(must_see, np.float64).reshape(1, 3), T, Kd,
                                                 int(image_size[0]), int(image_size[1]))
                if not inside[0]:
                    why.append(f"{t:g} cells: the pose does not see the region")
                    continue
            support = int(np.count_nonzero(reprojected_within(X, px, Kd, T, common)))
            rank = (height_band is None or in_height_band(T, height_band), support)
            if best is None or rank > best[3]:
                best = (T, inl, t, rank)
    if best is None:
        raise DegenerateRaysError("PnP on the attention found no pose: " + "; ".join(why))
    T, inl, t, (in_band, support) = best
    return T, {"inliers": int(len(inl)), "inlier_ratio": len(inl) / float(X.shape[0]), "patches": int(X.shape[0]),
               "threshold_cells": float(t), "support": support, "mean_confidence": float(np.mean(conf[inl])),
               "in_height_band": bool(in_band), "rejected": why}


def centre_weights(bearings: np.ndarray, sigma: float | None) -> np.ndarray | None:
    """Patch weights ``exp(-|b|^2 / (2 sigma^2))`` of patch bearings ``b = ((u-cx)/fx, (v-cy)/fy)``, or
    None for ``sigma`` None (every patch counts the same).

    An image goal is taken *of* its object: Instance ImageNav goal cameras look at the object's centre
    (the simulator's sampler, like the v3 data, aims within a quarter of the half field of view). So the
    patches near the image centre are the ones that show the goal instance, and the ones at the edges
    mostly show its surroundings, which every candidate region competes for alike. On four generated
    homes with two same-class chairs each (24 goal images), plain sums picked the right chair 13 times
    (chance), centre-weighted sums (sigma 0.25) 20 times."""
    if sigma is None:
        return None
    b = np.asarray(bearings, np.float64)
    return np.exp(-0.5 * np.sum(b * b, axis=1) / float(sigma) ** 2)


def region_ray_sets(source, regions: list[np.ndarray], rays_per_region: int, rng: np.random.Generator, *,
                    rays_per_gaussian: int = 1, max_offset: float = 0.1) -> list[RaySet]:
    """The sparse rays of region selection: ``rays_per_region`` rays from each region's valid Gaussians
    (``regions``: index arrays into ``source``; a region without any gets an empty set)."""
    from services.localization.rays import sample_rays

    sets = []
    for ids in regions:
        ids = np.asarray(ids, np.int64)
        ids = ids[source.valid[ids]]
        if ids.size == 0:
            sets.append(RaySet.empty())
            continue
        n_g = max(1, rays_per_region // rays_per_gaussian)
        g = rng.choice(ids, size=n_g, replace=ids.size < n_g)
        sets.append(sample_rays(source, g, rays_per_gaussian, rng, max_offset=max_offset))
    return sets


def concat_keys(parts: list[Keys | None]) -> Keys | None:
    """The encoded keys of concatenated ray sets, in order (None or empty parts: no rays; None if all are)."""
    parts = [p for p in parts if p is not None and len(p.k)]
    if not parts:
        return None
    if len(parts) == 1:
        return parts[0]
    if all(p.kf is not None for p in parts):
        kf = torch.cat([p.kf for p in parts])
        d = parts[0].k.shape[1]
        return Keys(kf[:, :d], kf[:, d:], kf)
    f = None if parts[0].f is None else torch.cat([p.f for p in parts])
    return Keys(torch.cat([p.k for p in parts]), f)


def score_region_sets(net: RayImageScorer, q: Queries, sets: list[RaySet], gaussian_features: np.ndarray | None = None,
                      *, patch_weights: np.ndarray | None = None, rays: RaySet | None = None,
                      keys: Keys | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Scores and shares of the regions whose rays are ``sets`` (see :func:`region_scores`); ``rays`` /
    ``keys``: their concatenation and its encoded keys when the caller has them (they depend on the
    map and the rays only, not on the goal image)."""
    allr = RaySet.concat(sets) if rays is None else rays
    if len(allr) == 0:
        raise DegenerateRaysError("no region casts rays")
    sr = score_rays(net, q, allr, gaussian_features, keep_attention=patch_weights is not None, keys=keys)
    # the weighted sum over patches in the attention's float32 (a float64 copy of [P, R] cost more than the sum)
    ray_s = sr.scores if patch_weights is None else \
        (np.asarray(patch_weights, np.float32) @ sr.attention).astype(np.float64)
    ends = np.cumsum([len(rs) for rs in sets])
    csum = np.concatenate([[0.0], np.cumsum(ray_s)])
    out = csum[ends] - csum[np.concatenate([[0], ends[:-1]])]
    return out, out / max(out.sum(), 1e-12)


def region_scores(net: RayImageScorer, q: Queries, source, regions: list[np.ndarray], rays_per_region: int,
                  rng: np.random.Generator, gaussian_features: np.ndarray | None = None, *,
                  rays_per_gaussian: int = 1, max_offset: float = 0.1,
                  patch_weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Local scoring for region selection (paper §3.4.1): ``rays_per_region`` rays from each region's
    Gaussians (``regions``: index arrays into ``source``), all scored *together* (one softmax over every
    ray, so the regions compete for each patch's attention); a region's score is the sum of its rays'
    scores, a ray's score the sum of its attention over the patches -- weighted by ``patch_weights[P]``
    when given (:func:`centre_weights`). Returns (scores[n_regions], shares[n_regions] summing to 1)."""
    sets = region_ray_sets(source, regions, rays_per_region, rng, rays_per_gaussian=rays_per_gaussian,
                           max_offset=max_offset)
    return score_region_sets(net, q, sets, gaussian_features, patch_weights=patch_weights)


def semantic_weighted(shares, mean_scores, power: float) -> np.ndarray:
    """Region selection's combined score: each region's attention ``shares[n]`` times its mean semantic
    score relative to the best candidate's, ``(mean / max mean) ^ power`` (scores at or below 0 count
    as a tiny positive number; ``power`` 0 = the shares alone, the paper's rule).

    Both stages of the hierarchy then vote: on a weak feature field the sparse-ray shares of the
    candidates differ by a few per cent (16 candidates, best ~0.13), and the semantic score separates
    the goal object's fragments from same-looking surfaces the threshold let through (bench home 3:
    the couch's regions had the three best means of 16 yet lost to a bed region by 0.133 to 0.115)."""
    sh = np.asarray(shares, np.float64).reshape(-1)
    m = np.asarray(mean_scores, np.float64).reshape(-1)
    if sh.shape != m.shape:
        raise InvalidInputError(f"{sh.size} shares for {m.size} mean scores")
    if power < 0 or not np.isfinite(power):
        raise InvalidInputError(f"power must be finite and >= 0, got {power}")
    if sh.size == 0 or power == 0:
        return sh.copy()
    m = np.maximum(np.where(np.isfinite(m), m, 0.0), 1e-6)
    return sh * (m / m.max()) ** float(power)

