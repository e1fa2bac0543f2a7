"""CDR (de)serialisation of ROS 2 messages with ``rosbags``' type store (ROS 2 Humble definitions).

Message type names are ROS 2 interface names (``sensor_msgs/msg/Image``); on the wire rmw_zenoh
spells them the DDS way (:func:`dds_type_name`) and keys carry the RIHS01 type hash (:func:`type_hash`).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_typestore

from shared.geometry import matrix_to_pose, pose_to_matrix

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
ODOMETRY = "nav_msgs/msg/Odometry"
TWIST = "geometry_msgs/msg/Twist"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
PATH = "nav_msgs/msg/Path"
OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"


class RosDecodeError(ValueError):
    """A ROS message that cannot be used; ``reason`` is a short counter name, the message says why."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


@lru_cache(maxsize=1)
def typestore():
    """The one type store (ROS 2 Humble's standard messages)."""
    return get_typestore(Stores.ROS2_HUMBLE)


def types() -> Any:
    """Namespace-like access to message classes: ``types()["sensor_msgs/msg/Image"]``."""
    return typestore().types


def deserialize(raw: bytes | memoryview, msgtype: str) -> Any:
    """A message object of CDR bytes (with the 4-byte encapsulation header); raises
    :class:`RosDecodeError` (reason ``malformed_cdr``) on anything that does not parse."""
    try:
        return typestore().deserialize_cdr(raw, msgtype)
    except Exception as exc:  # noqa: BLE001 - rosbags raises several kinds on garbage
        raise RosDecodeError("malformed_cdr", f"{msgtype}: cannot deserialize {len(raw)} bytes ({exc})") from exc


def serialize(msg: Any, msgtype: str | None = None) -> bytes:
    """Little-endian CDR bytes (with the encapsulation header) of a message object."""
    return bytes(typestore().serialize_cdr(msg, msgtype or msg.__msgtype__))


def dds_type_name(msgtype: str) -> str:
    """``sensor_msgs/msg/Image`` -> ``sensor_msgs::msg::dds_::Image_`` (rmw_zenoh's key chunk)."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def type_hash(msgtype: str) -> str:
    """The RIHS01 type hash rmw_zenoh puts in keys and liveliness tokens."""
    return typestore().hash_rihs01(msgtype)


# --------------------------------------------------------------------------------- common fields
def stamp_ns(header: Any) -> int:
    """int64 ns of a ``std_msgs/Header`` (or of a ``builtin_interfaces/Time`` itself)."""
    t = getattr(header, "stamp", header)
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def time_msg(ns: int) -> Any:
    T = types()["builtin_interfaces/msg/Time"]
    return T(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def header(ns: int, frame_id: str) -> Any:
    return types()["std_msgs/msg/Header"](stamp=time_msg(ns), frame_id=frame_id)


def transform_matrix(tf: Any) -> np.ndarray:
    """4x4 float64 of a ``geometry_msgs/Transform`` (translation + xyzw rotation): parent_from_child."""
    t, q = tf.translation, tf.rotation
    return pose_to_matrix([t.x, t.y, t.z], [q.x, q.y, q.z, q.w])


def pose_matrix(pose: Any) -> np.ndarray:
    """4x4 float64 of a ``geometry_msgs/Pose`` (position + xyzw orientation)."""
    p, q = pose.position, pose.orientation
    return pose_to_matrix([p.x, p.y, p.z], [q.x, q.y, q.z, q.w])


def pose_msg(T: np.ndarray) -> Any:
    """``geometry_msgs/Pose`` of a 4x4 rigid transform."""
    ty = types()
    p, q = matrix_to_pose(T)
    return ty["geometry_msgs/msg/Pose"](
        position=ty["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=ty["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


def transform_msg(T: np.ndarray) -> Any:
    """``geometry_msgs/Transform`` of a 4x4 rigid transform."""
    ty = types()
    p, q = matrix_to_pose(T)
    return ty["geometry_msgs/msg/Transform"](
        translation=ty["geometry_msgs/msg/Vector3"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
        rotation=ty["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))
