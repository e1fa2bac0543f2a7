"""One interface for every goal localizer, and the GauScoreMap pipeline (paper §3.3-3.4) with its ablations.

:class:`Localizer` ``.localize(goal_rgb, category=None, robot_pose=None, hfov_deg=None) -> Estimate``.
:func:`make_localizer` picks the implementation by method name:

=================  ======================================================================================
``gauscoremap``    goal category -> per-Gaussian semantic scores of the lifted field -> global scoring
                   (threshold, diffusion, connected components: candidate regions) -> sparse rays of every
                   region scored *together* by the trained ray/image network (one softmax over all rays, so
                   the regions compete for each patch's attention); region score = sum of its rays' scores;
                   best region wins (share x relative mean semantic score ^ ``RayConfig.region_semantic_power``)
                   -> dense rays in and around it -> the pose: with
                   ``RayConfig.pose_solver="pnp"`` (default, beyond the paper) PnP-RANSAC on each patch's
                   pixel vs the point its most attended rays start from; with ``"rays"`` (6DGS) the robust
                   line intersection of the top-k rays (camera centre), one round of rays re-cast at that
                   centre, rotation from the patches' attended points (or 6DGS's mean direction) plus the
                   predicted up vector. PnP falls back to the rays solver when too few patches agree.
                   Without a category from the caller (Instance ImageNav; ``OpenCategoryConfig``,
                   on by default) the candidates are the regions of *every* category (prior: the
                   classifier's probability) plus class-agnostic regions around the goal image's
                   attention peaks over the whole map, all scored in the one sparse pass
                   (share x prior^power); the winner's category is the goal's
                   (:meth:`GauScoreMapLocalizer._localize_open`). With ``enabled=False`` the paper's
                   path runs on the classifier's top-1 category.
``no_global``      the same ray stages over the whole map (no semantic prefilter, no regions)
``no_local``       the best semantic region's centre (global scoring's first candidate, ranked by
                   ``GlobalScoringConfig.rank_regions_by``); pose = a camera looking at it from the robot's side
``no_finetune``    ``gauscoremap`` with the scorer's weights before the per-map fine-tuning
``gt_region``      ``gauscoremap`` with the region chosen by an oracle position (evaluation only; with no
                   category given it searches the classifier's top-1 regions, then the Gaussians
                   around the oracle position)
``gaussnav``       the GaussNav-style peer (:mod:`services.localization.peers`)
``retrieval``      the retrieval floor (:mod:`services.localization.peers`)
``<m>+refine``     method ``m`` followed by the render-and-match refinement of its pose
                   (:class:`RefinedLocalizer`; also ``RefineConfig.enabled`` for the scorer methods)
=================  ======================================================================================

The scorer methods (with or without ``+refine``) end with the keyframe-matching pose stage
(``KeyframePoseConfig``, on by default; :mod:`services.localization.keyframe_pose`): the goal image
matched against the keyframes that see what the estimated camera sees (and those of the retrieval
descriptor's nearest keyframes), PnP + LM over them, kept only when verified.

Target position (the object the goal image shows) from the winning region: the opacity-weighted
centroid of the region's Gaussians that the *estimated* goal camera sees (inside its image, in front
of it), i.e. the part of the object the goal image shows; the whole region's centroid when the camera
sees fewer than 10 of them (``pose.target_from_region``). Without regions (``no_global``): the
attention-weighted point the goal image's central patches look at.

Confidence here: the share of the goal image's attention that the winning region gets in the sparse pass
(1 with a single candidate) times the region's mean semantic score clipped to [0, 1]; the service
replaces it with a calibrated probability (:mod:`services.localization.confidence`) and keeps it as
``details["confidence"]["heuristic"]``. A goal image of unknown field of view: ``hfov_deg=None`` is
``DEFAULT_HFOV_DEG`` here; the service estimates it instead (:mod:`services.localization.focal`).
"""

from __future__ import annotations

import abc
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from services.localization.backbone import check_goal_rgb
from services.localization.config import LocalizationSettings
from services.localization.errors import (
    DegenerateRaysError, InvalidInputError, LocalizationError, NoCandidatesError, NotLiftedError,
    UnknownCategoryError,
)
from shared.geometry import intrinsics_from_hfov, look_at, matrix_to_pose

#: default goal-image field of view when the caller gives none (the middle of IIN's 60-120 deg)
DEFAULT_HFOV_DEG = 90.0
#: the ``no_local`` camera: this far (m, horizontally) from the region centre, at this height (m):
#: the middle of the IIN goal-image statistics (0.5-2.0 m away, 0.78-1.56 m high)
NO_LOCAL_DISTANCE_M = 1.25
NO_LOCAL_HEIGHT_M = 1.17

SCORER_METHODS = ("gauscoremap", "no_global", "no_finetune", "gt_region")
METHODS = ("gauscoremap", "no_global", "no_local", "no_finetune", "gt_region", "gaussnav", "retrieval")


class UnknownMethodError(LocalizationError):
    """A method name that is not one of :data:`METHODS`."""

    code = "unknown_method"


# ----------------------------------------------------------------------------------------------- result
@dataclass
class CandidateScore:
    region_id: int
    centroid: np.ndarray
    extent: np.ndarray
    n_gaussians: int
    semantic_score: float
    geometric_score: float | None = None
    #: the category whose global scoring found the region (open-category selection: ``None`` for a
    #: class-agnostic attention-peak region); None on the paper's path (the estimate's category)
    category: str | None = None
    kind: str = "semantic"

    def to_dict(self) -> dict:
        return {"region_id": int(self.region_id), "centroid": [float(v) for v in self.centroid],
                "extent": [float(v) for v in self.extent], "n_gaussians": int(self.n_gaussians),
                "semantic_score": float(self.semantic_score),
                "geometric_score": None if self.geometric_score is None else float(self.geometric_score),
                "category": self.category, "kind": self.kind}


@dataclass
class Estimate:
    """A localization result: ``world_from_camera`` (4x4, optical) of the goal camera, the target
    object's world position, a confidence in [0, 1], the chosen region and the candidates."""

    method: str
    category: str
    world_from_camera: np.ndarray
    target_position: np.ndarray
    confidence: float
    region_id: int | None = None
    candidates: list[CandidateScore] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)
    compute: dict[str, float] = field(default_factory=dict)  # work per goal (rays scored, views matched, ...)
    details: dict[str, Any] = field(default_factory=dict)
    # per-Gaussian scores of this goal (for the score pictures); not serialised
    semantic_scores: np.ndarray | None = None
    geometric_scores: np.ndarray | None = None
    # what the pose came from (pixels [P, 2] of the goal image, world points [P, 3], confidence [P]); not
    # serialised: the focal search (services.localization.focal) and the confidence model read it
    correspondences: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    # the goal image's global descriptor (backbone.Patches.descriptor) when a stage computed it; not serialised
    goal_descriptor: np.ndarray | None = None

    @property
    def position(self) -> np.ndarray:
        return np.asarray(self.world_from_camera, np.float64)[:3, 3]

    def to_dict(self) -> dict:
        p, q = matrix_to_pose(self.world_from_camera)
        return {"method": self.method, "category": self.category,
                "goal_camera": {"position": [float(v) for v in p], "orientation_xyzw": [float(v) for v in q],
                                "world_from_camera": np.asarray(self.world_from_camera, float).tolist()},
                "target_position": [float(v) for v in self.target_position], "confidence": float(self.confidence),
                "region_id": None if self.region_id is None else int(self.region_id),
                "candidates": [c.to_dict() for c in self.candidates],
                "timings_ms": {k: round(float(v), 3) for k, v in self.timings_ms.items()},
                "compute": dict(self.compute), "details": _jsonable(self.details)}


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    return x


