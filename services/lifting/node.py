"""Zenoh wiring of the lifting service (no logic here: :class:`services.lifting.worker.LiftingWorker`).

* subscribes ``map.updated`` (:class:`~shared.messages.MapUpdated`, any map): one lifting thread lifts
  that map incrementally, when :class:`~services.lifting.schedule.LiftSchedule` says (a final map at
  once, a live one at most every ``live_interval_s``, or only encoded ahead with ``live`` off); the
  updates that arrive meanwhile coalesce into one pending lift of the newest snapshot, none is lost;
* at start, lifts the maps whose field is missing or stale (updates sent while it was down are gone);
* publishes :class:`~shared.messages.Progress` on ``map.progress`` while lifting;
* answers ``map.score`` (:class:`~shared.messages.ScoreRequest` -> :class:`~shared.messages.ScoreReply`):
  the relevancy of every Gaussian (or of the given stable ids) for a category, with the map's
  encoder; typed errors: ``not_ready`` (map not lifted yet), ``unknown_category``, ``bad_request``
  (ids not in the map, a field lifted with another encoder).

Maps live in ``GSM_MAPS_DIR`` (default ``<GSM_DATA_DIR>/maps``), one directory per map id.
"""

from __future__ import annotations

import logging
import threading

from services.lifting.config import LiftingSettings
from services.lifting.errors import FieldMismatchError, FieldNotFoundError, LiftInputError, LiftingError
from services.lifting.schedule import LiftSchedule
from services.lifting.worker import LiftingWorker
from shared import keys
from shared.encoders import EncoderError, EncoderSettings, UnknownCategoryError
from shared.log import setup_logging
from shared.messages import ErrorCode, MapUpdated, Progress, ScoreReply, ScoreRequest, now_ns
from shared.runtime import ServiceError, Service
from shared.settings import CommonSettings

log = logging.getLogger("gsm.lifting")


class LiftingNode:
    def __init__(self, settings: LiftingSettings | None = None, common: CommonSettings | None = None,
                 encoder_settings: EncoderSettings | None = None, encoder=None):
        self.settings = settings or LiftingSettings()
        self.common = common or CommonSettings()
        self.service = Service("lifting", self.common)
        self._pubs: dict[str, object] = {}
        self._plock = threading.Lock()
        self.schedule = LiftSchedule(self.settings.live, self.settings.live_interval_s)
        self.worker = LiftingWorker(self.common.maps_path, encoder=encoder, encoder_settings=encoder_settings,
                                    settings=self.settings, progress=self._progress)

    def _progress(self, map_id: str, fraction: float, message: str) -> None:
        k = keys.key("map.progress", map_id=map_id)
        with self._plock:
            pub = self._pubs.get(k)
            if pub is None:
                pub = self._pubs[k] = self.service.publisher(k, Progress)
        pub.put(Progress(service="lifting", map_id=map_id, stage="lifting", fraction=float(min(max(fraction, 0), 1)),
                         message=message[:500], stamp_ns=now_ns()))

    def _on_updated(self, msg: MapUpdated) -> None:
        self._request(msg.map_id)

    def _request(self, map_id: str) -> None:
        try:
            self.worker.map_path(map_id)
        except LiftInputError as exc:
            self.service.counters.inc("lift_errors")
            log.warning("update refused", extra={"map_id": map_id, "reason": str(exc)})
            return
        self.schedule.request(map_id, final=self.worker.map_final(map_id))

    def _lifting(self) -> None:
        """The lifting thread: serve the schedule until the service stops."""
        while not self.service.stopping:
            item = self.schedule.next(timeout=0.5)
            if item is None:
                continue
            map_id, action = item
            if action == "encode":
                try:
                    self.worker.encode_ahead(map_id)
                except (LiftingError, EncoderError) as exc:
                    log.warning("encoding ahead failed", extra={"map_id": map_id, "reason": str(exc)})
                continue
            self._lift(map_id)
            self.schedule.lifted(map_id, final=self.worker.map_final(map_id))

    def _lift(self, map_id: str) -> None:
        try:
            self.worker.map_updated(map_id)
            self.service.counters.inc("lifts")
        except (LiftingError, EncoderError) as exc:
            self.service.counters.inc("lift_errors")
            log.warning("lifting failed", extra={"map_id": map_id, "reason": str(exc)})
            self._progress(map_id, 0.0, f"lifting failed: {exc}")

    def _on_score(self, req: ScoreRequest, ctx) -> ScoreReply:
        try:
            scores, enc = self.worker.score(req.map_id, req.query, req.gaussian_ids)
        except FieldNotFoundError as exc:
            raise ServiceError(ErrorCode.not_ready, str(exc)) from None
        except UnknownCategoryError as exc:
            raise ServiceError(ErrorCode.unknown_category, str(exc)) from None
        except (FieldMismatchError, LiftInputError, EncoderError, ValueError) as exc:
            raise ServiceError(ErrorCode.bad_request, str(exc)) from None
        return ScoreReply(map_id=req.map_id, query=req.query, encoder=enc, scores=scores)

    def start(self) -> "LiftingNode":
        svc = self.service.open()
        svc.subscribe(keys.key("map.updated", map_id="*"), MapUpdated, self._on_updated, queue_size=8, name="updated")
        svc.queryable(keys.key("map.score", map_id="*"), ScoreRequest, self._on_score, workers=1, name="score")
        svc.add_health_detail(lambda: {"lifts": self.worker.lifts, "maps_dir": str(self.worker.maps_dir),
                                       "pending": self.schedule.pending(), "coalesced": self.schedule.coalesced})
        self.lifter = threading.Thread(target=self._lifting, name="lifting", daemon=True)
        self.lifter.start()
        svc.on_stopping(self.schedule.close)  # the lift in progress ends, the next one is not started
        svc.on_stop(lambda: self.lifter.join(timeout=self.common.shutdown_grace_s))
        svc.ready()
        self.catch_up = threading.Thread(target=self._catch_up, name="lifting-catch-up", daemon=True)
        self.catch_up.start()
        return self

    def _catch_up(self) -> None:
        """Lift the maps left unlifted or stale while this service was down (restart, crash)."""
        for map_id in self.worker.maps_needing_lift():
            log.info("catching up", extra={"map_id": map_id})
            self._request(map_id)


def main() -> int:
    common = CommonSettings()
    setup_logging(common.log_level, common.log_format, service="lifting")
    node = LiftingNode(common=common)
    node.start()
    return node.service.run()


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
