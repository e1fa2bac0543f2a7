"""gsplat's CUDA rasteriser behind our conventions (imported lazily; only used on CUDA tensors).

Differences handled here: gsplat evaluates pixel (u, v) at (u + 0.5, v + 0.5), we (OpenCV) at
(u, v): the principal point is shifted by +0.5 before the call. gsplat's footprint is 3 sigma
(ours is the exact alpha >= 1/255 ellipse), so the two agree to within a small fraction of a
grey level where Gaussians are opaque, not bit for bit.
"""

from __future__ import annotations

import torch


def gsplat_available() -> bool:
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return torch.cuda.is_available()


def rasterize_gsplat(means, quats, scales, opacities, colors, viewmat, K, width, height,
                     near_plane, far_plane, eps2d, background, with_depth, tile_size):
    """Returns (colors (H,W,D), depth (H,W) accumulated or None, alpha (H,W), num_visible)."""
    from gsplat import rasterization

    K2 = K.to(device=means.device, dtype=means.dtype).clone()
    K2[0, 2] = K2[0, 2] + 0.5
    K2[1, 2] = K2[1, 2] + 0.5
    bgs = None if background is None else background.reshape(1, -1).to(means.dtype)
    rc, ra, meta = rasterization(
        means, quats, scales, opacities, colors,
        viewmat.to(device=means.device, dtype=means.dtype)[None], K2[None], int(width), int(height),
        near_plane=near_plane, far_plane=far_plane, eps2d=eps2d, packed=False, tile_size=tile_size,
        backgrounds=bgs, render_mode="RGB+D" if with_depth else "RGB",
    )
    rc = rc[0]
    alpha = ra[0, ..., 0]
    radii = meta.get("radii")
    nvis = int((radii > 0).reshape(radii.shape[0], radii.shape[1], -1).all(-1).sum()) if radii is not None else -1
    if with_depth:
        return rc[..., :-1], rc[..., -1], alpha, nvis
    return rc, None, alpha, nvis
