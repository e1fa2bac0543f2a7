"""The GauScoreMap localizer (paper §3.3-3.4) as a composition of stages, and the render-and-match refinement.

:class:`StagedLocalizer` runs, for one goal image: the goal's category (the caller's, else the
encoder's classification) -> a **selection** stage (:mod:`.selection`: which candidate region the
image shows, and the pool of Gaussians around it) -> a **pose** stage (:mod:`.pose_stages`: the goal
camera from the scorer's dense rays, PnP or the 6DGS line intersection, then the view passes; or a
camera looking from the robot's side) -> a **target** rule (:mod:`.target`) -> the selection's
heuristic confidence -> :class:`~.interface.Estimate`. Which stages a method name runs, and the final
stages after it (render-and-match refinement, :class:`RefinedLocalizer`; the keyframe-matching pose,
:mod:`.keyframe_pose`), is the one table of :mod:`.methods`; the settings presets ``paper`` and
``default`` are in :mod:`.config` (docs/localization.md, "Presets and stages").

The target (:mod:`.target`): with a well-supported pose (``RayConfig.target_centre_min_inliers`` PnP
inliers, the default) the map's first surface at the estimated camera's image centre; else the
opacity-weighted centroid of the winning region's Gaussians that the estimated camera sees (the
whole region's when it sees fewer than 10); without a semantic region (``no_global``, a peak region)
the attention-weighted point the goal image's central patches look at.

Confidence here: the winner's selection score (its share of the goal image's attention in the sparse
pass, x prior in the open selection; 1 when nothing scored it) times its mean semantic score clipped to
[0, 1] (a peak region: its prior); the service replaces it with a calibrated probability
(:mod:`.confidence`) and keeps it as ``details["confidence"]["heuristic"]``. A goal image of unknown
field of view: ``hfov_deg=None`` is ``DEFAULT_HFOV_DEG`` here; the service estimates it instead
(:mod:`.focal`).
"""

from __future__ import annotations

import time

import numpy as np

from services.localization.backbone import check_goal_rgb
from services.localization.config import REFINE_SUFFIX, LocalizationSettings
from services.localization.goal import goal_classification, goal_intrinsics, robot_xy
from services.localization.interface import Estimate, Localizer, Timer
from services.localization.raypass import RayScoring
from services.localization.refine import refine_pose
from services.localization.selection import Goal, SelectionStage
from services.localization.target import RegionCentroid, heuristic_confidence


class StagedLocalizer(Localizer):
    """A selection stage, a pose stage and a target rule on the map ``ctx``
    (:class:`~services.localization.mapstate.MapContext`), reported under ``method``. ``scoring``: the
    map's ray scorer the stages share (None for a composition that uses no network)."""

    def __init__(self, method: str, ctx, encoder, settings: LocalizationSettings, *, selection: SelectionStage,
                 pose, target: RegionCentroid, scoring: RayScoring | None = None):
        self.method, self.ctx, self.encoder, self.settings = method, ctx, encoder, settings
        self.selection, self.pose, self.target, self.scoring = selection, pose, target, scoring

    def localize(self, goal_rgb, category=None, robot_pose=None, hfov_deg=None, *, oracle_position=None) -> Estimate:
        timer = Timer()
        rgb = check_goal_rgb(goal_rgb)
        K = goal_intrinsics(rgb, hfov_deg)
        goal = Goal(rgb, K, None, category, robot_xy(robot_pose), oracle_position,
                    np.random.default_rng(self.settings.localizer.seed), timer, scoring=self.scoring)
        self.selection.check(goal)
        with timer.stage("category"):
            goal.classification = goal_classification(self.encoder, rgb, category)
        W = rgb.shape[1]
        goal.details.update({"category_source": goal.classification.source,
                             "hfov_deg": float(np.degrees(2 * np.arctan(W / (2 * K[0, 0]))))})
        sel = self.selection.select(goal)
        T, sr, patches = self.pose.locate(goal, sel)
        with timer.stage("target"):
            tgt, winner = self.target.target(sel, T, sr, patches, K, goal.size, goal.details)
        return Estimate(
            method=self.method, category=sel.category, world_from_camera=T, target_position=tgt,
            confidence=heuristic_confidence(winner, sr), region_id=None if winner is None else int(winner.region.id),
            candidates=[c.to_score() for c in sel.candidates], timings_ms=timer.total(), compute=goal.compute,
            details=goal.details, semantic_scores=sel.semantic_scores,
            geometric_scores=None if sr is None else self.scoring.per_gaussian(sr),
            correspondences=None if sr is None else self.scoring.correspondences(sr, patches),
            goal_descriptor=None if patches is None else patches.descriptor())


class RefinedLocalizer(Localizer):
    """Any localizer followed by the render-and-match refinement (:func:`services.localization.refine.refine_pose`):
    the map is rendered at the estimated goal camera, the goal image matched to the render with local
    features, and PnP on the rendered depth corrects the pose (``RefineConfig``: a correction needs
    ``min_inliers``, moves the camera less than ``max_correction_m`` and must lower the inliers' median
    reprojection error below ``min_improvement`` x the current pose's, else the estimate stands).
    The target position is the base method's. ``details["refine"]`` says what happened, the timings
    get a ``refine`` stage."""

    def __init__(self, base: Localizer, ctx, settings: LocalizationSettings | None = None, method: str | None = None):
        self.base = base
        self.ctx = ctx
        self.settings = settings or ctx.settings
        self.method = method or f"{base.method}{REFINE_SUFFIX}"

    def localize(self, goal_rgb, category=None, robot_pose=None, hfov_deg=None, *, oracle_position=None) -> Estimate:
        est = self.base.localize(goal_rgb, category, robot_pose, hfov_deg, oracle_position=oracle_position)
        return self.refine_estimate(est, goal_rgb, hfov_deg)

    def refine_estimate(self, est: Estimate, goal_rgb, hfov_deg=None) -> Estimate:
        """``est`` (the base method's estimate of ``goal_rgb``) refined in place."""
        rgb = check_goal_rgb(goal_rgb)
        K = goal_intrinsics(rgb, hfov_deg)
        t = time.perf_counter()
        T, info = refine_pose(self.ctx.gmap, rgb, K, est.world_from_camera, self.settings.refine)
        ms = (time.perf_counter() - t) * 1e3
        est.timings_ms["refine"] = ms
        est.timings_ms["total"] = est.timings_ms.get("total", 0.0) + ms
        est.details["refine"] = info
        est.details["unrefined_world_from_camera"] = np.asarray(est.world_from_camera, float).copy()
        est.compute["refine_accepted"] = int(info.get("accepted", 0))
        est.world_from_camera = T
        est.method = self.method
        return est
