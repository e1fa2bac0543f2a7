"""The pose stages: the goal camera from the scorer's dense rays (:class:`RayPose`: PnP on the
attention or the 6DGS line intersection, then the view passes), or, without local scoring, a camera
that looks at the target from the robot's side (:class:`SideViewPose`)."""

from __future__ import annotations

import numpy as np
import torch

from services.localization.config import LocalizationSettings
from services.localization.errors import DegenerateRaysError
from services.localization.interface import Timer
from services.localization.pose import (
    camera_centre, orientation_from_correspondences, orientation_from_mean_direction, pnp_from_attention, pose_matrix,
    score_rays, target_from_region,
)
from services.localization.raypass import RayScoring
from services.localization.rays import RaySet, rays_toward
from services.localization.refine import visible_gaussians
from services.localization.upright import UprightRule
from shared.geometry import look_at

#: the ``no_local`` camera: this far (m, horizontally) from the region centre, at this height (m):
#: the middle of the IIN goal-image statistics (0.5-2.0 m away, 0.78-1.56 m high)
NO_LOCAL_DISTANCE_M = 1.25
NO_LOCAL_HEIGHT_M = 1.17


class RayPose:
    """Dense rays from a pool of Gaussians -> the goal camera (``RayConfig``: ``pose_solver`` pnp or
    rays, ``view_passes``)."""

    def __init__(self, ctx, settings: LocalizationSettings, scoring: RayScoring):
        self.ctx, self.settings, self.scoring = ctx, settings, scoring

    def locate(self, goal, sel):
        """The goal camera of ``goal`` (``selection.Goal``) from the dense pass over ``sel.pool``; its
        info goes into ``goal.details``. Returns (T world_from_camera 4x4, scored rays, patches)."""
        net, patches, q = goal.queries()
        must_see = None if sel.winner is None else sel.winner.region.centroid
        T, sr, info = self.pose(goal.timer, net, q, patches, sel.pool, self.scoring.dense_rng(sel.pool), goal.compute,
                                must_see, goal.size)
        goal.details.update(info)
        return T, sr, patches

    def pose(self, timer: Timer, net, q, patches, pool: np.ndarray, rng: np.random.Generator, compute: dict,
             must_see: np.ndarray | None = None, image_size: tuple[int, int] | None = None,
             n_rays: int | None = None, quick: bool = False):
        """Dense rays from ``pool`` (``n_rays``, default ``RayConfig.dense_rays``) -> PnP on their
        attention, then the view passes (:meth:`view_passes`, when ``image_size`` (W, H) is given); or,
        for the ``rays`` solver or when PnP finds no pose, camera centre (+ re-cast rounds) -> rotation.
        ``quick``: PnP with one RANSAC threshold (the middle one) and ``RayConfig.verify_pnp_iterations``,
        no view passes (a verification pose). Returns (T world_from_camera 4x4, scored rays, info)."""
        rc = self.settings.rays
        sc = self.scoring
        src = self.ctx.ray_source()
        gf = sc.gaussian_features
        with timer.stage("dense_rays"):
            rays = sc.sample(pool, rc.dense_rays if n_rays is None else int(n_rays), rng)
            if len(rays) < 2:
                raise DegenerateRaysError("the winning region casts no rays (no valid Gaussians)")
            sr = score_rays(net, q, rays, gf, keep_attention=True, keys=sc.keys(net, rays))
            compute["rays_scored"] = compute.get("rays_scored", 0) + len(rays)
        if rc.pose_solver == "pnp":
            with timer.stage("pnp"):
                try:
                    T, out = self.pnp(sr, patches, must_see, image_size, quick)
                except DegenerateRaysError as exc:
                    compute["pnp_fallback"] = 1
                    fallback_reason = str(exc)
                    out = None
            if out is not None:
                if quick or image_size is None:
                    return T, sr, out
                return self.view_passes(timer, net, q, patches, T, sr, out, compute, must_see, image_size)
        with timer.stage("triangulate"):
            centre, idx = camera_centre(sr, rc.top_k, rc.robust_iters)
        for _ in range(rc.recast_rounds):
            with timer.stage("recast"):
                pv = pool[src.valid[pool]]
                gid = rng.choice(pv, size=rc.recast_rays, replace=pv.size < rc.recast_rays)
                tgt = centre[None, :] + rng.normal(scale=rc.recast_spread, size=(len(gid), 3))
                extra = rays_toward(src, gid, tgt, max_offset=rc.max_offset)
                if len(extra) == 0:
                    break
                both = RaySet.concat([rays, extra])
                sr2 = score_rays(net, q, both, gf, keep_attention=True, keys=sc.keys(net, both))
                compute["rays_scored"] += len(both)
                try:
                    centre2, idx2 = camera_centre(sr2, rc.top_k, rc.robust_iters)
                except DegenerateRaysError:
                    break
                rays, sr, centre, idx = both, sr2, centre2, idx2
        with timer.stage("orientation"):
            up = None
            if rc.up_source == "network":
                with torch.no_grad():
                    up = net.up(q)[0].numpy().astype(np.float64)
            how = rc.orientation
            try:
                if rc.orientation == "correspondence":
                    R = orientation_from_correspondences(centre, sr, patches.bearings.astype(np.float64), up)
                else:
                    R = orientation_from_mean_direction(centre, sr, idx, up)
            except DegenerateRaysError:
                how = "mean_direction"
                R = orientation_from_mean_direction(centre, sr, idx, up)
        info = {"pose_solver": "rays", "orientation": how, "top_rays": int(len(idx))}
        if rc.pose_solver == "pnp":
            info["pnp_fallback"] = fallback_reason
        return pose_matrix(R, centre), sr, info

    def pnp(self, sr, patches, must_see, image_size, quick: bool = False) -> tuple[np.ndarray, dict]:
        """The goal camera by PnP on ``sr``'s attention (``pose.pnp_from_attention`` with ``RayConfig``'s
        settings: ``pnp_threshold_cells``, then ``pnp_retry_threshold_cells`` if those find no pose);
        ``quick``: one RANSAC threshold (the middle one), ``verify_pnp_iterations``, no retry.
        Returns (T, info for ``details``); :class:`DegenerateRaysError` when PnP finds no pose."""
        rc = self.settings.rays
        cell = float(np.median(np.diff(patches.xs))) if len(patches.xs) > 1 else 16.0
        thr = rc.pnp_threshold_cells
        tries = [(sorted(thr)[len(thr) // 2],)] if quick else [thr] + ([rc.pnp_retry_threshold_cells]
                                                                       if rc.pnp_retry_threshold_cells else [])
        for k, t in enumerate(tries):
            try:
                T, info = pnp_from_attention(sr, patches.pixels, patches.K, cell_px=cell, threshold_cells=t,
                                             min_inliers=rc.pnp_min_inliers, top_m=rc.pnp_top_m,
                                             seed=self.settings.localizer.seed,
                                             min_conf_quantile=rc.pnp_min_conf_quantile, must_see=must_see,
                                             image_size=image_size, upright=self.upright_rule(),
                                             iterations=rc.verify_pnp_iterations if quick else rc.pnp_ransac_iterations,
                                             solver=rc.pnp_ransac_solver, ransac=rc.pnp_ransac,
                                             height_band=self.height_band())
                break
            except DegenerateRaysError:
                if k == len(tries) - 1:
                    raise
        return T, {"pose_solver": "pnp", "pnp_inliers": info["inliers"], "pnp_threshold_cells": info["threshold_cells"],
                   "pnp_in_height_band": info["in_height_band"]}

    def view_passes(self, timer: Timer, net, q, patches, T: np.ndarray, sr, info: dict, compute: dict,
                    must_see, image_size):
        """``RayConfig.view_passes`` rounds of re-posing (beyond the paper; docs/localization.md): rays
        from the Gaussians the current pose ``T`` sees (``refine.visible_gaussians``), scored, PnP again
        with the same rules; the new pose replaces the old unless the PnP fails (then the rounds stop).
        Returns (T, sr, info) of the last pose; ``info["view_passes"]`` lists each round's Gaussians in
        view, inliers and camera move (m)."""
        rc = self.settings.rays
        sc = self.scoring
        W, H = image_size
        rounds, first = [], info["pnp_inliers"]
        for _ in range(rc.view_passes):
            with timer.stage("view_pass"):
                seen = visible_gaussians(self.ctx.gmap, T, patches.K, W, H, max_depth=rc.view_max_depth_m,
                                         long_side=rc.view_render_px, depth_tol=rc.view_depth_tol_m)
                row = {"gaussians": int(seen.size)}
                rounds.append(row)
                rays = sc.sample(seen, rc.view_rays, sc.dense_rng(seen))
                if len(rays) < rc.pnp_min_inliers:
                    row["result"] = "too few Gaussians in view"
                    break
                sr2 = score_rays(net, q, rays, sc.gaussian_features, keep_attention=True, keys=sc.keys(net, rays))
                compute["rays_scored"] = compute.get("rays_scored", 0) + len(rays)
                try:
                    T2, info2 = self.pnp(sr2, patches, must_see, image_size)
                except DegenerateRaysError as exc:
                    row["result"] = f"kept the previous pose: {exc}"
                    break
            row.update(inliers=info2["pnp_inliers"], moved_m=round(float(np.linalg.norm(T2[:3, 3] - T[:3, 3])), 3))
            T, sr, info = T2, sr2, info2
        return T, sr, ({**info, "view_passes": rounds, "pnp_inliers_region": first} if rounds else info)

    def height_band(self) -> tuple[float, float] | None:
        """World z range of plausible goal cameras: ``RayConfig.camera_height_range_m`` above the map's
        floor (None without a range or a floor)."""
        r = self.settings.rays.camera_height_range_m
        f = None if r is None else self.ctx.floor_z
        return None if f is None else (f + r[0], f + r[1])

    def upright_rule(self) -> UprightRule | None:
        rc = self.settings.rays
        return UprightRule(rc.upright_min_support, rc.upright_max_free_roll_deg) if rc.pnp_upright else None


class SideViewPose:
    """``no_local``: no network; a camera that looks at the winning region from the robot's side."""

    def __init__(self, ctx, settings: LocalizationSettings, scoring: RayScoring | None = None):
        self.ctx = ctx

    def locate(self, goal, sel):
        with goal.timer.stage("pose"):
            W, H = goal.size
            tgt, _ = target_from_region(self.ctx.means, self.ctx.opacities, sel.winner.region.gaussian_ids, None, None,
                                        W, H)
            return side_view(self.ctx, tgt, goal.robot_xy), None, None


def side_view(ctx, target: np.ndarray, rxy: np.ndarray | None) -> np.ndarray:
    """The ``no_local`` goal camera (world_from_camera 4x4): ``NO_LOCAL_DISTANCE_M`` from ``target`` [3]
    toward the robot's floor position ``rxy`` [2] (else toward the nearest keyframe camera: the side
    the map was observed from) at ``NO_LOCAL_HEIGHT_M``, looking at it."""
    t = np.asarray(target, float)
    if rxy is not None:
        side = np.asarray(rxy, float) - t[:2]
    else:
        cams = ctx.cameras()
        if cams:
            cc = np.stack([c.centre for c in cams])
            side = cc[int(np.argmin(np.linalg.norm(cc[:, :2] - t[:2], axis=1))), :2] - t[:2]
        else:
            side = np.array([1.0, 0.0])
    n = np.linalg.norm(side)
    side = side / n if n > 1e-6 else np.array([1.0, 0.0])
    eye = np.array([t[0] + NO_LOCAL_DISTANCE_M * side[0], t[1] + NO_LOCAL_DISTANCE_M * side[1], NO_LOCAL_HEIGHT_M])
    return look_at(eye, t)
