import numpy as np
import pytest

from shared.encoders.base import (
    DenseFeatures,
    EncoderIdentity,
    Readout,
    cell_bilinear,
    check_rgb,
    check_semantic,
    group_logsumexp,
    interp_matrix,
    relevancy_from_logits,
)
from shared.encoders.errors import EncoderInputError, EncoderMismatchError


def _grid(h=5, w=7, C=3, a=16.0, b=15.0):
    xs = a * np.arange(w) + b
    ys = a * np.arange(h) + b
    return xs, ys


def test_cell_bilinear_exact_at_centres_and_reproduces_linear_functions():
    xs, ys = _grid()
    rng = np.random.default_rng(0)
    # at cell centres: one weight of 1 on that cell
    jj, ii = np.meshgrid(np.arange(7), np.arange(5))
    idx, wt = cell_bilinear(xs, ys, xs[jj.ravel()], ys[ii.ravel()])
    best = idx[np.arange(idx.shape[0]), np.argmax(wt, axis=1)]
    assert np.array_equal(best, ii.ravel() * 7 + jj.ravel())
    assert np.allclose(wt.max(axis=1), 1.0)
    # a linear function of the cell position is reproduced inside the grid
    u = rng.uniform(xs[0], xs[-1], 200)
    v = rng.uniform(ys[0], ys[-1], 200)
    idx, wt = cell_bilinear(xs, ys, u, v)
    assert np.allclose(wt.sum(axis=1), 1.0)
    cx = np.tile(xs, 5)
    cy = np.repeat(ys, 7)
    f = 2.0 * cx - 3.0 * cy + 1.0
    assert np.allclose((wt * f[idx]).sum(axis=1), 2.0 * u - 3.0 * v + 1.0, atol=1e-3)
    # outside the grid: clamped to the border
    idx, wt = cell_bilinear(xs, ys, np.array([-50.0]), np.array([1000.0]))
    assert np.allclose((wt * f[idx]).sum(), 2.0 * xs[0] - 3.0 * ys[-1] + 1.0)


def test_dense_sample_and_upsample_agree():
    xs, ys = _grid()
    rng = np.random.default_rng(1)
    F = rng.normal(size=(5, 7, 4)).astype(np.float32)
    d = DenseFeatures(F, xs, ys, (90, 120))
    up = d.upsample()
    assert up.shape == (90, 120, 4)
    vv, uu = np.mgrid[0:90, 0:120]
    s = d.sample(uu.ravel(), vv.ravel()).reshape(90, 120, 4)
    assert np.allclose(up, s, atol=1e-5)
    # the dense matrix path gives the same
    My, Mx = interp_matrix(ys, 90), interp_matrix(xs, 120)
    assert np.allclose(np.einsum("Hh,hwk,Ww->HWk", My, F, Mx), up, atol=1e-5)
    # a resized output reads the image at scaled pixel centres
    small = d.upsample((45, 60))
    vv, uu = np.mgrid[0:45, 0:60]
    s2 = d.sample((uu.ravel() + 0.5) * 2 - 0.5, (vv.ravel() + 0.5) * 2 - 0.5).reshape(45, 60, 4)
    assert np.allclose(small, s2, atol=1e-5)
    # fn evaluated in chunks equals fn on the full upsample
    out = d.upsample(values=F, fn=lambda x: x.sum(axis=1), chunk_pixels=500)
    assert np.allclose(out, up.sum(axis=2), atol=1e-4)


def test_dense_rejects_mismatched_grid():
    with pytest.raises(EncoderInputError):
        DenseFeatures(np.zeros((3, 4, 2), np.float32), np.arange(5.0), np.arange(3.0), (10, 10))


def test_group_logsumexp_matches_direct():
    rng = np.random.default_rng(2)
    L = rng.normal(size=(6, 9)).astype(np.float32) * 5
    groups = np.array([0, 0, 1, 2, 2, 2, 3, 1, 4])
    out = group_logsumexp(L, groups, 5)
    for g in range(5):
        ref = np.log(np.exp(L[:, groups == g].astype(np.float64)).sum(axis=1))
        assert np.allclose(out[:, g], ref, atol=1e-4)
    with pytest.raises(ValueError):
        group_logsumexp(L, groups, 6)


