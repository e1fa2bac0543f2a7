"""The EWA projection of ``_project.project`` as numba kernels with an analytic backward.

Same conventions, culling and outputs as the torch version (which stays the reference the tests
compare against): one parallel loop over the Gaussians forward, one backward over the visible
ones, float64 inside. On the CPU the torch version's many small autograd ops over 20k-60k
Gaussians cost about as much as the rasteriser itself; these kernels do the same work in one
pass each way. Gradients flow to means, quats (raw, unnormalised) and scales, as in torch.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit, prange

from . import _numba_kernels as nk  # noqa: F401  (sets NUMBA_CACHE_DIR and the threading layer)
from ._project import ALPHA_MAX, Projected

_EPS_DEN = 1e-6


@njit(cache=True, inline="always")
def _rotmat(qw, qx, qy, qz, R):
    R[0, 0] = 1 - 2 * (qy * qy + qz * qz)
    R[0, 1] = 2 * (qx * qy - qw * qz)
    R[0, 2] = 2 * (qx * qz + qw * qy)
    R[1, 0] = 2 * (qx * qy + qw * qz)
    R[1, 1] = 1 - 2 * (qx * qx + qz * qz)
    R[1, 2] = 2 * (qy * qz - qw * qx)
    R[2, 0] = 2 * (qx * qz - qw * qy)
    R[2, 1] = 2 * (qy * qz + qw * qx)
    R[2, 2] = 1 - 2 * (qx * qx + qy * qy)


@njit(cache=True, inline="always")
def _sort3(s0, s1, s2):
    """Indices of the smallest and the middle of three values (ties: lower index first)."""
    a, b, c = 0, 1, 2
    va, vb, vc = s0, s1, s2
    if vb < va:
        a, b = b, a
        va, vb = vb, va
    if vc < vb:
        b, c = c, b
        vb, vc = vc, vb
        if vb < va:
            a, b = b, a
            va, vb = vb, va
    return a, b


@njit(cache=True, inline="always")
def _clip_limits(fx, fy, cx, cy, width, height):
    """Bounds (+x, -x, +y, -y) of x/z and y/z in the EWA Jacobian: the image plus 30 % of the half
    field of view on each side (as the torch projection clamps them)."""
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    return ((width - cx) / fx + 0.3 * tan_fovx, cx / fx + 0.3 * tan_fovx,
            (height - cy) / fy + 0.3 * tan_fovy, cy / fy + 0.3 * tan_fovy)


@njit(cache=True, parallel=True)
def project_forward(means, quats, scales, opac, W, t, fx, fy, cx, cy, width, height, near, far, eps2d, plane,
                    max_tan, out_m2, out_conic, out_depth, out_cov, out_ext, out_dgrad, ok):
    """Every output row i is filled where ``ok[i]`` (visible), as torch's ``project`` computes it."""
    n = means.shape[0]
    lim_xp, lim_xn, lim_yp, lim_yn = _clip_limits(fx, fy, cx, cy, width, height)
    for i in prange(n):
        ok[i] = False
        m0, m1, m2 = np.float64(means[i, 0]), np.float64(means[i, 1]), np.float64(means[i, 2])
        x = W[0, 0] * m0 + W[0, 1] * m1 + W[0, 2] * m2 + t[0]
        y = W[1, 0] * m0 + W[1, 1] * m1 + W[1, 2] * m2 + t[1]
        z = W[2, 0] * m0 + W[2, 1] * m1 + W[2, 2] * m2 + t[2]
        o = np.float64(opac[i])
        if not (z > near and z < far and o * 255.0 > 1.0):
            continue
        s0, s1, s2 = np.float64(scales[i, 0]), np.float64(scales[i, 1]), np.float64(scales[i, 2])
        rad = 3.5 * max(s0, max(s1, s2))
        u = fx * x / z + cx
        v = fy * y / z + cy
        mu = 0.3 * width + fx * rad / z
        mv = 0.3 * height + fy * rad / z
        if not (u > -mu and u < width + mu and v > -mv and v < height + mv):
            continue
        qw, qx, qy, qz = np.float64(quats[i, 0]), np.float64(quats[i, 1]), np.float64(quats[i, 2]), \
            np.float64(quats[i, 3])
        qn = max(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12)
        Rg = np.empty((3, 3))
        _rotmat(qw / qn, qx / qn, qy / qn, qz / qn, Rg)
        # cov3 = Rg diag(s^2) Rg^T; T = J W; cov2 = T cov3 T^T
        tx = z * min(max(x / z, -lim_xn), lim_xp)
        ty = z * min(max(y / z, -lim_yn), lim_yp)
        j00, j02 = fx / z, -fx * tx / (z * z)
        j11, j12 = fy / z, -fy * ty / (z * z)
        # T M with M = Rg diag(s): rows of T, then A = T Rg diag(s) (2x3)
        a00 = a01 = a02 = a10 = a11 = a12 = 0.0
        for k in range(3):
            t0k = j00 * W[0, k] + j02 * W[2, k]
            t1k = j11 * W[1, k] + j12 * W[2, k]
            a00 += t0k * Rg[k, 0]
            a01 += t0k * Rg[k, 1]
            a02 += t0k * Rg[k, 2]
            a10 += t1k * Rg[k, 0]
            a11 += t1k * Rg[k, 1]
            a12 += t1k * Rg[k, 2]
        a00 *= s0
        a10 *= s0
        a01 *= s1
        a11 *= s1
        a02 *= s2
        a12 *= s2
        sxx = a00 * a00 + a01 * a01 + a02 * a02 + eps2d
        sxy = a00 * a10 + a01 * a11 + a02 * a12
        syy = a10 * a10 + a11 * a11 + a12 * a12 + eps2d
        det = sxx * syy - sxy * sxy
        oc = min(o, ALPHA_MAX)
        thr = max(math.log(255.0 * oc), 0.0)
        ex = math.sqrt(2.0 * thr * max(sxx, 0.0)) + 0.01
        ey = math.sqrt(2.0 * thr * max(syy, 0.0)) + 0.01
        if not (det > 1e-12 and u + ex >= 0 and u - ex <= width - 1 and v + ey >= 0 and v - ey <= height - 1
                and math.isfinite(u) and math.isfinite(v)):
            continue
        ok[i] = True
        out_m2[i, 0] = u
        out_m2[i, 1] = v
        out_conic[i, 0] = syy / det
        out_conic[i, 1] = -sxy / det
        out_conic[i, 2] = sxx / det
        out_depth[i] = z
        out_cov[i, 0] = sxx
        out_cov[i, 1] = sxy
        out_cov[i, 2] = syy
        out_ext[i, 0] = ex
        out_ext[i, 1] = ey
        gu = 0.0
        gv = 0.0
        if plane:
            ka, kb = _sort3(s0, s1, s2)
            sa = s0 if ka == 0 else (s1 if ka == 1 else s2)
            sb = s0 if kb == 0 else (s1 if kb == 1 else s2)
            flat = min(max((1.0 - sa / max(sb, 1e-12)) / 0.5, 0.0), 1.0)
            n0 = W[0, 0] * Rg[0, ka] + W[0, 1] * Rg[1, ka] + W[0, 2] * Rg[2, ka]
            n1 = W[1, 0] * Rg[0, ka] + W[1, 1] * Rg[1, ka] + W[1, 2] * Rg[2, ka]
            n2 = W[2, 0] * Rg[0, ka] + W[2, 1] * Rg[1, ka] + W[2, 2] * Rg[2, ka]
            den = n0 * x / z + n1 * y / z + n2
            sg = 1.0 if den >= 0 else -1.0
            den = sg * max(abs(den), _EPS_DEN)
            lu, lv = max_tan * z / fx, max_tan * z / fy
            gu = min(max(-z * n0 / fx / den, -lu), lu) * flat
            gv = min(max(-z * n1 / fy / den, -lv), lv) * flat
        out_dgrad[i, 0] = gu
        out_dgrad[i, 1] = gv


