"""A tiny real map: a wall of Gaussians half "chair", half "couch", keyframes rendered by the real
renderer, with semantic-id images stored beside them (the simulator's recording convention)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

CLASSES = ("void", "chair", "couch", "wall")
W, H = 64, 48


def wall_map(ids: bool = True, n_extra: int = 0):
    from shared.gaussians import GaussianMap

    rng = np.random.default_rng(0)
    yy, zz = np.meshgrid(np.linspace(-2.0, 2.0, 41), np.linspace(-0.3, 2.3, 27))
    means = np.stack([np.full(yy.size, 2.0), yy.ravel(), zz.ravel()], axis=1)
    if n_extra:
        means = np.concatenate([means, np.stack([np.full(n_extra, 2.0), rng.uniform(-2, 2, n_extra),
                                                 rng.uniform(0, 2, n_extra)], axis=1)])
    label = np.where(means[:, 1] > 0, 1, 2)  # y > 0 (left in the image) = chair
    colors = np.where(label[:, None] == 1, [[0.8, 0.2, 0.2]], [[0.2, 0.2, 0.8]])
    g = GaussianMap.from_activated(means, colors, 0.07, 0.95,
                                   ids=(np.arange(len(means)) * 3 + 7) if ids else None)
    return g, label


def semantic_of_view(T, K, w, h):
    """Class of each pixel: the ray hits the plane x = 2; y > 0 -> chair, else couch."""
    vv, uu = np.mgrid[0:h, 0:w]
    d_cam = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu, float)], axis=-1)
    d = d_cam @ T[:3, :3].T
    t = (2.0 - T[0, 3]) / d[..., 0]
    y = T[1, 3] + t * d[..., 1]
    return np.where(y > 0, 1, 2).astype(np.uint16)


POSES = [((0.0, 0.0, 1.0), (2.0, 0.0, 1.0)), ((0.2, 0.6, 1.1), (2.0, 0.3, 1.0)), ((0.1, -0.6, 0.9), (2.0, -0.4, 1.0))]


def make_map(path, ids: bool = True, n_keyframes: int = 3):
    from shared.geometry import intrinsics_from_hfov, look_at
    from shared.mapdir import MapDir
    from shared.render import render_numpy

    md = MapDir.create(path)
    g, label = wall_map(ids)
    md.save_gaussians(g)
    K = intrinsics_from_hfov(W, H, 70.0)
    for k, (eye, tgt) in enumerate(POSES[:n_keyframes]):
        add_keyframe(md, g, k, look_at(eye, tgt), K)
    return md, g, label


def add_keyframe(md, g, k, T, K):
    from shared.render import render_numpy

    rgb, depth, _ = render_numpy(g, T, K, W, H)
    sem = semantic_of_view(T, K, W, H)
    name = f"{k:06d}.semantic.png"
    md.add_keyframe((rgb * 255).astype(np.uint8), depth, K, T, stamp_ns=1000 + k, kf_id=k,
                    extra={"semantic": name})
    cv2.imwrite(str(md.path / "keyframes" / name), sem)


@pytest.fixture
def tiny_map(tmp_path):
    return make_map(tmp_path / "map")


@pytest.fixture(scope="session")
def oracle():
    from shared.encoders.oracle import OracleEncoder

    return OracleEncoder(CLASSES, stride=2)


@pytest.fixture
def map_kit():
    """Helpers to build maps in a test: ``make_map(path, ids, n_keyframes)``, ``wall_map(ids, n_extra)``,
    ``add_keyframe(md, g, k, T, K)``, ``poses``, ``size``."""
    from types import SimpleNamespace

    return SimpleNamespace(make_map=make_map, wall_map=wall_map, add_keyframe=add_keyframe, poses=POSES,
                           size=(W, H), classes=CLASSES)