def test_group_logsumexp_exact_when_a_group_underflows():
    # groups lying > 87 nats below the row's maximum underflow in one float32 pass: recomputed exactly
    rng = np.random.default_rng(3)
    L = (rng.normal(size=(40, 12)) * 80).astype(np.float32)
    groups = np.array([0, 1, 2, 3, 0, 1, 2, 3, 4, 4, 5, 5])
    out = group_logsumexp(L, groups, 6)
    ref = np.stack([np.logaddexp.reduce(L[:, groups == g].astype(np.float64), axis=1) for g in range(6)], axis=1)
    assert np.all(np.isfinite(out))
    assert np.allclose(out, ref, rtol=1e-5, atol=1e-3)
    one = group_logsumexp(L[7], groups, 6)  # one row, no leading axis
    assert one.shape == (6,) and np.allclose(one, ref[7], rtol=1e-5, atol=1e-3)


def test_relevancy_modes():
    logits = np.array([[2.0, 1.0, 0.0], [0.0, 3.0, 0.0]], np.float32)
    groups = np.arange(3)
    p = relevancy_from_logits(logits, groups, "softmax")
    e = np.exp(logits)
    assert np.allclose(p, e[:, 0] / e.sum(axis=1))
    q = relevancy_from_logits(logits, groups, "pairwise")
    ref = np.minimum(1 / (1 + np.exp(-(logits[:, 0] - logits[:, 1]))), 1 / (1 + np.exp(-(logits[:, 0] - logits[:, 2]))))
    assert np.allclose(q, ref)
    assert np.all((p >= 0) & (p <= 1)) and np.all((q >= 0) & (q <= 1))


def test_readout_normalize_and_temperature():
    W = np.eye(3, dtype=np.float32)
    r = Readout(W, np.zeros(3, np.float32), np.arange(3), normalize=True, temperature=10.0, mode="softmax")
    f = np.array([[5.0, 0.0, 0.0]], np.float32)
    assert np.allclose(r.logits(f), [[10.0, 0.0, 0.0]])
    assert r.relevancy(f)[0] > 0.99
    with pytest.raises(EncoderInputError):
        r.logits(np.zeros((1, 4), np.float32))
    with pytest.raises(EncoderInputError):
        Readout(W, np.zeros(3, np.float32), np.array([1, 2, 3]), False, 1.0, "softmax")


def test_identity_roundtrip_and_mismatch():
    a = EncoderIdentity("efficientnet-lite0", "v1", 1280, {"long_side": 640, "output_stride": 16})
    b = EncoderIdentity.from_dict(a.to_dict())
    a.require_same(b)
    assert a.fingerprint == b.fingerprint
    c = EncoderIdentity("efficientnet-lite0", "v1", 1280, {"long_side": 320, "output_stride": 16})
    with pytest.raises(EncoderMismatchError, match="long_side"):
        a.require_same(c)
    assert a.fingerprint != c.fingerprint
    with pytest.raises(EncoderMismatchError):
        EncoderIdentity.from_dict({"name": "x"})


def test_input_checks():
    with pytest.raises(EncoderInputError, match="uint8"):
        check_rgb(np.zeros((10, 10, 3), np.float32))
    with pytest.raises(EncoderInputError, match="H x W x 3"):
        check_rgb(np.zeros((10, 10), np.uint8))
    with pytest.raises(EncoderInputError, match="too small"):
        check_rgb(np.zeros((4, 10, 3), np.uint8))
    with pytest.raises(EncoderInputError):
        check_rgb([[1, 2, 3]])
    with pytest.raises(EncoderInputError):
        check_semantic(np.zeros((5, 5), np.float32))
    with pytest.raises(EncoderInputError):
        check_semantic(np.zeros((5, 5), np.int32), (5, 6))
