"""What the gateway needs from the bus, and its Zenoh implementation.

The routes only see :class:`Bus`; :class:`ZenohBus` is the real one (a :class:`shared.runtime.Service`
named ``gateway``). Errors arrive as :class:`shared.runtime.RemoteError` / :class:`ServiceTimeout`.
"""

from __future__ import annotations

import threading
from typing import Protocol, TypeVar

from shared import keys
from shared.messages import Message, RobotState
from shared.runtime import Service

R = TypeVar("R", bound=Message)


class Bus(Protocol):
    def query(self, key_expr: str, request: Message, reply_type: type[R], timeout: float) -> R: ...

    def alive(self) -> list[tuple[str, str]]: ...

    def robot_state(self, robot_id: str) -> RobotState | None: ...


class ZenohBus:
    """The gateway's presence on the bus: queries, liveliness, and the last state of every robot."""

    def __init__(self, service: Service):
        self.service = service
        self._states: dict[str, RobotState] = {}
        self._lock = threading.Lock()
        service.subscribe(keys.wildcard("robot.state"), RobotState, self._on_state, queue_size=64)

    def _on_state(self, s: RobotState) -> None:
        with self._lock:
            old = self._states.get(s.robot_id)
            if old is None or s.stamp_ns >= old.stamp_ns:
                self._states[s.robot_id] = s

    def query(self, key_expr: str, request: Message, reply_type: type[R], timeout: float) -> R:
        return self.service.query(key_expr, request, reply_type, timeout=timeout)

    def alive(self) -> list[tuple[str, str]]:
        return self.service.alive()

    def robot_state(self, robot_id: str) -> RobotState | None:
        with self._lock:
            return self._states.get(robot_id)
