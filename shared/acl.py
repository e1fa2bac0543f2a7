"""Who may do what on the bus: Zenoh access-control rules derived from the key table.

A *principal* is one identity on the bus (its Zenoh username and its certificate's common name are
both its name): a robot (``robot.<robot_id>``), a service (``mapping``, ``lifting``, ``localization``,
``planning``, ``sim``, ``replay``, ``ros``), the ``gateway``, the recorder (``record``) or the
router's own client (``router``).
Its *role* names the entries of :data:`shared.keys.KEYS` it publishes, subscribes to, serves and
queries; :func:`acl_config` turns the principals into the router's ``access_control`` section
(default deny), so the key expressions come from the table only. What follows:

* a robot puts only ``robot/<its id>/rgbd`` and ``robot/<its id>/state``, subscribes only to its own
  ``cmd_vel`` and holds only its own ``robot/<its id>/alive/*`` token; it serves and queries nothing;
* only ``planning`` puts ``cmd_vel``; only the gateway and the services that need them query maps;
* the recorder only listens: it subscribes to what it records and asks for the map's Gaussians;
* a queryable is served at its key and at its replicas' keys below it (:func:`shared.keys.replica_key`);
* every service holds its ``alive/<service>/*`` token, serves its own health and may ask anyone's.

Zenoh checks a message against a rule only when the rule's key expression *includes* the message's
key, so the wildcard declarations of the services (``map/*/updated``) are covered by rules with the
same wildcards. Robot-scoped roles get their ``robot_id`` fields filled with their own ids.
"""

from __future__ import annotations

import string
from dataclasses import dataclass

from shared import keys

# What each capability lets through the router: (Zenoh ACL message, flow as seen by the router).
CAPABILITIES: dict[str, tuple[tuple[str, str], ...]] = {
    "publish": (("put", "ingress"), ("declare_subscriber", "egress")),
    "subscribe": (("declare_subscriber", "ingress"), ("put", "egress")),
    "serve": (("declare_queryable", "ingress"), ("query", "egress"), ("reply", "ingress")),
    "query": (("query", "ingress"), ("reply", "egress"), ("declare_queryable", "egress")),
    "token": (("liveliness_token", "ingress"),),
    "watch": (("declare_liveliness_subscriber", "ingress"), ("liveliness_query", "ingress"),
              ("liveliness_token", "egress"), ("reply", "egress")),
}
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")


@dataclass(frozen=True)
class Role:
    """The table entries one kind of principal uses (see the module docstring). Each is a name of
    :data:`shared.keys.KEYS`, or (name, fixed fields) such as ``("map.image", {"kind": "scores"})``."""

    publish: tuple = ()
    subscribe: tuple = ()
    serve: tuple = ()
    query: tuple = ()
    token: tuple = ()  # liveliness tokens it holds
    watch: tuple = ()  # liveliness tokens it subscribes to or asks for
    robot_scoped: bool = False  # robot_id fields are the principal's own robot ids, not "*"
    service: bool = True  # a shared.runtime.Service: alive token, own health, health of others


_ROBOT_OUT = ("robot.rgbd", "robot.state")
_CLAIM = {"token": ("robot.alive",), "watch": ("robot.alive",)}  # shared.robotid.claim
ROLES: dict[str, Role] = {
    "robot": Role(publish=_ROBOT_OUT, subscribe=("robot.cmd_vel",), **_CLAIM, robot_scoped=True, service=False),
    "sim": Role(publish=_ROBOT_OUT, subscribe=("robot.cmd_vel",), serve=("sim.reset",), **_CLAIM, robot_scoped=True),
    "replay": Role(publish=("robot.rgbd",), **_CLAIM, robot_scoped=True),
    "ros": Role(publish=_ROBOT_OUT, subscribe=("robot.cmd_vel", "map.updated", "map.occupancy", "map.localized",
                                               "map.planned"),
                query=("map.localize", "map.plan", "map.gaussians"), **_CLAIM, robot_scoped=True),
    "mapping": Role(publish=("map.updated", "map.progress"), subscribe=("robot.rgbd",), watch=("robot.alive",),
                    serve=("maps.list", "map.info", "map.finalize", "map.gaussians", "map.render")),
    "lifting": Role(publish=("map.progress",), subscribe=("map.updated",), serve=("map.score",)),
    "localization": Role(publish=("map.progress", "map.localized"), subscribe=("map.updated", "map.progress"),
                         serve=("map.localize", ("map.image", {"kind": "scores"}))),
    "planning": Role(publish=("robot.cmd_vel", "map.progress", "map.planned", "map.occupancy"),
                     subscribe=("robot.state", "robot.rgbd", "map.updated"),
                     serve=("map.plan", ("map.image", {"kind": "topdown"}), ("map.image", {"kind": "occupancy"}),
                            "robot.explore", "robot.navigate")),
    # gsm record: hears what it records (the ROS adapter's RECORDED), asks for the Gaussians, sends nothing
    "record": Role(subscribe=("robot.rgbd", "robot.state", "robot.cmd_vel", "map.localized", "map.planned",
                              "map.occupancy"), query=("map.gaussians",)),
    # the router's own client identity: its health check (the router's session itself is not filtered)
    "router": Role(),
    "gateway": Role(subscribe=("robot.state",),
                    query=("maps.list", "map.info", "map.finalize", "map.gaussians", "map.image", "map.localize",
                           "map.plan", "robot.explore", "robot.navigate")),
}
SERVICE_ROLES = tuple(r for r in ROLES if r != "robot")


