"""Answers made observable: a query's reply goes to its caller only, so what recorders and viewers
should see of it is published as an event as well (``map.localized`` here; the planner publishes its
``map.planned`` and ``map.occupancy`` through :class:`MapEvents` too)."""

from __future__ import annotations

import logging
import threading
from typing import Any, Callable

from shared import keys
from shared.messages import GoalLocalized, GoalQuery, Message, TargetEstimate, now_ns

log = logging.getLogger("gsm.events")


class MapEvents:
    """Publication of one per-map event key (``name`` in :data:`shared.keys.KEYS`, with a ``map_id``
    field) of ``service`` (a :class:`shared.runtime.Service`): a reliable, blocking publisher per map,
    declared by :meth:`prepare` before the work it reports (on a busy machine one goal event of two was
    lost when it was put, dropping on congestion, by a publisher declared a moment before); a
    publication that fails is logged, so the work it reports never fails for it."""

    def __init__(self, service: Any, name: str, msg_type: type[Message]):
        self.service, self.name, self.msg_type = service, name, msg_type
        self._pubs: dict[str, Any] = {}
        self._lock = threading.Lock()

    def prepare(self, map_id: str) -> Any:
        """The map's publisher, declared now if it is not yet (None when the map id is not a key chunk)."""
        with self._lock:
            pub = self._pubs.get(map_id)
            if pub is None:
                try:
                    pub = self._pubs[map_id] = self.service.publisher(keys.key(self.name, map_id=map_id), self.msg_type)
                except Exception:  # noqa: BLE001 - a bad map id is the query's to refuse
                    return None
            return pub

    def put(self, map_id: str, msg: Message) -> None:
        try:
            pub = self.prepare(map_id)
            if pub is not None:
                pub.put(msg)
        except Exception:  # noqa: BLE001 - the answer matters more than its event
            log.warning("event not published", extra={"key": self.name}, exc_info=True)


def announcing_goals(service: Any, handler: Callable[[GoalQuery, Any], TargetEstimate]
                     ) -> Callable[[GoalQuery, Any], TargetEstimate]:
    """``handler`` of ``map.localize`` queries that also publishes each estimate it returns, with the
    goal image, as :class:`~shared.messages.GoalLocalized` on ``map.localized`` of the query's map."""
    events = MapEvents(service, "map.localized", GoalLocalized)

    def wrapped(req: GoalQuery, ctx: Any) -> TargetEstimate:
        events.prepare(req.map_id)
        est = handler(req, ctx)
        events.put(req.map_id, GoalLocalized(stamp_ns=now_ns(), map_id=req.map_id, request_id=req.request_id,
                                             image=req.image, robot_pose=req.robot_pose, estimate=est))
        return est

    return wrapped
