"""Candidate-selection stages: which part of the map the goal image shows (paper §3.3-3.4).

Each stage's :meth:`select` returns a :class:`Selection` (the goal's category, the candidates with
their scores, the winner, the pool of Gaussians the pose's dense pass casts from):

* :class:`CategorySelection` (the paper): the category's global regions, sparse rays of all of them
  scored together, best share (x relative semantic score, ``RayConfig.region_semantic_power``) wins;
  optionally render-and-compare verification of the best few (``RayConfig.verify_regions``);
* :class:`OpenSelection` (``OpenCategoryConfig``, beyond the paper): every category's regions
  (prior: the classifier's probability) plus class-agnostic regions at the goal image's attention
  peaks, one sparse pass, share x prior^power; a winner with a weakly supported quick pose is checked
  against the next candidates' poses (``OpenCategoryConfig.support_min_inliers``);
* :class:`GoalRegions`: the open selection where it applies (no category from the caller, or
  ``with_category``), else the category's;
* ablations: :class:`WholeMap` (``no_global``: no regions, rays over the whole map),
  :class:`FirstRegion` (``no_local``: global scoring's first region, no network),
  :class:`OracleRegion` (``gt_region``: the region that holds the oracle position; evaluation only).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from services.localization.candidates import Candidate, global_regions, goal_categories, region_by_oracle, relative_semantic
from services.localization.config import LocalizationSettings
from services.localization.errors import DegenerateRaysError, InvalidInputError, NoCandidatesError, UnknownCategoryError
from services.localization.global_scoring import region_from_ids
from services.localization.interface import Timer
from services.localization.open_category import attention_peaks, ball_region_ids, combined_scores, excess_weights
from services.localization.pose import centre_weights, concat_keys, region_scores, score_rays, score_region_sets, semantic_weighted
from services.localization.pose_stages import RayPose
from services.localization.raypass import RayScoring
from services.localization.rays import RaySet, sample_rays
from services.localization.refine import render_similarity


@dataclass
class Goal:
    """One goal while the stages work on it: the image [H, W, 3] uint8, its K, the classification,
    the caller's inputs, the generator the selection draws from, and what the stages report."""

    rgb: np.ndarray
    K: np.ndarray
    classification: Any  # shared.encoders.base.Classification
    category: str | None  # the caller's
    robot_xy: np.ndarray | None
    oracle_position: Any
    rng: np.random.Generator
    timer: Timer
    compute: dict = field(default_factory=dict)
    details: dict = field(default_factory=dict)
    scoring: RayScoring | None = None
    _queries: tuple | None = None

    @property
    def size(self) -> tuple[int, int]:
        """(W, H) of the goal image."""
        return self.rgb.shape[1], self.rgb.shape[0]

    def queries(self):
        """(net, patches, q): the scorer and the goal image's patches and queries, made on first use."""
        if self._queries is None:
            net = self.scoring.net()
            patches, q = self.scoring.goal_patches(self.timer, net, self.rgb, self.K, self.compute)
            self._queries = (net, patches, q)
        return self._queries


@dataclass
class Selection:
    """What a selection stage chose. ``snap``: the candidates an image-centre target may report as its
    region (None: the image-centre rule does not apply)."""

    category: str
    candidates: list[Candidate]
    winner: Candidate | None
    pool: np.ndarray | None  # Gaussian ids of the dense pass (None: no pose from rays)
    semantic_scores: np.ndarray | None = None
    snap: list[Candidate] | None = None


class SelectionStage:
    """Base of the selection stages."""

    def __init__(self, ctx, encoder, settings: LocalizationSettings, pose: RayPose | None = None):
        self.ctx, self.encoder, self.settings, self.pose = ctx, encoder, settings, pose

    def check(self, goal: Goal) -> None:
        """Refuse a goal this stage cannot select for before any work (default: every goal)."""

    def select(self, goal: Goal) -> Selection:
        raise NotImplementedError

    def regions(self, goal: Goal, category: str):
        """(semantic scores [N], GlobalScoringResult) of ``category``, cached per map version."""
        return global_regions(self.ctx, self.encoder, category, self.settings.global_scoring, goal.timer)

    def category_regions(self, goal: Goal, cat: str):
        sem, gres = self.regions(goal, cat)
        goal.details["threshold"] = float(gres.threshold)
        goal.compute["regions"] = len(gres.regions)
        return sem, gres.regions

    def whole_map(self) -> np.ndarray:
        return np.flatnonzero(self.ctx.ray_source().valid)


