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
/gsm/goal_image             sensor_msgs/Image rgb8          every GoalLocalized (each answered goal)
/gsm/goal_camera            geometry_msgs/PoseStamped       every GoalLocalized: the goal camera
/gsm/target                 geometry_msgs/PoseStamped       every GoalLocalized: the target object
/gsm/plan                   nav_msgs/Path                   every reachable PathPlanned (queries, drives)
/gsm/occupancy              nav_msgs/OccupancyGrid          every OccupancyGrid the planner published
/gsm/gaussians              sensor_msgs/PointCloud2         the map's Gaussian centres, coloured (at the end)
==========================  ==============================  ==========================================

Goals, plans and grids come from the bus events ``map.localized``, ``map.planned`` and
``map.occupancy`` (the answers themselves are query replies, which only their callers see).
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from shared.messages import GoalLocalized, OccupancyGrid, PathPlanned, RgbdFrame, RobotState, VelocityCommand
from shared.ros import encode
from shared.ros.bag import RosbagWriter

from .adapter import cloud_of, goal_msgs, grid_of, path_of, twist_of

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

    def goal(self, ev: GoalLocalized) -> None:
        t = ev.stamp_ns
        cam, tgt = goal_msgs(ev.estimate, t)
        with self._lock:
            self._write("/gsm/goal_image", encode.image_msg(np.ascontiguousarray(ev.image), t, "goal_camera"), t)
            self._write("/gsm/goal_camera", cam, t)
            self._write("/gsm/target", tgt, t)

    def plan(self, ev: PathPlanned) -> None:
        if ev.path.reachable:
            with self._lock:
                self._write("/gsm/plan", path_of(ev.path, ev.stamp_ns), ev.stamp_ns)

    def occupancy(self, g: OccupancyGrid) -> None:
        with self._lock:
            self._write("/gsm/occupancy", grid_of(g), g.stamp_ns)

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
    """A picture of a recording as a viewer shows it: top-down, the last occupancy grid (free light,
    occupied dark, unknown white), over it the Gaussians below ``max_z`` m (a floor plan: the ceiling
    would hide the rest) as coloured points, the robot's path, the last goal's planned path (the first
    plan after it), goal camera and target; beside it the last colour image and the goal image. Read
    back through rosbags, so the picture shows what the file holds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from shared.ros.decode import decode_colour
    from shared.ros.msgs import deserialize, pose_matrix
    from rosbags.rosbag2 import Reader

    last: dict[str, object] = {}
    n: dict[str, int] = {}
    plans: list[tuple[int, bytes, str]] = []  # (time, CDR, type) of every path
    goal_t = -1
    with Reader(Path(mcap)) as r:
        for c, t, raw in r.messages():
            n[c.topic] = n.get(c.topic, 0) + 1
            if c.topic == "/gsm/plan":
                plans.append((t, raw, c.msgtype))
            elif c.topic in ("/camera/color/image_raw", "/gsm/goal_image", "/gsm/gaussians", "/robot/path",
                             "/gsm/goal_camera", "/gsm/target", "/gsm/occupancy"):
                last[c.topic] = deserialize(raw, c.msgtype)
                goal_t = t if c.topic == "/gsm/goal_image" else goal_t
    if plans:  # the goal's own plan, not the drive's last replan near the target
        _, raw, ty = next((p for p in plans if p[0] >= goal_t), plans[-1])
        last["/gsm/plan"] = deserialize(raw, ty)
    fig = plt.figure(figsize=(13, 6.5))
    ax = fig.add_axes([0.06, 0.08, 0.52, 0.82])
    if "/gsm/occupancy" in last:
        g = last["/gsm/occupancy"]
        cells = np.asarray(g.data, dtype=np.int8).reshape(g.info.height, g.info.width)
        shade = np.where(cells == 100, 0.35, np.where(cells == 0, 0.88, 1.0))
        o, res = g.info.origin.position, g.info.resolution
        ax.imshow(shade, cmap="gray", vmin=0, vmax=1, origin="lower", interpolation="nearest",
                  extent=(o.x, o.x + res * g.info.width, o.y, o.y + res * g.info.height))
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
                 f"{n.get('/tf', 0)} TF messages, {n.get('/cmd_vel', 0)} Twists, {n.get('/gsm/plan', 0)} plans, "
                 f"{n.get('/gsm/occupancy', 0)} occupancy grids", fontsize=9)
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
