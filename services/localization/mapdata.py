"""What the localization needs of a map, built from ``shared`` types (GaussianMap, MapDir keyframes)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from services.localization.config import RayConfig
from services.localization.rays import CameraView, RaySource, estimate_normals, orient_normals


def ray_source_from_map(gmap, cameras: Sequence[CameraView], cfg: RayConfig) -> RaySource:
    """Ray source of a :class:`~shared.gaussians.GaussianMap`: normals by PCA over ``cfg.normal_k``
    centres oriented toward ``cameras``; Gaussians below ``cfg.min_opacity`` or with a sigma above
    ``cfg.max_scale`` cast no rays."""
    means = gmap.means.astype(np.float64)
    normals = estimate_normals(means, k=cfg.normal_k)
    if cameras:
        normals = orient_normals(normals, means, cameras)
    scales = gmap.scales().astype(np.float64)
    valid = (gmap.opacities() >= cfg.min_opacity) & (scales.max(axis=1) <= cfg.max_scale)
    valid &= np.all(np.isfinite(means), axis=1)
    return RaySource(means, gmap.rotations(), scales, normals, gmap.sh_dc.astype(np.float64),
                     None if gmap.sh_rest is None else gmap.sh_rest.astype(np.float64), valid)
