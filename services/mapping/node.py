"""Zenoh wiring of the mapping service (no logic here: see ``live.py`` and ``mapper.py``).

* subscribes to ``robot.rgbd`` (:class:`~shared.messages.RgbdFrame`) of ``GSM_ROBOT_ID``; the
  runtime's bounded queue (``GSM_MAPPING_QUEUE_SIZE``) drops the oldest frame when full and counts
  it; a full fusion queue drops and counts too; rejected frames are counted by reason;
* publishes :class:`~shared.messages.Progress` (stage ``mapping``) after every fused keyframe and
  :class:`~shared.messages.MapUpdated` after every snapshot (``gaussians.ply`` on disk changed);
* answers ``map.info`` (MapInfo), ``maps.list`` (MapList), ``map.render`` (RenderReply: colour,
  depth, alpha at a pose), ``map.gaussians`` (GaussianSet, optionally a box / a cap) and
  ``map.finalize`` (the robot is done exploring: close the last submap, snapshot with mapping status
  ``done``; the map freezes once the frames received before the request are handled, later frames
  are counted, not fused);
* the map lives in ``<GSM_MAPS_DIR>/<GSM_MAP_ID>``; on start it restarts from the last snapshot (and
  fuses keyframes stored after it); on SIGTERM it drains briefly, then snapshots.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from shared import keys, robotid
from shared.log import setup_logging
from shared.messages import (
    Empty,
    ErrorCode,
    GaussianSet,
    MapInfo,
    MapList,
    MapRequest,
    MapStage,
    MapStatus,
    MapUpdated,
    Progress,
    RenderReply,
    RenderRequest,
    RgbdFrame,
)
from shared.runtime import QueryContext, Service, ServiceError
from shared.settings import CommonSettings

from .config import MappingConfig
from .frames import MapFrame
from .live import LiveEvent, LiveMapper

log = logging.getLogger("gsm.mapping")

_STAGE = {"absent": MapStage.empty, "running": MapStage.running, "done": MapStage.ready,
          "failed": MapStage.failed, "stale": MapStage.empty, "interrupted": MapStage.failed}


class MappingNode:
    def __init__(self, cfg: MappingConfig | None = None, common: CommonSettings | None = None):
        self.cfg = cfg or MappingConfig()
        self.common = common or CommonSettings()
        self.map_id = keys.check_chunk(self.common.map_id, "map_id")
        self.robot_id = keys.check_chunk(self.common.robot_id, "robot_id")
        self.map_dir = self.common.maps_path / self.map_id
        self.service = Service("mapping", self.common)
        self.live: LiveMapper | None = None
        self._pub_updated = None
        self._pub_progress = None
        self._claims: robotid.RobotClaims | None = None
        # finalize keeps the frames received before the request (they may still wait in the
        # subscription's queue while fusion is busy): the map freezes once that many were handled
        self._fin_lock = threading.Lock()
        self._frames_handled = 0
        self._finalize_at: int | None = None

    # ---- wiring -------------------------------------------------------------------------------
    def start(self) -> "MappingNode":
        # restore (and re-fuse) before going on the bus: once alive, every query is served
        self.live = LiveMapper(self.map_dir, self.map_id, self.cfg, on_event=self._on_event)
        svc = self.service.open()
        self._pub_updated = svc.publisher(keys.key("map.updated", map_id=self.map_id), MapUpdated)
        self._pub_progress = svc.publisher(keys.key("map.progress", map_id=self.map_id), Progress, block=False)
        # two sessions claiming this robot id: refuse its frames rather than merge two robots (shared.robotid)
        self._claims = robotid.RobotClaims.watch(svc.session, self.robot_id)
        svc.subscribe(keys.key("robot.rgbd", robot_id=self.robot_id), RgbdFrame, self._on_frame,
                      queue_size=self.cfg.queue_size, name="rgbd")
        svc.queryable(keys.key("map.info", map_id=self.map_id), MapRequest, self._on_info, name="info")
        svc.queryable(keys.key("maps.list"), Empty, self._on_list, name="list")
        svc.queryable(keys.key("map.render", map_id=self.map_id), RenderRequest, self._on_render, name="render")
        svc.queryable(keys.key("map.gaussians", map_id=self.map_id), MapRequest, self._on_gaussians, name="gaussians")
        svc.queryable(keys.key("map.finalize", map_id=self.map_id), MapRequest, self._on_finalize, name="finalize")
        svc.add_health_detail(lambda: {"mapping": self.live.stats() if self.live else {},
                                       "robot_conflict": self._claims.conflict(self.robot_id)})
        svc.on_stop(self._stop)
        svc.ready()
        return self

    def run(self) -> int:
        self.start()
        return self.service.run()

    def _stop(self) -> None:
        if self._claims is not None:
            self._claims.close()
        if self.live is not None:
            self.live.stop(drain_s=min(2.0, self.common.shutdown_grace_s / 2))

    # ---- handlers -----------------------------------------------------------------------------
    def _on_frame(self, msg: RgbdFrame) -> None:
        try:
            conflict = self._claims.conflict(self.robot_id) if self._claims is not None else None
            if conflict:
                self.service.counters.inc("frames.refused_robot_conflict")
                (log.warning if self.service.counters.get("frames.refused_robot_conflict") == 1 else log.debug)(
                    "frame refused", extra={"reason": conflict, "seq": msg.seq})
                return
            f = MapFrame(msg.rgb, msg.depth_m(), msg.intrinsics.K_matrix(), msg.world_from_camera.matrix(),
                         msg.stamp_ns, msg.seq)
            res = self.live.submit(f)
            self.service.counters.inc("frames.accepted" if res.accepted else "frames.not_fused")
            if not res.accepted:
                log.debug("frame not fused", extra={"reason": res.reason, "seq": msg.seq})
        finally:
            with self._fin_lock:
                self._frames_handled += 1
                due = self._finalize_at is not None and self._frames_handled >= self._finalize_at
            if due:
                self.live.finalize(wait=False)

    def _on_event(self, ev: LiveEvent) -> None:
        if self._pub_updated is None or self._pub_progress is None:
            return
        if ev.kind == "fused":
            done = self.live.mapper.num_keyframes
            frac = done / max(1, done + ev.queued)
            self._pub_progress.put(Progress(service="mapping", map_id=self.map_id, stage="mapping", fraction=frac,
                                            message=f"{ev.n_keyframes} keyframes, {ev.n_gaussians} Gaussians, "
                                                    f"{ev.queued} queued", stamp_ns=ev.stamp_ns))
        elif ev.kind == "snapshot":
            self._pub_updated.put(MapUpdated(map_id=self.map_id, stamp_ns=ev.stamp_ns, n_gaussians=ev.n_gaussians,
                                             n_keyframes=ev.n_keyframes, new_keyframes=ev.new_keyframes))

    def _check_map(self, map_id: str) -> None:
        if map_id != self.map_id:
            raise ServiceError(ErrorCode.not_found, f"this mapping node serves map {self.map_id!r}, not {map_id!r}")

    def info(self) -> MapInfo:
        st = self.live.stats()
        meta = self.live.mapdir.reload().meta
        g = self.live.view
        lo, hi = g.bounds()
        # ready = finalized (the robot finished exploring); until then a map with data is still growing.
        if self.live.final_error:
            mapping = MapStage.failed
        elif self.live.final_done:
            mapping = MapStage.ready
        else:
            mapping = MapStage.running if len(g) or st["fusion_queue"] else MapStage.empty
        status = meta.get("status", {})
        c = self.service.counters
        return MapInfo(
            map_id=self.map_id, n_gaussians=len(g), n_keyframes=st["keyframes"],
            bounds_min=lo.tolist() if len(g) else None, bounds_max=hi.tolist() if len(g) else None,
            status=MapStatus(mapping=mapping,
                             lifting=_STAGE.get(status.get("lifting", {}).get("state", "absent"), MapStage.empty),
                             training=_STAGE.get(status.get("training", {}).get("state", "absent"), MapStage.empty),
                             message=self.live.final_error or f"{st['submaps']} submaps, {st['fusion_queue']} "
                                                                 f"keyframes queued"),
            frames_received=c.get("sub.rgbd.received"),
            frames_dropped=c.get("sub.rgbd.dropped") + st["dropped_busy"],
            frames_rejected=int(st["rejected"]["total"]) + c.get("sub.rgbd.malformed"),
            encoder=status.get("lifting", {}).get("encoder"),
            updated_ns=int(meta.get("updated_ns", 0)),
        )

    def _on_info(self, req: MapRequest, ctx: QueryContext) -> MapInfo:
        self._check_map(req.map_id)
        return self.info()

    def _on_finalize(self, req: MapRequest, ctx: QueryContext) -> MapInfo:
        self._check_map(req.map_id)
        # Answer at once: the map freezes once the frames received before this request are handled
        # (at most finalize_drain_s later), the final merge runs in the background and map info says
        # mapping "ready" when it is on disk (then lifting and training follow).
        c = self.service.counters
        with self._fin_lock:
            at = self._finalize_at
            if at is None:
                at = c.get("sub.rgbd.received") - c.get("sub.rgbd.dropped") - c.get("sub.rgbd.malformed")
            due = self._frames_handled >= at
            if due and len(self.live.view) == 0 and not self.live.stats()["fusion_queue"]:
                raise ServiceError(ErrorCode.not_ready, f"map {self.map_id!r} has no keyframes to finalize")
            self._finalize_at = at
        if due:
            self.live.finalize(wait=False)
        else:  # a malformed sample still queued never reaches the handler: freeze by this time anyway
            t = threading.Timer(self.cfg.finalize_drain_s, self.live.finalize, kwargs={"wait": False})
            t.daemon = True
            t.start()
        return self.info()

    def _on_list(self, req: Empty, ctx: QueryContext) -> MapList:
        return MapList(maps=[self.info()])

    def _on_render(self, req: RenderRequest, ctx: QueryContext) -> RenderReply:
        self._check_map(req.map_id)
        if len(self.live.view) == 0:
            raise ServiceError(ErrorCode.not_ready, f"map {self.map_id!r} has no Gaussians yet")
        w, h = req.intrinsics.width, req.intrinsics.height
        if w * h > 4096 * 4096:
            raise ServiceError(ErrorCode.bad_request, f"render size {w}x{h} is too large")
        rgb, depth, alpha = self.live.render(req.world_from_camera.matrix(), req.intrinsics.K_matrix(), w, h)
        return RenderReply(rgb=rgb, depth=depth, alpha=alpha)

    def _on_gaussians(self, req: MapRequest, ctx: QueryContext) -> GaussianSet:
        self._check_map(req.map_id)
        lo = None if req.bounds_min is None else np.asarray(req.bounds_min, float)
        hi = None if req.bounds_max is None else np.asarray(req.bounds_max, float)
        if lo is not None and hi is not None and np.any(hi < lo):
            raise ServiceError(ErrorCode.bad_request, "bounds_max must be >= bounds_min")
        g = self.live.gaussians(lo, hi, req.max_gaussians)
        per = 64  # bytes per Gaussian on the wire
        if len(g) * per > self.common.max_message_bytes:
            raise ServiceError(ErrorCode.too_large, f"{len(g)} Gaussians exceed the message limit: pass "
                                                    f"max_gaussians or a box")
        return GaussianSet(map_id=self.map_id, means=g.means, quats_xyzw=g.quats_xyzw, log_scales=g.log_scales,
                           opacity_logits=g.opacity_logits, sh_dc=g.sh_dc, ids=g.ids)


def main(cfg: MappingConfig | None = None, common: CommonSettings | None = None) -> int:
    """``gsm node mapping``: the mapping service until SIGTERM / SIGINT."""
    common = common or CommonSettings()
    setup_logging(common.log_level, common.log_format, service="mapping")
    return MappingNode(cfg or MappingConfig(), common).run()
