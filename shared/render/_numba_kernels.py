"""numba CPU kernels of the tile rasteriser: tile binning, forward compositing, analytic backward,
per-pixel contribution lists.

All kernels share one alpha rule (see ``_project``):
  sigma = 0.5 (a dx^2 + c dy^2) + b dx dy,  dx = u - mx, dy = v - my  (pixel (u, v) at (u, v))
  alpha = min(0.99, o exp(-sigma)); a Gaussian is skipped where sigma < 0 or alpha < 1/255;
  front-to-back compositing stops *before* the Gaussian that would bring T to <= 1e-4.
Gaussians are visited in ascending camera depth; each one only over its alpha >= 1/255 box.
Arithmetic is float64 internally (inputs float32), identical in forward, backward and
contributions so that every kernel takes the same decisions.
"""

from __future__ import annotations

import os
import threading

import numpy as np
from numba import njit, prange

from shared.jit import numba

# Thread pools (environment notes): numba's default OpenMP layer shares torch's libgomp, whose
# workers spin after every parallel region unless OMP_WAIT_POLICY=PASSIVE was set before torch
# was imported; beside torch on 2 cores that made an optimisation step 5-8x slower. Unless the
# user chose, use numba's own "workqueue" pool (no spinning). It must not be entered from two
# threads at once, so every parallel kernel launch below holds KERNEL_LOCK.
if "NUMBA_THREADING_LAYER" not in os.environ and os.environ.get("OMP_WAIT_POLICY", "").upper() != "PASSIVE":
    numba.config.THREADING_LAYER = "workqueue"
KERNEL_LOCK = threading.RLock()

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4


@njit(cache=True, inline="always")
def tile_box(tile, ntx, ts, width, height):
    """Pixel box ``[x0, x1) x [y0, y1)`` of tile number ``tile`` (row-major, ``ntx`` tiles a row)."""
    ty = tile // ntx
    tx = tile - ty * ntx
    x0 = tx * ts
    y0 = ty * ts
    return x0, y0, min(x0 + ts, width), min(y0 + ts, height)


@njit(cache=True, inline="always")
def splat(g, means2d, conics, opac, dgrad):
    """Gaussian ``g``'s conic (a, b, c), opacity o, centre (mx, my) and depth gradient (gu, gv), float64."""
    return (np.float64(conics[g, 0]), np.float64(conics[g, 1]), np.float64(conics[g, 2]), np.float64(opac[g]),
            np.float64(means2d[g, 0]), np.float64(means2d[g, 1]), np.float64(dgrad[g, 0]), np.float64(dgrad[g, 1]))


@njit(cache=True, inline="always")
def pixel_contributions(px, py, lo, hi, tile_g, prect, means2d, conics, opac, gids, weights, store):
    """How many of the Gaussians ``tile_g[lo:hi]`` contribute to pixel (px, py), front to back, by the
    alpha rule above; with ``store``, their ids in ``gids`` and weights alpha T in ``weights``."""
    T = 1.0
    n = 0
    for k in range(lo, hi):
        g = tile_g[k]
        if px < prect[g, 0] or px > prect[g, 1] or py < prect[g, 2] or py > prect[g, 3]:
            continue
        dx = px - np.float64(means2d[g, 0])
        dy = py - np.float64(means2d[g, 1])
        sigma = 0.5 * (np.float64(conics[g, 0]) * dx * dx + np.float64(conics[g, 2]) * dy * dy) \
            + np.float64(conics[g, 1]) * dx * dy
        if sigma < 0.0:
            continue
        al = np.float64(opac[g]) * np.exp(-sigma)
        if al > ALPHA_MAX:
            al = ALPHA_MAX
        if al < ALPHA_MIN:
            continue
        nt = T * (1.0 - al)
        if nt <= T_MIN:
            break
        if store:
            gids[n] = g
            weights[n] = al * T
        T = nt
        n += 1
    return n


