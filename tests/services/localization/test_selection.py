"""Region selection rules and the inference shortcuts of the scorer stages.

* regions: the link factor of the config joins the fragments of one object, not two objects, and
  takes effect on a graph built with another factor;
* selection: share x relative mean semantic score (``pose.semantic_weighted``, the open-category
  ``localizer.relative_semantic``);
* inference shortcuts that must not change results: the fused key projection of the ray encoder,
  the partial sort of ``pose.patch_points``, the analytic Jacobian of the level-camera solver.
"""

import numpy as np
import pytest
import torch

from services.localization import pose as P
from services.localization.config import GlobalScoringConfig, ScorerConfig
from services.localization.errors import InvalidInputError
from services.localization.global_scoring import build_knn_graph, global_scoring, region_from_ids
from services.localization.candidates import Candidate, relative_semantic
from services.localization.rays import RaySet
from services.localization.scorer import build_scorer
from services.localization.upright import level_pose, project_with_jacobian


def _slab(x0, x1, step, rng):
    xs = np.arange(x0, x1 + 1e-9, step)
    ys = np.arange(0.0, 0.3 + 1e-9, step)
    g = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    return np.column_stack([g, np.full(len(g), 0.5)]) + rng.normal(scale=1e-4, size=(len(g), 3))


def test_link_factor_joins_an_objects_fragments_but_not_two_objects():
    """One object: two parts sampled at 1 cm joined by a strip of sparse (5 cm) Gaussians, as a lifted
    map samples a surface unevenly; a second object 30 cm away."""
    rng = np.random.default_rng(0)
    a1, strip, a2 = _slab(0.0, 0.4, 0.01, rng), _slab(0.45, 0.65, 0.05, rng), _slab(0.7, 1.0, 0.01, rng)
    A = np.concatenate([a1, strip, a2])
    B = _slab(1.3, 1.6, 0.01, rng)
    X = np.concatenate([A, B])
    lab = np.r_[np.zeros(len(A)), np.ones(len(B))]
    s = np.full(len(X), 0.9)
    cfg = GlobalScoringConfig(threshold="fixed", fixed_threshold=0.5, diffusion=False, knn=16, link_factor=8.0)
    graph = build_knn_graph(X, None, cfg)  # built at factor 8 (8 cm here)
    # the strip's 5 cm edges are kNN edges: at 8 x the 1 cm median spacing A is one region, B another
    assert graph.median_edge == pytest.approx(0.01, rel=0.05)
    regs = global_scoring(s, graph, cfg).regions
    owners = sorted(tuple(np.unique(lab[r.gaussian_ids])) for r in regs)
    assert owners == [(0.0,), (1.0,)] and max(r.size for r in regs) == len(A)
    # the factor is read from the config, not from the graph: at 3 the strip falls apart, and A with it
    regs3 = global_scoring(s, graph, cfg.model_copy(update={"link_factor": 3.0})).regions
    assert len(regs3) == 3 and all(len(np.unique(lab[r.gaussian_ids])) == 1 for r in regs3)
    assert sorted(r.size for r in regs3 if lab[r.gaussian_ids[0]] == 0) == sorted([len(a1), len(a2)])


def test_semantic_weighted_selection():
    shares = np.array([0.30, 0.27, 0.43])
    means = np.array([0.21, 0.26, 0.20])
    assert np.argmax(P.semantic_weighted(shares, means, 0.0)) == 2  # the share alone (the paper)
    c = P.semantic_weighted(shares, means, 1.0)
    assert np.argmax(c) == 2
    c = P.semantic_weighted(shares, means, 3.0)
    assert np.argmax(c) == 1  # the better-scored region wins a close share contest
    assert np.allclose(c, shares * (means / 0.26) ** 3)
    # scale free: the same decision for any positive multiple of the scores
    assert np.allclose(P.semantic_weighted(shares, 10 * means, 3.0), c)
    # non-positive means do not flip the sign
    assert np.all(P.semantic_weighted(shares, np.array([-0.1, 0.0, 0.2]), 1.0) >= 0)
    with pytest.raises(InvalidInputError):
        P.semantic_weighted(shares, means[:2], 1.0)
    with pytest.raises(InvalidInputError):
        P.semantic_weighted(shares, means, -1.0)


