"""The one table of Zenoh key expressions.

Every key lives under ``gsm/v1`` (``v1`` is the version chunk: a breaking change to a message bumps it
so that old and new nodes never talk past each other), then a robot or map namespace. Services build keys
only through :func:`key`; ``api_schemas/keys.json`` is generated from :data:`KEYS`.
"""

from __future__ import annotations

import re
import string
from dataclasses import dataclass
from typing import Literal

ROOT = "gsm"
VERSION = "v1"
PREFIX = f"{ROOT}/{VERSION}"
_CHUNK = re.compile(r"^[a-z0-9][a-z0-9_.-]{0,63}$")


@dataclass(frozen=True)
class KeySpec:
    name: str
    template: str  # relative to PREFIX, with {robot_id}/{map_id}/{service}/{instance} fields
    kind: Literal["publish", "query", "liveliness"]
    message: str  # published message, or the query's request type
    reply: str | None  # the query's reply type (an ErrorReply may always come instead)
    producer: str
    description: str


KEYS: dict[str, KeySpec] = {
    s.name: s
    for s in [
        KeySpec("robot.rgbd", "robot/{robot_id}/rgbd", "publish", "RgbdFrame", None, "robot / sim / replay",
                "RGB-D frames with the camera pose, stamped at acquisition"),
        KeySpec("robot.state", "robot/{robot_id}/state", "publish", "RobotState", None, "robot / sim",
                "the base pose and camera pitch after every step"),
        KeySpec("robot.alive", "robot/{robot_id}/alive/{instance}", "liveliness", "", None,
                "robot / sim / replay / ros", "liveliness token of the one session that speaks for a robot id "
                "(instance: its Zenoh id); a second claim is refused (shared.robotid)"),
        KeySpec("robot.cmd_vel", "robot/{robot_id}/cmd_vel", "publish", "VelocityCommand", None, "planning",
                "velocity commands the robot obeys"),
        KeySpec("sim.reset", "robot/{robot_id}/sim/reset", "query", "Pose", "RobotState", "sim",
                "simulator only: put the robot at a base pose (an episode's start); a real robot never serves it"),
        KeySpec("robot.navigate", "robot/{robot_id}/navigate", "query", "NavigateCommand", "NavigateStatus",
                "planning", "drive to a goal (go / cancel / status); the driving loop replans as the map grows"),
        KeySpec("robot.explore", "robot/{robot_id}/explore", "query", "ExploreCommand", "ExploreStatus", "planning",
                "start / stop / status of frontier exploration"),
        KeySpec("maps.list", "maps", "query", "Empty", "MapList", "mapping", "every map this deployment holds"),
        KeySpec("map.info", "map/{map_id}/info", "query", "MapRequest", "MapInfo", "mapping",
                "counts, bounds and status of a map"),
        KeySpec("map.finalize", "map/{map_id}/finalize", "query", "MapRequest", "MapInfo", "mapping",
                "the robot is done exploring: close the last submap, merge, snapshot, mark mapping done"),
        KeySpec("map.updated", "map/{map_id}/updated", "publish", "MapUpdated", None, "mapping",
                "a map gained keyframes or Gaussians"),
        KeySpec("map.progress", "map/{map_id}/progress", "publish", "Progress", None, "any",
                "progress of mapping, lifting, training, exploration"),
        KeySpec("map.gaussians", "map/{map_id}/gaussians", "query", "MapRequest", "GaussianSet", "mapping",
                "the Gaussians of a map, or of a box of it"),
        KeySpec("map.render", "map/{map_id}/render", "query", "RenderRequest", "RenderReply", "mapping",
                "render colour, depth and alpha at a camera pose"),
        KeySpec("map.score", "map/{map_id}/score", "query", "ScoreRequest", "ScoreReply", "lifting",
                "score a map's Gaussians against a category"),
        KeySpec("map.localize", "map/{map_id}/localize", "query", "GoalQuery", "TargetEstimate", "localization",
                "localize a goal image (any live replica answers)"),
        KeySpec("map.plan", "map/{map_id}/plan", "query", "PlanRequest", "PlannedPath", "planning",
                "a collision-free path on the map's occupancy"),
        KeySpec("map.localized", "map/{map_id}/localized", "publish", "GoalLocalized", None, "localization",
                "each answered map.localize query: the goal image and its estimate (recorders, viewers)"),
        KeySpec("map.planned", "map/{map_id}/planned", "publish", "PathPlanned", None, "planning",
                "each path planned: answered map.plan queries and the driving loop's (re)plans"),
        KeySpec("map.occupancy", "map/{map_id}/occupancy", "publish", "OccupancyGrid", None, "planning",
                "the occupancy grid the planner plans on: with each plan when it changed, and while driving or "
                "exploring (rate-limited)"),
        KeySpec("map.image", "map/{map_id}/image/{kind}", "query", "ImageRequest", "ImageReply",
                "planning (topdown, occupancy) / localization (scores)",
                "PNG pictures of a map; the kind chunk routes to the service that draws it"),
        KeySpec("service.health", "service/{service}/{instance}/health", "query", "Empty", "HealthStatus", "every service",
                "health and counters of one service instance"),
        KeySpec("service.alive", "alive/{service}/{instance}", "liveliness", "", None, "every service",
                "liveliness token held while an instance runs"),
    ]
}

_FIELDS = ("robot_id", "map_id", "service", "instance", "kind")


def check_chunk(value: str, what: str = "id") -> str:
    """A key chunk: lowercase letters, digits, ``_ . -``; at most 64 characters."""
    if not _CHUNK.match(value):
        raise ValueError(f"{what} {value!r} must match {_CHUNK.pattern} (lowercase, no '/', '*', '$')")
    return value


def key(name: str, **fields: str) -> str:
    """Full key expression of table entry ``name``; a field given as ``"*"`` makes a wildcard."""
    spec = KEYS[name]
    needed = {f for _, f, _, _ in string.Formatter().parse(spec.template) if f}
    if needed - fields.keys():
        raise KeyError(f"key {name} needs {sorted(needed - fields.keys())}")
    vals = {k: (v if v == "*" else check_chunk(v, k)) for k, v in fields.items() if k in needed}
    return f"{PREFIX}/{spec.template.format(**vals)}"


def replica_key(key_expr: str, instance: str) -> str:
    """One instance's own copy of a queryable's key: ``<key_expr>/replica/<instance>``. Two chunks
    more than the key, so a query on the key (or on ``*`` in its chunks) never reaches it and only a
    caller naming the replica does. Not a verbatim ``@`` chunk: access-control rules must be able to
    cover every replica with ``<key_expr>/**`` (no wildcard matches a verbatim chunk)."""
    return f"{key_expr}/replica/{check_chunk(instance, 'instance')}"


def wildcard(name: str) -> str:
    """Key expression of ``name`` with every field a wildcard (``*``)."""
    return key(name, **{f: "*" for f in _FIELDS})


def fields_of(name: str, key_expr: str) -> dict[str, str]:
    """Inverse of :func:`key`: the field values of a concrete key of entry ``name``."""
    pattern = re.escape(f"{PREFIX}/{KEYS[name].template}")
    pattern = re.sub(r"\\\{(\w+)\\\}", r"(?P<\1>[^/]+)", pattern)
    m = re.fullmatch(pattern, str(key_expr))
    if not m:
        raise ValueError(f"{key_expr!r} is not a {name} key")
    return m.groupdict()
