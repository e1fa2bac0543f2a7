"""What the system saw and produced, as ROS 2 messages in one MCAP file (Foxglove and Rerun open it as
it is). Topics (all in frame ``map``, stamped):

==========================  ==============================  ==========================================
topic                       type                            from
==========================  ==============================  ==========================================
/camera/color/image_raw     sensor_msgs/Image rgb8          every RgbdFrame
/camera/depth/image_raw     sensor_msgs/Image 32FC1 / 16UC1 every RgbdFrame (registered to colour)
/camera/color/camera_info   sensor_msgs/CameraInfo          every RgbdFrame
/tf                         tf2_msgs/TFMessage              map -> camera optical (frames), map -> base_link (states)
/robot/path                 nav_msgs/Path                   the base positions so far (every 10 states, and at the end)
/cmd_vel                    geometry_msgs/Twist             every VelocityCommand
/gsm/goal_image             sensor_msgs/Image rgb8          each goal
/gsm/goal_camera            geometry_msgs/PoseStamped       each goal's estimate
/gsm/target                 geometry_msgs/PoseStamped       each goal's estimate
/gsm/plan                   nav_msgs/Path                   each goal's planned path
/gsm/gaussians              sensor_msgs/PointCloud2         the map's Gaussian centres, coloured
==========================  ==============================  ==========================================
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from shared.messages import PlannedPath, RgbdFrame, RobotState, TargetEstimate, VelocityCommand
from shared.ros import encode
from shared.ros.bag import RosbagWriter

from .adapter import cloud_of, goal_msgs, path_of, twist_of

PATH_EVERY = 10


class McapRecorder:
    def __init__(self, out: Path, max_cloud_points: int = 200_000):
        self.out = Path(out)
        self._w = RosbagWriter(self.out, "mcap")
        self._lock = threading.Lock()
        self._trail: list[np.ndarray] = []
        self._last_ns = 0
        self.max_cloud_points = max_cloud_points
        self.counts: dict[str, int] = {}
        self._closed = False

    def _write(self, topic: str, msg, stamp_ns: int) -> None:
        if self._closed:  # samples still arriving after the recording ended are not part of it
            return
        self._w.write(topic, msg, stamp_ns)
        self._last_ns = max(self._last_ns, stamp_ns)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def frame(self, f: RgbdFrame) -> None:
        t, cam = f.stamp_ns, f.frame_id
        with self._lock:
            self._write("/tf", encode.tf_message([("map", cam, t, f.world_from_camera.matrix())]), t)
            self._write("/camera/color/camera_info",
                        encode.camera_info_msg(f.intrinsics.K_matrix(), f.intrinsics.width, f.intrinsics.height, t, cam), t)
            self._write("/camera/color/image_raw", encode.image_msg(f.rgb, t, cam), t)
            self._write("/camera/depth/image_raw", encode.image_msg(f.depth, t, cam), t)

    def state(self, s: RobotState) -> None:
        T = s.world_from_base.matrix()
        with self._lock:
            self._write("/tf", encode.tf_message([("map", "base_link", s.stamp_ns, T)]), s.stamp_ns)
            self._trail.append(T)
            if len(self._trail) % PATH_EVERY == 0:
                self._write("/robot/path", encode.path_msg(self._trail, s.stamp_ns), s.stamp_ns)

    def command(self, c: VelocityCommand) -> None:
        with self._lock:
            self._write("/cmd_vel", twist_of(c), c.stamp_ns)

    def goal(self, image: np.ndarray, est: TargetEstimate, path: PlannedPath | None, stamp_ns: int | None = None) -> None:
        t = stamp_ns or max(self._last_ns, time.time_ns())
        cam, tgt = goal_msgs(est, t)
        with self._lock:
            self._write("/gsm/goal_image", encode.image_msg(np.ascontiguousarray(image), t, "goal_camera"), t)
            self._write("/gsm/goal_camera", cam, t)
            self._write("/gsm/target", tgt, t)
            if path is not None and path.reachable:
                self._write("/gsm/plan", path_of(path, t), t)

    def gaussians(self, means: np.ndarray, sh_dc: np.ndarray, stamp_ns: int | None = None) -> None:
        with self._lock:
            t = stamp_ns or self._last_ns
            self._write("/gsm/gaussians", cloud_of(means, sh_dc, t, self.max_cloud_points), t)

    def close(self) -> Path:
        with self._lock:
            if self._closed:
                return self.out
            if self._trail:
                self._write("/robot/path", encode.path_msg(self._trail, self._last_ns), self._last_ns)
            self._closed = True
            return self._w.close()


def draw(mcap: Path, out: Path, max_z: float = 1.8) -> Path:
    """A picture of a recording as a viewer shows it: top-down, the Gaussians below ``max_z`` m (a floor
    plan: the ceiling would hide the rest) as coloured points, the robot's path, the planned path, goal
    camera and target; beside it the last colour image and the goal image. Read back through rosbags,
    so the picture shows what the file holds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from shared.ros.decode import decode_colour
    from shared.ros.msgs import deserialize, pose_matrix
    from rosbags.rosbag2 import Reader

    last: dict[str, object] = {}
    n: dict[str, int] = {}
    with Reader(Path(mcap)) as r:
        for c, _, raw in r.messages():
            n[c.topic] = n.get(c.topic, 0) + 1
            if c.topic in ("/camera/color/image_raw", "/gsm/goal_image", "/gsm/gaussians", "/robot/path", "/gsm/plan",
                           "/gsm/goal_camera", "/gsm/target"):
                last[c.topic] = deserialize(raw, c.msgtype)
    fig = plt.figure(figsize=(13, 6.5))
    ax = fig.add_axes([0.06, 0.08, 0.52, 0.82])
    if "/gsm/gaussians" in last:
        pc = last["/gsm/gaussians"]
        rec = np.frombuffer(np.asarray(pc.data).tobytes(), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
        rec = rec[rec["z"] < max_z]
        rec = rec[np.argsort(rec["z"])]  # higher points drawn last, as seen from above
        rgb = np.stack([(rec["rgb"] >> 16) & 255, (rec["rgb"] >> 8) & 255, rec["rgb"] & 255], 1) / 255.0
        ax.scatter(rec["x"], rec["y"], c=rgb, s=2.0, marker="s", linewidths=0)
    for topic, style, label in (("/robot/path", "-", "robot path"), ("/gsm/plan", "--", "planned path")):
        if topic in last:
            xy = np.array([[p.pose.position.x, p.pose.position.y] for p in last[topic].poses])
            if len(xy):
                ax.plot(xy[:, 0], xy[:, 1], style, lw=2, label=f"{label} ({topic})")
    if "/gsm/goal_camera" in last:
        T = pose_matrix(last["/gsm/goal_camera"].pose)
        ax.quiver(T[0, 3], T[1, 3], T[0, 2], T[1, 2], color="red", scale=8, width=0.006, label="goal camera")
    if "/gsm/target" in last:
        p = last["/gsm/target"].pose.position
        ax.plot([p.x], [p.y], "*", ms=18, color="gold", mec="k", label="target")
    ax.set_aspect("equal")
    ax.set_xlabel("map x (m)")
    ax.set_ylabel("map y (m)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"{Path(mcap).name} (top-down, map frame): {n.get('/camera/color/image_raw', 0)} images, "
                 f"{n.get('/tf', 0)} TF messages, {n.get('/cmd_vel', 0)} Twists", fontsize=9)
    for k, (topic, title) in enumerate((("/camera/color/image_raw", "last /camera/color/image_raw"),
                                        ("/gsm/goal_image", "/gsm/goal_image"))):
        a = fig.add_axes([0.62, 0.53 - 0.46 * k, 0.36, 0.4])
        a.axis("off")
        if topic in last:
            a.imshow(decode_colour(last[topic]))
        a.set_title(title, fontsize=9)
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
