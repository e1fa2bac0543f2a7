"""Compiled per-pixel loops of the renderer (numba, cached on disk).

Each kernel has a plain-numpy twin that the tests use as its oracle (``services.sim.textures`` keeps
``value_noise_numpy`` / ``hash2_numpy``; the gathering is checked against fancy indexing). They do
nothing clever: they fuse what numpy does in several passes over temporary arrays into one loop.
"""

from __future__ import annotations

import numpy as np

from shared.jit import numba

_M1 = np.uint32(0x8DA6B343)
_M2 = np.uint32(0xD8163841)
_M4 = np.uint32(0x5BD1E995)


@numba.njit(cache=True, inline="always")
def _avalanche(h):
    h ^= h >> np.uint32(13)
    h = np.uint32(h * _M4)
    h ^= h >> np.uint32(15)
    return np.float32(h >> np.uint32(8)) * np.float32(1.0 / (1 << 24))


@numba.njit(cache=True)
def value_noise(x, y, sw):
    """Smooth value noise of float32 ``x, y [N]`` with seed word ``sw`` (uint32): float32 [N]."""
    n = x.shape[0]
    out = np.empty(n, np.float32)
    three = np.float32(3.0)
    two = np.float32(2.0)
    for i in range(n):
        xf = np.floor(x[i])
        yf = np.floor(y[i])
        fx = x[i] - xf
        fy = y[i] - yf
        sx = fx * fx * (three - two * fx)
        sy = fy * fy * (three - two * fy)
        xi = np.uint32(np.int32(xf) & 0xFFFFFFFF)
        yi = np.uint32(np.int32(yf) & 0xFFFFFFFF)
        hx0 = np.uint32(xi * _M1)
        hx1 = np.uint32((xi + np.uint32(1)) * _M1)
        hy0 = np.uint32(yi * _M2) ^ sw
        hy1 = np.uint32((yi + np.uint32(1)) * _M2) ^ sw
        a = _avalanche(hx0 ^ hy0)
        b = _avalanche(hx1 ^ hy0)
        c = _avalanche(hx0 ^ hy1)
        d = _avalanche(hx1 ^ hy1)
        top = a + (b - a) * sx
        bot = c + (d - c) * sx
        out[i] = top + (bot - top) * sy
    return out


@numba.njit(cache=True)
def hash2(ix, iy, sw):
    """Pseudo-random float32 in [0, 1) of int64 lattice points ``ix, iy [N]`` and seed word ``sw``."""
    n = ix.shape[0]
    out = np.empty(n, np.float32)
    for i in range(n):
        hx = np.uint32(np.uint32(ix[i] & 0xFFFFFFFF) * _M1)
        hy = np.uint32(np.uint32(iy[i] & 0xFFFFFFFF) * _M2)
        out[i] = _avalanche(hx ^ hy ^ sw)
    return out


@numba.njit(cache=True)
def make_rays(dirs, R, t):
    """Rays ``[N, 6]`` float32: origin ``t`` and direction ``R @ dirs[i]`` (camera -> world)."""
    n = dirs.shape[0]
    rays = np.empty((n, 6), np.float32)
    for i in range(n):
        dx, dy, dz = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        rays[i, 0] = t[0]
        rays[i, 1] = t[1]
        rays[i, 2] = t[2]
        rays[i, 3] = R[0, 0] * dx + R[0, 1] * dy + R[0, 2] * dz
        rays[i, 4] = R[1, 0] * dx + R[1, 1] * dy + R[1, 2] * dz
        rays[i, 5] = R[2, 0] * dx + R[2, 1] * dy + R[2, 2] * dz
    return rays


@numba.njit(cache=True)
def gather_hits(t_hit, prim, tri_instance, tri_semantic, min_d, max_d, want_ids):
    """Depth (0 = miss or out of range), instance and semantic ids, and the hit mask of a cast."""
    n = t_hit.shape[0]
    depth = np.zeros(n, np.float32)
    inst = np.zeros(n if want_ids else 0, np.int32)
    sem = np.zeros(n if want_ids else 0, np.int32)
    hit = np.zeros(n, np.bool_)
    for i in range(n):
        t = t_hit[i]
        if np.isfinite(t):
            hit[i] = True
            if t >= min_d and t <= max_d:
                depth[i] = t
            if want_ids:
                p = prim[i]
                inst[i] = tri_instance[p]
                sem[i] = tri_semantic[p]
    return depth, inst, sem, hit


@numba.njit(cache=True)
def interp_uv(prim, bary, tri_uv, tri_material):
    """Texture coordinates ``[M, 2]`` (barycentric interpolation) and materials ``[M]`` of hits."""
    m = prim.shape[0]
    uv = np.empty((m, 2), np.float32)
    mat = np.empty(m, np.int32)
    for i in range(m):
        p = prim[i]
        a = bary[i, 0]
        b = bary[i, 1]
        w0 = np.float32(1.0) - a - b
        uv[i, 0] = w0 * tri_uv[p, 0, 0] + a * tri_uv[p, 1, 0] + b * tri_uv[p, 2, 0]
        uv[i, 1] = w0 * tri_uv[p, 0, 1] + a * tri_uv[p, 1, 1] + b * tri_uv[p, 2, 1]
        mat[i] = tri_material[p]
    return uv, mat


@numba.njit(cache=True)
def lambert(normals, view_dirs, light_dirs, light_w, ambient):
    """Lambert factor ``[N]`` with normals turned toward the viewer (see ``textures.lambert``)."""
    n = normals.shape[0]
    out = np.empty(n, np.float32)
    for i in range(n):
        nx, ny, nz = normals[i, 0], normals[i, 1], normals[i, 2]
        if nx * view_dirs[i, 0] + ny * view_dirs[i, 1] + nz * view_dirs[i, 2] > 0:
            nx, ny, nz = -nx, -ny, -nz
        acc = np.float32(ambient)
        for k in range(light_dirs.shape[0]):
            d = nx * light_dirs[k, 0] + ny * light_dirs[k, 1] + nz * light_dirs[k, 2]
            if d > 0:
                acc += light_w[k] * d
        out[i] = acc
    return out


@numba.njit(cache=True)
def group_by(keys, n_keys):
    """Counting sort of int32 ``keys [N]`` in ``[0, n_keys)``: ``(order [N], starts [n_keys + 1])``
    so that ``order[starts[k]:starts[k + 1]]`` are the indices with key ``k``, in increasing order."""
    counts = np.zeros(n_keys + 1, np.int64)
    for i in range(keys.shape[0]):
        counts[keys[i] + 1] += 1
    for k in range(n_keys):
        counts[k + 1] += counts[k]
    starts = counts.copy()
    fill = counts[:-1].copy()
    order = np.empty(keys.shape[0], np.int64)
    for i in range(keys.shape[0]):
        k = keys[i]
        order[fill[k]] = i
        fill[k] += 1
    return order, starts
