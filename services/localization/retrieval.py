"""The retrieval floor every localizer must clear (:class:`RetrievalLocalizer`): the keyframe whose
global descriptor (the L2-normalised mean of its backbone patch tokens) is nearest to the goal image's;
its pose is the answer. It counts its work per goal in ``Estimate.compute`` (descriptor comparisons)."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from services.localization.backbone import check_goal_rgb
from services.localization.candidates import candidate_list, global_regions
from services.localization.config import LocalizationSettings
from services.localization.errors import NoCandidatesError
from services.localization.goal import goal_category, goal_intrinsics
from services.localization.interface import Estimate, Localizer, Timer
from services.localization.pose import target_from_region
from services.localization.rays import CameraView, visible_mask

RETRIEVAL_ARTIFACT = "localization/retrieval.npz"


class RetrievalLocalizer(Localizer):
    method = "retrieval"

    def __init__(self, ctx, text_encoder, backbone, settings: LocalizationSettings | None = None):
        self.ctx = ctx
        self.encoder = text_encoder
        self.backbone = backbone
        self.settings = settings or ctx.settings

    def descriptors(self) -> tuple[np.ndarray, np.ndarray]:
        """(keyframe ids [M], unit descriptors [M, C]) of the map: the artifact written at training time
        when its backbone matches, else computed once from the keyframes (cached)."""
        def make():
            md = self.ctx.md
            if md.has_artifact(RETRIEVAL_ARTIFACT):
                a = md.read_artifact_npz(RETRIEVAL_ARTIFACT)
                if str(a.get("backbone", "")) == _ident_str(self.backbone.identity) and \
                        int(a.get("map_version", -1)) == self.ctx.version and \
                        len(a["keyframe_ids"]) == len(a["descriptors"]):
                    return a["keyframe_ids"].astype(np.int64), a["descriptors"].astype(np.float32)
            ids, D = [], []
            for info in self.ctx.keyframe_infos:
                kf = info.load()
                ids.append(kf.id)
                D.append(self.backbone.patches(kf.rgb, kf.K, self.settings.scorer.keyframe_long_side).descriptor())
            if not ids:
                raise NoCandidatesError(f"map {self.ctx.map_id!r} has no keyframes")
            return np.asarray(ids, np.int64), np.stack(D).astype(np.float32)

        return self.ctx.cached(f"retrieval:{_ident_str(self.backbone.identity)}", make)

    def localize(self, goal_rgb, category=None, robot_pose=None, hfov_deg=None, *, oracle_position=None) -> Estimate:
        timer = Timer()
        rgb = check_goal_rgb(goal_rgb)
        K = goal_intrinsics(rgb, hfov_deg)
        H, W = rgb.shape[:2]
        with timer.stage("category"):
            cat, cat_src = goal_category(self.encoder, rgb, category)
        with timer.stage("keyframe_descriptors"):
            ids, D = self.descriptors()
        with timer.stage("goal_descriptor"):
            g = self.backbone.patches(rgb, K, self.settings.scorer.goal_long_side).descriptor()
        with timer.stage("nearest"):
            sim = D @ g
            j = int(np.argmax(sim))
        kf = self.ctx.md.keyframe(int(ids[j]))
        T = kf.world_from_camera.copy()
        details: dict[str, Any] = {"category_source": cat_src, "keyframe": int(ids[j]), "similarity": float(sim[j])}
        regions, s, rid = [], None, None
        with timer.stage("target"):
            tgt = None
            try:
                s, gres = global_regions(self.ctx, self.encoder, cat, self.settings.global_scoring)
                regions = gres.regions
            except Exception as exc:  # noqa: BLE001 - no lifted field: the target comes from the depth below
                details["regions_unavailable"] = f"{type(exc).__name__}: {exc}"
            if regions:
                cam = CameraView(T, kf.K, kf.width, kf.height, kf.depth)
                seen = [(int(visible_mask(self.ctx.means[r.gaussian_ids], cam).sum()), r) for r in regions]
                n, best = max(seen, key=lambda t: t[0])
                if n > 0:
                    tgt, rule = target_from_region(self.ctx.means, self.ctx.opacities, best.gaussian_ids, T, K, W, H)
                    rid = int(best.id)
                    details["target_rule"] = "region_seen_by_keyframe"
            if tgt is None:
                tgt = _centre_point(kf)
                details["target_rule"] = "keyframe_centre_depth"
        second = float(np.partition(sim, -2)[-2]) if len(sim) > 1 else -1.0
        conf = float(np.clip(0.5 + 5.0 * (float(sim[j]) - second), 0.0, 1.0))
        return Estimate(method=self.method, category=cat, world_from_camera=T, target_position=np.asarray(tgt, float),
                        confidence=conf, region_id=rid, candidates=candidate_list(regions), timings_ms=timer.total(),
                        compute={"descriptor_comparisons": int(len(ids)), "images_encoded": 1}, details=details,
                        semantic_scores=s)


def _ident_str(ident: dict) -> str:
    return json.dumps(ident, sort_keys=True, default=str)


def _centre_point(kf) -> np.ndarray:
    """The world point at the median valid depth of the keyframe's central ninth."""
    H, W = kf.depth.shape
    c = kf.depth[H // 3: 2 * H // 3, W // 3: 2 * W // 3]
    z = c[np.isfinite(c) & (c > 0)]
    d = float(np.median(z)) if z.size else 1.5
    ray = np.array([((W - 1) / 2 - kf.K[0, 2]) / kf.K[0, 0], ((H - 1) / 2 - kf.K[1, 2]) / kf.K[1, 1], 1.0]) * d
    return kf.world_from_camera[:3, :3] @ ray + kf.world_from_camera[:3, 3]


def write_retrieval_artifact(md, keyframe_ids, descriptors, backbone_identity: dict, map_version: int) -> None:
    md.write_artifact_npz(RETRIEVAL_ARTIFACT, keyframe_ids=np.asarray(keyframe_ids, np.int64),
                          descriptors=np.asarray(descriptors, np.float32), backbone=np.array(_ident_str(backbone_identity)),
                          map_version=np.array(int(map_version)))


__all__ = ["RetrievalLocalizer", "write_retrieval_artifact", "RETRIEVAL_ARTIFACT"]
