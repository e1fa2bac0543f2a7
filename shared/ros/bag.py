"""rosbag2 recordings (sqlite3 or MCAP, a bag folder or a bare ``.mcap`` file) as an RGB-D dataset,
through the same pairing and pose lookup as the live ROS adapter (:class:`~shared.ros.rgbd.RgbdStream`).

One pass reads camera info, TF and odometry fully and only the headers of the images, pairing them by
stamp; images are decoded when a frame is accessed (so a long bag does not have to fit in memory).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from shared.datasets.frame import DatasetError, Frame, RgbdDataset
from shared.ros.msgs import CAMERA_INFO, COMPRESSED_IMAGE, IMAGE, ODOMETRY, TF_MESSAGE, RosDecodeError, deserialize, stamp_ns
from shared.ros.rgbd import Paired, RgbdStream, StreamSettings, decode_pair

# RealSense / Orbbec ROS 2 drivers' topics (depth registered to colour).
DEFAULT_TOPICS = {
    "colour": "/camera/color/image_raw",
    "depth": "/camera/aligned_depth_to_color/image_raw",
    "camera_info": "/camera/color/camera_info",
    "tf": "/tf",
    "tf_static": "/tf_static",
    "odom": "/odom",
}
_TYPES = {"colour": (IMAGE, COMPRESSED_IMAGE), "depth": (IMAGE, COMPRESSED_IMAGE), "camera_info": (CAMERA_INFO,),
          "tf": (TF_MESSAGE,), "tf_static": (TF_MESSAGE,), "odom": (ODOMETRY,)}


def parse_topics(spec: str | None) -> dict[str, str]:
    """``"colour=/cam/rgb,depth=/cam/depth"`` -> roles to topics over :data:`DEFAULT_TOPICS`
    (``color`` is accepted for ``colour``; an empty topic switches a role off)."""
    topics = dict(DEFAULT_TOPICS)
    for part in (spec or "").split(","):
        if not part.strip():
            continue
        role, sep, topic = part.partition("=")
        role = "colour" if role.strip() == "color" else role.strip()
        if not sep or role not in topics:
            raise DatasetError(f"--topics entry {part!r}: expected ROLE=/topic with ROLE one of {', '.join(topics)}")
        topics[role] = topic.strip()
    return topics


class RosbagDataset(RgbdDataset):
    """Frames of a rosbag2 recording (``fmt = "rosbag2"``); the world is the first of
    ``settings.world_frames`` the TF tree connects to the camera (REP-103, so ``z-up``)."""

    fmt = "rosbag2"

    def __init__(self, path: Path, topics: dict[str, str] | None = None, settings: StreamSettings | None = None):
        from rosbags.rosbag2 import Reader

        path = Path(path)
        self.topics = dict(DEFAULT_TOPICS, **(topics or {}))
        self.settings = settings or StreamSettings()
        try:
            self._reader = Reader(path)
            self._reader.open()
        except Exception as exc:  # noqa: BLE001 - rosbags raises its own error types
            raise DatasetError(f"{path}: not a readable rosbag2 (sqlite3 / MCAP): {exc}") from exc
        conns = {}
        have = sorted({f"{c.topic} ({c.msgtype})" for c in self._reader.connections})
        for role, topic in self.topics.items():
            cs = [c for c in self._reader.connections if c.topic == topic]
            if cs and cs[0].msgtype not in _TYPES[role]:
                raise DatasetError(f"{path}: {role} topic {topic} carries {cs[0].msgtype}, expected "
                                   f"{' or '.join(_TYPES[role])}")
            conns[role] = cs
        for role in ("colour", "depth", "camera_info"):
            if not conns[role]:
                raise DatasetError(f"{path}: no {role} topic {self.topics[role]!r}; the bag has {', '.join(have)} "
                                   "(name them with --topics colour=...,depth=...,camera_info=...)")
        self._conn = {r: cs[0] for r, cs in conns.items() if cs}
        by_id = {id(c): r for r, cs in conns.items() for c in cs}
        stream = RgbdStream(self.settings)
        pairs: list[Paired] = []
        wanted = [c for cs in conns.values() for c in cs]
        for conn, t, raw in self._reader.messages(connections=wanted):
            role = by_id.get(id(conn))
            if role is None:
                continue
            try:
                msg = deserialize(raw, conn.msgtype)
            except RosDecodeError as exc:
                stream.rejected[f"{role}.{exc.reason}"] += 1
                continue
            pairs += stream.dispatch(role, msg, item=(t, stamp_ns(msg.header)) if role in ("colour", "depth") else None)
        pairs += stream.flush()
        self.rejected = stream.counts()
        if not pairs:
            raise DatasetError(f"{path}: no colour + depth pair with a camera pose ({self.rejected or 'nothing read'})")
        cam = pairs[0].camera
        super().__init__(path, cam.K, cam.width, cam.height, "z-up")
        self._pairs = pairs
        self._poses = np.asarray([p.world_from_camera for p in pairs])
        self._stamps = np.asarray([p.stamp_ns for p in pairs], np.int64)
        self._names = [str(p.stamp_ns) for p in pairs]
        self.world_frame = pairs[0].world_frame

    def _message(self, role: str, ref: tuple[int, int]) -> tuple[str, Any]:
        conn = self._conn[role]
        bag_t, header_t = ref
        for c, _, raw in self._reader.messages(connections=[conn], start=bag_t, stop=bag_t + 1):
            msg = deserialize(raw, c.msgtype)
            if stamp_ns(msg.header) == header_t:
                return c.msgtype, msg
        raise DatasetError(f"{self.root}: {role} message at {bag_t} ns vanished from the bag")

    def _images(self, i: int):
        p = self._pairs[i]
        try:
            rgb, depth, _, _ = decode_pair(self._message("colour", p.colour), self._message("depth", p.depth),
                                           p.camera, self.settings.depth_scale)
        except RosDecodeError as exc:
            raise DatasetError(f"{self.root} frame {i} ({p.stamp_ns} ns): {exc}") from exc
        return rgb, depth, None, None

    def __getitem__(self, i):
        f = super().__getitem__(i)
        if isinstance(f, Frame):
            f.K = self._pairs[f.seq].camera.K.copy()
        return f

    def close(self) -> None:
        self._reader.close()


# ------------------------------------------------------------------------------------------ write
class RosbagWriter:
    """Write ROS 2 messages into a rosbag2 (``storage`` ``mcap`` or ``sqlite3``). ``out`` ending in
    ``.mcap`` gives one bare MCAP file (what Foxglove and Rerun open); otherwise a bag folder."""

    def __init__(self, out: Path, storage: str = "mcap"):
        import shutil
        import tempfile

        from rosbags.rosbag2 import StoragePlugin, Writer

        from shared.ros.msgs import typestore

        self.out = Path(out)
        self._file = self.out.suffix == ".mcap"
        if self.out.exists():
            raise FileExistsError(f"{self.out} exists")
        self._tmp = Path(tempfile.mkdtemp(prefix=".rosbag-", dir=self.out.parent)) if self._file else None
        self._shutil = shutil
        plugin = StoragePlugin.MCAP if (storage == "mcap" or self._file) else StoragePlugin.SQLITE3
        self._w = Writer(self._tmp / "bag" if self._file else self.out, version=9, storage_plugin=plugin)
        self._w.open()
        self._ts = typestore()
        self._conns: dict[str, Any] = {}

    def write(self, topic: str, msg: Any, stamp_ns: int) -> None:
        """Append ``msg`` on ``topic`` at log time ``stamp_ns`` (the connection is made on first use)."""
        from shared.ros.msgs import serialize

        msgtype = msg.__msgtype__
        c = self._conns.get(topic)
        if c is None:
            c = self._conns[topic] = self._w.add_connection(topic, msgtype, typestore=self._ts)
        elif c.msgtype != msgtype:
            raise ValueError(f"{topic} carries {c.msgtype}, not {msgtype}")
        self._w.write(c, int(stamp_ns), serialize(msg, msgtype))

    def close(self) -> Path:
        self._w.close()
        if self._file:
            src = next((self._tmp / "bag").glob("*.mcap"))
            src.replace(self.out)
            self._shutil.rmtree(self._tmp, ignore_errors=True)
        return self.out

    def __enter__(self) -> "RosbagWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def write_frames(frames, out: Path, storage: str = "mcap", camera_frame: str = "camera_color_optical_frame",
                 base_from_camera: np.ndarray | None = None, depth: str = "32FC1") -> Path:
    """Write RGB-D frames (:class:`~shared.datasets.frame.Frame`) as a RealSense-style rosbag2:
    colour ``rgb8``, depth registered to colour (``32FC1`` metres or ``16UC1`` mm), camera info,
    ``/tf`` ``map -> base_link`` at each frame's stamp and ``/tf_static`` ``base_link -> camera``."""
    from shared.geometry import BODY_FROM_OPTICAL, se3_inverse
    from shared.ros.encode import camera_info_msg, image_msg, tf_message

    if base_from_camera is None:
        base_from_camera = np.eye(4)
        base_from_camera[:3, :3] = BODY_FROM_OPTICAL
        base_from_camera[:3, 3] = [0.1, 0.0, 0.5]
    t_topics = DEFAULT_TOPICS
    with RosbagWriter(out, storage) as w:
        for i, f in enumerate(frames):
            t = f.stamp_ns
            if i == 0:
                w.write(t_topics["tf_static"], tf_message([("base_link", camera_frame, t, base_from_camera)]), t)
            w.write(t_topics["tf"], tf_message([("map", "base_link", t,
                                                 f.world_from_camera @ se3_inverse(base_from_camera))]), t)
            w.write(t_topics["camera_info"], camera_info_msg(f.K, f.width, f.height, t, camera_frame), t)
            w.write(t_topics["colour"], image_msg(f.rgb, t, camera_frame), t)
            d = f.depth if depth == "32FC1" else np.round(f.depth * 1000.0).astype(np.uint16)
            w.write(t_topics["depth"], image_msg(d, t, camera_frame), t)
    return Path(out)