def test_relative_semantic_compares_means_within_a_category():
    X = np.random.default_rng(0).normal(size=(30, 3))

    def reg(i, m):
        r = region_from_ids(i, np.arange(i, i + 5), X, None)
        r.mean_score = m
        return r

    cands = [Candidate(reg(0, 0.2), "semantic", "tv", 0.5), Candidate(reg(1, 0.1), "semantic", "tv", 0.5),
             Candidate(reg(2, 0.8), "semantic", "bed", 0.2), Candidate(reg(3, 0.0), "peak", None, 0.2)]
    f = relative_semantic(cands, 1.0)
    # each category's best is 1 (a bed's cosine scale does not beat a tv's), peaks are neutral
    assert np.allclose(f, [1.0, 0.5, 1.0, 1.0])
    assert np.allclose(relative_semantic(cands, 2.0), [1.0, 0.25, 1.0, 1.0])


def test_relative_semantic_size_factor_compares_sizes_within_a_category():
    X = np.random.default_rng(0).normal(size=(400, 3))

    def reg(i, n, m=0.5):
        r = region_from_ids(i, np.arange(n), X, None)
        r.mean_score = m
        return r

    # a 25-Gaussian tv region beside a 400-Gaussian one; the bed's size does not enter the tv's factor
    cands = [Candidate(reg(0, 400), "semantic", "tv", 0.5), Candidate(reg(1, 25), "semantic", "tv", 0.5),
             Candidate(reg(2, 100), "semantic", "bed", 0.2), Candidate(reg(3, 50), "peak", None, 0.2)]
    assert np.allclose(relative_semantic(cands, 1.0, 0.0), [1.0, 1.0, 1.0, 1.0])
    assert np.allclose(relative_semantic(cands, 1.0, 0.5), [1.0, 0.25, 1.0, 1.0])


def test_fused_key_projection_matches_the_training_path():
    torch.manual_seed(0)
    net = build_scorer(ScorerConfig(), 112)
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(std=0.2)
    o, d, c, f = torch.randn(64, 3), torch.randn(64, 3), torch.rand(64, 3), torch.randn(64, 64)
    k_train = net.encode_rays(o, d, c, f).k.detach()
    with torch.no_grad():
        k_infer = net.encode_rays(o, d, c, f).k
    assert torch.allclose(k_train, k_infer, rtol=1e-4, atol=1e-4 * float(k_train.abs().max()))


def test_patch_points_are_the_weighted_top_m_origins():
    rng = np.random.default_rng(1)
    A = rng.random((7, 50)).astype(np.float32)
    O = rng.normal(size=(50, 3)).astype(np.float32)
    rays = RaySet(O, O.copy(), np.zeros_like(O), np.arange(50))
    sr = P.ScoredRays(rays, A.sum(0), A)
    # the partial sort is kept on sr: later calls with fewer or more top rays read or widen it
    for m in (4, 2, 12, 4):
        X, conf = P.patch_points(sr, top_m=m)
        for p in range(7):
            top = np.argsort(-A[p])[:m]
            assert np.allclose(X[p], (A[p, top, None] * O[top]).sum(0) / A[p, top].sum(), atol=1e-5)
            assert conf[p] == pytest.approx(A[p, top].sum(), rel=1e-6)
    with pytest.raises(P.InvalidInputError):
        P.patch_points(P.ScoredRays(rays, A.sum(0), None))


