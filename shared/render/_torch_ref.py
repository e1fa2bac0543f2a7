"""Pure-torch reference rasteriser (the test oracle; also the fallback on a CUDA device without
gsplat). Dense over pixels, chunked over depth-sorted Gaussians, autograd backward; the same alpha
rule and cut-offs as the numba kernels (see ``_numba_kernels``)."""

from __future__ import annotations

import torch

from ._project import ALPHA_MAX, ALPHA_MIN, T_MIN


def rasterize_torch(means2d, conics, opac, feats, depths, width, height, bg, dgrad=None, chunk: int = 256):
    """Returns out (H, W, C) = sum w f + T bg and alpha (H, W). With ``dgrad`` (M, 2) the last
    channel is affine over each splat: f_last + gu (u - mx) + gv (v - my)."""
    dev, dt = means2d.device, means2d.dtype
    order = torch.argsort(depths.detach(), stable=True)
    m2, cn, op, ft = means2d[order], conics[order], opac[order], feats[order]
    dg = None if dgrad is None else dgrad[order]
    vs, us = torch.meshgrid(torch.arange(height, device=dev, dtype=dt), torch.arange(width, device=dev, dtype=dt),
                            indexing="ij")
    pu, pv = us.reshape(-1, 1), vs.reshape(-1, 1)
    P = pu.shape[0]
    T = torch.ones(P, device=dev, dtype=dt)
    done = torch.zeros(P, device=dev, dtype=torch.bool)
    out = torch.zeros(P, ft.shape[1], device=dev, dtype=dt)
    for s in range(0, m2.shape[0], chunk):
        e = min(s + chunk, m2.shape[0])
        dx = pu - m2[s:e, 0][None]
        dy = pv - m2[s:e, 1][None]
        a, b, c = cn[s:e, 0][None], cn[s:e, 1][None], cn[s:e, 2][None]
        sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
        al = (op[s:e][None] * torch.exp(-sigma)).clamp(max=ALPHA_MAX)
        with torch.no_grad():
            use = (sigma >= 0) & (al >= ALPHA_MIN)
        al = torch.where(use, al, torch.zeros_like(al))
        one_m = 1.0 - al
        cp = torch.cumprod(one_m, dim=1)
        t_excl = T[:, None] * torch.cat([torch.ones_like(cp[:, :1]), cp[:, :-1]], dim=1)
        with torch.no_grad():
            nxt = t_excl * one_m
            stop = use & (nxt <= T_MIN)
            # once a pixel stops, nothing after it counts (the stopping Gaussian neither)
            stopped = torch.cumsum(stop.to(torch.int32), dim=1) > 0
            valid = use & ~stopped & ~done[:, None]
        w = al * t_excl * valid
        out = out + w @ ft[s:e]
        if dg is not None:
            lin = (w * dx) @ dg[s:e, 0] + (w * dy) @ dg[s:e, 1]
            out = out + torch.cat([torch.zeros_like(out[:, :-1]), lin[:, None]], dim=1)
        T = T - w.sum(1)
        done = done | stopped[:, -1]
    out = out + T[:, None] * bg[None]
    return out.reshape(height, width, -1), (1.0 - T).reshape(height, width)
