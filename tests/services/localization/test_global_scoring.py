"""Global semantic scoring: scores, Otsu, diffusion, connected components."""

import numpy as np
import pytest

from services.localization.config import GlobalScoringConfig
from services.localization.errors import InvalidInputError
from services.localization.global_scoring import (
    appearance_vectors, build_knn_graph, cosine_scores, global_scoring, on_floor, otsu_threshold, relevancy_scores,
)


def _box(lo, hi, step=0.05):
    axes = [np.arange(a, b + 1e-9, step) for a, b in zip(lo, hi)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return g


def _scene(seed=0):
    """A floor, object A (x in [-2.3,-1.3], its middle slab scored low: the lifting missed it) and two
    same-class objects B, C 1 m apart. Returns centres, colours, scores, labels."""
    rng = np.random.default_rng(seed)
    floor = _box((-3.0, -1.5, 0.0), (3.0, 1.5, 0.0))
    A = _box((-2.3, -0.3, 0.05), (-1.3, 0.3, 0.6))
    B = _box((0.0, -0.3, 0.05), (0.6, 0.3, 0.6))
    C = _box((1.6, -0.3, 0.05), (2.2, 0.3, 0.6))
    P = np.concatenate([floor, A, B, C])
    lab = np.concatenate([np.zeros(len(floor)), np.ones(len(A)), 2 * np.ones(len(B)), 3 * np.ones(len(C))]).astype(int)
    col = np.where(lab[:, None] == 0, [0.5, 0.5, 0.5], 0.0)
    col[lab == 1] = [0.8, 0.2, 0.2]
    col[lab == 2] = [0.2, 0.2, 0.8]
    col[lab == 3] = [0.2, 0.7, 0.3]
    col = col + rng.normal(scale=0.02, size=col.shape)
    score = np.where(lab == 0, 0.1, 0.8) + rng.normal(scale=0.03, size=len(P))
    gap = (lab == 1) & (np.abs(P[:, 0] + 1.8) < 0.13)
    score[gap] = 0.25 + rng.normal(scale=0.03, size=gap.sum())
    return P, col.astype(np.float32), score.astype(np.float32), lab, gap


def test_cosine_and_relevancy_scores():
    F = np.array([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0], [0.0, 0.0]])
    s = cosine_scores(F, np.array([2.0, 0.0]))
    assert np.allclose(s, [1.0, 0.0, np.sqrt(0.5), 0.0], atol=1e-6)
    r = relevancy_scores(F, np.array([1.0, 0.0]), np.array([[0.0, 1.0]]), temperature=10.0)
    assert r[0] > 0.99 and r[1] < 0.01 and abs(r[2] - 0.5) < 1e-6
    with pytest.raises(InvalidInputError):
        cosine_scores(F, np.zeros(2))
    with pytest.raises(InvalidInputError):
        cosine_scores(F, np.ones(3))


def test_otsu_splits_a_bimodal_sample():
    rng = np.random.default_rng(0)
    v = np.concatenate([rng.normal(0.1, 0.03, 900), rng.normal(0.8, 0.03, 100)])
    t = otsu_threshold(v)
    assert 0.25 < t < 0.65


def test_diffusion_joins_a_split_object_and_keeps_two_separate_ones_apart():
    P, col, score, lab, gap = _scene()
    cfg = GlobalScoringConfig(threshold="fixed", fixed_threshold=0.5)
    graph = build_knn_graph(P, appearance_vectors(None, col), cfg)

    plain = global_scoring(score, graph, cfg.model_copy(update={"diffusion": False}))
    owners = [set(np.unique(lab[r.gaussian_ids])) for r in plain.regions]
    # without diffusion the threshold splits A into two regions
    assert sum(o == {1} for o in owners) == 2

    res = global_scoring(score, graph, cfg)
    owners = [np.unique(lab[r.gaussian_ids]) for r in res.regions]
    assert sorted(tuple(o) for o in owners) == [(1,), (2,), (3,)], owners
    a = next(r for r in res.regions if lab[r.gaussian_ids[0]] == 1)
    # the low-scored slab was filled in, and almost nothing of the floor joined
    assert np.mean(np.isin(np.flatnonzero(gap), a.gaussian_ids)) > 0.9
    assert np.all(lab[np.concatenate([r.gaussian_ids for r in res.regions])] != 0)
    # region summaries
    b = next(r for r in res.regions if lab[r.gaussian_ids[0]] == 2)
    assert np.allclose(b.centroid, [0.3, 0.0, 0.325], atol=0.03)
    assert np.allclose(b.extent, [0.6, 0.6, 0.55], atol=1e-6)
    assert b.mean_score > 0.7


def test_otsu_global_scoring_finds_all_instances():
    P, col, score, lab, _ = _scene(1)
    cfg = GlobalScoringConfig(threshold="otsu")
    graph = build_knn_graph(P, appearance_vectors(None, col), cfg)
    res = global_scoring(score, graph, cfg)
    assert {int(lab[r.gaussian_ids[0]]) for r in res.regions} == {1, 2, 3}
    assert len(res.regions) == 3


def test_default_threshold_seeds_only_the_top_of_a_weak_field():
    """A weak field (objects barely above a broad background): Otsu alone seeds half the map, the
    default (the larger of Otsu's and the 97 % quantile) only the best-scored few per cent."""
    rng = np.random.default_rng(4)
    s = np.concatenate([rng.normal(0.10, 0.04, 9700), rng.normal(0.22, 0.02, 300)])
    P = rng.uniform(0, 10, size=(len(s), 3))
    cfg = GlobalScoringConfig(diffusion=False)
    graph = build_knn_graph(P, None, cfg)
    assert global_scoring(s, graph, cfg.model_copy(update={"threshold": "otsu"})).seeds.mean() > 0.2
    res = global_scoring(s, graph, cfg)
    assert res.seeds.mean() <= 0.031
    assert res.seeds[-300:].mean() > 0.8


def test_regions_lying_on_the_floor_are_dropped():
    """A rug-like patch of floor that picked up the category's score is no candidate once the floor
    height is known; the objects standing on the floor stay; without a floor estimate it stays too."""
    P, col, score, lab, _ = _scene(1)
    rug = (lab == 0) & (np.abs(P[:, 0] + 0.5) < 0.25) & (np.abs(P[:, 1]) < 0.25)
    score = score.copy()
    score[rug] = 0.8
    cfg = GlobalScoringConfig(threshold="fixed", fixed_threshold=0.5, diffusion=False, min_top_above_floor_m=0.1)
    graph = build_knn_graph(P, appearance_vectors(None, col), cfg)
    owners = lambda res: {int(lab[r.gaussian_ids[0]]) for r in res.regions}  # noqa: E731
    assert owners(global_scoring(score, graph, cfg)) == {0, 1, 2, 3}  # no floor given
    assert owners(global_scoring(score, graph, cfg, floor_z=0.0)) == {1, 2, 3}
    assert owners(global_scoring(score, graph, cfg.model_copy(update={"min_top_above_floor_m": None}), floor_z=0.0)) \
        == {0, 1, 2, 3}
    # the rule itself: the 90th height percentile against floor + min_top
    flat = np.c_[np.zeros((50, 2)), np.full(50, 0.02)]
    assert on_floor(flat, 0.0, 0.1) and not on_floor(flat, None, 0.1) and not on_floor(flat, -0.2, 0.1)
    stray = flat.copy()
    stray[0, 2] = 0.8  # one stray Gaussian high above does not lift a floor patch
    assert on_floor(stray, 0.0, 0.1)
