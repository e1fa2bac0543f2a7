"""Target rules: where the object the goal image shows is (world, m), from the selection and the pose,
and the selection's heuristic confidence.

:class:`VisibleTarget` (the scorer methods): with a well-supported pose
(``RayConfig.target_centre_min_inliers`` PnP inliers) the first surface of the map at the estimated
camera's image centre, reported with the candidate of the goal's category there (within
``target_centre_snap_m``); else the opacity-weighted centroid of the winning region's Gaussians that
the estimated camera sees (the whole region's when it sees fewer than 10; ``pose.target_from_region``);
without a semantic winner (no regions, or a peak region) the attention-weighted point the goal image's
central patches look at. :class:`RegionCentroid` (``no_local``): the winning region's centroid.
"""

from __future__ import annotations

import numpy as np

from services.localization.config import LocalizationSettings
from services.localization.pose import centre_weights, nearest_region, patch_points, target_from_region
from services.localization.refine import centre_surface_point


class RegionCentroid:
    """The winning region's opacity-weighted centroid (no camera to see it with)."""

    def __init__(self, ctx, settings: LocalizationSettings):
        self.ctx, self.settings = ctx, settings

    def target(self, sel, T, sr, patches, K, size, details: dict):
        """(target [3], the winning candidate) of selection ``sel``; ``details["target_rule"]`` says how."""
        W, H = size
        tgt, how = target_from_region(self.ctx.means, self.ctx.opacities, sel.winner.region.gaussian_ids, None, None, W, H)
        details["target_rule"] = how
        return np.asarray(tgt, float), sel.winner


class VisibleTarget(RegionCentroid):
    """The image-centre surface, else the region's part in view, else the gaze point (module docstring)."""

    def target(self, sel, T, sr, patches, K, size, details: dict):
        W, H = size
        winner = sel.winner
        centred = None if sel.snap is None else self.centred(T, K, W, H, details.get("pnp_inliers"),
                                                            [c.region for c in sel.snap])
        if centred is not None:
            (tgt, chosen), how = centred, "image_centre"
            if chosen is not None and chosen.id != winner.region.id:
                details["selected_region_id"] = int(winner.region.id)
                winner = next(c for c in sel.snap if c.region.id == chosen.id)
        elif winner is not None and winner.kind == "semantic":
            tgt, how = target_from_region(self.ctx.means, self.ctx.opacities, winner.region.gaussian_ids, T, K, W, H)
        else:  # no region, or a peak region (a ball around the object, walls and floor included): where the image looks
            tgt, how = gaze_point(sr, patches, T), "gaze_point"
        details["target_rule"] = how
        return np.asarray(tgt, float), winner

    def centred(self, T: np.ndarray, K: np.ndarray, W: int, H: int, inliers: int | None, regions):
        """(target, region or None) when the estimated goal camera ``T`` is well supported
        (``RayConfig.target_centre_min_inliers``): the first surface at its image centre and the region
        of ``regions`` (candidates of the goal's category) there, if one comes within
        ``target_centre_snap_m``; else None (off, a weak pose, nothing seen there)."""
        rc = self.settings.rays
        if rc.target_centre_min_inliers is None or inliers is None or inliers < rc.target_centre_min_inliers:
            return None
        p = centre_surface_point(self.ctx.gmap, T, K, W, H, rc.target_centre_window)
        if p is None:
            return None
        i = nearest_region(p, self.ctx.means, [r.gaussian_ids for r in regions], rc.target_centre_snap_m)
        return p, (None if i is None else regions[i])


def gaze_point(sr, patches, T: np.ndarray) -> np.ndarray:
    """Where the goal image's central patches look: attention-weighted points of the patches, weighted
    by a Gaussian of their distance to the image centre (those in front of the camera ``T``)."""
    X, conf = patch_points(sr)
    w = conf * centre_weights(patches.bearings, 0.25)
    front = ((X - T[:3, 3]) @ T[:3, 2]) > 0.1
    if np.any(front):
        X, w = X[front], w[front]
    return np.average(X, axis=0, weights=w + 1e-12)


def heuristic_confidence(winner, sr) -> float:
    """The selection's confidence in [0, 1]: the winner's selection score (1 when none scored it) times
    its mean semantic score (a semantic region, clipped to [0, 1]) or its prior (a peak region);
    without a winner, how concentrated the dense pass's top rays are (share of the score in the top 1 %)."""
    if winner is None:
        s = np.sort(sr.scores)[::-1]
        k = max(1, len(s) // 100)
        return float(np.clip(float(s[:k].sum() / max(s.sum(), 1e-12)), 0.0, 1.0))
    share = 1.0 if winner.score is None else winner.score
    factor = float(np.clip(winner.region.mean_score, 0.0, 1.0)) if winner.kind == "semantic" else float(winner.prior)
    return float(np.clip(share * factor, 0.0, 1.0))