class FirstRegion(SelectionStage):
    """``no_local``: the best semantic region (global scoring's first, ``GlobalScoringConfig.rank_regions_by``)."""

    def select(self, goal: Goal) -> Selection:
        cat = goal.classification.category
        sem, regions = self.category_regions(goal, cat)
        if not regions:
            raise NoCandidatesError(f"global scoring found no {cat!r} region in map {self.ctx.map_id!r}")
        cands = [Candidate(r) for r in regions]
        return Selection(cat, cands, cands[0], None, sem)


class WholeMap(SelectionStage):
    """``no_global``: no semantic prefilter, no regions: the dense pass casts from the whole map."""

    def select(self, goal: Goal) -> Selection:
        goal.queries()
        return Selection(goal.classification.category, [], None, self.whole_map())


class OracleRegion(SelectionStage):
    """``gt_region``: the candidate region that holds the oracle position (``candidates.region_by_oracle``)."""

    def check(self, goal: Goal) -> None:
        if goal.oracle_position is None:
            raise InvalidInputError("method gt_region needs the oracle position of the goal object (oracle_position)")

    def select(self, goal: Goal) -> Selection:
        cat = goal.classification.category
        sem, regions = self.category_regions(goal, cat)
        goal.queries()
        cands = [Candidate(r) for r in regions]
        if not regions:
            goal.details["fallback"] = "no candidate region: rays over the whole map"
            return Selection(cat, cands, None, self.whole_map(), sem)
        r = region_by_oracle(regions, self.ctx.means, goal.oracle_position)
        return Selection(cat, cands, Candidate(r), goal.scoring.dense_pool(r), sem)


class CategorySelection(SelectionStage):
    """The paper's selection among the goal category's regions (see the module docstring)."""

    def select(self, goal: Goal) -> Selection:
        cat = goal.classification.category
        sem, regions = self.category_regions(goal, cat)
        net, patches, q = goal.queries()
        if not regions:
            goal.details["fallback"] = "no candidate region: rays over the whole map"
            return Selection(cat, [], None, self.whole_map(), sem)
        sc = goal.scoring
        ck = f"{cat}:{self.settings.global_scoring.model_dump_json()}"
        winner, geo = self.sparse_pass(goal, net, q, patches, regions, cache_key=ck)
        if self.settings.rays.verify_regions >= 2:
            winner = self.verify(goal, net, q, patches, regions, geo, lambda r: sc.cached_pool(ck, r))
        cands = [Candidate(r, score=geo[r.id]) for r in regions]
        # the pool depends on the map and the region only: kept per map version like the regions
        return Selection(cat, cands, next(c for c in cands if c.region.id == winner.id), sc.cached_pool(ck, winner),
                         sem, snap=cands)

    def sparse_pass(self, goal: Goal, net, q, patches, regions, cache_key: str | None = None):
        """Sparse rays of every region, scored together (``pose.score_region_sets``: one softmax over
        all rays); region score = sum of its rays' scores, shown as each region's share; the winner has
        the best share x relative mean semantic score ^ ``RayConfig.region_semantic_power``
        (``pose.semantic_weighted``). Returns (winner region, share by region id).

        The sparse rays and their encoded keys depend on the map, the regions and the generator's
        state only (not on the goal image): with ``cache_key`` they are kept per map version
        (``RayConfig.cache_sparse_keys``; ``RayScoring.rng_cached``)."""
        rc = self.settings.rays
        sc = goal.scoring
        rng = goal.rng
        with goal.timer.stage("sparse_rays"):
            w = centre_weights(patches.bearings, rc.region_centre_sigma)

            def sample():
                return sc.draw_region_rays(net, [r.gaussian_ids for r in regions], rc.sparse_rays_per_region, rng)

            if cache_key is not None:
                sets, allr, keys, _ = sc.rng_cached(f"sparse:{cache_key}:{sc.finetuned}:{rc.sparse_rays_per_region}:"
                                                    f"{sc.rays_per_gaussian()}:{rc.max_offset}", rng, sample)
            else:
                sets, allr, keys, _ = sample()
            _, shares = score_region_sets(net, q, sets, sc.gaussian_features, patch_weights=w, rays=allr, keys=keys)
        goal.compute["rays_scored"] = goal.compute.get("rays_scored", 0) + rc.sparse_rays_per_region * len(regions)
        geo = {r.id: float(sh) for r, sh in zip(regions, shares)}
        comb = semantic_weighted(shares, [r.mean_score for r in regions], rc.region_semantic_power)
        return regions[int(np.argmax(comb))], geo

    def verify(self, goal: Goal, net, q, patches, regions, score: dict, pool_of):
        """Render-and-compare verification of region selection (beyond the paper; docs/localization.md):
        the best ``RayConfig.verify_regions`` regions by ``score`` (region id -> share) are each posed
        (a dense pass of ``verify_dense_rays`` rays from ``pool_of(region)`` and a quick PnP), the map
        is rendered at each pose and compared with the goal image (``refine.render_similarity``, NCC);
        the best score x (1 + NCC) / 2 wins (a failed pose counts NCC -1). Skipped when the best score
        is ``verify_margin`` times the second's. Returns the winner."""
        rc = self.settings.rays
        W, H = goal.size
        order = sorted(regions, key=lambda r: -score[r.id])[: rc.verify_regions]
        if len(order) < 2 or score[order[0].id] >= rc.verify_margin * max(score[order[1].id], 1e-12):
            goal.details["verified"] = "skipped (clear winner)"
            return order[0]
        rows = []
        with goal.timer.stage("verify"):
            for k, r in enumerate(order):
                # its own generator: the main one stays where the selection left it, so a verified
                # top region gets the pose it gets without verification
                vr = np.random.default_rng([self.settings.localizer.seed, 7, k])
                vc: dict = {}
                try:
                    T, _, _ = self.pose.pose(Timer(), net, q, patches, pool_of(r), vr, vc, r.centroid, (W, H),
                                             n_rays=rc.verify_dense_rays, quick=True)
                    sim = render_similarity(self.ctx.gmap, goal.rgb, goal.K, T, rc.verify_long_side)
                except DegenerateRaysError:
                    sim = -1.0
                goal.compute["rays_scored"] = goal.compute.get("rays_scored", 0) + vc.get("rays_scored", 0)
                rows.append((r, score[r.id], sim))
        best = max(rows, key=lambda x: x[1] * (1.0 + x[2]) / 2.0)
        goal.details["verified"] = [{"region_id": int(r.id), "score": round(sc, 4), "ncc": round(sim, 3)}
                                    for r, sc, sim in rows]
        goal.compute["regions_verified"] = len(rows)
        return best[0]


