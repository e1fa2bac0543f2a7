"""Candidates for a goal image whose category nobody names (``OpenCategoryConfig``; pure numpy).

Instance ImageNav gives the robot an image, not a category. The paper's path classifies the image
and keeps the regions of the top-1 category only; here the candidates come from every category (each
with the classifier's probability as a prior) plus class-agnostic regions where the goal image's
attention over the whole map peaks, and they all compete in one sparse-ray pass
(:class:`services.localization.selection.OpenSelection`).

* :func:`excess_weights`: each ray's score above a quantile of all of them (the top rays only).
* :func:`attention_peaks`: floor-plan cells of summed ray weights, each cell with its 8 neighbours;
  the best cells, far enough apart, give the peak centres (weight-weighted means of their points).
* :func:`ball_region_ids`: the Gaussians (above the floor) within a radius of a centre.
* :func:`combined_scores`: share x prior^power, renormalised to sum to 1.
"""

from __future__ import annotations

import numpy as np

from services.localization.errors import InvalidInputError

#: the 3 x 3 neighbourhood of a floor cell
_NEIGHBOURS = np.array([(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)], np.int64)


def _cell_keys(cells: np.ndarray) -> np.ndarray:
    """One int64 key per integer floor cell (x, y), |x|, |y| < 2**31."""
    c = np.asarray(cells, np.int64)
    return (c[:, 0] << 32) + (c[:, 1] & 0xFFFFFFFF)


def excess_weights(scores: np.ndarray, quantile: float) -> np.ndarray:
    """``max(scores - q, 0)`` with ``q`` the ``quantile`` (in [0, 1)) of ``scores [R]``; 0 keeps the
    plain scores, clipped at 0.

    Why: summed plain scores favour whatever casts the most rays (walls, floors, big furniture): a
    cell's mass grows with its ray count even where every ray scores averagely. Above a high quantile
    only the rays that match the goal image count, so a small object with a few good rays can peak."""
    s = np.asarray(scores, np.float64).reshape(-1)
    if not 0.0 <= quantile < 1.0:
        raise InvalidInputError(f"quantile must be in [0, 1), got {quantile}")
    if np.any(~np.isfinite(s)):
        raise InvalidInputError("scores must be finite")
    base = float(np.quantile(s, quantile)) if quantile > 0 and s.size else 0.0
    return np.clip(s - base, 0.0, None)


def attention_peaks(points: np.ndarray, weights: np.ndarray, cell: float, count: int,
                    min_separation: float) -> list[np.ndarray]:
    """Up to ``count`` peak centres ``[3]`` of the non-negative ``weights[R]`` at ``points[R, 3]``.

    Each point's weight goes to its floor cell (``cell`` m, x-y); a cell's mass is the sum over it and
    its 8 neighbours. Cells are taken best first; one whose centre lies within ``min_separation`` (x-y)
    of a peak already taken is skipped; a peak's centre is the weighted mean of the points within 1.5
    cells (x-y) of its cell's centre. Peaks come best first; none when every weight is zero."""
    P = np.asarray(points, np.float64)
    w = np.asarray(weights, np.float64).reshape(-1)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) != len(w):
        raise InvalidInputError(f"points must be [R, 3] with one weight each, got {P.shape} and {w.shape}")
    if not (cell > 0 and np.isfinite(cell)):
        raise InvalidInputError(f"cell must be a positive length, got {cell}")
    if np.any(~np.isfinite(w)) or np.any(w < 0) or np.any(~np.isfinite(P)):
        raise InvalidInputError("weights must be finite and non-negative, points finite")
    if count <= 0 or len(P) == 0 or w.sum() <= 0:
        return []
    cells = np.floor(P[:, :2] / cell).astype(np.int64)
    uk, inv = np.unique(cells, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    mass = np.bincount(inv, weights=w, minlength=len(uk))
    keys = _cell_keys(uk)
    order_k = np.argsort(keys)
    sk = keys[order_k]
    nb = np.zeros(len(uk))
    for off in _NEIGHBOURS:
        q = _cell_keys(uk + off)
        pos = np.clip(np.searchsorted(sk, q), 0, len(sk) - 1)
        hit = sk[pos] == q
        nb[hit] += mass[order_k[pos[hit]]]
    out: list[np.ndarray] = []
    for i in np.argsort(-nb, kind="stable"):
        if nb[i] <= 0:
            break
        c = (uk[i] + 0.5) * cell
        if any(np.linalg.norm(c - o[:2]) < min_separation for o in out):
            continue
        near = np.linalg.norm(P[:, :2] - c, axis=1) <= 1.5 * cell
        if w[near].sum() <= 0:
            continue
        out.append(np.average(P[near], axis=0, weights=w[near]))
        if len(out) >= count:
            break
    return out


def ball_region_ids(means: np.ndarray, centre: np.ndarray, radius: float, min_z: float | None = None,
                    valid: np.ndarray | None = None, tree=None) -> np.ndarray:
    """Indices (ascending) of the Gaussians ``means [N, 3]`` within ``radius`` (m) of ``centre`` (above
    ``min_z`` and ``valid`` when given). ``tree``: a ``scipy.spatial.cKDTree`` of ``means`` that
    proposes the candidates (the same answer; on bench home 0, 240k centres, a scan took ~6 ms, the tree ~0.5 ms)."""
    c = np.asarray(centre, np.float64)
    if tree is None:
        ids = np.arange(len(means))
    else:  # a hair wider than the exact test below, which decides
        ids = np.sort(np.asarray(tree.query_ball_point(c, float(radius) * (1 + 1e-9) + 1e-12), np.int64))
    P = np.asarray(means[ids], np.float64)
    m = np.sum((P - c) ** 2, axis=1) <= float(radius) ** 2
    if min_z is not None:
        m &= P[:, 2] > float(min_z)
    if valid is not None:
        m &= np.asarray(valid, bool)[ids]
    return ids[m]


def combined_scores(shares: np.ndarray, priors: np.ndarray, power: float) -> np.ndarray:
    """``shares x priors ** power``, normalised to sum to 1 (uniform when all are zero)."""
    s = np.asarray(shares, np.float64)
    p = np.asarray(priors, np.float64)
    if s.shape != p.shape:
        raise InvalidInputError(f"shares {s.shape} and priors {p.shape} differ")
    if np.any(p < 0) or np.any(s < 0):
        raise InvalidInputError("shares and priors must be non-negative")
    v = s * (p ** float(power) if power else np.ones_like(p))
    t = v.sum()
    return v / t if t > 0 else np.full(len(v), 1.0 / max(len(v), 1))


__all__ = ["attention_peaks", "excess_weights", "ball_region_ids", "combined_scores"]