@dataclass(frozen=True)
class Principal:
    """One identity: ``name`` is its Zenoh username and its certificate's common name."""

    name: str
    role: str
    robot_ids: tuple[str, ...] = ()
    extra_keys: tuple[str, ...] = ()  # key expressions outside gsm/v1 it may use fully (ROS 2)

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"unknown role {self.role!r} (have: {', '.join(ROLES)})")
        keys.check_chunk(self.name, "principal name")
        for rid in self.robot_ids:
            keys.check_chunk(rid, "robot_id")
        if ROLES[self.role].robot_scoped and not self.robot_ids:
            raise ValueError(f"a {self.role} principal needs at least one robot id")


def robot_principal(robot_id: str) -> Principal:
    return Principal(f"robot.{keys.check_chunk(robot_id, 'robot_id')}", "robot", (robot_id,))


def _fields(spec: keys.KeySpec) -> set[str]:
    return {f for _, f, _, _ in string.Formatter().parse(spec.template) if f}


def expand(use: str | tuple[str, dict[str, str]], principal: Principal) -> list[str]:
    """Key expressions of one table entry for ``principal``: its robot ids when robot-scoped, else ``*``."""
    name, fixed = (use, {}) if isinstance(use, str) else use
    spec = keys.KEYS[name]
    role = ROLES[principal.role]
    base = {f: "*" for f in _fields(spec)}
    base.update(fixed)
    if "robot_id" in base and role.robot_scoped:
        return [keys.key(name, **{**base, "robot_id": rid}) for rid in principal.robot_ids]
    return [keys.key(name, **base)]


def capabilities(principal: Principal) -> dict[str, list[str]]:
    """Capability -> key expressions of ``principal`` (served and queried keys include their replicas)."""
    role = ROLES[principal.role]
    out: dict[str, list[str]] = {c: [] for c in CAPABILITIES}
    for cap in ("publish", "subscribe", "serve", "query", "token", "watch"):
        for use in getattr(role, cap):
            for k in expand(use, principal):
                out[cap] += [k, f"{k}/**"] if cap in ("serve", "query") else [k]
    if role.service:
        own = principal.role
        out["token"].append(keys.key("service.alive", service=own, instance="*"))
        out["serve"].append(keys.key("service.health", service=own, instance="*"))
        out["query"].append(keys.wildcard("service.health"))
        out["watch"].append(keys.wildcard("service.alive"))
    return {c: sorted(set(v)) for c, v in out.items() if v}


def acl_config(principals: list[Principal]) -> dict:
    """The router's ``access_control`` section: default deny, one subject and one policy per principal.

    A subject matches a session only when both its certificate's common name and its username are the
    principal's name (mutual TLS *and* user/password)."""
    names = [p.name for p in principals]
    if len(set(names)) != len(names):
        raise ValueError(f"principal names must be unique: {names}")
    rules, subjects, policies = [], [], []
    for p in principals:
        ids = []
        for cap, kexprs in capabilities(p).items():
            for flow in ("ingress", "egress"):
                msgs = [m for m, f in CAPABILITIES[cap] if f == flow]
                if msgs:
                    rid = f"{p.name}/{cap}/{flow}"
                    rules.append({"id": rid, "permission": "allow", "flows": [flow], "messages": msgs,
                                  "key_exprs": kexprs})
                    ids.append(rid)
        if p.extra_keys:
            rid = f"{p.name}/extra"
            rules.append({"id": rid, "permission": "allow", "flows": ["ingress", "egress"],
                          "messages": list(ALL_MESSAGES), "key_exprs": list(p.extra_keys)})
            ids.append(rid)
        subjects.append({"id": p.name, "cert_common_names": [p.name], "usernames": [p.name]})
        policies.append({"id": p.name, "rules": ids, "subjects": [p.name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
