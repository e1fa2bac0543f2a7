"""One robot id, one robot: claiming a robot id on the bus, and watching the claims.

A session that speaks for a robot (a robot, the simulator, a replay, the ROS 2 adapter) holds the
liveliness token ``robot/<robot_id>/alive/<zid>`` (:func:`claim`). A second session that claims the
same id is refused with a reason before it publishes anything (if the other claim does not go away
within ``wait_s``, the time a killed robot's session takes to drop). Two that start at the same
moment both see each other after declaring: the one with the smaller Zenoh id keeps the claim.

The consumers of a robot's frames watch the claims (:class:`RobotClaims`): while two sessions claim
one id (a robot that does not call :func:`claim` is not seen, one that does is), :meth:`RobotClaims.conflict`
gives the reason, and the consumer refuses that robot's frames instead of merging two robots into one
map. On a secured bus only the robot's own credential may declare its token (:mod:`shared.acl`).
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Callable

import zenoh

from shared import keys
from shared.runtime import liveliness_change


class RobotIdTaken(Exception):
    """Another session already speaks for this robot id."""


REFUSED_EXIT = 3  # the exit code of a robot-side process whose robot id is taken


def run_refused_if_taken(command: str, run: Callable[[], int]) -> int:
    """``run()``'s exit code, or :data:`REFUSED_EXIT` with the reason on stderr when its robot id is
    taken (the entry point of every robot-side process: ``command`` names it in the message)."""
    try:
        return run()
    except RobotIdTaken as exc:
        print(f"{command}: refused: {exc}", file=sys.stderr)
        return REFUSED_EXIT


def claimants(session: zenoh.Session, robot_id: str, timeout_s: float = 1.0) -> list[str]:
    """Zenoh ids of the sessions that hold ``robot_id``'s token now, sorted."""
    out = []
    for reply in session.liveliness().get(keys.key("robot.alive", robot_id=robot_id, instance="*"), timeout=timeout_s):
        if reply.ok is not None:
            out.append(keys.fields_of("robot.alive", str(reply.ok.key_expr))["instance"])
    return sorted(set(out))


def claim(session: zenoh.Session, robot_id: str, wait_s: float = 3.0, settle_s: float = 0.3):
    """Declare that this session speaks for ``robot_id`` and return the liveliness token (hold it;
    undeclare it at shutdown). Raises :class:`RobotIdTaken` with the reason when another session
    holds the id for longer than ``wait_s`` seconds."""
    me = str(session.info.zid())
    deadline = time.monotonic() + wait_s
    while True:
        others = [z for z in claimants(session, robot_id) if z != me]
        if not others:
            break
        if time.monotonic() >= deadline:
            raise RobotIdTaken(f"robot id {robot_id!r} is already claimed by session {', '.join(others)}: "
                               f"two robots with one id would be merged into one map; give this one another "
                               f"GSM_ROBOT_ID or stop the other")
        time.sleep(0.2)
    token = session.liveliness().declare_token(keys.key("robot.alive", robot_id=robot_id, instance=me))
    time.sleep(settle_s)
    others = [z for z in claimants(session, robot_id) if z != me]
    if others and min(others) < me:
        token.undeclare()
        raise RobotIdTaken(f"robot id {robot_id!r} was claimed at the same moment by session {min(others)}, "
                           f"which keeps it")
    return token


class RobotClaims:
    """The claims on robot ids, kept current by a liveliness subscriber (history included)."""

    def __init__(self) -> None:
        self._claims: dict[str, dict[str, float]] = {}  # robot id -> zid -> when seen (monotonic)
        self._lock = threading.Lock()
        self._sub = None

    @classmethod
    def watch(cls, session: zenoh.Session, robot_id: str = "*") -> "RobotClaims":
        rc = cls()
        rc._sub = session.liveliness().declare_subscriber(
            keys.key("robot.alive", robot_id=robot_id, instance="*"), rc.on_sample, history=True)
        return rc

    def on_sample(self, sample: zenoh.Sample) -> None:
        if (seen := liveliness_change(sample, "robot.alive")) is None:
            return
        f, alive = seen
        with self._lock:
            held = self._claims.setdefault(f["robot_id"], {})
            if alive:
                held.setdefault(f["instance"], time.monotonic())
            else:
                held.pop(f["instance"], None)

    def conflict(self, robot_id: str) -> str | None:
        """Why ``robot_id``'s frames must be refused now, or None (zero or one claim)."""
        with self._lock:
            held = sorted(self._claims.get(robot_id, {}).items(), key=lambda kv: kv[1])
        if len(held) < 2:
            return None
        return (f"robot id {robot_id!r} is claimed by {len(held)} sessions ({', '.join(z for z, _ in held)}); "
                f"its frames are refused until only one is left")

    def snapshot(self) -> dict[str, list[str]]:
        with self._lock:
            return {r: sorted(z) for r, z in self._claims.items() if z}

    def close(self) -> None:
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:  # noqa: BLE001 - already gone with the session
                pass
            self._sub = None
