"""Pose from scored rays: Kabsch, PnP on attention correspondences, target rule, region scores."""

import numpy as np
import pytest
import torch

from services.localization import pose as P
from services.localization.config import ScorerConfig
from services.localization.errors import DegenerateRaysError
from services.localization.rays import RaySet, RaySource
from services.localization.scorer import build_scorer
from shared.geometry import intrinsics_from_hfov, look_at, rotation_angle_deg


def _rot(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    from shared.geometry import quat_xyzw_to_rotmat

    return quat_xyzw_to_rotmat(q)


def test_kabsch_recovers_a_rotation_from_noisy_vectors():
    rng = np.random.default_rng(0)
    R = _rot(rng)
    a = rng.normal(size=(50, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = a @ R.T + rng.normal(scale=0.01, size=a.shape)
    Re = P.kabsch(a, b, np.ones(50))
    assert rotation_angle_deg(Re, R) < 1.0
    with pytest.raises(DegenerateRaysError):
        P.kabsch(np.tile([[0, 0, 1.0]], (5, 1)), np.tile([[1.0, 0, 0]], (5, 1)), np.ones(5))


def _attention_case(rng, outlier_frac=0.0, n=120):
    """A camera, n patches seeing points on a wall 3 m away; ray j starts at patch j's point."""
    W, H = 320, 240
    K = intrinsics_from_hfov(W, H, 80.0)
    T = look_at([0.3, -0.2, 1.2], [3.0, 0.5, 1.0])
    px = np.column_stack([rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n)])
    z = rng.uniform(2.0, 4.0, n)
    pc = np.column_stack([(px[:, 0] - K[0, 2]) / K[0, 0] * z, (px[:, 1] - K[1, 2]) / K[1, 1] * z, z])
    Xw = pc @ T[:3, :3].T + T[:3, 3]
    rays = RaySet(Xw.astype(np.float32), np.tile([[1.0, 0, 0]], (n, 1)).astype(np.float32),
                  np.full((n, 3), 0.5, np.float32), np.arange(n))
    A = np.full((n, n), 0.1 / (n - 1))
    np.fill_diagonal(A, 0.9)
    bad = rng.random(n) < outlier_frac
    for j in np.flatnonzero(bad):
        A[j] = np.full(n, 0.1 / (n - 1))
        A[j, rng.integers(n)] = 0.9
    return P.ScoredRays(rays, A.sum(0), A), px, K, T


@pytest.mark.parametrize("ransac", P.RANSAC_KINDS)
def test_pnp_from_attention_recovers_the_goal_camera(ransac):
    rng = np.random.default_rng(1)
    sr, px, K, T = _attention_case(rng)
    Te, info = P.pnp_from_attention(sr, px, K, cell_px=16.0, top_m=1, ransac=ransac)
    assert np.linalg.norm(Te[:3, 3] - T[:3, 3]) < 1e-3
    assert rotation_angle_deg(Te[:3, :3], T[:3, :3]) < 0.05
    # a third of the patches attend to wrong rays: RANSAC keeps the rest
    sr, px, K, T = _attention_case(rng, outlier_frac=0.33)
    Te, info = P.pnp_from_attention(sr, px, K, cell_px=16.0, top_m=1, ransac=ransac)
    assert np.linalg.norm(Te[:3, 3] - T[:3, 3]) < 1e-2
    assert 0.55 < info["inlier_ratio"] < 0.8
    # nothing consistent: refused
    sr, px, K, T = _attention_case(rng, outlier_frac=1.0, n=40)
    with pytest.raises(DegenerateRaysError):
        P.pnp_from_attention(sr, px, K, cell_px=2.0, top_m=1, min_inliers=12, ransac=ransac)


def test_unknown_ransac_kind_is_a_typed_error():
    from services.localization.errors import InvalidInputError

    sr, px, K, _ = _attention_case(np.random.default_rng(1))
    with pytest.raises(InvalidInputError, match="usac"):
        P.pnp_from_attention(sr, px, K, cell_px=16.0, top_m=1, ransac="lmeds")


def test_mirrored_pose_reflects_the_camera_in_the_points_plane():
    rng = np.random.default_rng(2)
    X = np.column_stack([rng.uniform(1.0, 2.0, 50), rng.uniform(0.0, 1.0, 50), np.full(50, 0.5)])  # a bed top
    T = look_at([0.3, -0.2, 1.2], [1.5, 0.5, 0.5])
    M = P.mirrored_pose(T, X)
    assert np.allclose(M[:3, 3], [0.3, -0.2, -0.2], atol=1e-9)  # 0.7 m above the plane -> 0.7 m below
    assert np.allclose(M[:3, 2], T[:3, 2] * [1, 1, -1], atol=1e-9)  # looking up at it instead of down
    assert abs(M[2, 0]) < 1e-9 and abs(np.linalg.det(M[:3, :3]) - 1) < 1e-9  # level, a proper rotation


def test_pnp_height_band_prefers_cameras_inside_it_and_never_refuses_for_it():
    rng = np.random.default_rng(1)
    sr, px, K, T = _attention_case(rng)  # the true camera is 1.2 m high
    Te, info = P.pnp_from_attention(sr, px, K, cell_px=16.0, top_m=1, height_band=(0.3, 2.2))
    assert info["in_height_band"] and np.linalg.norm(Te[:3, 3] - T[:3, 3]) < 1e-3
    # a band that excludes every pose the correspondences allow: the best outside it still stands
    Te, info = P.pnp_from_attention(sr, px, K, cell_px=16.0, top_m=1, height_band=(2.5, 3.0))
    assert not info["in_height_band"] and np.linalg.norm(Te[:3, 3] - T[:3, 3]) < 1e-3
    assert P.in_height_band(T, (1.0, 1.3)) and not P.in_height_band(T, (1.3, 2.0))


def test_target_is_the_part_of_the_region_the_goal_camera_sees():
    rng = np.random.default_rng(2)
    A = rng.normal([3.0, 0.0, 0.5], 0.1, size=(200, 3))  # in front of the camera
    B = rng.normal([0.0, 3.0, 0.5], 0.1, size=(100, 3))  # off to the side, outside the view
    means = np.vstack([A, B])
    ids = np.arange(len(means))
    K = intrinsics_from_hfov(160, 120, 60.0)
    T = look_at([0.0, 0.0, 1.0], [3.0, 0.0, 0.5])
    tgt, how = P.target_from_region(means, None, ids, T, K, 160, 120)
    assert how == "region_in_view" and np.linalg.norm(tgt - A.mean(0)) < 1e-9
    # no camera: the whole region's (opacity-weighted) centroid
    w = np.ones(len(means))
    w[200:] = 3.0
    tgt, how = P.target_from_region(means, w, ids, None, None, 0, 0)
    assert how == "region" and np.allclose(tgt, np.average(means, axis=0, weights=w))
    # a camera that sees none of it: the whole region
    T_away = look_at([0.0, 0.0, 1.0], [-3.0, -3.0, 1.0])
    _, how = P.target_from_region(means, None, ids, T_away, K, 160, 120)
    assert how == "region"


def test_nearest_region_within_reach():
    means = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.2, 0.0, 0.0], [3.0, 0.0, 0.0]])
    ids = [np.array([0]), np.array([1, 2]), np.array([], np.int64), np.array([3])]
    assert P.nearest_region([1.15, 0.05, 0.0], means, ids, 0.15) == 1
    assert P.nearest_region([0.1, 0.0, 0.0], means, ids, 0.15) == 0
    assert P.nearest_region([2.0, 0.0, 0.0], means, ids, 0.15) is None