class Timer:
    """Per-stage wall-clock timings in ms."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}
        self._t0 = time.perf_counter()

    @contextmanager
    def stage(self, name: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.ms[name] = self.ms.get(name, 0.0) + (time.perf_counter() - t) * 1e3

    def total(self) -> dict[str, float]:
        out = dict(self.ms)
        out["total"] = (time.perf_counter() - self._t0) * 1e3
        return out


# -------------------------------------------------------------------------------------------- helpers
def goal_intrinsics(rgb: np.ndarray, hfov_deg: float | None) -> np.ndarray:
    h, w = rgb.shape[:2]
    try:
        hf = DEFAULT_HFOV_DEG if hfov_deg is None else float(np.asarray(hfov_deg, np.float64).reshape(()))
    except (TypeError, ValueError):
        raise InvalidInputError(f"hfov_deg must be one number (degrees), got {hfov_deg!r}") from None
    if not (0.0 < hf < 180.0):
        raise InvalidInputError(f"hfov_deg must be in (0, 180), got {hfov_deg}")
    return intrinsics_from_hfov(w, h, hf)


def robot_xy(robot_pose) -> np.ndarray | None:
    """The robot's floor position from ``robot_pose``: a 4x4 world_from_base / camera matrix, or
    (x, y[, yaw]) / (x, y, z)."""
    if robot_pose is None:
        return None
    if hasattr(robot_pose, "matrix") and callable(robot_pose.matrix):  # a shared.messages.Pose
        robot_pose = robot_pose.matrix()
    try:
        a = np.asarray(robot_pose, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"robot_pose must be a 4x4 matrix or (x, y[, yaw]), got {type(robot_pose).__name__}") from None
    if a.shape == (4, 4):
        xy = a[:2, 3]
    elif a.ndim == 1 and a.size in (2, 3):
        xy = a[:2]
    else:
        raise InvalidInputError(f"robot_pose must be a 4x4 matrix or (x, y[, yaw]), got shape {a.shape}")
    if not np.all(np.isfinite(xy)):
        raise InvalidInputError("robot_pose is not finite")
    return xy


def goal_classification(encoder, rgb: np.ndarray, category: str | None):
    """The goal image's :class:`~shared.encoders.base.Classification`: the caller's category (source
    ``"caller"``), else the encoder's classification (its probabilities over the vocabulary)."""
    from shared.encoders.errors import EncoderError
    from shared.encoders.errors import UnknownCategoryError as EncUnknown

    try:
        return encoder.goal_category(rgb, category)
    except EncUnknown as exc:
        raise UnknownCategoryError(str(exc)) from None
    except EncoderError as exc:
        if category is None:
            raise InvalidInputError(f"the goal image's category cannot be determined ({exc}); pass category=") from None
        raise


def goal_category(encoder, rgb: np.ndarray, category: str | None) -> tuple[str, str]:
    """(category, source) of a goal image: the caller's, else the encoder's classification."""
    c = goal_classification(encoder, rgb, category)
    return c.category, c.source


def category_scores(ctx, encoder, category: str, method: str) -> np.ndarray:
    """Per-Gaussian semantic score ``[N]`` of ``category`` (through the field's projection)."""
    from shared.field import FieldMismatchError
    from shared.field import score_gaussians
    from shared.encoders.errors import UnknownCategoryError as EncUnknown

    try:
        q = encoder.text_query(category)
    except EncUnknown as exc:
        raise UnknownCategoryError(str(exc)) from None
    try:
        return score_gaussians(ctx.field, q, method).astype(np.float64)
    except FieldMismatchError as exc:
        raise NotLiftedError(f"the map was lifted with another encoder than the query's: {exc} (re-lift it)") from None


def global_regions(ctx, encoder, category: str, cfg, timer: "Timer | None" = None):
    """(semantic scores [N], GlobalScoringResult) of ``category`` on the map: they depend on the map and
    the category only (not on the goal image), so they are computed once per map version and category
    and cached in the map's context; ``timer`` gets the stages of a cache miss."""
    from services.localization.global_scoring import global_scoring

    def make():
        t = timer or Timer()
        with t.stage("semantic_scores"):
            s = category_scores(ctx, encoder, category, cfg.score)
        with t.stage("graph"):
            graph = ctx.graph()  # query independent: built once per map version
        with t.stage("global_scoring"):
            res = global_scoring(s, graph, cfg, ctx.floor_z if cfg.min_top_above_floor_m is not None else None)
        return s, res

    computed = []

    def make_once():
        computed.append(True)
        return make()

    out = ctx.cached(f"global:{category}:{cfg.model_dump_json()}", make_once)
    if not computed and timer is not None:
        timer.ms["global_cached"] = 0.0
    return out


def goal_categories(encoder, open_cfg) -> list[str]:
    """The categories a goal can be of: ``OpenCategoryConfig.categories``, else the encoder's vocabulary."""
    if open_cfg.categories is not None:
        return list(open_cfg.categories)
    return list(getattr(encoder, "vocabulary", ()) or ())


def prepare_regions(ctx, encoder, categories, cfg) -> dict[str, float]:
    """Compute and cache (:func:`global_regions`) the global regions of every category in
    ``categories`` on the map; returns the seconds each took (0 for one already cached).

    Why: a category's regions depend on the map only, and their first computation (0.8 s of semantic
    scores plus the diffusion on a 240k-Gaussian map, 2-3 s of CPU) would otherwise fall on the first
    goal of each category -- or, without a category, on the first goal of all of them."""
    import time

    out = {}
    for c in categories:
        t = time.perf_counter()
        global_regions(ctx, encoder, c, cfg)
        out[str(c)] = time.perf_counter() - t
    return out


def relative_semantic(cands, power: float, size_power: float = 0.0) -> np.ndarray:
    """Per open-category candidate: a semantic region's mean score relative to the best mean among its
    category's candidates, ``^ power`` (the cosine scales of different queries differ, so the means are
    compared within a category only), times its size relative to its category's largest candidate
    ``^ size_power``; 1 for a peak region."""
    out = np.ones(len(cands))
    best: dict[str, float] = {}
    big: dict[str, int] = {}
    for c in cands:
        if c.kind == "semantic":
            best[c.category] = max(best.get(c.category, 1e-6), float(c.region.mean_score))
            big[c.category] = max(big.get(c.category, 1), int(c.region.size))
    for i, c in enumerate(cands):
        if c.kind == "semantic":
            out[i] = (max(float(c.region.mean_score), 1e-6) / best[c.category]) ** float(power)
            if size_power:
                out[i] *= (int(c.region.size) / big[c.category]) ** float(size_power)
    return out


def candidate_list(regions, geo: dict[int, float] | None = None) -> list[CandidateScore]:
    return [CandidateScore(r.id, r.centroid, r.extent, r.size, r.mean_score,
                           None if geo is None else geo.get(r.id)) for r in regions]


def region_by_oracle(regions, means: np.ndarray, oracle_position, *, margin: float = 0.3, max_dist: float = 1.0,
                     radius: float = 0.6):
    """The candidate region that holds the oracle position (box + ``margin``), else the one whose
    centroid is nearest within ``max_dist``; else a region made of the Gaussians within ``radius``."""
    from services.localization.global_scoring import region_from_ids

    p = np.asarray(oracle_position, dtype=np.float64).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise InvalidInputError(f"oracle_position must be a finite 3-vector, got {oracle_position!r}")
    inside = [r for r in regions if np.all(p >= r.bbox_min - margin) and np.all(p <= r.bbox_max + margin)]
    if inside:
        return min(inside, key=lambda r: float(np.linalg.norm(r.centroid - p)))
    if regions:
        best = min(regions, key=lambda r: float(np.linalg.norm(r.centroid - p)))
        if np.linalg.norm(best.centroid - p) <= max_dist:
            return best
    ids = np.flatnonzero(np.linalg.norm(means - p, axis=1) <= radius)
    if ids.size < 3:
        raise NoCandidatesError(f"no Gaussians within {radius} m of the oracle position {p.tolist()}")
    return region_from_ids(len(regions), ids, means, None)


