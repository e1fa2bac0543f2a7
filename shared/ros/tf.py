"""A TF buffer: the tree of ``/tf`` and ``/tf_static`` (and odometry as ``odom -> base``), looked
up at a stamp with interpolation (linear position, spherical-linear rotation), like tf2.

Frames are names without a leading ``/``. Each child has one parent (a tree, as tf2 requires);
a dynamic edge keeps its samples for ``cache_s`` seconds. A lookup that would extrapolate beyond
``tolerance_ns`` or falls into a gap wider than ``max_gap_ns`` is refused with the reason.
"""

from __future__ import annotations

import bisect
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shared.geometry import matrix_to_pose, pose_to_matrix, quat_slerp_xyzw, se3_inverse
from shared.ros.msgs import RosDecodeError, pose_matrix, stamp_ns, transform_matrix


class TfLookupError(RosDecodeError):
    """A transform that is not known (yet) at the stamp asked; ``reason`` is ``tf_missing``,
    ``tf_future`` (newer data may still come) or ``tf_past`` / ``tf_gap``."""


def _interpolate(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray], s: float) -> np.ndarray:
    """4x4 pose between (position, xyzw) samples a and b at ``s``: linear position, slerp rotation."""
    return pose_to_matrix((1 - s) * a[0] + s * b[0], quat_slerp_xyzw(a[1], b[1], s))


@dataclass
class _Edge:
    parent: str
    static: bool
    stamps: list[int] = field(default_factory=list)
    poses: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (position, xyzw)


def _clean(frame: str) -> str:
    return str(frame).lstrip("/")