def test_region_scores_prefer_the_region_the_image_shows():
    rng = np.random.default_rng(3)
    n = 400
    means = np.vstack([rng.normal([2, 0, 0.5], 0.2, (n, 3)), rng.normal([0, 2, 0.5], 0.2, (n, 3))])
    N = len(means)
    src = RaySource(means, np.tile(np.eye(3), (N, 1, 1)), np.full((N, 3), 0.01), np.tile([0, 0, 1.0], (N, 1)),
                    np.zeros((N, 3)))
    cfg = ScorerConfig(feature_dim=8)
    f = np.zeros((N, 8), np.float32)
    f[:n, 0] = 1.0  # region A's token feature
    f[n:, 1] = 1.0  # region B's
    f += rng.normal(scale=0.05, size=f.shape).astype(np.float32)
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    torch.manual_seed(0)
    net = build_scorer(cfg, 8).eval()  # untrained: the token-similarity prior alone
    patches = np.tile(f[:1], (20, 1))[None]  # an image that shows region A only
    q = net.encode_image(torch.from_numpy(patches), torch.zeros(1, 20, 2), torch.full((1, 20, 3), 0.5))
    scores, shares = P.region_scores(net, q, src, [np.arange(n), np.arange(n, N)], 256, rng, f)
    assert shares[0] > 0.95 and abs(scores.sum() - 20.0) < 1e-3


