"""Procedural materials and the compiled kernels against their numpy oracles."""

from __future__ import annotations

import numpy as np
import pytest

from services.sim import kernels as K
from services.sim.textures import (
    KINDS,
    LIGHTS,
    AMBIENT,
    Material,
    MaterialError,
    hash2,
    hash2_numpy,
    lambert,
    shade_material,
    value_noise,
    value_noise_numpy,
)


def test_compiled_noise_and_hash_equal_numpy():
    rng = np.random.default_rng(0)
    x = (rng.random(5000) * 400 - 200).astype(np.float32)
    y = (rng.random(5000) * 400 - 200).astype(np.float32)
    for seed in (0, 7, 2**31 - 5):
        assert np.array_equal(value_noise(x, y, seed), value_noise_numpy(x, y, seed))
        ix, iy = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64) - 3
        assert np.array_equal(hash2(ix, iy, seed), hash2_numpy(ix, iy, seed))
    v = value_noise(x, y, 1)
    assert 0.0 <= v.min() and v.max() <= 1.0 and v.std() > 0.1
    # smooth: nearby points have nearby values
    assert np.abs(value_noise(x + 1e-3, y, 1) - v).max() < 0.01


def test_compiled_lambert_and_grouping():
    rng = np.random.default_rng(1)
    n = rng.standard_normal((1000, 3)).astype(np.float32)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = rng.standard_normal((1000, 3)).astype(np.float32)
    ref = n * np.where(np.sum(n * d, 1) > 0, -1.0, 1.0)[:, None]
    want = AMBIENT + sum(w * np.clip(ref @ ld, 0, None) for ld, w in LIGHTS)
    assert np.allclose(lambert(n, d), want, atol=1e-5)
    keys = rng.integers(0, 9, 500).astype(np.int32)
    order, starts = K.group_by(keys, 10)
    for k in range(10):
        assert np.array_equal(order[starts[k]:starts[k + 1]], np.flatnonzero(keys == k))


@pytest.mark.parametrize("kind", [k for k in KINDS if k not in ("vertex", "image")])
def test_every_pattern_is_bounded_deterministic_and_textured(kind):
    p1 = 0.01 if kind in ("tiles", "brick") else 0.2  # grout / mortar width in metres
    m = Material(kind, (0.8, 0.3, 0.2), (0.1, 0.4, 0.7), scale=0.1, p1=p1, p2=0.5, seed=3)
    u, v = np.meshgrid(np.linspace(0, 1, 64, dtype=np.float32), np.linspace(0, 1, 64, dtype=np.float32))
    c = shade_material(m, u.ravel(), v.ravel())
    assert c.shape == (64 * 64, 3) and c.dtype == np.float32
    assert c.min() >= 0 and c.max() <= 1
    assert np.array_equal(c, shade_material(m, u.ravel(), v.ravel()))
    assert c.std(axis=0).max() > 0.005  # never a flat colour: features exist
    other = shade_material(Material(kind, (0.8, 0.3, 0.2), (0.1, 0.4, 0.7), scale=0.1, p1=p1, p2=0.5, seed=4), u.ravel(), v.ravel())
    if kind not in ("dots", "checker", "stripes", "tiles", "brick"):  # seeded noise differs between seeds
        assert not np.array_equal(c, other)


def test_material_validation_and_round_trip():
    with pytest.raises(MaterialError):
        Material("glitter")
    with pytest.raises(MaterialError):
        Material("plain", scale=0)
    with pytest.raises(MaterialError):
        Material("plain", color_a=(1, 2))
    m = Material("wood", (0.5, 0.3, 0.1), (0.2, 0.1, 0.0), 0.1, p1=0.15, seed=9, name="oak")
    assert Material.from_dict(m.to_dict()) == m
    with pytest.raises(MaterialError):
        shade_material(Material("vertex"), np.zeros(3), np.zeros(3))