class OpenSelection(SelectionStage):
    """Every category's regions and the attention-peak regions, scored together (``OpenCategoryConfig``).
    The goal's category is the winning region's (the classifier's top-1 when a peak region wins). With
    ``with_category`` a caller's category comes this way too: its regions only (all, prior 1) and the
    peak regions."""

    def select(self, goal: Goal) -> Selection:
        oc = self.settings.open_category
        cls = goal.classification
        compute, details = goal.compute, goal.details
        probs = {str(c): float(p) for c, p in cls.scores.items()}
        cap = oc.regions_per_category
        if cls.source == "caller":  # OpenCategoryConfig.with_category: the caller's category only
            cats, probs, cap = [cls.category], {cls.category: 1.0}, None
        else:
            cats = goal_categories(self.encoder, oc) or list(probs)
        if not cats:
            raise UnknownCategoryError("no categories to search: the encoder has no vocabulary and "
                                       "OpenCategoryConfig.categories is empty")
        cands = self.semantic_candidates(goal, cats, probs, cap)
        net, patches, q = goal.queries()
        w = centre_weights(patches.bearings, self.settings.rays.region_centre_sigma)
        if oc.peaks > 0:
            cands += self.peak_candidates(goal, net, q, w, start_id=len(cands))
        compute["regions"] = len(cands)
        compute["regions_semantic"] = sum(c.kind == "semantic" for c in cands)
        compute["regions_peak"] = sum(c.kind == "peak" for c in cands)
        details.update({"classifier_category": cls.category, "classifier_probs": probs, "open_categories": cats})
        if not cands:
            raise NoCandidatesError(f"no candidate region for the goal image in map {self.ctx.map_id!r} "
                                    f"(no category region of {cats} and no attention peak)")
        best, shares = self.sparse_pass(goal, net, q, w, cands)
        if oc.support_min_inliers is not None and self.pose is not None and len(cands) > 1:
            best = self.supported(goal, net, q, patches, cands, best)
        if best.kind == "semantic":
            cat, cat_src = best.category, "regions"
        else:
            cat, cat_src = cls.category, ("caller" if cls.source == "caller" else "classifier")
        details.update({"category_source": cat_src, "winner_kind": best.kind,
                        "winner_prior": float(best.prior), "winner_share": float(shares[best.region.id])})
        sem = self.regions(goal, cat)[0] if cat in cats else None
        same = [c for c in cands if c.kind == "semantic" and c.category == cat]
        return Selection(cat, cands, best, goal.scoring.dense_pool(best.region), sem, snap=same)

    def supported(self, goal: Goal, net, q, patches, cands: list[Candidate], best: Candidate) -> Candidate:
        """The pose-support check (``OpenCategoryConfig.support_min_inliers``, beyond the paper): the
        winner of the sparse pass is posed quickly (a dense pass from its pool and one PnP,
        ``RayPose.pose(quick=True)``) and stays with at least ``support_min_inliers`` PnP inliers; else
        the next candidates by score are posed too (``support_candidates`` in all), and among the winner
        and those that reach ``support_min_inliers`` the best selection score x inliers wins (none
        with an inlier: the winner stays). ``details["support"]`` lists the poses.

        Why: the sparse pass's shares of a 0.6 m peak ball of mixed surfaces and of a small object's
        region are not comparable; whether the goal image's patches find a consistent camera in a
        candidate's Gaussians is (docs/eval-iin.md, "The ranking")."""
        oc = self.settings.open_category
        order = [best] + [c for c in sorted(cands, key=lambda c: -(c.score or 0.0)) if c is not best]
        rows, vote = [], []
        with goal.timer.stage("support"):
            for k, c in enumerate(order[: oc.support_candidates]):
                # its own generator: the main one stays where the selection left it
                vr = np.random.default_rng([self.settings.localizer.seed, 11, k])
                vc: dict = {}
                try:
                    _, _, info = self.pose.pose(Timer(), net, q, patches, goal.scoring.dense_pool(c.region), vr, vc,
                                                c.region.centroid, goal.size, quick=True)
                    n = int(info.get("pnp_inliers", 0) or 0)
                except DegenerateRaysError:
                    n = 0
                goal.compute["rays_scored"] = goal.compute.get("rays_scored", 0) + vc.get("rays_scored", 0)
                rows.append({"region_id": int(c.region.id), "kind": c.kind, "inliers": n})
                # a rival competes only with a supported pose: a quick pose's count is noisy
                vote.append(float(c.score or 0.0) * n if k == 0 or n >= oc.support_min_inliers else 0.0)
                if k == 0 and n >= oc.support_min_inliers:
                    break
        goal.details["support"] = rows
        goal.compute["regions_posed"] = len(rows)
        if len(rows) == 1 or max(vote) <= 0:
            return best
        return order[int(np.argmax(vote))]

    def semantic_candidates(self, goal: Goal, cats, probs: dict, cap: int | None) -> list[Candidate]:
        """The best ``cap`` (None: all) global regions of every category (cached per map version and
        category), renumbered so that the ids are unique among all candidates."""
        out = []
        for c in cats:
            _, gres = self.regions(goal, c)
            for r in gres.regions[:cap]:
                out.append(Candidate(replace(r, id=len(out)), "semantic", c, float(probs.get(c, 0.0))))
        return out

    def peak_candidates(self, goal: Goal, net, q, w, start_id: int) -> list[Candidate]:
        """Class-agnostic regions where the goal image's (centre-weighted) attention over the whole map
        peaks: ``peak_rays`` rays from Gaussians above the floor, scored together; their scores above
        the ``peak_quantile`` (``open_category.excess_weights``) summed per floor cell
        (``open_category.attention_peaks``); each peak's region = the Gaussians within ``peak_radius_m``."""
        oc = self.settings.open_category
        sc = goal.scoring
        rng = goal.rng
        src = self.ctx.ray_source()
        P = self.ctx.means
        with goal.timer.stage("peak_rays"):
            def sample():
                # the whole-map rays and their keys depend on the map and the generator's state only:
                # kept per map version like the selection pass's (RayScoring.rng_cached)
                pool = np.flatnonzero(src.valid & (P[:, 2] > oc.peak_min_z_m))
                if pool.size == 0:
                    return None
                ids = rng.choice(pool, size=min(oc.peak_rays, pool.size), replace=False)
                rays = sample_rays(src, ids, 1, rng, max_offset=self.settings.rays.max_offset)
                return rays, (sc.keys(net, rays) if len(rays) else None), rng.bit_generator.state

            got = sc.rng_cached(f"peaks:{sc.finetuned}:{oc.peak_rays}:{oc.peak_min_z_m}:"
                                f"{self.settings.rays.max_offset}", rng, sample)
            if got is None:
                return []
            rays, keys, _ = got
            if len(rays) == 0:
                return []
            sr = score_rays(net, q, rays, sc.gaussian_features, keep_attention=w is not None, keys=keys)
            s = sr.scores if w is None else (np.asarray(w, np.float32) @ sr.attention).astype(np.float64)
            goal.compute["rays_scored"] = goal.compute.get("rays_scored", 0) + len(rays)
            centres = attention_peaks(P[rays.gaussian_ids], excess_weights(s, oc.peak_quantile), oc.peak_cell_m, oc.peaks,
                                      2.0 * oc.peak_radius_m)
            out = []
            tree = self.ctx.cached("means_kdtree", lambda: cKDTree(P)) if centres else None
            for c in centres:
                g = ball_region_ids(P, c, oc.peak_radius_m, oc.peak_min_z_m, tree=tree)
                if g.size >= oc.peak_min_gaussians:
                    out.append(Candidate(region_from_ids(start_id + len(out), g, P, None), "peak", None,
                                         float(oc.peak_prior)))
        return out

    def sparse_pass(self, goal: Goal, net, q, w, cands: list[Candidate]):
        """Sparse rays of every candidate scored together (``pose.score_region_sets``), then share x
        prior^power (x the relative semantic factor); sets each candidate's ``score``. Returns (best
        candidate, shares by region id)."""
        oc = self.settings.open_category
        rc = self.settings.rays
        sc = goal.scoring
        rng = goal.rng
        n_rays = max(oc.min_rays_per_region, oc.sparse_rays_total // len(cands))
        with goal.timer.stage("sparse_rays"):
            # the semantic candidates come first and are the same for every goal of a category set, and
            # the generator reaches this pass in the same state (the peaks' pass restores it): their
            # rays and keys are kept per map version (rng_cached), the peak regions' drawn after them
            n_sem = next((i for i, c in enumerate(cands) if c.kind != "semantic"), len(cands))

            def draw(part):
                return sc.draw_region_rays(net, [c.region.gaussian_ids for c in part], n_rays, rng)

            ident = ";".join(f"{c.category}:{c.region.size}:{c.region.gaussian_ids[:1].tolist()}" for c in cands[:n_sem])
            sem = sc.rng_cached(f"opensparse:{sc.finetuned}:{zlib.crc32(ident.encode())}:{n_sem}:"
                                f"{n_rays}:{sc.rays_per_gaussian()}:{rc.max_offset}", rng, lambda: draw(cands[:n_sem]))
            peaks = draw(cands[n_sem:])
            sets = sem[0] + peaks[0]
            _, shares = score_region_sets(net, q, sets, sc.gaussian_features, patch_weights=w,
                                          rays=RaySet.concat([sem[1], peaks[1]]), keys=concat_keys([sem[2], peaks[2]]))
        goal.compute["rays_scored"] = goal.compute.get("rays_scored", 0) + n_rays * len(cands)
        priors = np.array([c.prior for c in cands])
        comb = combined_scores(shares, priors, oc.prior_power)
        if oc.semantic_power > 0 or oc.size_power > 0:
            comb = comb * relative_semantic(cands, oc.semantic_power, oc.size_power)
            comb = comb / max(float(comb.sum()), 1e-12)  # still a distribution over the candidates
        k = min(oc.fine_candidates, len(cands))
        if k >= 2:  # the fine pass: the best k again, with more rays each; it decides among them
            top = np.argsort(-comb, kind="stable")[:k]
            with goal.timer.stage("fine_rays"):
                _, fs = region_scores(net, q, self.ctx.ray_source(), [cands[i].region.gaussian_ids for i in top],
                                      oc.fine_rays_per_region, rng, sc.gaussian_features,
                                      rays_per_gaussian=sc.rays_per_gaussian(), max_offset=rc.max_offset, patch_weights=w)
            goal.compute["rays_scored"] += oc.fine_rays_per_region * k
            fc = combined_scores(fs, priors[top], oc.prior_power)
            # the fine pass splits the top candidates' coarse mass anew; the others keep theirs
            mass = float(comb[top].sum())
            comb = comb.copy()
            comb[top] = fc * mass
            shares = np.asarray(shares, np.float64).copy()
            shares[top] = np.asarray(fs) * float(shares[top].sum())
        for c, v in zip(cands, comb):
            c.score = float(v)
        return cands[int(np.argmax(comb))], {c.region.id: float(v) for c, v in zip(cands, shares)}


class GoalRegions(SelectionStage):
    """The open selection where it applies (``OpenCategoryConfig.enabled``, and no category from the
    caller or ``with_category``), else the paper's selection among the category's regions."""

    def __init__(self, ctx, encoder, settings: LocalizationSettings, pose: RayPose | None = None):
        super().__init__(ctx, encoder, settings, pose)
        self.open = OpenSelection(ctx, encoder, settings, pose)
        self.category = CategorySelection(ctx, encoder, settings, pose)

    def select(self, goal: Goal) -> Selection:
        oc = self.settings.open_category
        if oc.enabled and (goal.category is None or oc.with_category):
            return self.open.select(goal)
        return self.category.select(goal)