def _key_case(seed=5, n=300, sh_rest=None, **cfg_kw):
    rng = np.random.default_rng(seed)
    means = rng.normal(size=(n, 3))
    src = RaySource(means, np.tile(np.eye(3), (n, 1, 1)), np.full((n, 3), 0.02), np.tile([0, 0, 1.0], (n, 1)),
                    rng.normal(size=(n, 3)), sh_rest, valid=rng.random(n) > 0.2)
    f = rng.normal(size=(n, 8)).astype(np.float32)
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    torch.manual_seed(seed)
    net = build_scorer(ScorerConfig(feature_dim=8, **cfg_kw), 8).eval()
    with torch.no_grad():  # a scorer whose learned term is not near zero, so the keys differ per Gaussian
        net.key.weight.normal_()
    return rng, src, f, net


def test_gaussian_keys_equal_the_encoded_rays_keys_and_are_filled_where_asked():
    from services.localization.rays import sample_rays

    rng, src, f, net = _key_case()
    gk = P.GaussianKeys(net, src, f)
    ids = np.flatnonzero(src.valid)[:50]
    rays = sample_rays(src, rng.choice(ids, 400), 3, rng)  # several rays per Gaussian, directions differ
    want = P.encode_keys(net, rays, f)
    got = gk.keys(rays.gaussian_ids)
    assert gk.filled == len(np.unique(rays.gaussian_ids))  # only the Gaussians asked for were encoded
    assert torch.allclose(got.k, want.k, atol=1e-5) and torch.equal(got.f, want.f)
    a = P.score_rays(net, net.encode_image(torch.from_numpy(f[None, :20]), torch.zeros(1, 20, 2),
                                           torch.full((1, 20, 3), 0.5)), rays, f, keys=got).scores
    b = P.score_rays(net, net.encode_image(torch.from_numpy(f[None, :20]), torch.zeros(1, 20, 2),
                                           torch.full((1, 20, 3), 0.5)), rays, f).scores
    assert np.allclose(a, b, atol=1e-5)  # the joint product (Keys.kf) scores what the two terms score
    assert got.kf is not None and torch.equal(got.kf, torch.cat([got.k, got.f], dim=1))
    half = len(rays) // 2
    both = P.concat_keys([gk.keys(rays.gaussian_ids[:half]), gk.keys(rays.gaussian_ids[half:])])
    assert both.kf is not None and torch.equal(both.kf, got.kf)
    gk.fill()
    assert gk.filled == int(src.valid.sum())
    assert gk.keys(np.zeros(0, np.int64)).k.shape == (0, net.cfg.dim)  # an empty ray set has empty keys


@pytest.mark.parametrize("case", [{"ray_origin": True}, {"ray_direction": True}, {"sh": True}])
def test_gaussian_keys_refuse_keys_that_depend_on_more_than_the_gaussian(case):
    from services.localization.errors import InvalidInputError

    sh = np.zeros((300, 3, 3)) if case.pop("sh", False) else None
    _, src, f, net = _key_case(sh_rest=sh, **case)
    assert not P.GaussianKeys.applies(net, src)
    with pytest.raises(InvalidInputError):
        P.GaussianKeys(net, src, f)