def test_level_camera_jacobian_matches_finite_differences():
    K = np.array([[120.0, 0, 80.0], [0, 130.0, 60.0], [0, 0, 1]])
    rng = np.random.default_rng(2)
    p = np.array([1.0, -0.5, 1.2, 0.7, -0.35])
    X = (level_pose(p)[:3, :3] @ np.stack([rng.uniform(-1, 1, 20), rng.uniform(-1, 1, 20), rng.uniform(1.5, 4, 20)])).T + p[:3]
    uv, z, J = project_with_jacobian(p, X, K)
    from services.localization.rays import project_to_camera

    uv0, z0, _ = project_to_camera(X, level_pose(p), K, 1 << 30, 1 << 30)
    assert np.allclose(uv, uv0) and np.allclose(z, z0)
    for i in range(5):
        e = np.zeros(5)
        e[i] = 1e-6
        num = (project_with_jacobian(p + e, X, K)[0] - project_with_jacobian(p - e, X, K)[0]) / 2e-6
        assert np.allclose(J[:, :, i], num, atol=1e-4 * np.abs(J).max())


def test_cached_selection_pass_gives_the_fresh_result(room_map, oracle, backbone, goal_views):
    """The selection pass's rays and keys are kept per map and category: a second goal gets the same
    estimate as a localizer that samples and encodes them afresh."""
    from services.localization.methods import make_localizer
    from services.localization.mapstate import MapContext

    HFOV = 75.0
    fresh_settings = room_map.settings.model_copy(deep=True)
    fresh_settings.rays.cache_sparse_keys = False
    cached_ctx = MapContext(room_map.path, room_map.settings)
    fresh_ctx = MapContext(room_map.path, fresh_settings)
    cached = make_localizer("gauscoremap", cached_ctx, oracle, backbone)
    fresh = make_localizer("gauscoremap", fresh_ctx, oracle, backbone)
    (rgb1, _), (rgb2, _) = goal_views[1][0], goal_views[2][0]
    cached.localize(rgb1, "chair", hfov_deg=HFOV)  # fills the cache
    assert any(k.startswith("x:sparse:chair:") for k in cached_ctx.cached_names())
    a = cached.localize(rgb2, "chair", hfov_deg=HFOV)
    b = fresh.localize(rgb2, "chair", hfov_deg=HFOV)
    assert not any(k.startswith("x:sparse:") for k in fresh_ctx.cached_names())
    assert [c.geometric_score for c in a.candidates] == pytest.approx([c.geometric_score for c in b.candidates], rel=1e-6)
    assert a.region_id == b.region_id
    assert np.allclose(a.world_from_camera, b.world_from_camera, atol=1e-6)
    assert np.allclose(a.geometric_scores, b.geometric_scores, rtol=1e-5, atol=1e-8)


def test_cached_peak_pass_gives_the_fresh_result(room_map, oracle, backbone, goal_views):
    """No category given (open selection with attention-peak regions): the whole-map peak rays, the
    semantic candidates' selection rays and their keys are kept per map; the second goal's estimate
    equals an uncached localizer's."""
    from shared.encoders.base import Classification
    from shared.encoders.oracle import OracleEncoder

    from services.localization.methods import make_localizer
    from services.localization.mapstate import MapContext

    class Guess(OracleEncoder):  # the oracle's field and queries with a classifier's guess (no category given)
        def classify(self, rgb, *, semantic=None, vocabulary=None):
            return Classification(category="chair", scores={"chair": 0.6, "table": 0.4}, source="model")

    enc = Guess(oracle.class_names)
    HFOV = 75.0
    s_cached = room_map.settings.model_copy(deep=True)
    s_cached.open_category.categories = ("chair", "table")
    s_fresh = s_cached.model_copy(deep=True)
    s_fresh.rays.cache_sparse_keys = False
    cached_ctx, fresh_ctx = MapContext(room_map.path, s_cached), MapContext(room_map.path, s_fresh)
    cached = make_localizer("gauscoremap", cached_ctx, enc, backbone, s_cached)
    fresh = make_localizer("gauscoremap", fresh_ctx, enc, backbone, s_fresh)
    (rgb1, _), (rgb2, _) = goal_views[1][0], goal_views[2][0]
    cached.localize(rgb1, None, hfov_deg=HFOV)
    assert any(k.startswith("x:peaks:") for k in cached_ctx.cached_names())
    # the semantic candidates' selection rays too (one entry per category set and ray budget)
    assert sum(k.startswith("x:opensparse:") for k in cached_ctx.cached_names()) == 1
    a, b = cached.localize(rgb2, None, hfov_deg=HFOV), fresh.localize(rgb2, None, hfov_deg=HFOV)
    assert not any(k.startswith(("x:peaks:", "x:opensparse:")) for k in fresh_ctx.cached_names())
    assert a.compute["regions_peak"] == b.compute["regions_peak"] >= 1
    assert [c.geometric_score for c in a.candidates] == pytest.approx([c.geometric_score for c in b.candidates], rel=1e-6)
    assert a.region_id == b.region_id and a.category == b.category
    assert np.allclose(a.world_from_camera, b.world_from_camera, atol=1e-6)


