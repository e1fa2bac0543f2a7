"""Answers made observable: a query's reply goes to its caller only, so what recorders and viewers
should see of it is published as an event as well (``map.localized``; the planner publishes its
``map.planned`` and ``map.occupancy`` itself)."""

from __future__ import annotations

import logging
import threading
from typing import Any, Callable

from shared import keys
from shared.messages import GoalLocalized, GoalQuery, TargetEstimate, now_ns

log = logging.getLogger("gsm.events")


def announcing_goals(service: Any, handler: Callable[[GoalQuery, Any], TargetEstimate]
                     ) -> Callable[[GoalQuery, Any], TargetEstimate]:
    """``handler`` of ``map.localize`` queries that also publishes each estimate it returns, with the
    goal image, as :class:`~shared.messages.GoalLocalized` on ``map.localized`` of the query's map
    (``service``: a :class:`shared.runtime.Service`). Best effort: a publication that fails (or finds
    the bus congested) never fails the answer."""
    pubs: dict[str, Any] = {}
    lock = threading.Lock()

    def wrapped(req: GoalQuery, ctx: Any) -> TargetEstimate:
        est = handler(req, ctx)
        try:
            with lock:
                pub = pubs.get(req.map_id)
                if pub is None:
                    pub = pubs[req.map_id] = service.publisher(keys.key("map.localized", map_id=req.map_id),
                                                               GoalLocalized, block=False)
            pub.put(GoalLocalized(stamp_ns=now_ns(), map_id=req.map_id, request_id=req.request_id, image=req.image,
                                  robot_pose=req.robot_pose, estimate=est))
        except Exception:  # noqa: BLE001 - the caller's answer matters more than its event
            log.debug("goal event not published", exc_info=True)
        return est

    return wrapped
