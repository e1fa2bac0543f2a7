"""Ray geometry: normals, ray sampling, triangulation, the 6DGS target."""

import numpy as np
import pytest

from services.localization.errors import DegenerateRaysError, InvalidInputError
from services.localization.rays import (
    CameraView, RaySource, estimate_normals, orient_normals, ray_point_distance, sample_rays,
    sixdgs_target, triangulate, triangulate_robust,
)
from shared.geometry import intrinsics_from_hfov, look_at


def _noisy_rays(rng, point, n, noise_deg, spread=2.0):
    origins = point + rng.uniform(-spread, spread, size=(n, 3))
    d = point - origins
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d += rng.normal(scale=np.radians(noise_deg), size=d.shape)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # rays point from the surface toward the camera: origin + s d reaches the point for s > 0
    return origins, d


def test_triangulation_recovers_known_point_from_noisy_rays():
    rng = np.random.default_rng(0)
    p = np.array([1.5, -0.7, 1.3])
    o, d = _noisy_rays(rng, p, 200, noise_deg=1.0)
    est = triangulate(o, d)
    # 1 deg of noise at ~2 m is ~3.5 cm per ray; 200 rays average it well below that
    assert np.linalg.norm(est - p) < 0.02
    exact = triangulate(*_noisy_rays(rng, p, 5, noise_deg=0.0))
    assert np.allclose(exact, p, atol=1e-9)


def test_robust_triangulation_ignores_outlier_rays():
    rng = np.random.default_rng(1)
    p = np.array([0.0, 0.0, 1.4])
    o, d = _noisy_rays(rng, p, 80, noise_deg=0.5)
    q = np.array([3.0, 2.0, 0.5])  # a second, wrong "camera" that 25 % of the rays point at
    o2, d2 = _noisy_rays(rng, q, 25, noise_deg=0.5)
    O, D = np.concatenate([o, o2]), np.concatenate([d, d2])
    plain = triangulate(O, D)
    robust = triangulate_robust(O, D, iters=5)
    assert np.linalg.norm(robust - p) < 0.5 * np.linalg.norm(plain - p)
    assert np.linalg.norm(robust - p) < 0.1


def test_triangulation_refuses_degenerate_sets():
    o = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    d = np.tile([[0.0, 0.0, 1.0]], (3, 1))
    with pytest.raises(DegenerateRaysError):
        triangulate(o, d)  # all parallel
    with pytest.raises(DegenerateRaysError):
        triangulate(o[:1], d[:1])  # one ray
    with pytest.raises(DegenerateRaysError):
        triangulate(o, np.array([[0, 0, 1.0], [1, 0, 0], [0, 1, 0]]), weights=np.array([1.0, 0.0, 0.0]))
    with pytest.raises(DegenerateRaysError):
        # the same line three times (collinear origins along the shared direction)
        triangulate(np.array([[0, 0, 0.0], [0, 0, 1.0], [0, 0, 2.0]]), d)
    with pytest.raises(InvalidInputError):
        triangulate(np.zeros((3, 2)), np.zeros((3, 2)))
    # nearly parallel but not quite: two rays 90 deg apart determine the point
    assert np.allclose(triangulate(np.array([[0, 0, 0.0], [1, 0, 1.0]]), np.array([[0, 0, 1.0], [-1, 0, 0]])),
                       [0, 0, 1.0])


