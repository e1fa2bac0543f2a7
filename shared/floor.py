"""The floor height of a z-up (REP-103) world: the lowest strong mode of a height histogram (walls
spread evenly over heights, tables and beds are higher than the floor, the floor is the lowest large
horizontal surface). Planning (occupancy) and localization (plausible goal-camera heights) use it."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["FloorError", "lowest_strong_mode", "estimate_floor_height", "estimate_floor_from_gaussians"]


class FloorError(ValueError):
    """No sample to estimate the floor from, or samples of the wrong shape."""


def lowest_strong_mode(centres: np.ndarray, hist: np.ndarray, frac: float, smooth_bins: float) -> float | None:
    """Centre of the lowest mode of the histogram ``hist`` over bin ``centres`` (m) that reaches ``frac``
    of the highest mode after Gaussian smoothing by ``smooth_bins``; None when the histogram is empty."""
    if hist.sum() <= 0:
        return None
    from scipy.ndimage import gaussian_filter1d

    r = max(1, int(math.ceil(3 * smooth_bins)))
    h = gaussian_filter1d(hist.astype(np.float64), smooth_bins, mode="constant", truncate=3.0)
    peak = h.max()
    if peak <= 0:
        return None
    left = np.concatenate([[-np.inf], h[:-1]])
    right = np.concatenate([h[1:], [-np.inf]])
    modes = np.flatnonzero((h >= left) & (h >= right) & (h >= frac * peak))
    i = int(modes[0])
    # refine: weighted mean of the raw histogram over the mode's bin and its neighbours
    lo, hi = max(0, i - 1), min(len(hist), i + 2)
    w = hist[lo:hi]
    return float((centres[lo:hi] * w).sum() / w.sum()) if w.sum() > 0 else float(centres[i])


def estimate_floor_height(
    z: np.ndarray,
    weights: np.ndarray | None = None,
    below: float | None = None,
    bin_m: float = 0.01,
    strong_fraction: float = 0.3,
) -> float:
    """The floor height: the lowest mode of the height histogram of ``z`` that reaches
    ``strong_fraction`` of the highest mode (walls spread evenly over heights, tables and beds are
    higher than the floor, the floor is the lowest large horizontal surface).

    Args:
        z: heights (m) of surface samples (depth hits, Gaussian centres).
        weights: optional non-negative weight per sample.
        below: only samples below this height count (e.g. the lowest camera minus a margin).
    Raises:
        FloorError: no sample to estimate from.
    """
    z = np.asarray(z, dtype=np.float64).ravel()
    w = np.ones_like(z) if weights is None else np.asarray(weights, dtype=np.float64).ravel()
    if w.shape != z.shape:
        raise FloorError(f"weights shape {w.shape} differs from z shape {z.shape}")
    ok = np.isfinite(z) & np.isfinite(w) & (w > 0)
    if below is not None:
        ok &= z < below
    z, w = z[ok], w[ok]
    if z.size == 0:
        raise FloorError("no surface samples below the cameras to estimate the floor height from")
    lo, hi = float(z.min()), float(z.max())
    n = max(1, int(math.ceil((hi - lo) / bin_m)) + 1)
    hist, edges = np.histogram(z, bins=n, range=(lo - 0.5 * bin_m, lo + (n - 0.5) * bin_m), weights=w)
    centres = 0.5 * (edges[:-1] + edges[1:])
    f = lowest_strong_mode(centres, hist.astype(np.float64), strong_fraction, smooth_bins=1.5)
    if f is None:
        raise FloorError("height histogram is empty")
    return f


def estimate_floor_from_gaussians(
    means: np.ndarray,
    covariances: np.ndarray,
    opacities: np.ndarray,
    below: float | None = None,
) -> float:
    """Floor height of a Gaussian map: the lowest strong mode of the centres' heights, each Gaussian
    weighted by opacity x horizontal footprint area x flatness (horizontal splats dominate, wall
    splats and floaters hardly count)."""
    m = np.asarray(means, dtype=np.float64)
    C = np.asarray(covariances, dtype=np.float64)
    a = np.asarray(opacities, dtype=np.float64)
    det2 = np.clip(C[:, 0, 0] * C[:, 1, 1] - C[:, 0, 1] ** 2, 0.0, None)
    area = np.sqrt(det2)
    sz = np.sqrt(np.clip(C[:, 2, 2], 1e-12, None))
    flat = np.clip(np.sqrt(np.sqrt(det2)) / (sz * 3.0), 0.0, 1.0)  # 1 when sigma_z <= 1/3 horizontal sigma
    return estimate_floor_height(m[:, 2], a * area * flat, below=below)
