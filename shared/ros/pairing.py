"""Approximate-time pairing of colour and depth by header stamp (the policy of message_filters'
ApproximateTime for two topics, with a slop): each colour image takes the depth image nearest in
stamp within ``slop_ns``; a pair is emitted once no closer partner can still arrive (stamps on one
topic only grow). Unpaired and out-of-order messages are dropped and counted by reason.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass
from typing import Any

STREAMS = ("colour", "depth")


@dataclass
class Stamped:
    stamp_ns: int
    item: Any


class ApproxTimePairer:
    def __init__(self, slop_ns: int, max_queue: int = 30):
        if slop_ns < 0:
            raise ValueError("slop must be >= 0")
        self.slop = int(slop_ns)
        self.max_queue = int(max_queue)
        self.q: dict[str, collections.deque[Stamped]] = {s: collections.deque() for s in STREAMS}
        self._last: dict[str, int] = {}
        self.dropped: collections.Counter[str] = collections.Counter()

    def push(self, stream: str, stamp_ns: int, item: Any) -> list[tuple[Stamped, Stamped]]:
        """Add one message of ``stream`` (colour / depth); returns the (colour, depth) pairs now final."""
        if stream not in self.q:
            raise KeyError(f"stream {stream!r} is not one of {STREAMS}")
        last = self._last.get(stream)
        if last is not None and stamp_ns <= last:
            self.dropped[f"{stream}_out_of_order"] += 1
            return []
        self._last[stream] = stamp_ns
        q = self.q[stream]
        q.append(Stamped(int(stamp_ns), item))
        if len(q) > self.max_queue:
            q.popleft()
            self.dropped[f"{stream}_unpaired"] += 1
        return self._match()

    def _match(self) -> list[tuple[Stamped, Stamped]]:
        out = []
        cq, dq = self.q["colour"], self.q["depth"]
        while cq and dq:
            c = cq[0]
            while dq and dq[0].stamp_ns < c.stamp_ns - self.slop:
                dq.popleft()
                self.dropped["depth_unpaired"] += 1
            if not dq:
                break
            if dq[0].stamp_ns > c.stamp_ns + self.slop:
                cq.popleft()
                self.dropped["colour_unpaired"] += 1
                continue
            if dq[-1].stamp_ns < c.stamp_ns:
                break  # a closer depth may still come
            k = min((i for i in range(len(dq)) if abs(dq[i].stamp_ns - c.stamp_ns) <= self.slop),
                    key=lambda i: abs(dq[i].stamp_ns - c.stamp_ns))
            best = dq[k]
            gap = abs(best.stamp_ns - c.stamp_ns)
            if gap > 0:
                nxt = cq[1] if len(cq) > 1 else None
                if nxt is None and best.stamp_ns > c.stamp_ns:
                    break  # the next colour image may sit closer to this depth
                if nxt is not None and abs(best.stamp_ns - nxt.stamp_ns) < gap:
                    cq.popleft()
                    self.dropped["colour_unpaired"] += 1
                    continue
            cq.popleft()
            for _ in range(k):
                dq.popleft()
                self.dropped["depth_unpaired"] += 1
            dq.popleft()
            out.append((c, best))
        return out

    def pending(self) -> dict[str, int]:
        return {s: len(q) for s, q in self.q.items()}
