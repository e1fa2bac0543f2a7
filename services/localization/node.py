"""Zenoh wiring of the localization service (no logic here: :class:`services.localization.service.LocalizationService`).

Service ``localization`` (``shared.runtime.Service``), keys from ``shared.keys``:

* answers ``map/<id>/localize`` (:class:`~shared.messages.GoalQuery` -> :class:`~shared.messages.TargetEstimate`)
  for any map in ``GSM_MAPS_DIR`` (default ``<GSM_DATA_DIR>/maps``); typed errors:
  ``not_found`` (no such map), ``not_ready`` (not lifted / not trained yet), ``unknown_category``,
  ``unreadable_image``, ``bad_request`` (unknown method, bad map id, a map id that disagrees with the key,
  ``gt_region`` without ``oracle_position``); ``oracle_position`` is read by ``gt_region`` only;
* answers ``map/<id>/image/scores`` (:class:`~shared.messages.ImageRequest` -> :class:`~shared.messages.ImageReply`
  PNG): the last goal's semantic and geometric scores from above;
* subscribes ``map/*/updated`` and ``map/*/progress``: a map whose mapping and lifting are done (for
  its current version) gets its scorer fine-tuned once, in the background; publishes
  :class:`~shared.messages.Progress` (stage ``training``) on ``map/<id>/progress`` meanwhile.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any

from services.localization.config import LocalizationSettings
from services.localization.errors import LocalizationError
from services.localization.service import LocalizationService, error_code
from shared import events, keys
from shared.log import setup_logging
from shared.messages import (
    Candidate, ErrorCode, GoalQuery, ImageReply, ImageRequest, MapUpdated, Pose, Progress, TargetEstimate, now_ns,
)
from shared.runtime import Service, ServiceError
from shared.settings import CommonSettings

log = logging.getLogger("gsm.localization")


def estimate_message(req: GoalQuery, est) -> TargetEstimate:
    return TargetEstimate(
        request_id=req.request_id, map_id=req.map_id, method=est.method, category=est.category,
        goal_camera=Pose.from_matrix(est.world_from_camera), target_position=[float(v) for v in est.target_position],
        confidence=float(min(max(est.confidence, 0.0), 1.0)), region_id=est.region_id,
        confidence_reason=(est.details.get("confidence") or {}).get("reason"),
        hfov_deg=(est.details.get("focal") or {}).get("hfov_deg"), hfov_source=(est.details.get("focal") or {}).get("source"),
        candidates=[Candidate(region_id=int(c.region_id), centroid=[float(v) for v in c.centroid],
                              extent=[float(v) for v in c.extent], n_gaussians=int(c.n_gaussians),
                              semantic_score=float(c.semantic_score),
                              geometric_score=None if c.geometric_score is None else float(c.geometric_score),
                              category=c.category, kind=c.kind)
                    for c in est.candidates],
        timings_ms={k: float(v) for k, v in est.timings_ms.items()})


class LocalizationNode:
    def __init__(self, settings: LocalizationSettings | None = None, common: CommonSettings | None = None,
                 encoder_settings=None, text_encoder=None, backbone=None, maps_dir: str | Path | None = None):
        self.settings = settings or LocalizationSettings()
        self.common = common or CommonSettings()
        if maps_dir is None:
            maps_dir = self.common.maps_path
        self.service = Service("localization", self.common)
        self._pubs: dict[str, Any] = {}
        self._plock = threading.Lock()
        self.core = LocalizationService(maps_dir, self.settings, encoder_settings=encoder_settings,
                                        text_encoder=text_encoder, backbone=backbone, progress=self._progress)

    # ---------------------------------------------------------------------------------- progress
    def _progress(self, map_id: str, fraction: float, message: str) -> None:
        if self.service.session is None:
            return
        try:
            k = keys.key("map.progress", map_id=map_id)
        except ValueError:
            return
        with self._plock:
            pub = self._pubs.get(k)
            if pub is None:
                pub = self._pubs[k] = self.service.publisher(k, Progress, block=False)
        pub.put(Progress(service="localization", map_id=map_id, stage="training",
                         fraction=float(min(max(fraction, 0.0), 1.0)), message=message[:500], stamp_ns=now_ns()))

    def _on_updated(self, msg: MapUpdated) -> None:
        if self.core.on_map_event(msg.map_id):
            self.service.counters.inc("trainings_started")

    def _on_progress(self, msg: Progress) -> None:
        # lifting (or mapping) finished a pass: the map may now be due for training
        if msg.map_id and msg.stage in ("lifting", "mapping") and msg.fraction >= 1.0:
            if self.core.on_map_event(msg.map_id):
                self.service.counters.inc("trainings_started")

    # ---------------------------------------------------------------------------------- queries
    @staticmethod
    def _check_key(map_id: str, ctx) -> None:
        try:
            f = keys.fields_of("map.localize", ctx.key_expr) if ctx.key_expr.endswith("/localize") else \
                keys.fields_of("map.image", ctx.key_expr)
        except ValueError:
            return
        if f.get("map_id") not in (None, "*", map_id):
            raise ServiceError(ErrorCode.bad_request, f"request for map {map_id!r} sent to the key of {f['map_id']!r}")

    def _on_localize(self, req: GoalQuery, ctx) -> TargetEstimate:
        self._check_key(req.map_id, ctx)
        if req.oracle_position is not None and not self.common.evaluation:
            # ground truth has no place in a robot's request: only an evaluation deployment takes it
            raise ServiceError(ErrorCode.bad_request, "oracle_position is evaluation ground truth and this "
                                                      "deployment is not an evaluation (GSM_EVALUATION=false)")
        try:
            est = self.core.localize_query(req)  # oracle_position is read by gt_region only (evaluation)
        except LocalizationError as exc:
            self.service.counters.inc(f"localize.{exc.code}")
            raise ServiceError(ErrorCode(error_code(exc)), str(exc)) from None
        self.service.counters.inc(f"localize.ok.{est.method}")
        return estimate_message(req, est)

    def _on_image(self, req: ImageRequest, ctx) -> ImageReply:
        self._check_key(req.map_id, ctx)
        if req.kind != "scores":
            raise ServiceError(ErrorCode.bad_request, f"localization draws 'scores' pictures, not {req.kind!r}")
        try:
            png = self.core.scores_png(req.map_id)
        except LocalizationError as exc:
            raise ServiceError(ErrorCode(error_code(exc)), str(exc)) from None
        import cv2
        import numpy as np

        img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
        return ImageReply(png=png, width=int(img.shape[1]), height=int(img.shape[0]))

    # ---------------------------------------------------------------------------------- lifecycle
    def start(self) -> "LocalizationNode":
        svc = self.service.open()
        svc.subscribe(keys.key("map.updated", map_id="*"), MapUpdated, self._on_updated, queue_size=16, name="updated")
        svc.subscribe(keys.key("map.progress", map_id="*"), Progress, self._on_progress, queue_size=64, name="progress")
        svc.queryable(keys.key("map.localize", map_id="*"), GoalQuery, events.announcing_goals(svc, self._on_localize),
                      workers=1, name="localize")  # each answer also on map.localized
        svc.queryable(keys.key("map.image", map_id="*", kind="scores"), ImageRequest, self._on_image, workers=1,
                      name="image-scores")
        svc.add_health_detail(lambda: {"maps_dir": str(self.core.maps_dir), "training": self.core.training_active(),
                                       "trainings": self.core.trainings, "localizations": self.core.localizations})
        svc.on_stop(self.core.close)
        svc.ready()
        # maps that became ready while no localization node ran
        threading.Thread(target=self.core.scan, name="localization-scan", daemon=True).start()
        return self

    def close(self) -> None:
        self.service.shutdown()


def main() -> int:
    """``gsm node localization``: serve until SIGTERM / SIGINT."""
    common = CommonSettings()
    setup_logging(common.log_level, common.log_format, service="localization")
    node = LocalizationNode(LocalizationSettings(), common)
    node.start()
    return node.service.run()


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
