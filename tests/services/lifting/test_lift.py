"""The LUDVIG aggregation on hand-built contributions, against a brute-force per-pixel reference."""

import numpy as np
import pytest

from services.lifting.errors import LiftInputError
from shared.field import Projection
from services.lifting.lift import LiftAccumulator, PixelContributions
from shared.encoders.base import DenseFeatures, EncoderIdentity

C = 6
ENC = EncoderIdentity("test", "1", C, {})


def _dense(rng, image_hw=(48, 64), grid=(6, 8)):
    h, w = grid
    H, W = image_hw
    xs = (np.arange(w) + 0.5) * W / w - 0.5
    ys = (np.arange(h) + 0.5) * H / h - 0.5
    return DenseFeatures(rng.normal(size=(h, w, C)).astype(np.float32), xs, ys, image_hw)


def _contrib(rng, n_g, width=16, height=12, m=400):
    return PixelContributions(
        rng.integers(0, width * height, m).astype(np.int64),
        rng.integers(0, n_g, m).astype(np.int32),
        rng.uniform(0.0, 1.0, m).astype(np.float32),
        width,
        height,
    )


def _reference(views, n_g):
    """sum w F(pixel) / sum w, with F read at each contribution's pixel by DenseFeatures.sample."""
    num = np.zeros((n_g, C))
    den = np.zeros(n_g)
    for c, d in views:
        H, W = d.image_hw
        u = (c.pixel_index % c.width + 0.5) * (W / c.width) - 0.5
        v = (c.pixel_index // c.width + 0.5) * (H / c.height) - 0.5
        F = d.sample(u, v).astype(np.float64)
        np.add.at(num, c.gaussian_id, c.weight[:, None] * F)
        np.add.at(den, c.gaussian_id, c.weight)
    return np.where(den[:, None] > 0, num / np.maximum(den[:, None], 1e-300), 0.0), den


def test_matches_brute_force_identity_projection():
    rng = np.random.default_rng(0)
    n_g = 30
    views = [(_contrib(rng, n_g), _dense(rng)) for _ in range(3)]
    acc = LiftAccumulator(n_g, Projection.identity(C), ENC)
    for k, (c, d) in enumerate(views):
        acc.add_view(c, d, keyframe_id=k)
    ref, den = _reference(views, n_g)
    assert np.allclose(acc.mean_coords(), ref, atol=1e-5)
    assert np.allclose(acc.weight, den, atol=1e-5)
    f = acc.to_field(min_weight=0.5)
    assert np.array_equal(f.valid, (den >= 0.5) & (np.linalg.norm(ref, axis=1) > 0))
    assert np.allclose(f.norms, np.linalg.norm(ref, axis=1), atol=1e-2)
    assert list(f.keyframes) == [0, 1, 2]


def test_projection_before_the_product_is_exact():
    rng = np.random.default_rng(1)
    n_g = 20
    views = [(_contrib(rng, n_g), _dense(rng)) for _ in range(2)]
    proj = Projection.fit_pca(np.concatenate([d.flat() for _, d in views]), 3)
    acc = LiftAccumulator(n_g, proj, ENC)
    for c, d in views:
        acc.add_view(c, d)
    ref, den = _reference(views, n_g)
    seen = den > 0
    assert np.allclose(acc.mean_coords()[seen], proj.apply(ref[seen]), atol=1e-4)


def test_render_smaller_than_image_and_out_of_grid_pixels():
    rng = np.random.default_rng(2)
    d = _dense(rng, image_hw=(480, 640), grid=(30, 40))
    c = _contrib(rng, 10, width=160, height=120, m=2000)
    acc = LiftAccumulator(10, Projection.identity(C), ENC)
    acc.add_view(c, d)
    ref, _ = _reference([(c, d)], 10)
    assert np.allclose(acc.mean_coords(), ref, atol=1e-5)


def test_incremental_equals_batch_and_state_roundtrip():
    rng = np.random.default_rng(3)
    n_g = 25
    views = [(_contrib(rng, n_g), _dense(rng)) for _ in range(4)]
    batch = LiftAccumulator(n_g, Projection.identity(C), ENC)
    for c, d in views:
        batch.add_view(c, d)
    inc = LiftAccumulator(n_g, Projection.identity(C), ENC)
    for c, d in views[:2]:
        inc.add_view(c, d)
    inc = LiftAccumulator.from_state(inc.state_arrays())
    for c, d in views[2:][::-1]:
        inc.add_view(c, d)
    assert np.allclose(inc.mean_coords(), batch.mean_coords(), atol=1e-5)
    assert np.allclose(inc.weight, batch.weight)


def test_remap_by_stable_ids():
    rng = np.random.default_rng(4)
    ids = np.array([10, 11, 12, 13], np.int64)
    acc = LiftAccumulator(4, Projection.identity(C), ENC, ids=ids)
    acc.sums[:] = rng.normal(size=(4, C))
    acc.weight[:] = [1.0, 2.0, 3.0, 4.0]
    new_ids = np.array([13, 99, 10, 12], np.int64)  # 11 pruned, 99 new, order changed
    out, kept = acc.remap(new_ids)
    assert kept == 3
    assert np.allclose(out.weight, [4.0, 0.0, 1.0, 3.0])
    assert np.allclose(out.sums[0], acc.sums[3]) and np.allclose(out.sums[2], acc.sums[0])
    assert np.all(out.sums[1] == 0)
    with pytest.raises(LiftInputError, match="stable"):
        LiftAccumulator(2, Projection.identity(C), ENC).remap(np.array([1, 2]))


def test_bad_contributions_are_rejected():
    rng = np.random.default_rng(5)
    d = _dense(rng)
    acc = LiftAccumulator(5, Projection.identity(C), ENC)
    with pytest.raises(LiftInputError, match="pixel_index"):
        acc.add_view(PixelContributions(np.array([16 * 12]), np.array([0]), np.array([1.0], np.float32), 16, 12), d)
    with pytest.raises(LiftInputError, match="gaussian_id"):
        acc.add_view(PixelContributions(np.array([0]), np.array([5]), np.array([1.0], np.float32), 16, 12), d)
    with pytest.raises(LiftInputError, match="weights"):
        acc.add_view(PixelContributions(np.array([0]), np.array([1]), np.array([-1.0], np.float32), 16, 12), d)
    with pytest.raises(LiftInputError):
        PixelContributions(np.array([0, 1]), np.array([0]), np.array([1.0], np.float32), 16, 12)
    bad = DenseFeatures(np.zeros((6, 8, C + 1), np.float32), d.xs, d.ys, d.image_hw)
    with pytest.raises(LiftInputError, match="dim"):
        acc.add_view(_contrib(rng, 5), bad)
    # an empty view changes nothing
    st = acc.add_view(PixelContributions(np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros(0, np.float32), 16, 12), d)
    assert st["contributions"] == 0 and np.all(acc.weight == 0)


def test_agrees_with_the_renderers_own_accumulate():
    """shared.render.Contributions.accumulate on per-pixel features = our cell-space accumulation."""
    from shared import render
    from shared.gaussians import GaussianMap
    from shared.geometry import intrinsics_from_hfov, look_at

    rng = np.random.default_rng(6)
    yy, zz = np.meshgrid(np.linspace(-1.2, 1.2, 25), np.linspace(0.2, 1.8, 17))
    means = np.stack([np.full(yy.size, 2.0) + rng.normal(0, 0.05, yy.size), yy.ravel(), zz.ravel()], axis=1)
    g = GaussianMap.from_activated(means, rng.uniform(0, 1, (len(means), 3)), 0.06, 0.8)
    T = look_at([0.0, 0.0, 1.0], [2.0, 0.0, 1.0])
    K = intrinsics_from_hfov(32, 24, 70.0)
    c = render.contributions(g, T, K, 32, 24)
    assert len(c) > 0
    d = _dense(rng, image_hw=(96, 128), grid=(6, 8))
    acc = LiftAccumulator(len(g), Projection.identity(C), ENC)
    acc.add_view(PixelContributions.from_render(c, 32, 24), d)
    per_pixel = d.upsample((24, 32))  # the features at the render's pixel centres
    swf, sw = c.accumulate(per_pixel)
    assert np.allclose(acc.weight, sw, atol=1e-4)
    assert np.allclose(acc.sums, swf, atol=1e-3)
