"""Seeding: new Gaussians by back-projecting keyframe pixels at their depth.

A uniform pixel grid (``stride``) plus the pixels of a twice denser grid at strong colour edges
(above the ``edge_quantile`` of the frame's gradient magnitude), restricted to an optional mask (where the
current map renders empty or too deep). Each seed gets the pixel's colour, an initial scale from
the mean distance to its ``knn`` nearest seeds, and a flattened ellipsoid oriented along the
surface normal estimated from the depth image.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree

from shared.gaussians import GaussianMap, logit, rgb_to_sh_dc
from shared.geometry import backproject_depth

from .config import SeedingConfig


def edge_mask(rgb: np.ndarray, valid: np.ndarray, quantile: float) -> np.ndarray:
    """Pixels whose colour-gradient magnitude is above ``quantile`` of the valid pixels' (HxW bool)."""
    if quantile >= 1.0 or not valid.any():
        return np.zeros(valid.shape, bool)
    f = rgb.astype(np.float32) / 255.0
    gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.sqrt((gx * gx + gy * gy).sum(axis=2))
    thr = max(float(np.quantile(mag[valid], quantile)), 0.05)
    return mag > thr


def _one_sided(P: np.ndarray, axis: int) -> np.ndarray:
    """Difference along ``axis`` taking, per pixel, the forward or backward neighbour whose depth
    is closer (robust at depth discontinuities and image borders); NaN if neither exists."""
    fwd = np.full_like(P, np.nan)
    bwd = np.full_like(P, np.nan)
    if axis == 1:
        fwd[:, :-1] = P[:, 1:] - P[:, :-1]
        bwd[:, 1:] = P[:, 1:] - P[:, :-1]
    else:
        fwd[:-1] = P[1:] - P[:-1]
        bwd[1:] = P[1:] - P[:-1]
    fz, bz = np.abs(fwd[..., 2]), np.abs(bwd[..., 2])
    use_b = np.isnan(fz) | (bz < fz)
    return np.where(use_b[..., None], bwd, fwd)


def depth_normals(pts_cam: np.ndarray) -> np.ndarray:
    """Camera-frame unit normals HxWx3 from back-projected points (one-sided differences toward
    the nearer-depth neighbour), facing the camera; NaN where no neighbour exists."""
    P = pts_cam
    n = np.cross(_one_sided(P, 1), _one_sided(P, 0))
    norm = np.linalg.norm(n, axis=2, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm
        flip = (n * P).sum(axis=2) > 0
    n[flip] *= -1
    return n


def quats_z_to(normals: np.ndarray) -> np.ndarray:
    """w x y z quaternions (N, 4) rotating the local z axis onto unit vectors ``normals`` (N, 3)."""
    n = normals
    w = 1.0 + n[:, 2]
    q = np.stack([w, -n[:, 1], n[:, 0], np.zeros(len(n))], axis=1)
    bad = w < 1e-6
    q[bad] = [0.0, 1.0, 0.0, 0.0]
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def knn_scale(points: np.ndarray, k: int, lo: float, hi: float) -> np.ndarray:
    """Mean distance to the k nearest other points, clipped to [lo, hi] (N,)."""
    n = len(points)
    if n == 0:
        return np.zeros(0)
    if n == 1:
        return np.full(1, hi)
    kk = min(k + 1, n)
    d, _ = cKDTree(points).query(points, k=kk)
    return np.clip(d[:, 1:].mean(axis=1), lo, hi)


def seed_gaussians(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, world_from_camera: np.ndarray,
                   cfg: SeedingConfig, mask: np.ndarray | None = None, stride: int | None = None,
                   rng: np.random.Generator | None = None, first_id: int = 0, source: int = -1) -> GaussianMap:
    """Seeds of one keyframe (see the module docstring). ``depth`` metres, 0 = invalid; ``mask``
    HxW bool restricts where seeds may go. Returns a GaussianMap with ``ids`` first_id.. and
    ``extra['source']`` = ``source``."""
    h, w = depth.shape
    stride = int(stride or cfg.stride)
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        valid &= mask
    grid = np.zeros((h, w), bool)
    if rng is None:
        ou = ov = 0
    else:
        ou, ov = (int(x) for x in rng.integers(0, stride, 2))
    grid[ov::stride, ou::stride] = True
    # edges at twice the grid's density
    es = max(1, stride // 2)
    egrid = np.zeros((h, w), bool)
    egrid[ov % es::es, ou % es::es] = True
    sel = valid & (grid | (egrid & edge_mask(rgb, valid, cfg.edge_quantile)))
    pts = backproject_depth(depth, K)
    normals_c = depth_normals(pts)
    vs, us = np.nonzero(sel)
    if len(vs) == 0:
        g = GaussianMap.empty()
        return GaussianMap(g.means, g.quats_wxyz, g.log_scales, g.opacity_logits, g.sh_dc,
                           ids=np.zeros(0, np.int64), extra={"source": np.zeros(0, np.int32)})
    pc = pts[vs, us]
    nc = normals_c[vs, us]
    # missing normal: face the camera
    miss = ~np.all(np.isfinite(nc), axis=1)
    nc[miss] = -pc[miss] / np.linalg.norm(pc[miss], axis=1, keepdims=True)
    R = world_from_camera[:3, :3]
    pw = pc @ R.T + world_from_camera[:3, 3]
    nw = nc @ R.T
    s = knn_scale(pw, cfg.knn, cfg.min_scale_m, cfg.max_scale_m) * cfg.scale_factor
    # never below half a pixel's footprint at that depth
    s = np.maximum(s, 0.5 * pc[:, 2] / max(K[0, 0], K[1, 1]))
    scales = np.stack([s, s, s * cfg.flatten], axis=1)
    n = len(pw)
    return GaussianMap(
        means=pw.astype(np.float32),
        quats_wxyz=quats_z_to(nw).astype(np.float32),
        log_scales=np.log(scales).astype(np.float32),
        opacity_logits=np.full(n, logit(cfg.init_opacity), np.float32),
        sh_dc=rgb_to_sh_dc(rgb[vs, us].astype(np.float64) / 255.0),
        ids=np.arange(first_id, first_id + n, dtype=np.int64),
        extra={"source": np.full(n, source, np.int32)},
    )


def densify_mask(depth: np.ndarray, rendered_alpha: np.ndarray, rendered_depth: np.ndarray,
                 cfg: SeedingConfig) -> np.ndarray:
    """Where the current map needs new seeds: rendered alpha below ``densify_alpha`` or rendered
    (expected) depth behind the sensor's by more than rel * depth + abs (HxW bool)."""
    valid = depth > 0
    empty = rendered_alpha < cfg.densify_alpha
    too_deep = rendered_depth > depth * (1.0 + cfg.densify_depth_rel) + cfg.densify_depth_abs_m
    return valid & (empty | too_deep)