class TfBuffer:
    def __init__(self, cache_s: float = 30.0, tolerance_ns: int = 0, max_gap_ns: int = 1_000_000_000):
        self.cache_ns = int(cache_s * 1e9)
        self.tolerance_ns = int(tolerance_ns)
        self.max_gap_ns = int(max_gap_ns)
        self._edges: dict[str, _Edge] = {}
        self._lock = threading.Lock()

    # ------------------------------------------------------------------------------------ input
    def set_transform(self, parent: str, child: str, stamp: int, T: np.ndarray, static: bool = False) -> None:
        """Add ``parent_from_child`` (4x4) at ``stamp`` ns. Raises :class:`RosDecodeError`
        (``bad_transform``) for non-finite or non-rigid input, ``tf_reparent`` when a child changes parent,
        ``out_of_order`` for a sample older than the edge's newest (dropped)."""
        parent, child = _clean(parent), _clean(child)
        if not parent or not child or parent == child:
            raise RosDecodeError("bad_transform", f"transform {parent!r} -> {child!r} needs two distinct frames")
        T = np.asarray(T, dtype=np.float64)
        if not np.isfinite(T).all():
            raise RosDecodeError("bad_transform", f"transform {parent} -> {child} holds NaN / inf")
        p, q = matrix_to_pose(T)
        with self._lock:
            e = self._edges.get(child)
            if e is None or e.static != static:
                e = self._edges[child] = _Edge(parent, static)
            elif e.parent != parent:
                raise RosDecodeError("tf_reparent", f"frame {child} has parent {e.parent}, not {parent} (not a tree)")
            if static:
                e.stamps, e.poses = [stamp], [(p, q)]
                return
            if e.stamps and stamp < e.stamps[-1]:
                raise RosDecodeError("out_of_order", f"transform {parent} -> {child} at {stamp} ns is older "
                                                     f"than the last one ({e.stamps[-1]} ns)")
            if e.stamps and stamp == e.stamps[-1]:
                e.poses[-1] = (p, q)
                return
            e.stamps.append(stamp)
            e.poses.append((p, q))
            cut = bisect.bisect_left(e.stamps, stamp - self.cache_ns)
            if cut > 0:
                del e.stamps[:cut], e.poses[:cut]

    def add_tf_message(self, msg: Any, static: bool = False) -> list[RosDecodeError]:
        """Every transform of a ``tf2_msgs/TFMessage``; the refused ones are returned, not raised."""
        errors = []
        for t in msg.transforms:
            try:
                try:
                    T = transform_matrix(t.transform)
                except ValueError as exc:  # a zero or NaN quaternion
                    raise RosDecodeError("bad_transform", f"{t.header.frame_id} -> {t.child_frame_id}: {exc}") from exc
                self.set_transform(t.header.frame_id, t.child_frame_id, stamp_ns(t.header), T, static)
            except RosDecodeError as exc:
                errors.append(exc)
        return errors

    def add_odometry(self, msg: Any) -> None:
        """``nav_msgs/Odometry`` as the dynamic edge ``header.frame_id -> child_frame_id``."""
        try:
            T = pose_matrix(msg.pose.pose)
        except ValueError as exc:
            raise RosDecodeError("bad_transform", f"odometry {msg.header.frame_id} -> {msg.child_frame_id}: {exc}") from exc
        self.set_transform(msg.header.frame_id, msg.child_frame_id, stamp_ns(msg.header), T)

    # ----------------------------------------------------------------------------------- lookup
    def frames(self) -> set[str]:
        with self._lock:
            return self._frames()

    def _frames(self) -> set[str]:
        return set(self._edges) | {e.parent for e in self._edges.values()}

    def _chain(self, frame: str) -> list[str]:
        out = [frame]
        while out[-1] in self._edges and len(out) < 64:
            out.append(self._edges[out[-1]].parent)
        return out

    def _edge_at(self, child: str, stamp: int) -> np.ndarray:
        e = self._edges[child]
        if e.static:
            return pose_to_matrix(*e.poses[0])
        st = e.stamps
        k = bisect.bisect_left(st, stamp)
        if k < len(st) and st[k] == stamp:
            return pose_to_matrix(*e.poses[k])
        if k == len(st):
            if stamp - st[-1] <= self.tolerance_ns:
                return pose_to_matrix(*e.poses[-1])
            raise TfLookupError("tf_future", f"{e.parent} -> {child} known up to {st[-1]} ns, asked {stamp} ns "
                                             f"({(stamp - st[-1]) / 1e6:.1f} ms later)")
        if k == 0:
            if st[0] - stamp <= self.tolerance_ns:
                return pose_to_matrix(*e.poses[0])
            raise TfLookupError("tf_past", f"{e.parent} -> {child} known from {st[0]} ns, asked {stamp} ns "
                                           f"({(st[0] - stamp) / 1e6:.1f} ms earlier)")
        if st[k] - st[k - 1] > self.max_gap_ns:
            raise TfLookupError("tf_gap", f"{e.parent} -> {child} has a {(st[k] - st[k - 1]) / 1e9:.2f} s gap "
                                          f"around {stamp} ns")
        s = (stamp - st[k - 1]) / (st[k] - st[k - 1])
        return _interpolate(e.poses[k - 1], e.poses[k], s)

    def lookup(self, target: str, source: str, stamp: int) -> np.ndarray:
        """4x4 ``target_from_source`` at ``stamp`` ns (e.g. ``lookup("map", "camera_optical", t)`` is
        the camera's pose in the map). Raises :class:`TfLookupError`."""
        target, source = _clean(target), _clean(source)
        with self._lock:
            up_s, up_t = self._chain(source), self._chain(target)
            common = next((f for f in up_s if f in set(up_t)), None)
            if common is None:
                raise TfLookupError("tf_missing", f"no transform chain connects {target} and {source} "
                                                  f"(known frames: {', '.join(sorted(self._frames())) or 'none'})")
            T_common_source = np.eye(4)
            for child in up_s[: up_s.index(common)]:
                T_common_source = self._edge_at(child, stamp) @ T_common_source
            T_common_target = np.eye(4)
            for child in up_t[: up_t.index(common)]:
                T_common_target = self._edge_at(child, stamp) @ T_common_target
        return se3_inverse(T_common_target) @ T_common_source

    def latest_stamp(self, child: str) -> int | None:
        """Newest stamp of a dynamic edge (None for unknown or static frames)."""
        with self._lock:
            e = self._edges.get(_clean(child))
            return e.stamps[-1] if e is not None and not e.static and e.stamps else None