def test_sixdgs_target_on_hand_built_case():
    K = intrinsics_from_hfov(100, 80, 90.0)
    T = look_at([0.0, 0.0, 1.0], [3.0, 0.0, 1.0])  # camera at (0,0,1) looking along +x
    origins = np.array([
        [3.0, 0.0, 1.0],   # in view, ray straight at the camera: d = 0 -> 1
        [3.0, 0.0, 1.0],   # in view, ray offset: passes 0.5 m from the camera
        [-2.0, 0.0, 1.0],  # behind the camera, pointing at it -> 0 (not seen)
        [3.0, 9.0, 1.0],   # far to the left, outside the 90 deg field of view -> 0
        [3.0, 0.0, 1.0],   # in view but pointing away: distance to its origin, 3 m
    ])
    toward = np.array([-1.0, 0.0, 0.0])
    off = np.array([-3.0, 0.5, 0.0]) / np.linalg.norm([-3.0, 0.5, 0.0])
    dirs = np.array([toward, off, [1.0, 0, 0], [-3.0, -9.0, 0.0] / np.linalg.norm([3, 9, 0]), [1.0, 0, 0]])
    t = sixdgs_target(origins, dirs, T, K, 100, 80, scale=0.5)
    d_off = ray_point_distance(T[:3, 3], origins[1:2], off[None])[0]
    assert d_off == pytest.approx(3.0 * 0.5 / np.hypot(3.0, 0.5), rel=1e-9)
    expected = np.array([1.0, 1.0 - np.tanh(d_off / 0.5), 0.0, 0.0, 1.0 - np.tanh(3.0 / 0.5)])
    assert np.allclose(t, expected, atol=1e-12)
    # the reference rule (origin in front of the camera) keeps the out-of-view ray
    t_ref = sixdgs_target(origins, dirs, T, K, 100, 80, scale=0.5, fov_limited=False)
    assert t_ref[3] > 0.5 and t_ref[2] == 0.0
    # rescaled to sum to the number of patches
    t_n = sixdgs_target(origins, dirs, T, K, 100, 80, scale=0.5, n_patches=64)
    assert t_n.sum() == pytest.approx(64.0) and np.allclose(t_n / t_n[0], expected)
    # a depth image that shows a wall at 2 m hides the origins at 3 m
    wall = np.full((80, 100), 2.0, np.float32)
    assert np.all(sixdgs_target(origins, dirs, T, K, 100, 80, depth=wall) == 0.0)
    with pytest.raises(InvalidInputError):
        sixdgs_target(origins, dirs, T, K, 100, 80, scale=0.0)


def _plane(n=400, seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1, 1, size=(n, 2))
    return np.column_stack([xy, np.zeros(n)])


def test_normals_are_oriented_toward_the_cameras():
    pts = _plane()
    nrm = estimate_normals(pts, k=20)
    assert np.all(np.abs(nrm[:, 2]) > 0.99)
    K = intrinsics_from_hfov(64, 48, 90.0)
    cam_below = CameraView(look_at([0.1, 0.0, -2.0], [0.0, 0.0, 0.0], up=(0, 1, 0)), K, 64, 48)
    down = orient_normals(nrm, pts, [cam_below])
    assert np.all(down[:, 2] < 0)
    cam_above = CameraView(look_at([0.1, 0.0, 2.0], [0.0, 0.0, 0.0], up=(0, 1, 0)), K, 64, 48)
    up = orient_normals(nrm, pts, [cam_above])
    assert np.all(up[:, 2] > 0)


def test_rays_leave_the_normal_facing_side_of_the_ellipsoid():
    rng = np.random.default_rng(3)
    n = 50
    means = rng.uniform(-1, 1, size=(n, 3))
    normals = np.tile([0.0, 0.0, 1.0], (n, 1))
    scales = np.tile([0.05, 0.02, 0.01], (n, 1))
    Rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    src = RaySource(means, np.tile(Rz, (n, 1, 1)), scales, normals, np.zeros((n, 3)))
    rays = sample_rays(src, np.arange(n), 25, rng)
    assert len(rays) == n * 25
    assert np.all(rays.directions[:, 2] >= 0)
    assert np.allclose(np.linalg.norm(rays.directions, axis=1), 1.0, atol=1e-5)
    # the origin lies on the 1-sigma ellipsoid: |S^-1 R^T (o - mu)| = 1
    local = (rays.origins - means[rays.gaussian_ids]) @ Rz
    assert np.allclose(np.linalg.norm(local / scales[rays.gaussian_ids], axis=1), 1.0, atol=1e-4)
    # SH DC of zero is mid grey
    assert np.allclose(rays.colours, 0.5)
