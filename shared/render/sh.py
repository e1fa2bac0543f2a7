"""Real spherical harmonics up to degree 3 in the 3DGS / gsplat basis and sign convention."""

from __future__ import annotations

import torch

_C0 = 0.28209479177387814
_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
       1.445305721320277, -0.5900435899266435)


def eval_sh(coeffs: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """coeffs [N, K, 3] with K in {1, 4, 9, 16} (band-major, DC first), dirs [N, 3] viewing
    directions (camera -> Gaussian, any length) -> SH value [N, 3] (add 0.5 for RGB)."""
    K = coeffs.shape[1]
    if K not in (1, 4, 9, 16):
        raise ValueError(f"{K} SH coefficients is not (degree+1)^2 for degree <= 3")
    out = _C0 * coeffs[:, 0]
    if K == 1:
        return out
    d = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z = d[:, 0:1], d[:, 1:2], d[:, 2:3]
    out = out - _C1 * y * coeffs[:, 1] + _C1 * z * coeffs[:, 2] - _C1 * x * coeffs[:, 3]
    if K == 4:
        return out
    xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
    out = (out + _C2[0] * xy * coeffs[:, 4] + _C2[1] * yz * coeffs[:, 5] + _C2[2] * (2 * zz - xx - yy) * coeffs[:, 6]
           + _C2[3] * xz * coeffs[:, 7] + _C2[4] * (xx - yy) * coeffs[:, 8])
    if K == 9:
        return out
    return (out + _C3[0] * y * (3 * xx - yy) * coeffs[:, 9] + _C3[1] * xy * z * coeffs[:, 10]
            + _C3[2] * y * (4 * zz - xx - yy) * coeffs[:, 11] + _C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * coeffs[:, 12]
            + _C3[4] * x * (4 * zz - xx - yy) * coeffs[:, 13] + _C3[5] * z * (xx - yy) * coeffs[:, 14]
            + _C3[6] * x * (xx - 3 * yy) * coeffs[:, 15])
