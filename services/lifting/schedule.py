"""When the lifting node lifts which map (pure logic; the node's lifting thread asks :meth:`LiftSchedule.next`).

A map is lifted from what is on disk, so a lift always takes the newest snapshot: requests for a map
coalesce into at most one pending entry (the newest wins) and none is ever dropped. A final map (its
mapping is done) is due at once. A map still being mapped is a live preview: it is due at most once
per ``live_interval_s`` after its last live lift ended, so that the lifting of a growing map costs a
bounded share of the CPU whatever the snapshot rate; with ``live`` off its keyframes are only
encoded ahead (work the final lift reuses) and only the final map is lifted.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable, Literal

Action = Literal["lift", "encode"]


@dataclass
class _Pending:
    final: bool
    since: float  # clock of the first request not served yet


class LiftSchedule:
    """Pending lift requests by map id (thread-safe; :meth:`request` never blocks)."""

    def __init__(self, live: bool = True, live_interval_s: float = 30.0, clock: Callable[[], float] = time.monotonic):
        self.live, self.live_interval_s, self.clock = live, float(live_interval_s), clock
        self._pending: dict[str, _Pending] = {}
        self._last_live: dict[str, float] = {}  # clock at which the map's last live lift ended
        self._cv = threading.Condition()
        self._closed = False
        self.requests = self.coalesced = 0

    def request(self, map_id: str, final: bool) -> None:
        """Map ``map_id`` changed (``final``: its mapping is done); merged with a pending request of it."""
        with self._cv:
            self.requests += 1
            p = self._pending.get(map_id)
            if p is None:
                self._pending[map_id] = _Pending(final, self.clock())
            else:
                self.coalesced += 1
                p.final = p.final or final
            self._cv.notify_all()

    def pending(self) -> dict[str, bool]:
        """``{map id: final}`` of the requests not served yet."""
        with self._cv:
            return {k: p.final for k, p in self._pending.items()}

    def due_at(self, map_id: str) -> float:
        """Clock time at which the pending request of ``map_id`` is served."""
        with self._cv:
            return self._due(map_id, self._pending[map_id])

    def _due(self, map_id: str, p: _Pending) -> float:
        if p.final or not self.live or map_id not in self._last_live:
            return p.since
        return max(p.since, self._last_live[map_id] + self.live_interval_s)

    def next(self, timeout: float | None = None) -> tuple[str, Action] | None:
        """The next due request, removed from the pending ones: ``(map id, "lift" | "encode")``
        (``encode``: a live map with live lifting off), the earliest due first; None after
        ``timeout`` seconds (of ``time.monotonic``) or once closed."""
        end = None if timeout is None else time.monotonic() + timeout
        with self._cv:
            while not self._closed:
                now = self.clock()
                due = sorted((self._due(k, p), k) for k, p in self._pending.items())
                if due and due[0][0] <= now:
                    map_id = due[0][1]
                    p = self._pending.pop(map_id)
                    return map_id, ("lift" if p.final or self.live else "encode")
                wait = (due[0][0] - now) if due else None
                if end is not None:
                    left = end - time.monotonic()
                    if left <= 0:
                        return None
                    wait = left if wait is None else min(wait, left)
                self._cv.wait(wait)
            return None

    def lifted(self, map_id: str, final: bool) -> None:
        """A lift of ``map_id`` ended: a live one starts its interval, a final one forgets the map."""
        with self._cv:
            if final:
                self._last_live.pop(map_id, None)
            else:
                self._last_live[map_id] = self.clock()
            self._cv.notify_all()

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()
