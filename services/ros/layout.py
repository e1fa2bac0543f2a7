"""Where ROS 2 topics live in Zenoh, for both ways a ROS 2 robot reaches us.

* rmw_zenoh (ROS 2's Zenoh middleware, rmw_zenoh_cpp 0.2 / Jazzy and later): data on
  ``<domain>/<topic without leading />/<pkg>::msg::dds_::<Name>_/<RIHS01 hash>``; every sample carries an
  attachment (int64 LE sequence number, int64 LE source timestamp ns, a 1-byte length 16 and the
  16-byte publisher GID); discovery through liveliness tokens
  ``@ros2_lv/<domain>/<zid>/<nid>/<eid>/<MP|MS|NN>/<enclave>/<ns>/<node>[/<topic>/<type>/<hash>/<qos>]``
  with ``/`` inside names written ``%``.
* zenoh-bridge-ros2dds (a DDS robot): ``[<bridge namespace>/]<topic without leading />``, raw CDR.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from shared.ros.msgs import dds_type_name, type_hash

GID_LEN = 16
ATTACHMENT_LEN = 8 + 8 + 1 + GID_LEN
# rmw_zenoh writes only what differs from its default QoS (reliable, volatile, keep last 10):
# reliability:durability:history,depth:deadline s,ns:lifespan s,ns:liveliness,lease s,ns
QOS_DEFAULT = "::,:,:,:,,"
QOS_TRANSIENT_LOCAL = ":1:,:,:,:,,"  # durability 1 = TRANSIENT_LOCAL (latched: /tf_static, maps)


def rmw_key(domain_id: int, topic: str, msgtype: str, hash_: str | None = None) -> str:
    """rmw_zenoh's data key of ``topic`` (fully qualified) carrying ``msgtype``; ``hash_="*"`` matches any
    type hash (a robot on another ROS distribution hashes differently), None puts ours."""
    return f"{int(domain_id)}/{topic.strip('/')}/{dds_type_name(msgtype)}/{hash_ or type_hash(msgtype)}"


def bridge_key(bridge_namespace: str, topic: str) -> str:
    """zenoh-bridge-ros2dds' key of ``topic``."""
    t = topic.strip("/")
    return f"{bridge_namespace.strip('/')}/{t}" if bridge_namespace.strip("/") else t


def mangle(name: str) -> str:
    """A ROS name inside one liveliness key chunk (``/`` -> ``%``; an empty name is ``%``)."""
    return name.replace("/", "%") or "%"


def node_token(domain_id: int, zid: str, nid: int, namespace: str, node: str, enclave: str = "/") -> str:
    return f"@ros2_lv/{domain_id}/{zid}/{nid}/{nid}/NN/{mangle(enclave)}/{mangle(namespace)}/{mangle(node)}"


def entity_token(kind: str, domain_id: int, zid: str, nid: int, eid: int, namespace: str, node: str, topic: str,
                 msgtype: str, qos: str = QOS_DEFAULT, enclave: str = "/") -> str:
    """Liveliness token of a publisher (``MP``) or subscription (``MS``) of ``topic``."""
    if kind not in ("MP", "MS"):
        raise ValueError(f"entity kind {kind!r} is not MP or MS")
    return (f"@ros2_lv/{domain_id}/{zid}/{nid}/{eid}/{kind}/{mangle(enclave)}/{mangle(namespace)}/{mangle(node)}/"
            f"{mangle(topic)}/{dds_type_name(msgtype)}/{type_hash(msgtype)}/{qos}")


@dataclass(frozen=True)
class Attachment:
    """rmw_zenoh's per-sample attachment."""

    sequence: int
    source_timestamp_ns: int
    gid: bytes

    def encode(self) -> bytes:
        if len(self.gid) != GID_LEN:
            raise ValueError(f"a GID has {GID_LEN} bytes, got {len(self.gid)}")
        return struct.pack("<qqB", self.sequence, self.source_timestamp_ns, GID_LEN) + self.gid

    @classmethod
    def parse(cls, raw: bytes) -> "Attachment":
        """Raises ValueError for anything but the 33-byte layout (older rmw_zenoh used key-value pairs)."""
        if len(raw) != ATTACHMENT_LEN or raw[16] != GID_LEN:
            raise ValueError(f"attachment of {len(raw)} bytes is not rmw_zenoh's (seq, timestamp, 16-byte GID)")
        seq, ts, _ = struct.unpack_from("<qqB", raw)
        return cls(seq, ts, bytes(raw[17:]))
