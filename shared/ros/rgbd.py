"""From ROS 2 camera topics to RGB-D frames with camera poses: the one pipeline that the ROS adapter
(live) and the rosbag2 reader (recordings) share.

:class:`RgbdStream` takes messages by role (``colour``, ``depth``, ``camera_info``, ``tf``,
``tf_static``, ``odom``), pairs colour and depth by stamp (:class:`~shared.ros.pairing.ApproxTimePairer`),
looks the colour camera's optical frame up in the world frame at the colour stamp
(:class:`~shared.ros.tf.TfBuffer`) and returns :class:`Paired` records; pairs whose transform has not
arrived yet wait up to ``tf_wait_ns``. Images stay opaque items here, so a recording can pair by
header first and decode later; :func:`decode_pair` turns a pair's two messages into our arrays.
Every drop is counted in ``rejected`` by reason.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shared.ros import decode
from shared.ros.decode import CameraModel
from shared.ros.msgs import COMPRESSED_IMAGE, IMAGE, RosDecodeError, stamp_ns
from shared.ros.pairing import ApproxTimePairer, Stamped
from shared.ros.tf import TfBuffer, TfLookupError

ROLES = ("colour", "depth", "camera_info", "tf", "tf_static", "odom")


@dataclass
class StreamSettings:
    """How a stream of ROS camera topics becomes frames (see ``services/ros/config.py`` for the
    documented settings a deployment sets)."""

    slop_ns: int = 20_000_000
    depth_scale: float = 0.001
    world_frames: tuple[str, ...] = ("map", "odom")
    undistort: bool = True
    tf_wait_ns: int = 500_000_000
    tf_tolerance_ns: int = 0
    tf_cache_s: float = 30.0
    max_queue: int = 30


@dataclass
class Paired:
    """A colour + depth pair with the pose of the colour camera (optical) at the colour stamp."""

    stamp_ns: int
    colour: Any
    depth: Any
    camera: CameraModel | None  # None: the pair came before any camera info and waits for one
    world_from_camera: np.ndarray
    world_frame: str
    camera_frame: str


@dataclass
class _Waiting:
    c: Stamped
    d: Stamped
    camera_frame: str
    camera: CameraModel | None  # None: the pair came before any camera info and waits for one


@dataclass
class RgbdStream:
    settings: StreamSettings = field(default_factory=StreamSettings)

    def __post_init__(self) -> None:
        s = self.settings
        self.tf = TfBuffer(cache_s=s.tf_cache_s, tolerance_ns=s.tf_tolerance_ns)
        self.pairer = ApproxTimePairer(s.slop_ns, s.max_queue)
        self.camera: CameraModel | None = None
        self.rejected: collections.Counter[str] = collections.Counter()
        self._waiting: collections.deque[_Waiting] = collections.deque()
        self.newest_image_ns = 0

    # -------------------------------------------------------------------------------- messages
    def camera_info(self, msg: Any) -> list[Paired]:
        try:
            self.camera = decode.camera_model(msg, allow_distortion=self.settings.undistort)
        except RosDecodeError as exc:
            self.rejected[f"camera_info.{exc.reason}"] += 1
            raise
        return self._retry()

    def transforms(self, msg: Any, static: bool) -> list[Paired]:
        """A ``tf2_msgs/TFMessage``; returns the waiting pairs it completes."""
        for exc in self.tf.add_tf_message(msg, static):
            self.rejected[f"tf.{exc.reason}"] += 1
        return self._retry()

    def odometry(self, msg: Any) -> list[Paired]:
        try:
            self.tf.add_odometry(msg)
        except RosDecodeError as exc:
            self.rejected[f"odom.{exc.reason}"] += 1
            raise
        return self._retry()

    def image(self, stream: str, msg: Any, item: Any = None) -> list[Paired]:
        """A colour or depth image (its header is read here; ``item`` defaults to ``msg``)."""
        t = stamp_ns(msg.header)
        self.newest_image_ns = max(self.newest_image_ns, t)
        pairs = self.pairer.push(stream, t, (msg if item is None else item, str(msg.header.frame_id)))
        for c, d in pairs:
            self._waiting.append(_Waiting(c, d, c.item[1], self.camera))
        return self._retry()

    def dispatch(self, role: str, msg: Any, item: Any = None) -> list[Paired]:
        """Route one decoded message by role; refused messages are counted, never raised."""
        try:
            if role in ("colour", "depth"):
                return self.image(role, msg, item)
            if role == "camera_info":
                return self.camera_info(msg)
            if role in ("tf", "tf_static"):
                return self.transforms(msg, role == "tf_static")
            if role == "odom":
                return self.odometry(msg)
        except RosDecodeError:
            return []
        raise KeyError(f"unknown role {role!r}; expected one of {ROLES}")

    # ------------------------------------------------------------------------------------ pose
    def camera_pose(self, camera_frame: str, stamp: int) -> tuple[np.ndarray, str]:
        """``world_from_camera`` (4x4) and the world frame used (the first of ``world_frames`` that the
        TF tree connects to the camera)."""
        err: TfLookupError | None = None
        for wf in self.settings.world_frames:
            try:
                return self.tf.lookup(wf, camera_frame, stamp), wf
            except TfLookupError as exc:
                if err is None or err.reason == "tf_missing":
                    err = exc
        assert err is not None
        raise err

    def _retry(self) -> list[Paired]:
        out, keep = [], collections.deque()
        while self._waiting:
            w = self._waiting.popleft()
            waited = self.newest_image_ns - w.c.stamp_ns
            if w.camera is None:
                w.camera = self.camera
                if w.camera is None:
                    if waited <= self.settings.tf_wait_ns:
                        keep.append(w)
                    else:
                        self.rejected["no_camera_info"] += 1
                    continue
            try:
                T, wf = self.camera_pose(w.camera_frame, w.c.stamp_ns)
            except TfLookupError as exc:
                if exc.reason in ("tf_future", "tf_missing") and waited <= self.settings.tf_wait_ns:
                    keep.append(w)
                else:
                    self.rejected[f"pose.{exc.reason}"] += 1
                continue
            out.append(Paired(w.c.stamp_ns, w.c.item[0], w.d.item[0], w.camera, T, wf, w.camera_frame))
        self._waiting = keep
        return out

    def flush(self) -> list[Paired]:
        """At the end of a recording: the waiting pairs that the TF now completes; the rest counted."""
        self.newest_image_ns = np.iinfo(np.int64).max
        return self._retry()

    def counts(self) -> dict[str, int]:
        """Every drop so far by reason (``pairing.*``, ``pose.*``, ``tf.*``, ``camera_info.*`` ...)."""
        out = dict(self.rejected)
        out.update({f"pairing.{k}": v for k, v in self.pairer.dropped.items()})
        return out

    def waiting(self) -> int:
        return len(self._waiting)


def decode_image(msgtype: str, msg: Any, role: str, depth_scale: float) -> tuple[np.ndarray, int]:
    """(array, invalid depth count) of a colour / depth ``Image`` or ``CompressedImage``."""
    if msgtype == IMAGE:
        return (decode.decode_colour(msg), 0) if role == "colour" else decode.decode_depth(msg, depth_scale)
    if msgtype == COMPRESSED_IMAGE:
        if role == "colour":
            return decode.decode_compressed_colour(msg), 0
        return decode.decode_compressed_depth(msg, depth_scale)
    raise RosDecodeError("unsupported_type", f"{role} topic carries {msgtype}, expected {IMAGE} or {COMPRESSED_IMAGE}")


def decode_pair(colour: tuple[str, Any], depth: tuple[str, Any], cam: CameraModel, depth_scale: float = 0.001,
                keep_units: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """``(rgb uint8 [H, W, 3], depth float32 [H, W] m, K [3, 3], invalid depth pixels)`` of a pair's
    ``(msgtype, msg)`` colour and depth messages, undistorted with the camera model. With
    ``keep_units``, 16UC1 depth stays uint16 in units of ``depth_scale`` (no conversion).

    Depth must be registered to colour (``aligned_depth_to_color``): sizes must agree with each other
    and with the camera info, else :class:`RosDecodeError` ``size_mismatch``."""
    rgb, _ = decode_image(colour[0], colour[1], "colour", depth_scale)
    units = decode.depth_units(depth[1]) if keep_units and depth[0] == IMAGE else None
    dep, bad = (units, 0) if units is not None else decode_image(depth[0], depth[1], "depth", depth_scale)
    h, w = rgb.shape[:2]
    if dep.shape != (h, w):
        raise RosDecodeError("size_mismatch", f"depth is {dep.shape[1]}x{dep.shape[0]}, colour {w}x{h} "
                                              "(subscribe to depth registered to colour)")
    if (cam.width, cam.height) != (w, h):
        raise RosDecodeError("size_mismatch", f"camera_info is {cam.width}x{cam.height}, images {w}x{h}")
    if cam.distorted:
        rgb, dep = cam.undistort(rgb), cam.undistort(dep, nearest=True)
    return rgb, dep, cam.K.copy(), bad
