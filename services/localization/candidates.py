"""Candidate regions of a goal category on the map (paper §3.3), kept per map version, and the rules
that compare candidates: the semantic scores, the category's global regions, the open selection's
relative semantic factor, the oracle's region (evaluation only)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from services.localization.errors import InvalidInputError, NoCandidatesError, NotLiftedError, UnknownCategoryError
from services.localization.global_scoring import global_scoring, region_from_ids
from services.localization.interface import CandidateScore, Timer
from shared.encoders.errors import UnknownCategoryError as EncoderUnknownCategory
from shared.field import FieldMismatchError, score_gaussians


@dataclass
class Candidate:
    """A candidate region of a selection: ``kind`` ``"semantic"`` (a global region of ``category``;
    ``category`` None on the paper's path, where it is the goal's) or ``"peak"`` (class-agnostic);
    ``prior`` its weight; ``score`` what the selection pass gave it (None: not scored)."""

    region: object  # services.localization.global_scoring.Region (id unique among the candidates)
    kind: str = "semantic"
    category: str | None = None
    prior: float = 1.0
    score: float | None = None

    def to_score(self) -> CandidateScore:
        r = self.region
        return CandidateScore(region_id=r.id, centroid=r.centroid, extent=r.extent, n_gaussians=r.size,
                              semantic_score=r.mean_score, geometric_score=self.score, category=self.category,
                              kind=self.kind)


def category_scores(ctx, encoder, category: str, method: str) -> np.ndarray:
    """Per-Gaussian semantic score ``[N]`` of ``category`` (through the field's projection)."""
    try:
        q = encoder.text_query(category)
    except EncoderUnknownCategory as exc:
        raise UnknownCategoryError(str(exc)) from None
    try:
        return score_gaussians(ctx.field, q, method).astype(np.float64)
    except FieldMismatchError as exc:
        raise NotLiftedError(f"the map was lifted with another encoder than the query's: {exc} (re-lift it)") from None


def global_regions(ctx, encoder, category: str, cfg, timer: Timer | None = None):
    """(semantic scores [N], GlobalScoringResult) of ``category`` on the map: they depend on the map and
    the category only (not on the goal image), so they are computed once per map version and category
    and cached in the map's context; ``timer`` gets the stages of a cache miss."""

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
    ``categories`` on the map; returns the seconds each took (0 for one already cached). Their first
    computation would otherwise fall on the first goal of each category (docs/localization.md)."""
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
    """The estimate's candidates of ``regions`` (``global_scoring.Region``) with their selection scores ``geo``."""
    return [Candidate(r, score=None if geo is None else geo.get(r.id)).to_score() for r in regions]


def region_by_oracle(regions, means: np.ndarray, oracle_position, *, margin: float = 0.3, max_dist: float = 1.0,
                     radius: float = 0.6):
    """The candidate region that holds the oracle position (box + ``margin``), else the one whose
    centroid is nearest within ``max_dist``; else a region made of the Gaussians within ``radius``."""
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