@njit(cache=True, parallel=True)
def project_backward(idx, means, quats, scales, W, t, fx, fy, cx, cy, width, height, eps2d, plane, max_tan,
                     g_m2, g_conic, g_depth, g_dgrad, g_means, g_quats, g_scales):
    """Gradients of the visible rows ``idx`` (M,) w.r.t. means, raw quats and scales (M rows each)."""
    lim_xp, lim_xn, lim_yp, lim_yn = _clip_limits(fx, fy, cx, cy, width, height)
    for j in prange(idx.shape[0]):
        i = idx[j]
        m0, m1, m2 = np.float64(means[i, 0]), np.float64(means[i, 1]), np.float64(means[i, 2])
        x = W[0, 0] * m0 + W[0, 1] * m1 + W[0, 2] * m2 + t[0]
        y = W[1, 0] * m0 + W[1, 1] * m1 + W[1, 2] * m2 + t[1]
        z = W[2, 0] * m0 + W[2, 1] * m1 + W[2, 2] * m2 + t[2]
        s = np.empty(3)
        s[0], s[1], s[2] = np.float64(scales[i, 0]), np.float64(scales[i, 1]), np.float64(scales[i, 2])
        qw, qx, qy, qz = np.float64(quats[i, 0]), np.float64(quats[i, 1]), np.float64(quats[i, 2]), \
            np.float64(quats[i, 3])
        qnorm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qn = max(qnorm, 1e-12)
        w_, x_, y_, z_ = qw / qn, qx / qn, qy / qn, qz / qn
        Rg = np.empty((3, 3))
        _rotmat(w_, x_, y_, z_, Rg)
        ux, uy = x / z, y / z
        cl_x = ux < -lim_xn or ux > lim_xp
        cl_y = uy < -lim_yn or uy > lim_yp
        tx = z * min(max(ux, -lim_xn), lim_xp)
        ty = z * min(max(uy, -lim_yn), lim_yp)
        j00, j02 = fx / z, -fx * tx / (z * z)
        j11, j12 = fy / z, -fy * ty / (z * z)
        T = np.empty((2, 3))
        for k in range(3):
            T[0, k] = j00 * W[0, k] + j02 * W[2, k]
            T[1, k] = j11 * W[1, k] + j12 * W[2, k]
        # A = T Rg diag(s); cov2 = A A^T + eps
        A = np.zeros((2, 3))
        for r in range(2):
            for c in range(3):
                acc = 0.0
                for k in range(3):
                    acc += T[r, k] * Rg[k, c]
                A[r, c] = acc * s[c]
        sxx = A[0, 0] * A[0, 0] + A[0, 1] * A[0, 1] + A[0, 2] * A[0, 2] + eps2d
        sxy = A[0, 0] * A[1, 0] + A[0, 1] * A[1, 1] + A[0, 2] * A[1, 2]
        syy = A[1, 0] * A[1, 0] + A[1, 1] * A[1, 1] + A[1, 2] * A[1, 2] + eps2d
        det = sxx * syy - sxy * sxy
        d2 = det * det
        g0, g1, g2 = np.float64(g_conic[j, 0]), np.float64(g_conic[j, 1]), np.float64(g_conic[j, 2])
        ga = g0 * (-syy * syy / d2) + g1 * (sxy * syy / d2) + g2 * (1.0 / det - sxx * syy / d2)
        gb = g0 * (2 * sxy * syy / d2) + g1 * (-1.0 / det - 2 * sxy * sxy / d2) + g2 * (2 * sxx * sxy / d2)
        gc = g0 * (1.0 / det - sxx * syy / d2) + g1 * (sxx * sxy / d2) + g2 * (-sxx * sxx / d2)
        # d/dA of (A0.A0, A0.A1, A1.A1): G_A = [[2ga, gb], [gb, 2gc]] A
        GA = np.empty((2, 3))
        for c in range(3):
            GA[0, c] = 2 * ga * A[0, c] + gb * A[1, c]
            GA[1, c] = gb * A[0, c] + 2 * gc * A[1, c]
        # A = T B with B = Rg diag(s): dB = T^T GA, dT = GA B^T
        gRg = np.zeros((3, 3))
        gs = np.zeros(3)
        gT = np.zeros((2, 3))
        for k in range(3):
            for c in range(3):
                tb = T[0, k] * GA[0, c] + T[1, k] * GA[1, c]  # dL/dB[k, c]
                gRg[k, c] += tb * s[c]
                gs[c] += tb * Rg[k, c]
        for r in range(2):
            for k in range(3):
                acc = 0.0
                for c in range(3):
                    acc += GA[r, c] * Rg[k, c] * s[c]
                gT[r, k] = acc
        # T = J W: dJ = dT W^T (only the non-zero entries of J)
        gj00 = gT[0, 0] * W[0, 0] + gT[0, 1] * W[0, 1] + gT[0, 2] * W[0, 2]
        gj02 = gT[0, 0] * W[2, 0] + gT[0, 1] * W[2, 1] + gT[0, 2] * W[2, 2]
        gj11 = gT[1, 0] * W[1, 0] + gT[1, 1] * W[1, 1] + gT[1, 2] * W[1, 2]
        gj12 = gT[1, 0] * W[2, 0] + gT[1, 1] * W[2, 1] + gT[1, 2] * W[2, 2]
        gx = 0.0
        gy = 0.0
        gz = 0.0
        gz += -gj00 * fx / (z * z) - gj11 * fy / (z * z)
        gz += gj02 * 2 * fx * tx / (z * z * z) + gj12 * 2 * fy * ty / (z * z * z)
        gtx = -gj02 * fx / (z * z)
        gty = -gj12 * fy / (z * z)
        if cl_x:
            gz += gtx * min(max(ux, -lim_xn), lim_xp)
        else:
            gx += gtx
        if cl_y:
            gz += gty * min(max(uy, -lim_yn), lim_yp)
        else:
            gy += gty
        # mean2d and depth
        gu, gv = np.float64(g_m2[j, 0]), np.float64(g_m2[j, 1])
        gx += gu * fx / z
        gy += gv * fy / z
        gz += -gu * fx * x / (z * z) - gv * fy * y / (z * z) + np.float64(g_depth[j])
        if plane:
            ka, kb = _sort3(s[0], s[1], s[2])
            sa, sb = s[ka], s[kb]
            sbc = max(sb, 1e-12)
            fl_raw = (1.0 - sa / sbc) / 0.5
            flat = min(max(fl_raw, 0.0), 1.0)
            n = np.empty(3)
            for r in range(3):
                n[r] = W[r, 0] * Rg[0, ka] + W[r, 1] * Rg[1, ka] + W[r, 2] * Rg[2, ka]
            den0 = n[0] * x / z + n[1] * y / z + n[2]
            sg = 1.0 if den0 >= 0 else -1.0
            den = sg * max(abs(den0), _EPS_DEN)
            lu, lv = max_tan * z / fx, max_tan * z / fy
            ru = -z * n[0] / fx / den
            rv = -z * n[1] / fy / den
            gdu, gdv = np.float64(g_dgrad[j, 0]), np.float64(g_dgrad[j, 1])
            gflat = gdu * min(max(ru, -lu), lu) + gdv * min(max(rv, -lv), lv)
            gru = gdu * flat if -lu <= ru <= lu else 0.0
            grv = gdv * flat if -lv <= rv <= lv else 0.0
            gn = np.zeros(3)
            # ru = -z n0 / (fx den), rv = -z n1 / (fy den)
            gz += -gru * n[0] / (fx * den) - grv * n[1] / (fy * den)
            gn[0] += -gru * z / (fx * den)
            gn[1] += -grv * z / (fy * den)
            gden = gru * z * n[0] / (fx * den * den) + grv * z * n[1] / (fy * den * den)
            if abs(den0) <= _EPS_DEN:
                gden = 0.0
            gn[0] += gden * x / z
            gn[1] += gden * y / z
            gn[2] += gden
            gx += gden * n[0] / z
            gy += gden * n[1] / z
            gz += -gden * (n[0] * x + n[1] * y) / (z * z)
            for k in range(3):  # n = W Rg[:, ka]
                gRg[k, ka] += W[0, k] * gn[0] + W[1, k] * gn[1] + W[2, k] * gn[2]
            if 0.0 <= fl_raw <= 1.0:
                gs[ka] += gflat * (-2.0 / sbc)
                if sb >= 1e-12:
                    gs[kb] += gflat * 2.0 * sa / (sbc * sbc)
        # Rg(q normalised) -> q normalised -> raw q
        gw = 2 * (x_ * (gRg[2, 1] - gRg[1, 2]) + y_ * (gRg[0, 2] - gRg[2, 0]) + z_ * (gRg[1, 0] - gRg[0, 1]))
        gqx = 2 * (-2 * x_ * (gRg[1, 1] + gRg[2, 2]) + y_ * (gRg[1, 0] + gRg[0, 1]) + z_ * (gRg[2, 0] + gRg[0, 2])
                   + w_ * (gRg[2, 1] - gRg[1, 2]))
        gqy = 2 * (x_ * (gRg[1, 0] + gRg[0, 1]) - 2 * y_ * (gRg[0, 0] + gRg[2, 2]) + z_ * (gRg[2, 1] + gRg[1, 2])
                   + w_ * (gRg[0, 2] - gRg[2, 0]))
        gqz = 2 * (x_ * (gRg[2, 0] + gRg[0, 2]) + y_ * (gRg[2, 1] + gRg[1, 2]) - 2 * z_ * (gRg[0, 0] + gRg[1, 1])
                   + w_ * (gRg[1, 0] - gRg[0, 1]))
        if qnorm > 1e-12:
            dot = w_ * gw + x_ * gqx + y_ * gqy + z_ * gqz
            g_quats[j, 0] = (gw - w_ * dot) / qn
            g_quats[j, 1] = (gqx - x_ * dot) / qn
            g_quats[j, 2] = (gqy - y_ * dot) / qn
            g_quats[j, 3] = (gqz - z_ * dot) / qn
        else:
            g_quats[j, 0] = gw / qn
            g_quats[j, 1] = gqx / qn
            g_quats[j, 2] = gqy / qn
            g_quats[j, 3] = gqz / qn
        for k in range(3):  # p = W m + t
            g_means[j, k] = W[0, k] * gx + W[1, k] * gy + W[2, k] * gz
            g_scales[j, k] = gs[k]


