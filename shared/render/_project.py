"""EWA projection of 3-D Gaussians to the image (torch, differentiable), shared by every backend.

Conventions: ``viewmat`` = camera_from_world (4x4), optical camera (x right, y down, z forward);
pixel (u, v) has its centre at image coordinate (u, v) as in OpenCV (so ``cx = (W-1)/2`` is the
image centre). The 2-D covariance gets ``eps2d`` added to its diagonal (as gsplat does) and the
Jacobian clamps the view direction to 1.3x the field of view (as gsplat does).

The footprint of a Gaussian is the exact bounding box of the ellipse where its alpha
``o * exp(-0.5 d^T Sigma^-1 d)`` is >= 1/255; outside it, the rasteriser's alpha test would drop
the Gaussian anyway, so culling by the box changes no pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4


def quat_wxyz_to_rotmat_torch(q: torch.Tensor) -> torch.Tensor:
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


@dataclass
class Projected:
    """Projected Gaussians, only the visible ones (``index`` into the input rows).

    means2d (M,2) pixels; conics (M,3) = (a, b, c) of Sigma2d^-1 = [[a, b], [b, c]]; depths (M,)
    camera z (metres); depth_grad (M,2) d(depth)/d(u, v) in metres per pixel of the plane through
    the centre across the Gaussian's shortest axis (zeros for depth_mode="center"); cov2d (M,3) =
    (xx, xy, yy); extent (M,2) half-width/height of the alpha >= 1/255 box (no grad); index (M,)
    int64 rows of the input."""

    means2d: torch.Tensor
    conics: torch.Tensor
    depths: torch.Tensor
    cov2d: torch.Tensor
    extent: torch.Tensor
    index: torch.Tensor
    depth_grad: torch.Tensor


def project(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    viewmat: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    depth_mode: str = "plane",
    max_tan: float = 5.0,
) -> Projected:
    """Project (see the module docstring). ``depth_mode="plane"``: a Gaussian's depth varies over
    its footprint like the plane through its centre normal to its shortest axis (blended from
    centre depth for near-isotropic ones; slope capped at ``max_tan`` x depth / focal per
    pixel), which removes the near-bias that constant centre depth has on oblique surfaces;
    ``"center"``: constant camera z of the centre (gsplat's "RGB+D")."""
    dtype = means.dtype
    viewmat = viewmat.to(dtype)
    K = K.to(dtype)
    R = viewmat[:3, :3]
    t = viewmat[:3, 3]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    with torch.no_grad():
        # cheap pre-cull before the covariance work: in front, opaque enough, and the centre
        # within (its largest 3.5-sigma radius + 1.3x the field of view) of the image
        pc = means.detach() @ R.detach().T + t.detach()
        z_all = pc[:, 2]
        keep = (z_all > near_plane) & (z_all < far_plane) & (opacities.detach() * 255.0 > 1.0)
        zc = z_all.clamp_min(near_plane)
        rad = 3.5 * scales.detach().max(dim=1).values
        fxd, fyd, cxd, cyd = float(fx), float(fy), float(cx), float(cy)
        u = fxd * pc[:, 0] / zc + cxd
        v = fyd * pc[:, 1] / zc + cyd
        mu = 0.3 * width + fxd * rad / zc
        mv = 0.3 * height + fyd * rad / zc
        keep &= (u > -mu) & (u < width + mu) & (v > -mv) & (v < height + mv)
        idx = torch.nonzero(keep).squeeze(1)
    m = means.index_select(0, idx)
    p = m @ R.T + t
    x, y, z = p.unbind(-1)
    Rg = quat_wxyz_to_rotmat_torch(quats.index_select(0, idx))
    sc = scales.index_select(0, idx)
    M = Rg * sc[:, None, :]
    cov3 = M @ M.transpose(1, 2)
    covc = R @ cov3 @ R.T
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    lim_xp = (width - cx) / fx + 0.3 * tan_fovx
    lim_xn = cx / fx + 0.3 * tan_fovx
    lim_yp = (height - cy) / fy + 0.3 * tan_fovy
    lim_yn = cy / fy + 0.3 * tan_fovy
    tx = z * torch.minimum(torch.maximum(x / z, -lim_xn), lim_xp)
    ty = z * torch.minimum(torch.maximum(y / z, -lim_yn), lim_yp)
    zeros = torch.zeros_like(z)
    J = torch.stack([fx / z, zeros, -fx * tx / (z * z), zeros, fy / z, -fy * ty / (z * z)], -1).reshape(-1, 2, 3)
    cov2 = J @ covc @ J.transpose(1, 2)
    sxx = cov2[:, 0, 0] + eps2d
    sxy = cov2[:, 0, 1]
    syy = cov2[:, 1, 1] + eps2d
    det = sxx * syy - sxy * sxy
    mean2d = torch.stack([fx * x / z + cx, fy * y / z + cy], -1)
    with torch.no_grad():
        o = opacities.detach().index_select(0, idx).clamp(max=ALPHA_MAX)
        thr = torch.log(255.0 * o).clamp_min(0)
        ex = torch.sqrt(2.0 * thr * sxx.detach().clamp_min(0)) + 0.01
        ey = torch.sqrt(2.0 * thr * syy.detach().clamp_min(0)) + 0.01
        md = mean2d.detach()
        ok = (det.detach() > 1e-12) & (md[:, 0] + ex >= 0) & (md[:, 0] - ex <= width - 1) \
            & (md[:, 1] + ey >= 0) & (md[:, 1] - ey <= height - 1) & torch.isfinite(md).all(1)
        sel = torch.nonzero(ok).squeeze(1)
    det = det.index_select(0, sel)
    sxx, sxy, syy = sxx.index_select(0, sel), sxy.index_select(0, sel), syy.index_select(0, sel)
    conics = torch.stack([syy / det, -sxy / det, sxx / det], -1)
    zs = z.index_select(0, sel)
    if depth_mode == "plane" and sel.numel():
        ss, order = torch.sort(sc.index_select(0, sel), dim=1)
        flat = ((1.0 - ss[:, 0] / ss[:, 1].clamp_min(1e-12)) / 0.5).clamp(0.0, 1.0)
        Rs = Rg.index_select(0, sel)
        nw = torch.gather(Rs, 2, order[:, 0].view(-1, 1, 1).expand(-1, 3, 1)).squeeze(2)
        nc = nw @ R.T
        ps = p.index_select(0, sel)
        denom = nc[:, 0] * ps[:, 0] / zs + nc[:, 1] * ps[:, 1] / zs + nc[:, 2]
        with torch.no_grad():
            sgn = torch.where(denom >= 0, 1.0, -1.0).to(denom.dtype)
        denom = sgn * denom.abs().clamp_min(1e-6)
        lim_u, lim_v = max_tan * zs.detach() / fx, max_tan * zs.detach() / fy
        gu = torch.maximum(torch.minimum(-zs * nc[:, 0] / fx / denom, lim_u), -lim_u) * flat
        gv = torch.maximum(torch.minimum(-zs * nc[:, 1] / fy / denom, lim_v), -lim_v) * flat
        depth_grad = torch.stack([gu, gv], -1)
    elif depth_mode in ("plane", "center"):
        depth_grad = torch.zeros(sel.numel(), 2, dtype=dtype, device=means.device)
    else:
        raise ValueError(f"depth_mode must be 'plane' or 'center', got {depth_mode!r}")
    return Projected(
        means2d=mean2d.index_select(0, sel),
        conics=conics,
        depths=zs,
        cov2d=torch.stack([sxx, sxy, syy], -1),
        extent=torch.stack([ex, ey], -1).index_select(0, sel),
        index=idx.index_select(0, sel),
        depth_grad=depth_grad,
    )