# ------------------------------------------------------------------------------------------ interface
class Localizer(abc.ABC):
    """Localizes a goal image in one map."""

    method: str = "abstract"

    @abc.abstractmethod
    def localize(self, goal_rgb: np.ndarray, category: str | None = None, robot_pose=None,
                 hfov_deg: float | None = None, *, oracle_position=None) -> Estimate:
        """The goal camera's pose and the target's position (see :class:`Estimate`)."""


class GauScoreMapLocalizer(Localizer):
    """The paper's pipeline and its ablations (see the module docstring)."""

    def __init__(self, ctx, text_encoder, backbone, settings: LocalizationSettings | None = None,
                 method: str = "gauscoremap"):
        if method not in SCORER_METHODS + ("no_local",):
            raise UnknownMethodError(f"GauScoreMapLocalizer does not run method {method!r}")
        self.ctx = ctx
        self.encoder = text_encoder
        self.backbone = backbone
        self.settings = settings or ctx.settings
        self.method = method

    # -- stages
    def _global(self, timer: Timer, category: str):
        return global_regions(self.ctx, self.encoder, category, self.settings.global_scoring, timer)

    def _net(self):
        trained = self.ctx.trained
        if self.backbone.identity != trained.backbone and trained.backbone:
            from services.localization.errors import NotTrainedError

            raise NotTrainedError(f"the map's scorer was trained with backbone {trained.backbone}, this service "
                                  f"runs {self.backbone.identity}: retrain (gsm map train)")
        return trained, trained.net(finetuned=self.method != "no_finetune")

    def _queries(self, net, patches):
        import torch

        feats = net.project_tokens_np(patches.tokens)
        q = net.encode_image(torch.from_numpy(feats[None]), torch.from_numpy(patches.bearings[None]),
                             torch.from_numpy(np.asarray(patches.colours, np.float32)[None]))
        return q

    def _goal_patches(self, timer: Timer, net, rgb: np.ndarray, K: np.ndarray, compute: dict):
        """The goal image's patch tokens and the scorer's queries of them."""
        with timer.stage("patches"):
            patches = self.backbone.patches(rgb, K, self.settings.scorer.goal_long_side)
            q = self._queries(net, patches)
        compute["patches"] = int(patches.num_patches)
        return patches, q

    def _sample(self, src, ids: np.ndarray, n_rays: int, rng: np.random.Generator):
        from services.localization.rays import sample_rays

        rc = self.settings.rays
        ids = np.asarray(ids, np.int64)
        ids = ids[src.valid[ids]]
        if ids.size == 0:
            from services.localization.rays import RaySet

            return RaySet.empty()
        rpg = self._infer_rpg()
        n_g = max(1, n_rays // rpg)
        pick = rng.choice(ids, size=n_g, replace=ids.size < n_g)
        return sample_rays(src, pick, rpg, rng, max_offset=rc.max_offset)

    def _infer_rpg(self) -> int:
        rc = self.settings.rays
        if rc.infer_rays_per_gaussian is not None:
            return int(rc.infer_rays_per_gaussian)
        return 1 if rc.pose_solver == "pnp" else 4

    def _pose(self, timer: Timer, net, q, patches, pool: np.ndarray, rng: np.random.Generator, compute: dict,
              must_see: np.ndarray | None = None, image_size: tuple[int, int] | None = None,
              n_rays: int | None = None, quick: bool = False):
        """Dense rays from ``pool`` (``n_rays``, default ``RayConfig.dense_rays``) -> PnP on their
        attention, then the view passes (:meth:`_view_passes`, when ``image_size`` is given); or, for the
        ``rays`` solver or when PnP finds no pose, camera centre (+ re-cast rounds) -> rotation.
        ``quick``: PnP with one RANSAC threshold (the middle one) and ``RayConfig.verify_pnp_iterations``,
        no view passes (a verification pose). Returns (T, sr, info)."""
        import torch

        from services.localization.pose import (
            camera_centre, orientation_from_correspondences, orientation_from_mean_direction, pose_matrix, score_rays,
        )
        from services.localization.rays import RaySet, rays_toward

        rc = self.settings.rays
        src = self.ctx.ray_source()
        gf = self.ctx.trained.gaussian_features
        with timer.stage("dense_rays"):
            rays = self._sample(src, pool, rc.dense_rays if n_rays is None else int(n_rays), rng)
            if len(rays) < 2:
                raise DegenerateRaysError("the winning region casts no rays (no valid Gaussians)")
            sr = score_rays(net, q, rays, gf, keep_attention=True, keys=self._keys(net, rays))
            compute["rays_scored"] = compute.get("rays_scored", 0) + len(rays)
        if rc.pose_solver == "pnp":
            with timer.stage("pnp"):
                try:
                    T, out = self._pnp(sr, patches, must_see, image_size, quick)
                except DegenerateRaysError as exc:
                    compute["pnp_fallback"] = 1
                    fallback_reason = str(exc)
                    out = None
            if out is not None:
                if quick or image_size is None:
                    return T, sr, out
                return self._view_passes(timer, net, q, patches, T, sr, out, compute, must_see, image_size)
        with timer.stage("triangulate"):
            centre, idx = camera_centre(sr, rc.top_k, rc.robust_iters)
        for _ in range(rc.recast_rounds):
            with timer.stage("recast"):
                pv = pool[src.valid[pool]]
                gid = rng.choice(pv, size=rc.recast_rays, replace=pv.size < rc.recast_rays)
                tgt = centre[None, :] + rng.normal(scale=rc.recast_spread, size=(len(gid), 3))
                extra = rays_toward(src, gid, tgt, max_offset=rc.max_offset)
                if len(extra) == 0:
                    break
                both = RaySet.concat([rays, extra])
                sr2 = score_rays(net, q, both, gf, keep_attention=True, keys=self._keys(net, both))
                compute["rays_scored"] += len(both)
                try:
                    centre2, idx2 = camera_centre(sr2, rc.top_k, rc.robust_iters)
                except DegenerateRaysError:
                    break
                rays, sr, centre, idx = both, sr2, centre2, idx2
        with timer.stage("orientation"):
            up = None
            if rc.up_source == "network":
                with torch.no_grad():
                    up = net.up(q)[0].numpy().astype(np.float64)
            how = rc.orientation
            try:
                if rc.orientation == "correspondence":
                    R = orientation_from_correspondences(centre, sr, patches.bearings.astype(np.float64), up)
                else:
                    R = orientation_from_mean_direction(centre, sr, idx, up)
            except DegenerateRaysError:
                how = "mean_direction"
                R = orientation_from_mean_direction(centre, sr, idx, up)
        info = {"pose_solver": "rays", "orientation": how, "top_rays": int(len(idx))}
        if rc.pose_solver == "pnp":
            info["pnp_fallback"] = fallback_reason
        return pose_matrix(R, centre), sr, info

    def _pnp(self, sr, patches, must_see, image_size, quick: bool = False) -> tuple[np.ndarray, dict]:
        """The goal camera by PnP on ``sr``'s attention (``pose.pnp_from_attention`` with ``RayConfig``'s
        settings: ``pnp_threshold_cells``, then ``pnp_retry_threshold_cells`` if those find no pose);
        ``quick``: one RANSAC threshold (the middle one), ``verify_pnp_iterations``, no retry.
        Returns (T, info for ``details``); :class:`DegenerateRaysError` when PnP finds no pose."""
        from services.localization.pose import pnp_from_attention

        rc = self.settings.rays
        cell = float(np.median(np.diff(patches.xs))) if len(patches.xs) > 1 else 16.0
        thr = rc.pnp_threshold_cells
        tries = [(sorted(thr)[len(thr) // 2],)] if quick else [thr] + ([rc.pnp_retry_threshold_cells]
                                                                       if rc.pnp_retry_threshold_cells else [])
        for k, t in enumerate(tries):
            try:
                T, info = pnp_from_attention(sr, patches.pixels, patches.K, cell_px=cell, threshold_cells=t,
                                             min_inliers=rc.pnp_min_inliers, top_m=rc.pnp_top_m,
                                             seed=self.settings.localizer.seed,
                                             min_conf_quantile=rc.pnp_min_conf_quantile, must_see=must_see,
                                             image_size=image_size, upright=self._upright_rule(),
                                             iterations=rc.verify_pnp_iterations if quick else rc.pnp_ransac_iterations,
                                             solver=rc.pnp_ransac_solver, ransac=rc.pnp_ransac,
                                             height_band=self._height_band())
                break
            except DegenerateRaysError:
                if k == len(tries) - 1:
                    raise
        return T, {"pose_solver": "pnp", "pnp_inliers": info["inliers"], "pnp_threshold_cells": info["threshold_cells"],
                   "pnp_in_height_band": info["in_height_band"]}

    def _view_passes(self, timer: Timer, net, q, patches, T: np.ndarray, sr, info: dict, compute: dict,
                     must_see, image_size):
        """``RayConfig.view_passes`` rounds of re-posing (beyond the paper): rays from the Gaussians the
        current pose ``T`` sees (``refine.visible_gaussians``), scored, PnP again with the same rules;
        the new pose replaces the old unless the PnP fails (then the rounds stop). Returns (T, sr, info)
        of the last pose; ``info["view_passes"]`` lists each round's Gaussians in view, inliers and
        camera move (m).

        Why: the dense pool is the winning region and its surroundings, so the goal image's patches
        that show the rest of the room attend to wrong surfaces and PnP has its inliers on a small
        part of the image. On the bench homes (two training seeds, with and without the category) one
        round took the ray-stage medians from 0.14-0.36 m to 0.10-0.23 m at no more CPU per goal (with
        fewer region rays and one RANSAC threshold, see the README); posing from the true camera's
        view gave 0.06-0.14 m."""
        from services.localization.pose import score_rays
        from services.localization.refine import visible_gaussians

        rc = self.settings.rays
        src = self.ctx.ray_source()
        W, H = image_size
        rounds, first = [], info["pnp_inliers"]
        for _ in range(rc.view_passes):
            with timer.stage("view_pass"):
                seen = visible_gaussians(self.ctx.gmap, T, patches.K, W, H, max_depth=rc.view_max_depth_m,
                                         long_side=rc.view_render_px, depth_tol=rc.view_depth_tol_m)
                row = {"gaussians": int(seen.size)}
                rounds.append(row)
                rays = self._sample(src, seen, rc.view_rays, self._dense_rng(seen))
                if len(rays) < rc.pnp_min_inliers:
                    row["result"] = "too few Gaussians in view"
                    break
                sr2 = score_rays(net, q, rays, self.ctx.trained.gaussian_features, keep_attention=True,
                                 keys=self._keys(net, rays))
                compute["rays_scored"] = compute.get("rays_scored", 0) + len(rays)
                try:
                    T2, info2 = self._pnp(sr2, patches, must_see, image_size)
                except DegenerateRaysError as exc:
                    row["result"] = f"kept the previous pose: {exc}"
                    break
            row.update(inliers=info2["pnp_inliers"], moved_m=round(float(np.linalg.norm(T2[:3, 3] - T[:3, 3])), 3))
            T, sr, info = T2, sr2, info2
        return T, sr, ({**info, "view_passes": rounds, "pnp_inliers_region": first} if rounds else info)

    def _height_band(self) -> tuple[float, float] | None:
        """World z range of plausible goal cameras: ``RayConfig.camera_height_range_m`` above the map's
        floor (None without a range or a floor)."""
        r = self.settings.rays.camera_height_range_m
        f = None if r is None else self.ctx.floor_z
        return None if f is None else (f + r[0], f + r[1])

    def _upright_rule(self):
        from services.localization.upright import UprightRule

        rc = self.settings.rays
        return UprightRule(rc.upright_min_support, rc.upright_max_free_roll_deg) if rc.pnp_upright else None

    @staticmethod
    def _geometric_per_gaussian(n: int, *srs) -> np.ndarray:
        g = np.zeros(n)
        for sr in srs:
            if sr is not None:
                np.add.at(g, sr.rays.gaussian_ids, sr.scores)
        return g

    def _centred_target(self, T: np.ndarray, K: np.ndarray, W: int, H: int, inliers: int | None, regions):
        """(target, region or None) when the estimated goal camera ``T`` is well supported
        (``RayConfig.target_centre_min_inliers``): the first surface at its image centre and the region
        of ``regions`` (candidates of the goal's category) there, if one comes within
        ``target_centre_snap_m``; else None (off, a weak pose, nothing seen there)."""
        from services.localization.pose import nearest_region
        from services.localization.refine import centre_surface_point

        rc = self.settings.rays
        if rc.target_centre_min_inliers is None or inliers is None or inliers < rc.target_centre_min_inliers:
            return None
        p = centre_surface_point(self.ctx.gmap, T, K, W, H, rc.target_centre_window)
        if p is None:
            return None
        i = nearest_region(p, self.ctx.means, [r.gaussian_ids for r in regions], rc.target_centre_snap_m)
        return p, (None if i is None else regions[i])

    def _gaze_point(self, sr, patches, T: np.ndarray) -> np.ndarray:
        """Where the goal image's central patches look: attention-weighted points of the patches,
        weighted by a Gaussian of their distance to the image centre."""
        from services.localization.pose import centre_weights, patch_points

        X, conf = patch_points(sr)
        w = conf * centre_weights(patches.bearings, 0.25)
        front = ((X - T[:3, 3]) @ T[:3, 2]) > 0.1
        if np.any(front):
            X, w = X[front], w[front]
        return np.average(X, axis=0, weights=w + 1e-12)

    # -- the pipeline
    def localize(self, goal_rgb, category=None, robot_pose=None, hfov_deg=None, *, oracle_position=None) -> Estimate:
        from services.localization.pose import target_from_region

        timer = Timer()
        rng = np.random.default_rng(self.settings.localizer.seed)
        rgb = check_goal_rgb(goal_rgb)
        K = goal_intrinsics(rgb, hfov_deg)
        H, W = rgb.shape[:2]
        rxy = robot_xy(robot_pose)
        if self.method == "gt_region" and oracle_position is None:
            raise InvalidInputError("method gt_region needs the oracle position of the goal object (oracle_position)")
        with timer.stage("category"):
            cls = goal_classification(self.encoder, rgb, category)
        cat, cat_src = cls.category, cls.source
        compute: dict[str, float] = {}
        details: dict[str, Any] = {"category_source": cat_src, "hfov_deg": float(np.degrees(2 * np.arctan(W / (2 * K[0, 0]))))}
        sem = None
        regions = []
        oc = self.settings.open_category
        open_sel = (category is None or oc.with_category) and oc.enabled and self.method in ("gauscoremap", "no_finetune")
        if open_sel:
            return self._localize_open(timer, rng, rgb, K, cls, compute, details)
        if self.method != "no_global":
            sem, gres = self._global(timer, cat)
            regions = gres.regions
            details["threshold"] = float(gres.threshold)
            compute["regions"] = len(regions)

        # ---- without local scoring: the best semantic region, seen from the robot's side
        if self.method == "no_local":
            if not regions:
                raise NoCandidatesError(f"global scoring found no {cat!r} region in map {self.ctx.map_id!r}")
            r = regions[0]
            with timer.stage("pose"):
                tgt, how = target_from_region(self.ctx.means, self.ctx.opacities, r.gaussian_ids, None, None, W, H)
                T = self._look_from_side(tgt, rxy)
            details["target_rule"] = how
            return Estimate(self.method, cat, T, tgt, float(np.clip(r.mean_score, 0, 1)), r.id, candidate_list(regions),
                            timer.total(), compute, details, sem, None)

        trained, net = self._net()
        src = self.ctx.ray_source()
        patches, q = self._goal_patches(timer, net, rgb, K, compute)

        # ---- region selection
        winner, geo, share = None, None, 1.0
        if self.method == "no_global":
            pool = np.flatnonzero(src.valid)
        else:
            if not regions:
                details["fallback"] = "no candidate region: rays over the whole map"
                pool = np.flatnonzero(src.valid)
            elif self.method == "gt_region":
                winner = region_by_oracle(regions, self.ctx.means, oracle_position)
                pool = self._dense_pool(winner)
            else:
                ck = f"{cat}:{self.settings.global_scoring.model_dump_json()}"
                winner, geo, share = self._select(timer, net, q, patches, regions, src, rng, compute, cache_key=ck)
                if self.settings.rays.verify_regions >= 2:
                    winner = self._verify(timer, net, q, patches, regions, geo, rgb, K,
                                          lambda r: self._cached_pool(ck, r), compute, details)
                    share = geo[winner.id]
                # the pool depends on the map and the region only: kept per map version like the regions
                pool = self._cached_pool(ck, winner)
        T, dense_sr, pinfo = self._pose(timer, net, q, patches, pool, self._dense_rng(pool), compute,
                                        None if winner is None else winner.centroid, (W, H))
        details.update(pinfo)
        with timer.stage("target"):
            centred = None if winner is None or self.method == "gt_region" else \
                self._centred_target(T, K, W, H, pinfo.get("pnp_inliers"), regions)
            if centred is not None:
                (tgt, chosen), how = centred, "image_centre"
                if chosen is not None and chosen.id != winner.id:
                    details["selected_region_id"] = int(winner.id)
                    winner = chosen
                    share = geo[winner.id] if geo is not None else share
            elif winner is not None:
                tgt, how = target_from_region(self.ctx.means, self.ctx.opacities, winner.gaussian_ids, T, K, W, H)
            else:
                tgt, how = self._gaze_point(dense_sr, patches, T), "gaze_point"
        details["target_rule"] = how
        sem_factor = 1.0 if winner is None else float(np.clip(winner.mean_score, 0.0, 1.0))
        conf = float(np.clip(share * sem_factor, 0.0, 1.0)) if winner is not None else float(
            np.clip(self._gaze_confidence(dense_sr), 0.0, 1.0))
        geo_g = self._geometric_per_gaussian(len(self.ctx.means), dense_sr)
        return Estimate(self.method, cat, T, np.asarray(tgt, float), conf, None if winner is None else int(winner.id),
                        candidate_list(regions, geo), timer.total(), compute, details, sem, geo_g,
                        correspondences=self._correspondences(dense_sr, patches),
                        goal_descriptor=patches.descriptor())

    def _localize_open(self, timer: Timer, rng, rgb, K, cls, compute: dict, details: dict) -> Estimate:
        """No category from the caller (``OpenCategoryConfig``): the candidates are every category's
        global regions (prior: the classifier's probability of the category) and class-agnostic
        regions around the peaks of the goal image's attention over the whole map; one sparse pass
        scores them together, share x prior decides; then the dense pass, pose and target as on the
        paper's path. The goal's category is the winning region's (the classifier's top-1 when a peak
        region wins); ``details`` say where it came from. With ``with_category`` a caller's category
        comes this way too: its regions only (all of them, prior 1) and the peak regions."""
        from services.localization.pose import centre_weights, target_from_region

        oc = self.settings.open_category
        H, W = rgb.shape[:2]
        probs = {str(c): float(p) for c, p in cls.scores.items()}
        cap = oc.regions_per_category
        if cls.source == "caller":  # OpenCategoryConfig.with_category: the caller's category only
            cats, probs, cap = [cls.category], {cls.category: 1.0}, None
        else:
            cats = goal_categories(self.encoder, oc) or list(probs)
        if not cats:
            raise UnknownCategoryError("no categories to search: the encoder has no vocabulary and "
                                       "OpenCategoryConfig.categories is empty")
        cands = self._semantic_candidates(timer, cats, probs, cap)
        trained, net = self._net()
        src = self.ctx.ray_source()
        patches, q = self._goal_patches(timer, net, rgb, K, compute)
        w = centre_weights(patches.bearings, self.settings.rays.region_centre_sigma)
        if oc.peaks > 0:
            cands += self._peak_candidates(timer, net, q, w, src, rng, compute, start_id=len(cands))
        compute["regions"] = len(cands)
        compute["regions_semantic"] = sum(c.kind == "semantic" for c in cands)
        compute["regions_peak"] = sum(c.kind == "peak" for c in cands)
        details.update({"classifier_category": cls.category, "classifier_probs": probs,
                        "open_categories": cats})
        if not cands:
            raise NoCandidatesError(f"no candidate region for the goal image in map {self.ctx.map_id!r} "
                                    f"(no category region of {cats} and no attention peak)")
        best, scores, shares = self._select_open(timer, net, q, w, cands, src, rng, compute)
        winner = best.region
        if best.kind == "semantic":
            cat, cat_src = best.category, "regions"
        else:
            cat, cat_src = cls.category, ("caller" if cls.source == "caller" else "classifier")
        details.update({"category_source": cat_src, "winner_kind": best.kind,
                        "winner_prior": float(best.prior), "winner_share": float(shares[winner.id])})
        sem = self._global(timer, cat)[0] if cat in cats else None
        pool = self._dense_pool(winner)
        T, dense_sr, pinfo = self._pose(timer, net, q, patches, pool, self._dense_rng(pool), compute, winner.centroid,
                                        (W, H))
        details.update(pinfo)
        with timer.stage("target"):
            same = [c for c in cands if c.kind == "semantic" and c.category == cat]
            centred = self._centred_target(T, K, W, H, pinfo.get("pnp_inliers"), [c.region for c in same])
            if centred is not None:
                (tgt, chosen), how = centred, "image_centre"
                if chosen is not None and chosen.id != winner.id:
                    details["selected_region_id"] = int(winner.id)
                    best = next(c for c in same if c.region.id == chosen.id)
                    winner = best.region
            elif best.kind == "semantic":
                tgt, how = target_from_region(self.ctx.means, self.ctx.opacities, winner.gaussian_ids, T, K, W, H)
            else:  # a peak region is a ball around the object, walls and floor included: where the image looks
                tgt, how = self._gaze_point(dense_sr, patches, T), "gaze_point"
        details["target_rule"] = how
        sem_factor = float(np.clip(winner.mean_score, 0.0, 1.0)) if best.kind == "semantic" else float(best.prior)
        conf = float(np.clip(scores[winner.id] * sem_factor, 0.0, 1.0))
        geo_g = self._geometric_per_gaussian(len(self.ctx.means), dense_sr)
        cl = [CandidateScore(c.region.id, c.region.centroid, c.region.extent, c.region.size, c.region.mean_score,
                             float(scores[c.region.id]), c.category, c.kind) for c in cands]
        return Estimate(self.method, cat, T, np.asarray(tgt, float), conf, int(winner.id), cl, timer.total(),
                        compute, details, sem, geo_g, correspondences=self._correspondences(dense_sr, patches),
                        goal_descriptor=patches.descriptor())

    def _semantic_candidates(self, timer: Timer, cats, probs: dict, cap: int | None):
        """The best ``cap`` (None: all) global regions of every category (cached per map version and category),
        renumbered so that the ids are unique among all candidates."""
        from dataclasses import replace

        from services.localization.open_category import OpenCandidate

        out = []
        for c in cats:
            _, gres = self._global(timer, c)
            for r in gres.regions[:cap]:
                out.append(OpenCandidate(replace(r, id=len(out)), "semantic", c, float(probs.get(c, 0.0))))
        return out

    def _peak_candidates(self, timer: Timer, net, q, w, src, rng, compute: dict, start_id: int):
        """Class-agnostic regions where the goal image's (centre-weighted) attention over the whole map
        peaks: ``peak_rays`` rays from Gaussians above the floor, scored together; their scores above
        the ``peak_quantile`` (``open_category.excess_weights``) summed per floor cell
        (``open_category.attention_peaks``); each peak's region = the Gaussians within ``peak_radius_m``."""
        from scipy.spatial import cKDTree

        from services.localization.global_scoring import region_from_ids
        from services.localization.open_category import OpenCandidate, attention_peaks, ball_region_ids, excess_weights
        from services.localization.pose import score_rays
        from services.localization.rays import sample_rays

        oc = self.settings.open_category
        P = self.ctx.means
        gf = self.ctx.trained.gaussian_features
        with timer.stage("peak_rays"):
            def sample():
                # the whole-map rays and their keys depend on the map and the generator's state only:
                # kept per map version like the selection pass's (_rng_cached)
                pool = np.flatnonzero(src.valid & (P[:, 2] > oc.peak_min_z_m))
                if pool.size == 0:
                    return None
                ids = rng.choice(pool, size=min(oc.peak_rays, pool.size), replace=False)
                rays = sample_rays(src, ids, 1, rng, max_offset=self.settings.rays.max_offset)
                return rays, (self._keys(net, rays) if len(rays) else None), rng.bit_generator.state

            got = self._rng_cached(f"peaks:{self.method != 'no_finetune'}:{oc.peak_rays}:{oc.peak_min_z_m}:"
                                   f"{self.settings.rays.max_offset}", rng, sample)
            if got is None:
                return []
            rays, keys, _ = got
            if len(rays) == 0:
                return []
            sr = score_rays(net, q, rays, gf, keep_attention=w is not None, keys=keys)
            s = sr.scores if w is None else (np.asarray(w, np.float32) @ sr.attention).astype(np.float64)
            compute["rays_scored"] = compute.get("rays_scored", 0) + len(rays)
            centres = attention_peaks(P[rays.gaussian_ids], excess_weights(s, oc.peak_quantile), oc.peak_cell_m, oc.peaks,
                                      2.0 * oc.peak_radius_m)
            out = []
            tree = self.ctx.cached("means_kdtree", lambda: cKDTree(P)) if centres else None
            for c in centres:
                g = ball_region_ids(P, c, oc.peak_radius_m, oc.peak_min_z_m, tree=tree)
                if g.size >= oc.peak_min_gaussians:
                    out.append(OpenCandidate(region_from_ids(start_id + len(out), g, P, None), "peak", None,
                                             float(oc.peak_prior)))
        return out

    def _select_open(self, timer: Timer, net, q, w, cands, src, rng, compute):
        """Sparse rays of every candidate scored together (``pose.region_scores``), then share x
        prior^power. Returns (best candidate, combined scores by region id, shares by region id)."""
        import zlib

        from services.localization.open_category import combined_scores
        from services.localization.pose import concat_keys, region_scores, score_region_sets
        from services.localization.rays import RaySet

        oc = self.settings.open_category
        rc = self.settings.rays
        gf = self.ctx.trained.gaussian_features
        n_rays = max(oc.min_rays_per_region, oc.sparse_rays_total // len(cands))
        with timer.stage("sparse_rays"):
            # the semantic candidates come first and are the same for every goal of a category set, and
            # the generator reaches this pass in the same state (the peaks' pass restores it): their
            # rays and keys are kept per map version (_rng_cached), the peak regions' drawn after them
            n_sem = next((i for i, c in enumerate(cands) if c.kind != "semantic"), len(cands))

            def draw(part):
                return self._draw_region_rays(net, src, [c.region.gaussian_ids for c in part], n_rays, rng)

            ident = ";".join(f"{c.category}:{c.region.size}:{c.region.gaussian_ids[:1].tolist()}" for c in cands[:n_sem])
            sem = self._rng_cached(f"opensparse:{self.method != 'no_finetune'}:{zlib.crc32(ident.encode())}:{n_sem}:"
                                   f"{n_rays}:{self._infer_rpg()}:{rc.max_offset}", rng, lambda: draw(cands[:n_sem]))
            peaks = draw(cands[n_sem:])
            sets = sem[0] + peaks[0]
            _, shares = score_region_sets(net, q, sets, gf, patch_weights=w, rays=RaySet.concat([sem[1], peaks[1]]),
                                          keys=concat_keys([sem[2], peaks[2]]))
        compute["rays_scored"] = compute.get("rays_scored", 0) + n_rays * len(cands)
        priors = np.array([c.prior for c in cands])
        comb = combined_scores(shares, priors, oc.prior_power)
        if oc.semantic_power > 0 or oc.size_power > 0:
            comb = comb * relative_semantic(cands, oc.semantic_power, oc.size_power)
            comb = comb / max(float(comb.sum()), 1e-12)  # still a distribution over the candidates
        k = min(oc.fine_candidates, len(cands))
        if k >= 2:  # the fine pass: the best k again, with more rays each; it decides among them
            top = np.argsort(-comb, kind="stable")[:k]
            with timer.stage("fine_rays"):
                _, fs = region_scores(net, q, src, [cands[i].region.gaussian_ids for i in top], oc.fine_rays_per_region,
                                      rng, self.ctx.trained.gaussian_features, rays_per_gaussian=self._infer_rpg(),
                                      max_offset=rc.max_offset, patch_weights=w)
            compute["rays_scored"] += oc.fine_rays_per_region * k
            fc = combined_scores(fs, priors[top], oc.prior_power)
            # the fine pass splits the top candidates' coarse mass anew; the others keep theirs
            mass = float(comb[top].sum())
            comb = comb.copy()
            comb[top] = fc * mass
            shares = np.asarray(shares, np.float64).copy()
            shares[top] = np.asarray(fs) * float(shares[top].sum())
        b = int(np.argmax(comb))
        return cands[b], {c.region.id: float(v) for c, v in zip(cands, comb)}, \
            {c.region.id: float(v) for c, v in zip(cands, shares)}

    def _correspondences(self, sr, patches):
        """(goal pixels [P, 2], attended world points [P, 3], attention mass [P]) of the pose's pass, as
        its PnP reads them (``pose.patch_points`` with ``RayConfig.pnp_top_m``)."""
        from services.localization.pose import patch_points

        X, conf = patch_points(sr, top_m=self.settings.rays.pnp_top_m)
        return np.asarray(patches.pixels, np.float64), X, np.asarray(conf, np.float64)

    def _gaze_confidence(self, sr) -> float:
        """Without regions: how concentrated the top rays are (share of the score in the top 1 %)."""
        s = np.sort(sr.scores)[::-1]
        k = max(1, len(s) // 100)
        return float(s[:k].sum() / max(s.sum(), 1e-12))

    def _dense_rng(self, pool: np.ndarray) -> np.random.Generator:
        """The dense pass's generator, seeded by ``LocalizerConfig.seed`` and the pool's Gaussian ids: a
        region's pose depends on the region alone, not on how many candidates the selection drew
        rays for before it (with the selection's generator, an unrelated region appearing or going
        moved the medians by tenths of a metre)."""
        import zlib

        ids = np.ascontiguousarray(np.asarray(pool, dtype=np.int64))
        return np.random.default_rng([int(self.settings.localizer.seed), zlib.crc32(ids.tobytes())])

    def _dense_pool(self, region) -> np.ndarray:
        """Sorted ids of the Gaussians in the region's box grown by ``RayConfig.dense_margin`` (m), and the region's own."""
        m = self.settings.rays.dense_margin
        P = self.ctx.means
        lo, hi = np.asarray(region.bbox_min, np.float64) - m, np.asarray(region.bbox_max, np.float64) + m
        # the box test over the x slab only (x-sorted ids kept per map version): ~4 ms less a goal at
        # 240k Gaussians; the slab is widened by 1 mm against float32 rounding, the test stays exact
        order = self.ctx.cached("means_x_order", lambda: np.argsort(P[:, 0], kind="stable"))
        xs = self.ctx.cached("means_x_sorted", lambda: P[order, 0])
        c = order[np.searchsorted(xs, lo[0] - 1e-3, "left"):np.searchsorted(xs, hi[0] + 1e-3, "right")]
        Q = P[c]
        pool = c[np.all((Q >= lo) & (Q <= hi), axis=1)]
        return np.union1d(pool, region.gaussian_ids)

    def _select(self, timer: Timer, net, q, patches, regions, src, rng, compute, cache_key: str | None = None):
        """Sparse rays of every region, scored together (``pose.region_scores``: one softmax over all
        rays); region score = sum of its rays' scores, shown as each region's share; the winner has the
        best share x relative mean semantic score ^ ``RayConfig.region_semantic_power``
        (``pose.semantic_weighted``).

        The sparse rays and their encoded keys depend on the map, the regions and the generator's
        state only (not on the goal image): with ``cache_key`` (the category's global scoring) they
        are kept per map version (``RayConfig.cache_sparse_keys``), keyed by the generator's state,
        and the generator is left where sampling them left it, so a cached pass gives the same
        result as a fresh one (:meth:`_rng_cached`)."""
        from services.localization.pose import centre_weights, score_region_sets, semantic_weighted

        rc = self.settings.rays
        gf = self.ctx.trained.gaussian_features
        with timer.stage("sparse_rays"):
            w = centre_weights(patches.bearings, rc.region_centre_sigma)

            def sample():
                return self._draw_region_rays(net, src, [r.gaussian_ids for r in regions], rc.sparse_rays_per_region,
                                              rng)

            if cache_key is not None:
                sets, allr, keys, _ = self._rng_cached(f"sparse:{cache_key}:{self.method != 'no_finetune'}:"
                                                       f"{rc.sparse_rays_per_region}:{self._infer_rpg()}:"
                                                       f"{rc.max_offset}", rng, sample)
            else:
                sets, allr, keys, _ = sample()
            _, shares = score_region_sets(net, q, sets, gf, patch_weights=w, rays=allr, keys=keys)
        compute["rays_scored"] = compute.get("rays_scored", 0) + rc.sparse_rays_per_region * len(regions)
        geo = {r.id: float(sh) for r, sh in zip(regions, shares)}
        comb = semantic_weighted(shares, [r.mean_score for r in regions], rc.region_semantic_power)
        best = regions[int(np.argmax(comb))]
        return best, geo, geo[best.id]

    def _draw_region_rays(self, net, src, id_lists, n_rays: int, rng: np.random.Generator):
        """The selection pass's rays of the regions ``id_lists`` (``n_rays`` each, ``pose.region_ray_sets``),
        their concatenation and encoded keys, and the generator's state after drawing: what
        :meth:`_rng_cached` keeps."""
        from services.localization.pose import region_ray_sets
        from services.localization.rays import RaySet

        rc = self.settings.rays
        sets = region_ray_sets(src, id_lists, n_rays, rng, rays_per_gaussian=self._infer_rpg(), max_offset=rc.max_offset)
        allr = RaySet.concat(sets)
        return sets, allr, self._keys(net, allr), rng.bit_generator.state

    def gaussian_keys(self, net=None):
        """The map's per-Gaussian key store of this method's scorer (``pose.GaussianKeys``, kept per map
        version), or None when ``RayConfig.cache_gaussian_keys`` is off or the keys depend on more than
        the ray's Gaussian."""
        from services.localization.pose import GaussianKeys

        net = self._net()[1] if net is None else net
        src = self.ctx.ray_source()
        if not (self.settings.rays.cache_gaussian_keys and GaussianKeys.applies(net, src)):
            return None
        return self.ctx.cached(f"gaussian_keys:{self.method != 'no_finetune'}",
                               lambda: GaussianKeys(net, src, self.ctx.trained.gaussian_features))

    def _keys(self, net, rays):
        """Encoded keys of ``rays``: gathered from :meth:`gaussian_keys` where it applies, else encoded."""
        from services.localization.pose import encode_keys

        gk = self.gaussian_keys(net)
        return encode_keys(net, rays, self.ctx.trained.gaussian_features) if gk is None else gk.keys(rays.gaussian_ids)

    def _rng_cached(self, name: str, rng: np.random.Generator, sample):
        """``sample()`` -- rays drawn from ``rng`` and their encoded keys, a tuple whose last item is
        the generator's state after drawing, or None -- kept per map version under ``name`` and the
        generator's state before (``RayConfig.cache_sparse_keys``); on a hit the generator is moved to
        where drawing left it, so a cached pass gives what a fresh one would."""
        import json

        if not self.settings.rays.cache_sparse_keys:
            return sample()
        got = self.ctx.cached(f"{name}:{json.dumps(rng.bit_generator.state, sort_keys=True)}", sample)
        if got is not None:
            rng.bit_generator.state = got[-1]
        return got

    def _cached_pool(self, cache_key: str, region) -> np.ndarray:
        return self.ctx.cached(f"pool:{cache_key}:{region.id}:{self.settings.rays.dense_margin}",
                               lambda: self._dense_pool(region))

    def _verify(self, timer: Timer, net, q, patches, regions, score: dict, rgb: np.ndarray, K: np.ndarray,
                pool_of, compute: dict, details: dict):
        """Render-and-compare verification of region selection (beyond the paper): the best
        ``RayConfig.verify_regions`` regions by ``score`` (region id -> the selection's share) are each
        posed (a dense pass of ``verify_dense_rays`` rays from ``pool_of(region)`` and a quick PnP),
        the map is rendered at each pose and compared with the goal image
        (:func:`services.localization.refine.render_similarity`, NCC in [-1, 1]); the region with the
        best score x (1 + NCC) / 2 wins (a failed pose counts NCC -1). Skipped when the best score is
        ``verify_margin`` times the second's. Returns the winner.

        Why: the shares of a weak field's candidates differ by a few per cent, and a wrong region's
        pose shows a view that is not the goal image (bench home 3: the couch's regions ranked 3rd
        and 4th by share, their renders' NCC 0.45 / 0.34 against -0.07 / -0.03 for the two above)."""
        from services.localization.refine import render_similarity

        rc = self.settings.rays
        H, W = rgb.shape[:2]
        order = sorted(regions, key=lambda r: -score[r.id])[: rc.verify_regions]
        if len(order) < 2 or score[order[0].id] >= rc.verify_margin * max(score[order[1].id], 1e-12):
            details["verified"] = "skipped (clear winner)"
            return order[0]
        rows = []
        with timer.stage("verify"):
            for k, r in enumerate(order):
                # its own generator: the main one stays where the selection left it, so a verified
                # top region gets the pose it gets without verification
                vr = np.random.default_rng([self.settings.localizer.seed, 7, k])
                vc: dict = {}
                try:
                    T, _, _ = self._pose(Timer(), net, q, patches, pool_of(r), vr, vc, r.centroid, (W, H),
                                         n_rays=rc.verify_dense_rays, quick=True)
                    sim = render_similarity(self.ctx.gmap, rgb, K, T, rc.verify_long_side)
                except DegenerateRaysError:
                    sim = -1.0
                compute["rays_scored"] = compute.get("rays_scored", 0) + vc.get("rays_scored", 0)
                rows.append((r, score[r.id], sim))
        best = max(rows, key=lambda x: x[1] * (1.0 + x[2]) / 2.0)
        details["verified"] = [{"region_id": int(r.id), "score": round(sc, 4), "ncc": round(sim, 3)}
                               for r, sc, sim in rows]
        compute["regions_verified"] = len(rows)
        return best[0]

    def _look_from_side(self, target: np.ndarray, rxy: np.ndarray | None) -> np.ndarray:
        """A camera ``NO_LOCAL_DISTANCE_M`` from ``target`` toward the robot (else toward the nearest
        keyframe camera: the side the map was observed from) at ``NO_LOCAL_HEIGHT_M``, looking at it."""
        t = np.asarray(target, float)
        if rxy is not None:
            side = np.asarray(rxy, float) - t[:2]
        else:
            cams = self.ctx.cameras()
            if cams:
                cc = np.stack([c.centre for c in cams])
                side = cc[int(np.argmin(np.linalg.norm(cc[:, :2] - t[:2], axis=1))), :2] - t[:2]
            else:
                side = np.array([1.0, 0.0])
        n = np.linalg.norm(side)
        side = side / n if n > 1e-6 else np.array([1.0, 0.0])
        eye = np.array([t[0] + NO_LOCAL_DISTANCE_M * side[0], t[1] + NO_LOCAL_DISTANCE_M * side[1], NO_LOCAL_HEIGHT_M])
        return look_at(eye, t)


class RefinedLocalizer(Localizer):
    """Any localizer followed by the render-and-match refinement (:func:`services.localization.refine.refine_pose`):
    the map is rendered at the estimated goal camera, the goal image matched to the render with local
    features, and PnP on the rendered depth corrects the pose (``RefineConfig``: a correction needs
    ``min_inliers``, moves the camera less than ``max_correction_m`` and must lower the inliers' median
    reprojection error below ``min_improvement`` x the current pose's, else the estimate stands).
    The target position is the base method's. ``details["refine"]`` says what happened, the timings
    get a ``refine`` stage."""

    def __init__(self, base: Localizer, ctx, settings: LocalizationSettings | None = None, method: str | None = None):
        self.base = base
        self.ctx = ctx
        self.settings = settings or ctx.settings
        self.method = method or f"{base.method}{REFINE_SUFFIX}"

    def localize(self, goal_rgb, category=None, robot_pose=None, hfov_deg=None, *, oracle_position=None) -> Estimate:
        est = self.base.localize(goal_rgb, category, robot_pose, hfov_deg, oracle_position=oracle_position)
        return self.refine_estimate(est, goal_rgb, hfov_deg)

    def refine_estimate(self, est: Estimate, goal_rgb, hfov_deg=None) -> Estimate:
        """``est`` (the base method's estimate of ``goal_rgb``) refined in place."""
        from services.localization.refine import refine_pose

        rgb = check_goal_rgb(goal_rgb)
        K = goal_intrinsics(rgb, hfov_deg)
        t = time.perf_counter()
        T, info = refine_pose(self.ctx.gmap, rgb, K, est.world_from_camera, self.settings.refine)
        ms = (time.perf_counter() - t) * 1e3
        est.timings_ms["refine"] = ms
        est.timings_ms["total"] = est.timings_ms.get("total", 0.0) + ms
        est.details["refine"] = info
        est.details["unrefined_world_from_camera"] = np.asarray(est.world_from_camera, float).copy()
        est.compute["refine_accepted"] = int(info.get("accepted", 0))
        est.world_from_camera = T
        est.method = self.method
        return est


#: ``<method>+refine``: that method's estimate refined by render-and-match (:class:`RefinedLocalizer`)
REFINE_SUFFIX = "+refine"


def split_method(method: str) -> tuple[str, bool]:
    """(base method, refine?) of a method name such as ``gauscoremap+refine``."""
    m = str(method)
    if m.endswith(REFINE_SUFFIX):
        return m[: -len(REFINE_SUFFIX)], True
    return m, False


def make_localizer(method: str, ctx, text_encoder, backbone, settings: LocalizationSettings | None = None) -> Localizer:
    """The localizer of ``method`` on the map ``ctx`` (:class:`~services.localization.mapstate.MapContext`):
    one of :data:`METHODS`, optionally with the suffix ``+refine`` (render-and-match refinement of its
    pose); with ``RefineConfig.enabled`` the scorer methods are refined without the suffix too.
    :class:`UnknownMethodError` otherwise."""
    base, refine = split_method(method)
    settings = settings or ctx.settings
    loc = _make_base(base, ctx, text_encoder, backbone, settings)
    if refine or (settings.refine.enabled and base in SCORER_METHODS):
        loc = RefinedLocalizer(loc, ctx, settings, method if refine else base)
    if settings.keyframe_pose.enabled and base in SCORER_METHODS:  # the final pose stage (keyframe_pose.py)
        from services.localization.keyframe_pose import KeyframePosedLocalizer

        loc = KeyframePosedLocalizer(loc, ctx, backbone, settings)
    return loc


def _make_base(method: str, ctx, text_encoder, backbone, settings) -> Localizer:
    if method in SCORER_METHODS or method == "no_local":
        return GauScoreMapLocalizer(ctx, text_encoder, backbone, settings, method)
    if method == "gaussnav":
        from services.localization.peers import GaussNavLocalizer

        return GaussNavLocalizer(ctx, text_encoder, settings)
    if method == "retrieval":
        from services.localization.peers import RetrievalLocalizer

        return RetrievalLocalizer(ctx, text_encoder, backbone, settings)
    raise UnknownMethodError(f"unknown localization method {method!r}; known: {', '.join(METHODS)}")


def methods_needing(method: str) -> set[str]:
    """What a method needs of a map: ``lifted`` and/or ``trained``."""
    method, refine = split_method(method)
    if method in SCORER_METHODS:
        return {"lifted", "trained"}
    if method in ("no_local", "gaussnav"):
        return {"lifted"}
    if method == "retrieval":
        return set()
    raise UnknownMethodError(f"unknown localization method {method!r}; known: {', '.join(METHODS)}")


__all__ = ["Localizer", "GauScoreMapLocalizer", "RefinedLocalizer", "REFINE_SUFFIX", "split_method", "Estimate", "CandidateScore", "UnknownMethodError", "METHODS",
           "SCORER_METHODS", "make_localizer", "methods_needing", "goal_intrinsics", "goal_category", "goal_classification",
           "category_scores", "global_regions", "goal_categories", "prepare_regions", "region_by_oracle", "DEFAULT_HFOV_DEG", "Timer"]