class _Project(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, opacities, viewmat, K, width, height, near, far, eps2d, plane, max_tan):
        # float32 or float64 as given (float64 inside either way)
        npa = lambda a: np.ascontiguousarray(a.detach().cpu().numpy())  # noqa: E731
        mn, qt, sc, op = npa(means), npa(quats), npa(scales), npa(opacities.to(means.dtype))
        V = viewmat.detach().cpu().numpy().astype(np.float64)
        Kn = K.detach().cpu().numpy().astype(np.float64)
        W, t = np.ascontiguousarray(V[:3, :3]), np.ascontiguousarray(V[:3, 3])
        n = mn.shape[0]
        m2 = np.empty((n, 2))
        cn = np.empty((n, 3))
        dp = np.empty(n)
        cv = np.empty((n, 3))
        ex = np.empty((n, 2))
        dg = np.empty((n, 2))
        ok = np.empty(n, np.bool_)
        args = (float(Kn[0, 0]), float(Kn[1, 1]), float(Kn[0, 2]), float(Kn[1, 2]), int(width), int(height))
        with nk.KERNEL_LOCK:
            project_forward(mn, qt, sc, op, W, t, *args, float(near), float(far), float(eps2d), bool(plane),
                            float(max_tan), m2, cn, dp, cv, ex, dg, ok)
        idx = np.nonzero(ok)[0]
        ctx.saved = (idx, mn, qt, sc, W, t, args, float(eps2d), bool(plane), float(max_tan))
        ctx.n = n
        ctx.dtypes = (means.dtype, means.device)
        dt, dev = means.dtype, means.device
        tt = lambda a: torch.from_numpy(np.ascontiguousarray(a[idx])).to(device=dev, dtype=dt)  # noqa: E731
        index = torch.from_numpy(idx.astype(np.int64)).to(dev)
        ctx.mark_non_differentiable(index)
        return tt(m2), tt(cn), tt(dp), tt(dg), tt(cv), tt(ex), index

    @staticmethod
    def backward(ctx, g_m2, g_cn, g_dp, g_dg, _g_cv, _g_ex, _g_idx):
        idx, mn, qt, sc, W, t, args, eps2d, plane, max_tan = ctx.saved
        m = idx.shape[0]
        z = lambda g, shape: (np.zeros(shape, mn.dtype) if g is None  # noqa: E731
                              else np.ascontiguousarray(g.detach().cpu().numpy(), dtype=mn.dtype))
        gm, gq, gs = np.zeros((m, 3)), np.zeros((m, 4)), np.zeros((m, 3))
        with nk.KERNEL_LOCK:
            project_backward(idx.astype(np.int64), mn, qt, sc, W, t, *args, eps2d, plane, max_tan, z(g_m2, (m, 2)),
                             z(g_cn, (m, 3)), z(g_dp, (m,)), z(g_dg, (m, 2)), gm, gq, gs)
        n, (dt, dev) = ctx.n, ctx.dtypes

        def scatter(g, d):
            out = np.zeros((n, d), mn.dtype)
            out[idx] = g
            return torch.from_numpy(out).to(device=dev, dtype=dt)

        return scatter(gm, 3), scatter(gq, 4), scatter(gs, 3), None, None, None, None, None, None, None, None, None, \
            None


def project_numba(means, quats, scales, opacities, viewmat, K, width, height, near_plane=0.01, far_plane=1e10,
                  eps2d=0.3, depth_mode="plane", max_tan=5.0) -> Projected:
    """:func:`shared.render._project.project` on CPU tensors through the numba kernels."""
    if depth_mode not in ("plane", "center"):
        raise ValueError(f"depth_mode must be 'plane' or 'center', got {depth_mode!r}")
    m2, cn, dp, dg, cv, ex, index = _Project.apply(means, quats, scales, opacities, viewmat, K, int(width),
                                                   int(height), near_plane, far_plane, eps2d,
                                                   depth_mode == "plane", max_tan)
    return Projected(means2d=m2, conics=cn, depths=dp, cov2d=cv.detach(), extent=ex.detach(), index=index,
                     depth_grad=dg)
