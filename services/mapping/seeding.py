"""Seeding: new Gaussians by back-projecting keyframe pixels at their depth.

A uniform pixel grid (``stride``) plus the pixels of a twice denser grid at strong colour edges
(above the ``edge_quantile`` of the frame's gradient magnitude), restricted to an optional mask (where the
current map renders empty or too deep). Each seed gets the pixel's colour and a flat ellipsoid on
the surface estimated from the depth image. Its size comes from the pixel footprint
(``scale_from="footprint"``): a seed placed every ``s`` pixels at depth ``z`` covers ``s z / f``
metres across the view ray and ``s z / (f cos theta)`` along the surface's slope away from the
camera (theta: angle between the ray and the normal), so seeds on an oblique floor are elongated
the way the pixel grid is; the size does not depend on which other pixels the mask let through
(isolated seeds at edges stay pixel-sized). ``scale_from="knn"`` uses the mean distance to the
``knn`` nearest seeds instead.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree

from shared.gaussians import GaussianMap, logit, quat_wxyz_to_rotmat, rgb_to_sh_dc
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


def quats_frame(normals: np.ndarray, tangents: np.ndarray) -> np.ndarray:
    """w x y z quaternions (N, 4) of the rotations whose z axis is ``normals`` and x axis is
    ``tangents`` (N, 3 unit vectors, tangents orthogonal to normals)."""
    q = quats_z_to(normals)
    R = quat_wxyz_to_rotmat(q)
    e1, e2 = R[:, :, 0], R[:, :, 1]
    phi = np.arctan2((e2 * tangents).sum(1), (e1 * tangents).sum(1))
    c, s = np.cos(0.5 * phi), np.sin(0.5 * phi)
    w, x, y, z = q.T
    out = np.stack([w * c - z * s, x * c + y * s, y * c - x * s, w * s + z * c], axis=1)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def footprint_frame(points_cam: np.ndarray, normals_cam: np.ndarray, spacing_px: np.ndarray, focal: float,
                    max_stretch: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per seed (camera frame): the in-surface direction of the slope away from the camera (N, 3),
    the seed spacing on the surface across it (N,) and along it (N,) in metres, from the pixel
    footprint ``spacing_px * z / focal`` stretched by 1 / cos(theta) (at most ``max_stretch``)."""
    r = points_cam / np.linalg.norm(points_cam, axis=1, keepdims=True)
    n = normals_cam
    cos = np.abs((r * n).sum(1))
    t = r - (r * n).sum(1, keepdims=True) * n
    tn = np.linalg.norm(t, axis=1, keepdims=True)
    # facing the camera: any in-plane direction (the footprint is round)
    alt = np.cross(n, np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]]))
    t = np.where(tn > 1e-6, t / np.maximum(tn, 1e-12), alt / np.linalg.norm(alt, axis=1, keepdims=True))
    across = spacing_px * points_cam[:, 2] / focal
    along = across / np.maximum(cos, 1.0 / max_stretch)
    return t, across, along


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


def seed_colors(rgb: np.ndarray, vs: np.ndarray, us: np.ndarray, on_grid: np.ndarray, stride: int,
                blur: float) -> np.ndarray:
    """Seed colours (N, 3) in [0, 1]: a grid seed off the colour edges (``on_grid``) stands for
    ``stride`` x ``stride`` pixels and takes their Gaussian-weighted mean (sigma
    ``blur * stride / 2`` px; 0: the pixel itself), a seed on an edge its own pixel (the edge stays
    sharp)."""
    col = rgb[vs, us].astype(np.float64) / 255.0
    if blur > 0 and stride > 1 and on_grid.any():
        sig = blur * stride / 2.0
        b = cv2.GaussianBlur(rgb.astype(np.float32), (0, 0), sigmaX=sig, sigmaY=sig, borderType=cv2.BORDER_REFLECT)
        col[on_grid] = b[vs[on_grid], us[on_grid]].astype(np.float64) / 255.0
    return col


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
    edges = edge_mask(rgb, valid, cfg.edge_quantile)
    sel = valid & (grid | (egrid & edges))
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
    focal = float(0.5 * (K[0, 0] + K[1, 1]))
    if cfg.scale_from == "footprint":
        # grid seeds cover `stride` pixels, seeds only on the denser edge grid `es`
        spacing = np.where(grid[vs, us], float(stride), float(es))
        tc, across, along = footprint_frame(pc, nc, spacing, focal, cfg.max_stretch)
        lo, hi = cfg.min_scale_m, cfg.max_scale_m
        s_across = np.clip(cfg.footprint_factor * across, lo, hi)
        s_along = np.clip(cfg.footprint_factor * along, lo, hi)
        scales = np.stack([s_along, s_across, s_across * cfg.flatten], axis=1)
        quats = quats_frame(nw, tc @ R.T)
    else:
        s = knn_scale(pw, cfg.knn, cfg.min_scale_m, cfg.max_scale_m) * cfg.scale_factor
        # never below half a pixel's footprint at that depth
        s = np.maximum(s, 0.5 * pc[:, 2] / max(K[0, 0], K[1, 1]))
        scales = np.stack([s, s, s * cfg.flatten], axis=1)
        quats = quats_z_to(nw)
    n = len(pw)
    return GaussianMap(
        means=pw.astype(np.float32),
        quats_wxyz=quats.astype(np.float32),
        log_scales=np.log(scales).astype(np.float32),
        opacity_logits=np.full(n, logit(cfg.init_opacity), np.float32),
        sh_dc=rgb_to_sh_dc(seed_colors(rgb, vs, us, grid[vs, us] & ~edges[vs, us], stride, cfg.color_blur)),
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