@njit(cache=True)
def build_tiles(means2d, extent, order, width, height, ts):
    """Bin Gaussians to tiles in the given (depth) order.

    Returns tile_off (ntiles+1,) int64, tile_g (n_isect,) int32 (Gaussian rows, ascending depth
    within each tile), prect (M, 4) int32 pixel box [u0, u1, v0, v1] inclusive (u0 > u1 if empty)."""
    m = means2d.shape[0]
    ntx = (width + ts - 1) // ts
    nty = (height + ts - 1) // ts
    ntiles = ntx * nty
    prect = np.empty((m, 4), np.int32)
    counts = np.zeros(ntiles + 1, np.int64)
    for g in range(m):
        mx = np.float64(means2d[g, 0])
        my = np.float64(means2d[g, 1])
        ex = np.float64(extent[g, 0])
        ey = np.float64(extent[g, 1])
        fx0 = max(0.0, np.ceil(mx - ex))
        fx1 = min(width - 1.0, np.floor(mx + ex))
        fy0 = max(0.0, np.ceil(my - ey))
        fy1 = min(height - 1.0, np.floor(my + ey))
        if not (fx0 <= fx1 and fy0 <= fy1):
            prect[g, 0] = 1
            prect[g, 1] = 0
            prect[g, 2] = 1
            prect[g, 3] = 0
            continue
        x0 = int(fx0)
        x1 = int(fx1)
        y0 = int(fy0)
        y1 = int(fy1)
        prect[g, 0] = x0
        prect[g, 1] = x1
        prect[g, 2] = y0
        prect[g, 3] = y1
        for ty in range(y0 // ts, y1 // ts + 1):
            for tx in range(x0 // ts, x1 // ts + 1):
                counts[ty * ntx + tx + 1] += 1
    for i in range(ntiles):
        counts[i + 1] += counts[i]
    tile_off = counts
    pos = tile_off[:-1].copy()
    tile_g = np.empty(tile_off[ntiles], np.int32)
    for oi in range(order.shape[0]):
        g = order[oi]
        x0 = prect[g, 0]
        x1 = prect[g, 1]
        y0 = prect[g, 2]
        y1 = prect[g, 3]
        if x0 > x1:
            continue
        for ty in range(y0 // ts, y1 // ts + 1):
            for tx in range(x0 // ts, x1 // ts + 1):
                t = ty * ntx + tx
                tile_g[pos[t]] = g
                pos[t] += 1
    return tile_off, tile_g, prect


@njit(parallel=True, cache=True)
def forward(tile_off, tile_g, prect, means2d, conics, opac, feats, dgrad, bg, width, height, ts,
            out, alpha_out, t_final, last):
    """Composite feats (M, C) front to back. The last channel is affine over the splat when
    dgrad (M, 2) is non-zero: f_last + gu dx + gv dy (planar depth). Writes out (H, W, C) float32
    = sum w f + T bg, alpha_out (H, W) float32 = 1 - T, t_final (H, W) float64, last (H, W) int64
    (exclusive end of each pixel's contributing range in tile_g)."""
    ntx = (width + ts - 1) // ts
    nty = (height + ts - 1) // ts
    nch = feats.shape[1]
    for tile in prange(ntx * nty):
        x0, y0, x1, y1 = tile_box(tile, ntx, ts, width, height)
        tw = x1 - x0
        npix = tw * (y1 - y0)
        T = np.ones(npix)
        acc = np.zeros((npix, nch))
        done = np.zeros(npix, np.bool_)
        lst = np.full(npix, tile_off[tile], np.int64)
        ndone = 0
        for k in range(tile_off[tile], tile_off[tile + 1]):
            g = tile_g[k]
            gx0, gx1, gy0, gy1 = max(prect[g, 0], x0), min(prect[g, 1], x1 - 1), max(prect[g, 2], y0), \
                min(prect[g, 3], y1 - 1)  # its alpha >= 1/255 box within the tile
            if gx0 > gx1 or gy0 > gy1:
                continue
            a, b, c, o, mx, my, gu, gv = splat(g, means2d, conics, opac, dgrad)
            for py in range(gy0, gy1 + 1):
                dy = py - my
                for px in range(gx0, gx1 + 1):
                    li = (py - y0) * tw + (px - x0)
                    if done[li]:
                        continue
                    dx = px - mx
                    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
                    if sigma < 0.0:
                        continue
                    al = o * np.exp(-sigma)
                    if al > ALPHA_MAX:
                        al = ALPHA_MAX
                    if al < ALPHA_MIN:
                        continue
                    nt = T[li] * (1.0 - al)
                    if nt <= T_MIN:
                        done[li] = True
                        ndone += 1
                        continue
                    w = al * T[li]
                    for ch in range(nch):
                        acc[li, ch] += w * feats[g, ch]
                    acc[li, nch - 1] += w * (gu * dx + gv * dy)
                    T[li] = nt
                    lst[li] = k + 1
            if ndone == npix:
                break
        for py in range(y0, y1):
            for px in range(x0, x1):
                li = (py - y0) * tw + (px - x0)
                for ch in range(nch):
                    out[py, px, ch] = acc[li, ch] + T[li] * bg[ch]
                alpha_out[py, px] = 1.0 - T[li]
                t_final[py, px] = T[li]
                last[py, px] = lst[li]


@njit(parallel=True, cache=True)
def backward(tile_off, tile_g, prect, means2d, conics, opac, feats, dgrad, bg, width, height, ts,
             t_final, last, g_out, g_alpha, g_isect):
    """Analytic backward. g_isect (n_isect, 8 + C) float32 receives, per tile/Gaussian pair,
    dL/d(mx, my, a, b, c, o, gu, gv, f_0..f_C-1); reduce with ``reduce_isect``."""
    ntx = (width + ts - 1) // ts
    nty = (height + ts - 1) // ts
    nch = feats.shape[1]
    for tile in prange(ntx * nty):
        x0, y0, x1, y1 = tile_box(tile, ntx, ts, width, height)
        tw = x1 - x0
        npix = tw * (y1 - y0)
        T = np.empty(npix)
        Tf = np.empty(npix)
        R = np.empty((npix, nch))
        lst = np.empty(npix, np.int64)
        for py in range(y0, y1):
            for px in range(x0, x1):
                li = (py - y0) * tw + (px - x0)
                T[li] = t_final[py, px]
                Tf[li] = t_final[py, px]
                lst[li] = last[py, px]
                for ch in range(nch):
                    R[li, ch] = bg[ch]
        df = np.zeros(nch)
        for k in range(tile_off[tile + 1] - 1, tile_off[tile] - 1, -1):
            g = tile_g[k]
            for j in range(8 + nch):
                g_isect[k, j] = 0.0
            gx0, gx1, gy0, gy1 = max(prect[g, 0], x0), min(prect[g, 1], x1 - 1), max(prect[g, 2], y0), \
                min(prect[g, 3], y1 - 1)  # its alpha >= 1/255 box within the tile
            if gx0 > gx1 or gy0 > gy1:
                continue
            a, b, c, o, mx, my, gu, gv = splat(g, means2d, conics, opac, dgrad)
            s_gu = 0.0
            s_gv = 0.0
            s_mx = 0.0
            s_my = 0.0
            s_a = 0.0
            s_b = 0.0
            s_c = 0.0
            s_o = 0.0
            for ch in range(nch):
                df[ch] = 0.0
            hit = False
            for py in range(gy0, gy1 + 1):
                dy = py - my
                for px in range(gx0, gx1 + 1):
                    li = (py - y0) * tw + (px - x0)
                    if k >= lst[li]:
                        continue
                    dx = px - mx
                    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
                    if sigma < 0.0:
                        continue
                    gval = np.exp(-sigma)
                    al = o * gval
                    clamped = al > ALPHA_MAX
                    if clamped:
                        al = ALPHA_MAX
                    if al < ALPHA_MIN:
                        continue
                    hit = True
                    one_m = 1.0 - al
                    ti = T[li] / one_m
                    w = al * ti
                    dal = 0.0
                    for ch in range(nch):
                        go = np.float64(g_out[py, px, ch])
                        f = np.float64(feats[g, ch])
                        if ch == nch - 1:
                            f += gu * dx + gv * dy
                            wg = w * go
                            s_gu += wg * dx
                            s_gv += wg * dy
                            s_mx -= wg * gu
                            s_my -= wg * gv
                        df[ch] += w * go
                        dal += go * (f - R[li, ch])
                        R[li, ch] = al * f + one_m * R[li, ch]
                    dal = dal * ti + np.float64(g_alpha[py, px]) * Tf[li] / one_m
                    T[li] = ti
                    if not clamped:
                        s_o += dal * gval
                        ds = -dal * al
                        s_a += ds * 0.5 * dx * dx
                        s_b += ds * dx * dy
                        s_c += ds * 0.5 * dy * dy
                        s_mx -= ds * (a * dx + b * dy)
                        s_my -= ds * (b * dx + c * dy)
            if hit:
                g_isect[k, 0] = s_mx
                g_isect[k, 1] = s_my
                g_isect[k, 2] = s_a
                g_isect[k, 3] = s_b
                g_isect[k, 4] = s_c
                g_isect[k, 5] = s_o
                g_isect[k, 6] = s_gu
                g_isect[k, 7] = s_gv
                for ch in range(nch):
                    g_isect[k, 8 + ch] = df[ch]


@njit(cache=True)
def reduce_isect(tile_g, g_isect, m):
    """Sum per-intersection gradients into per-Gaussian rows: (m, 8 + C) float32."""
    out = np.zeros((m, g_isect.shape[1]), np.float64)
    for k in range(tile_g.shape[0]):
        g = tile_g[k]
        for j in range(g_isect.shape[1]):
            out[g, j] += g_isect[k, j]
    return out.astype(np.float32)


@njit(parallel=True, cache=True)
def contributions(tile_off, tile_g, prect, means2d, conics, opac, width, height, ts, cap, offsets, gids, weights):
    """Per pixel (H*W,) int64: the number of contributing Gaussians (at most ``cap`` if cap > 0). Given
    ``offsets`` (H*W + 1,), it also fills gids / weights in the slots offsets[p] .. offsets[p+1] of each
    pixel p, front to back, keeping the cap largest weights (still in front-to-back order) when cap > 0;
    with an empty ``offsets`` it only counts (the first pass, which sizes the second)."""
    fill = offsets.shape[0] > 0
    ntx = (width + ts - 1) // ts
    nty = (height + ts - 1) // ts
    counts = np.zeros(width * height, np.int64)
    for tile in prange(ntx * nty):
        x0, y0, x1, y1 = tile_box(tile, ntx, ts, width, height)
        nmax = tile_off[tile + 1] - tile_off[tile]
        ids = np.empty(nmax, np.int32)
        ws = np.empty(nmax, np.float64)
        for py in range(y0, y1):
            for px in range(x0, x1):
                n = pixel_contributions(px, py, tile_off[tile], tile_off[tile + 1], tile_g, prect, means2d, conics,
                                        opac, ids, ws, fill)
                p = py * width + px
                if cap > 0 and n > cap:
                    if fill:
                        sel = np.sort(np.argsort(-ws[:n], kind="mergesort")[:cap])
                        for j in range(cap):
                            gids[offsets[p] + j] = ids[sel[j]]
                            weights[offsets[p] + j] = ws[sel[j]]
                    n = cap
                elif fill:
                    for j in range(n):
                        gids[offsets[p] + j] = ids[j]
                        weights[offsets[p] + j] = ws[j]
                counts[p] = n
    return counts


@njit(parallel=True, cache=True)
def accumulate_features(pixel_index, gaussian_id, weight, pix_feats, num_gaussians, nthreads):
    """sum_w[N] and sum_wf[N, D] (float64) over contributions; pix_feats (H*W, D) float32.
    Parallel over ``nthreads`` private buffers, summed at the end."""
    m = pixel_index.shape[0]
    d = pix_feats.shape[1]
    sw = np.zeros((nthreads, num_gaussians))
    swf = np.zeros((nthreads, num_gaussians, d))
    chunk = (m + nthreads - 1) // nthreads
    for t in prange(nthreads):
        s = t * chunk
        e = min(m, s + chunk)
        for i in range(s, e):
            g = gaussian_id[i]
            w = np.float64(weight[i])
            p = pixel_index[i]
            sw[t, g] += w
            for j in range(d):
                swf[t, g, j] += w * pix_feats[p, j]
    return sw.sum(axis=0), swf.sum(axis=0)
