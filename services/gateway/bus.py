"""What the gateway needs from the bus, and its Zenoh implementation.

The routes only see :class:`Bus`; :class:`ZenohBus` is the real one (a :class:`shared.runtime.Service`
named ``gateway``). Errors arrive as :class:`shared.runtime.RemoteError` / :class:`ServiceTimeout`.
"""

from __future__ import annotations

import threading
from typing import Protocol, TypeVar

from shared import keys
from shared.messages import HealthStatus, Message, RobotState
from shared.runtime import LiveSet, Service

R = TypeVar("R", bound=Message)


class Bus(Protocol):
    def query(self, key_expr: str, request: Message, reply_type: type[R], timeout: float) -> R: ...

    def alive(self) -> list[tuple[str, str]]: ...

    def health(self) -> list[HealthStatus]: ...

    def robot_state(self, robot_id: str) -> RobotState | None: ...


# Queries that take seconds of compute go round-robin to the live replicas of their service (their
# replica keys); Zenoh's own routing would send every one to the same best-matching replica.
SPREAD = {"map.localize": "localization"}


class ZenohBus:
    """The gateway's presence on the bus: queries (spread over replicas where :data:`SPREAD` says so),
    liveliness, and the last state of every robot."""

    def __init__(self, service: Service):
        self.service = service
        self._states: dict[str, RobotState] = {}
        self._lock = threading.Lock()
        service.subscribe(keys.wildcard("robot.state"), RobotState, self._on_state, queue_size=64)
        self._live = {svc: service.live_set(svc) for svc in sorted(set(SPREAD.values()))}

    def _on_state(self, s: RobotState) -> None:
        with self._lock:
            old = self._states.get(s.robot_id)
            if old is None or s.stamp_ns >= old.stamp_ns:
                self._states[s.robot_id] = s

    def _spread_over(self, key_expr: str) -> LiveSet | None:
        for name, svc in SPREAD.items():
            try:
                keys.fields_of(name, key_expr)
            except ValueError:
                continue
            return self._live[svc]
        return None

    def query(self, key_expr: str, request: Message, reply_type: type[R], timeout: float) -> R:
        """One query; a spread one goes to the next live replica. A replica that vanished answers
        nothing (:class:`ServiceTimeout`): the gateway's retry of idempotent queries then reaches the
        next one in turn."""
        live = self._spread_over(key_expr)
        instance = live.next() if live is not None else None
        return self.service.query(key_expr, request, reply_type, timeout=timeout, instance=instance)

    def replicas(self, service: str) -> list[str]:
        """Live instances of a spread service (empty for others)."""
        live = self._live.get(service)
        return live.instances() if live is not None else []

    def alive(self) -> list[tuple[str, str]]:
        return self.service.alive()

    def health(self) -> list[HealthStatus]:
        """The health of every live instance that answers within a second."""
        return self.service.health_of_all()

    def robot_state(self, robot_id: str) -> RobotState | None:
        with self._lock:
            return self._states.get(robot_id)