def test_a_callers_category_can_take_the_open_selection(room_map, oracle, backbone, goal_views):
    """``OpenCategoryConfig.with_category``: the caller's category's regions (all, prior 1) and the
    attention-peak regions are the candidates; no other category's region is one, and the estimate keeps
    the caller's category."""
    from services.localization.methods import make_localizer
    from services.localization.mapstate import MapContext

    s = room_map.settings.model_copy(deep=True)
    s.open_category.with_category = True
    s.open_category.categories = ("chair", "table")
    ctx = MapContext(room_map.path, s)
    rgb, _ = goal_views[1][0]
    est = make_localizer("gauscoremap", ctx, oracle, backbone, s).localize(rgb, "chair", hfov_deg=75.0)
    n_chair = len(make_localizer("gauscoremap", MapContext(room_map.path, room_map.settings), oracle, backbone,
                                 room_map.settings).localize(rgb, "chair", hfov_deg=75.0).candidates)
    assert est.compute["regions_semantic"] == n_chair >= 1 and est.compute["regions_peak"] >= 1
    assert {c.category for c in est.candidates if c.kind == "semantic"} == {"chair"}
    assert est.category == "chair" and est.details["category_source"] in ("regions", "caller")
    assert est.details["open_categories"] == ["chair"]


def test_the_support_check_poses_the_next_candidates_only_when_the_winner_is_weakly_supported(room_map, oracle, backbone,
                                                                                             goal_views):
    """``OpenCategoryConfig.support_min_inliers``: a winner with enough PnP inliers stays after one quick
    pose; with an unreachable count the best ``support_candidates`` are posed and the winner stays; with
    a count that some rival reaches, selection score x inliers decides among the winner and those
    rivals."""
    from services.localization.methods import make_localizer
    from services.localization.mapstate import MapContext

    rgb, _ = goal_views[1][0]

    def run(**upd):
        s = room_map.settings.model_copy(deep=True)
        s.open_category.categories = ("chair", "table")
        s.open_category.with_category = True
        for k, v in upd.items():
            setattr(s.open_category, k, v)
        return make_localizer("gauscoremap", MapContext(room_map.path, s), oracle, backbone, s).localize(
            rgb, "chair", hfov_deg=75.0)

    plain = run()
    easy = run(support_min_inliers=1)
    assert len(easy.details["support"]) == 1 and easy.region_id == plain.region_id
    hard = run(support_min_inliers=10 ** 6, support_candidates=3)
    posed = hard.details["support"]
    assert len(posed) == min(3, len(plain.candidates)) and posed[0]["region_id"] == plain.region_id
    assert hard.region_id == plain.region_id  # no rival reaches the count: the sparse pass's winner stays
    some = run(support_min_inliers=max(r["inliers"] for r in posed), support_candidates=3)
    score = {c.region_id: c.geometric_score for c in plain.candidates}
    top = max(r["inliers"] for r in posed)
    rivals = [r for r in posed if r is posed[0] or r["inliers"] >= top]
    if posed[0]["inliers"] < top:  # the winner falls short of the best pose: the supported ones vote
        assert some.region_id == max(rivals, key=lambda r: score[r["region_id"]] * r["inliers"])["region_id"]
