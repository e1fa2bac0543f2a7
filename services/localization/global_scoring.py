"""Global semantic scoring (paper §3.3): per-Gaussian relevancy of a category query, threshold,
LUDVIG-style diffusion over a kNN graph of Gaussian centres, connected components -> candidate regions.

Pure numpy / scipy; the query embedding and the per-Gaussian features come from the lifting side as
plain arrays (``features[N, C]``, ``query[C]``).

Diffusion. LUDVIG iterates ``f <- sqrt(u) A (sqrt(u) f)`` with renormalisation, a power iteration that
converges to one dominant object: right for segmenting one prompted object, wrong for finding *every*
instance of a category. Here the same operator is used with a restart toward the thresholded seeds
(label propagation): ``f <- (1 - a) f0 + a sqrt(u) A (sqrt(u) f)``, with ``A`` the row-normalised kNN
adjacency whose edge weights combine appearance similarity (``exp(-|e_i - e_j|^2 / (bw median^2))`` on
a per-Gaussian appearance vector) and geometric proximity (``exp(-|x_i - x_j|^2 / 2 sigma^2)``). Mass
spreads along edges of similar appearance, so a part of an object that the threshold missed is filled
in from both sides, while the gap between two objects (no edges, or edges to different-looking
surfaces) stays empty.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from services.localization.config import GlobalScoringConfig
from services.localization.errors import InvalidInputError


# ----------------------------------------------------------------------------------------------- scores
def cosine_scores(features: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Cosine similarity ``[N]`` of each row of ``features[N, C]`` with ``query[C]`` (rows of zero norm
    score 0)."""
    F = np.asarray(features, dtype=np.float32)
    q = np.asarray(query, dtype=np.float32).reshape(-1)
    if F.ndim != 2 or F.shape[1] != q.shape[0]:
        raise InvalidInputError(f"features {F.shape} and query {q.shape} have different widths")
    qn = np.linalg.norm(q)
    if not np.isfinite(qn) or qn == 0:
        raise InvalidInputError("query embedding is zero or not finite")
    fn = np.linalg.norm(F, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (F @ (q / qn)) / fn
    return np.where(fn > 0, s, 0.0).astype(np.float32)


def relevancy_scores(features: np.ndarray, query: np.ndarray, negatives: np.ndarray,
                     temperature: float = 10.0) -> np.ndarray:
    """LERF relevancy ``[N]``: min over negatives of the pairwise softmax of the query's cosine against
    that negative's, at ``temperature``."""
    s_q = cosine_scores(features, query).astype(np.float64)
    neg = np.asarray(negatives, dtype=np.float32)
    if neg.ndim != 2 or neg.shape[0] == 0:
        raise InvalidInputError(f"negatives must be [M, C] with M >= 1, got {neg.shape}")
    best = np.ones_like(s_q)
    for q_n in neg:
        s_n = cosine_scores(features, q_n).astype(np.float64)
        p = 1.0 / (1.0 + np.exp(-temperature * (s_q - s_n)))
        best = np.minimum(best, p)
    return best.astype(np.float32)


def otsu_threshold(values: np.ndarray, bins: int = 256) -> float:
    """Otsu's threshold of a 1-D sample (maximises the between-class variance of a histogram)."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    v = v[np.isfinite(v)]
    if v.size == 0:
        raise InvalidInputError("otsu_threshold of an empty sample")
    lo, hi = float(v.min()), float(v.max())
    if hi - lo < 1e-12:
        return hi
    hist, edges = np.histogram(v, bins=bins, range=(lo, hi))
    p = hist.astype(np.float64) / v.size
    centres = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(p)
    m0 = np.cumsum(p * centres)
    mt = m0[-1]
    w1 = 1.0 - w0
    with np.errstate(invalid="ignore", divide="ignore"):
        between = (mt * w0 - m0) ** 2 / (w0 * w1)
    between[~np.isfinite(between)] = -1.0
    b = between[:-1]
    best = np.flatnonzero(b >= b.max() - 1e-9 * max(abs(b.max()), 1e-30))
    # an empty gap between the modes gives a plateau: take its middle
    k = int(best[len(best) // 2])
    return float(edges[k + 1])


# ------------------------------------------------------------------------------------------------ graph
@dataclass
class KnnGraph:
    """Symmetric weighted kNN graph over Gaussian centres (query independent: build once per map).

    ``adjacency`` is a CSR matrix of edge weights (no self loops); ``link_length`` the geometric
    distance below which two selected neighbours belong to the same region."""

    centres: np.ndarray
    adjacency: sp.csr_matrix
    distances: sp.csr_matrix  # same pattern, Euclidean edge lengths
    median_edge: float
    link_length: float

    def __len__(self) -> int:
        return int(self.centres.shape[0])


def appearance_vectors(features: np.ndarray | None, colours: np.ndarray | None, *, pca_dims: int = 16,
                       colour_weight: float = 1.0, seed: int = 0) -> np.ndarray:
    """Per-Gaussian appearance vectors for the diffusion's edge weights: a PCA of the (L2-normalised)
    lifted features to ``pca_dims`` dimensions, concatenated with ``colour_weight`` x RGB."""
    parts = []
    if features is not None:
        F = np.asarray(features, dtype=np.float32)
        F = F / np.maximum(np.linalg.norm(F, axis=1, keepdims=True), 1e-8)
        d = int(min(pca_dims, F.shape[1]))
        if d < F.shape[1]:
            rng = np.random.default_rng(seed)
            sample = F[rng.choice(len(F), size=min(len(F), 20000), replace=False)]
            mu = sample.mean(0)
            _, _, Vt = np.linalg.svd(sample - mu, full_matrices=False)
            F = (F - mu) @ Vt[:d].T
        parts.append(F)
    if colours is not None and colour_weight > 0:
        parts.append(colour_weight * np.asarray(colours, dtype=np.float32))
    if not parts:
        raise InvalidInputError("appearance_vectors needs features or colours")
    return np.concatenate(parts, axis=1).astype(np.float32)


def build_knn_graph(centres: np.ndarray, appearance: np.ndarray | None, cfg: GlobalScoringConfig) -> KnnGraph:
    """kNN graph (``cfg.knn`` neighbours) with appearance x geometry edge weights (see module doc)."""
    X = np.asarray(centres, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3 or not np.all(np.isfinite(X)):
        raise InvalidInputError(f"centres must be finite [N, 3], got {X.shape}")
    n = len(X)
    if n < 2:
        raise InvalidInputError("a graph needs at least 2 Gaussians")
    k = int(min(cfg.knn, n - 1))
    dist, idx = cKDTree(X).query(X, k=k + 1, workers=-1)
    dist, idx = dist[:, 1:], idx[:, 1:]
    median = float(np.median(dist[:, 0])) if n > 1 else 1.0
    median = max(median, 1e-4)
    sigma = cfg.geo_sigma_factor * float(np.median(dist[:, -1]))
    w = np.exp(-(dist ** 2) / (2.0 * max(sigma, 1e-6) ** 2))
    if appearance is not None:
        E = np.asarray(appearance, dtype=np.float32)
        if E.shape[0] != n:
            raise InvalidInputError(f"appearance has {E.shape[0]} rows for {n} centres")
        de = np.empty(dist.shape, dtype=np.float64)
        sq = np.einsum("nc,nc->n", E, E)
        for a in range(0, n, 65536):
            b = min(n, a + 65536)
            dot = np.einsum("nc,nkc->nk", E[a:b], E[idx[a:b]])
            de[a:b] = np.maximum(sq[a:b, None] + sq[idx[a:b]] - 2.0 * dot, 0.0)
        med_e = float(np.median(de)) + 1e-12
        w = w * np.exp(-de / (cfg.bandwidth * med_e))
    rows = np.repeat(np.arange(n), k)
    W = sp.csr_matrix((w.ravel(), (rows, idx.ravel())), shape=(n, n))
    D = sp.csr_matrix((dist.ravel() + 1e-12, (rows, idx.ravel())), shape=(n, n))
    W = W.maximum(W.T).tocsr()
    D = D.maximum(D.T).tocsr()
    link = cfg.link_factor * median
    return KnnGraph(X, W, D, median, link)


# -------------------------------------------------------------------------------------------- diffusion
def _hops_support(graph: KnnGraph, seeds: np.ndarray, hops: int) -> np.ndarray:
    sup = seeds.copy()
    A = graph.adjacency
    for _ in range(max(0, hops)):
        nxt = (A @ sup.astype(np.float32)) > 0
        if np.all(nxt <= sup):
            break
        sup = sup | nxt
    return sup


def diffuse(graph: KnnGraph, seeds: np.ndarray, unary: np.ndarray | None, cfg: GlobalScoringConfig) -> np.ndarray:
    """Diffused seed mass ``[N]`` in [0, 1] (see module doc). ``seeds`` is a boolean [N] mask (or
    values in [0, 1]); ``unary`` an optional per-Gaussian prior in [0, 1]. Only Gaussians within
    ``cfg.support_hops`` graph hops of a seed take part (the rest stay 0)."""
    n = len(graph)
    f0 = np.asarray(seeds, dtype=np.float64).reshape(-1)
    if f0.shape[0] != n:
        raise InvalidInputError(f"{f0.shape[0]} seeds for a graph of {n}")
    if not np.any(f0 > 0):
        return np.zeros(n)
    sup = _hops_support(graph, f0 > 0, cfg.support_hops)
    ids = np.flatnonzero(sup)
    A = graph.adjacency[ids][:, ids].tocsr()
    deg = np.asarray(A.sum(axis=1)).ravel()
    Ainv = sp.diags(1.0 / np.maximum(deg, 1e-12)) @ A  # row-normalised
    s = np.ones(len(ids)) if unary is None else np.clip(np.asarray(unary, float)[ids], 0, 1) ** (0.5 * cfg.unary_power)
    f0s = f0[ids]
    f = f0s.copy()
    a = cfg.diffusion_alpha
    for _ in range(cfg.diffusion_iters):
        f = (1.0 - a) * f0s + a * s * (Ainv @ (s * f))
    out = np.zeros(n)
    out[ids] = np.clip(f, 0.0, 1.0)
    return out


# -------------------------------------------------------------------------------------------- regions
@dataclass
class Region:
    """A candidate region: a connected set of Gaussians likely to be one instance of the category."""

    id: int
    gaussian_ids: np.ndarray  # int64 indices into the map
    centroid: np.ndarray  # [3] world metres (mean of the centres)
    bbox_min: np.ndarray  # [3]
    bbox_max: np.ndarray  # [3]
    mean_score: float  # mean semantic score of its Gaussians

    @property
    def extent(self) -> np.ndarray:
        """Size of the axis-aligned box around the region, [3] metres."""
        return self.bbox_max - self.bbox_min

    @property
    def size(self) -> int:
        return int(len(self.gaussian_ids))

    def to_dict(self) -> dict:
        return {"id": self.id, "num_gaussians": self.size, "centroid": self.centroid.tolist(),
                "bbox_min": self.bbox_min.tolist(), "bbox_max": self.bbox_max.tolist(),
                "extent": self.extent.tolist(), "mean_score": self.mean_score}


def region_from_ids(rid: int, ids: np.ndarray, centres: np.ndarray, scores: np.ndarray | None) -> Region:
    ids = np.asarray(ids, dtype=np.int64)
    P = centres[ids]
    ms = float(np.mean(scores[ids])) if scores is not None and len(ids) else 0.0
    return Region(rid, ids, P.mean(0), P.min(0), P.max(0), ms)


def on_floor(centres: np.ndarray, floor_z: float | None, min_top_m: float | None, quantile: float = 0.9) -> bool:
    """Whether a region's Gaussian centres ``[M, 3]`` (world, m) lie on the floor: their ``quantile``
    height is less than ``min_top_m`` above ``floor_z``. False when either is None.

    Why: every Instance ImageNav category stands up from the floor, so a flat patch of floor (a rug
    beside the dining chairs) that picked up a weak category score is never the goal, yet its rays
    match the goal image's floor and can win the selection (bench home 1: two chair goals won by
    2-cm-thin floor regions; off by default, see ``GlobalScoringConfig.min_top_above_floor_m``). The
    quantile keeps a stray high Gaussian from hiding such a patch."""
    if floor_z is None or min_top_m is None or len(centres) == 0:
        return False
    return bool(np.quantile(np.asarray(centres, np.float64)[:, 2], quantile) < float(floor_z) + float(min_top_m))


def connected_regions(graph: KnnGraph, selected: np.ndarray, scores: np.ndarray, cfg: GlobalScoringConfig,
                      floor_z: float | None = None) -> list[Region]:
    """Connected components of the selected Gaussians (graph edges shorter than ``cfg.link_factor`` x
    the graph's median nearest-neighbour distance; the factor is read from ``cfg``, not from the
    graph, so that a changed factor takes effect on a cached graph), at least
    ``cfg.min_region_gaussians`` each, not lying on the floor (:func:`on_floor`, with the map's
    ``floor_z``, world z in m, when known), sorted by summed (or mean) score, at most ``cfg.max_regions``."""
    sel = np.flatnonzero(np.asarray(selected, dtype=bool))
    if sel.size == 0:
        return []
    D = graph.distances[sel][:, sel].tocsr()
    D.data = (D.data <= cfg.link_factor * graph.median_edge).astype(np.float64)
    D.eliminate_zeros()
    ncomp, labels = connected_components(D, directed=False)
    regions = []
    for c in range(ncomp):
        ids = sel[labels == c]
        if len(ids) >= cfg.min_region_gaussians and not on_floor(graph.centres[ids], floor_z, cfg.min_top_above_floor_m):
            regions.append(region_from_ids(-1, ids, graph.centres, scores))
    if cfg.rank_regions_by == "mass":
        regions.sort(key=lambda r: (-r.mean_score * r.size, -r.mean_score))
    else:
        regions.sort(key=lambda r: (-r.mean_score, -r.size))
    regions = regions[: cfg.max_regions] if cfg.max_regions > 0 else regions
    for i, r in enumerate(regions):
        r.id = i
    return regions


@dataclass
class GlobalScoringResult:
    scores: np.ndarray  # [N] semantic score per Gaussian
    threshold: float
    seeds: np.ndarray  # [N] bool, thresholded scores
    diffused: np.ndarray  # [N] diffused mass (zeros without diffusion)
    selected: np.ndarray  # [N] bool, Gaussians in some candidate region
    regions: list[Region] = field(default_factory=list)


def global_scoring(scores: np.ndarray, graph: KnnGraph, cfg: GlobalScoringConfig,
                   floor_z: float | None = None) -> GlobalScoringResult:
    """Threshold the per-Gaussian ``scores``, diffuse (``cfg.diffusion``), take connected components
    (those lying on the floor at world z ``floor_z`` m dropped, :func:`connected_regions`)."""
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if s.shape[0] != len(graph):
        raise InvalidInputError(f"{s.shape[0]} scores for a graph of {len(graph)} Gaussians")
    if cfg.threshold == "otsu":
        thr = otsu_threshold(s)
    elif cfg.threshold == "quantile":
        thr = float(np.quantile(s, cfg.seed_quantile))
    elif cfg.threshold == "otsu+quantile":
        thr = max(otsu_threshold(s), float(np.quantile(s, cfg.seed_quantile)))
    else:
        thr = float(cfg.fixed_threshold)
    if cfg.min_score is not None:
        thr = max(thr, float(cfg.min_score))
    seeds = s > thr
    if cfg.diffusion and np.any(seeds):
        lo, hi = float(s.min()), float(s.max())
        unary = (s - lo) / max(hi - lo, 1e-12)
        f = diffuse(graph, seeds, unary, cfg)
        selected = f >= cfg.diffused_threshold
    else:
        f = np.zeros_like(s)
        selected = seeds
    regions = connected_regions(graph, selected, s.astype(np.float32), cfg, floor_z)
    return GlobalScoringResult(s.astype(np.float32), thr, seeds, f.astype(np.float32), selected, regions)
