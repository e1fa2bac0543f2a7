"""The ROS 2 adapter's logic (no Zenoh here: ``node.py`` wires it).

:class:`RosAdapter` turns CDR samples of the robot's topics into our :class:`~shared.messages.RgbdFrame`
and :class:`~shared.messages.RobotState` (through :class:`shared.ros.rgbd.RgbdStream`, as the rosbag2
reader does), counts every refusal by reason and says which inputs are missing; the ``*_msg``
functions turn what the system produces into ROS 2 messages (frame ``map``, stamped).
"""

from __future__ import annotations

import collections
import threading
import time
import uuid
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import ValidationError

from shared.gaussians import sh_dc_to_rgb
from shared.geometry import yaw_from_quat_xyzw
from shared.messages import (CameraIntrinsics, GoalQuery, OccupancyGrid, PlannedPath, Pose, RgbdFrame, RobotState,
                             TargetEstimate, VelocityCommand)
from shared.ros import encode
from shared.ros.msgs import (
    CAMERA_INFO,
    COMPRESSED_IMAGE,
    IMAGE,
    ODOMETRY,
    TF_MESSAGE,
    RosDecodeError,
    deserialize,
)
from shared.ros.rgbd import RgbdStream, decode_image, decode_pair
from shared.ros.tf import TfLookupError

from .config import RosConfig

INPUT_ROLES = ("colour", "depth", "camera_info", "tf", "tf_static", "odom")


def input_types(cfg: RosConfig) -> dict[str, str]:
    """Message type of every input role this configuration reads (roles with no topic are left out)."""
    t = cfg.topics
    types = {"colour": COMPRESSED_IMAGE if t.colour_transport == "compressed" else IMAGE,
             "depth": COMPRESSED_IMAGE if t.depth_transport == "compressed" else IMAGE,
             "camera_info": CAMERA_INFO, "tf": TF_MESSAGE, "tf_static": TF_MESSAGE, "odom": ODOMETRY}
    if cfg.pose_source != "odometry":
        types.pop("odom")
    return {r: ty for r, ty in types.items() if getattr(t, r)}


@dataclass
class Produced:
    frame: RgbdFrame
    state: RobotState | None


class RosAdapter:
    def __init__(self, cfg: RosConfig, robot_id: str = "robot0"):
        self.cfg = cfg
        self.robot_id = robot_id
        self.types = input_types(cfg)
        self.stream = RgbdStream(cfg.stream())
        self.rejected: collections.Counter[str] = collections.Counter()
        self._last_seen: dict[str, float] = {}
        self._t0 = time.monotonic()
        self._seq = 0
        self.last_error = ""
        self._lock = threading.Lock()

    def topic(self, role: str) -> str:
        return self.cfg.resolve(getattr(self.cfg.topics, role))

    # ------------------------------------------------------------------------------------ input
    def on_sample(self, role: str, raw: bytes, now: float | None = None) -> list[Produced]:
        """One CDR sample of an input role; returns the frames (and states) it completes. Never raises
        for bad input: the refusal is counted under ``rejected[<role>.<reason>]``."""
        with self._lock:
            self._last_seen[role] = time.monotonic() if now is None else now
            try:
                msg = deserialize(raw, self.types[role])
            except RosDecodeError as exc:
                self.rejected[f"{role}.{exc.reason}"] += 1
                return []
            pairs = self.stream.dispatch(role, msg)
            out = []
            for p in pairs:
                try:
                    rgb, depth, K, bad = decode_pair((self.types["colour"], p.colour), (self.types["depth"], p.depth),
                                                     p.camera, self.cfg.depth_scale, keep_units=True)
                    if bad:
                        self.rejected["depth.invalid_pixels_zeroed"] += 1
                    frame = RgbdFrame(
                        stamp_ns=p.stamp_ns, seq=self._seq, frame_id=p.camera_frame or "camera_optical",
                        robot_id=self.robot_id, rgb=rgb, depth=depth,
                        world_from_camera=Pose.from_matrix(p.world_from_camera, frame_id="world"),
                        intrinsics=CameraIntrinsics.from_K(K, rgb.shape[1], rgb.shape[0], depth_scale=self.cfg.depth_scale))
                except RosDecodeError as exc:
                    self.rejected[f"frame.{exc.reason}"] += 1
                    continue
                except (ValidationError, ValueError) as exc:
                    self.rejected["frame.invalid"] += 1
                    self.last_error = str(exc)[:300]
                    continue
                self._seq += 1
                out.append(Produced(frame, self._state(p.stamp_ns, p.world_frame, p.camera_frame)))
            return out

    def _state(self, stamp: int, world_frame: str, camera_frame: str) -> RobotState | None:
        """The base pose at a frame's stamp (None when TF does not reach the base frame)."""
        try:
            T = self.stream.tf.lookup(world_frame, self.cfg.base_frame, stamp)
            base_cam = self.stream.tf.lookup(self.cfg.base_frame, camera_frame, stamp)
        except TfLookupError as exc:
            self.rejected[f"state.{exc.reason}"] += 1
            return None
        fwd = base_cam[:3, 2]  # the optical axis in the base frame: its elevation is the camera pitch
        pitch = float(np.arctan2(fwd[2], np.hypot(fwd[0], fwd[1])))
        return RobotState(stamp_ns=stamp, robot_id=self.robot_id, world_from_base=Pose.from_matrix(T, frame_id="world"),
                          camera_pitch_rad=pitch, step=self._seq)

    # ----------------------------------------------------------------------------------- health
    def missing(self, now: float | None = None) -> list[str]:
        """Inputs silent for ``stale_after_s`` (or never heard), e.g. ``no camera_info on
        /camera/color/camera_info for 5 s``. ``/tf_static`` is latched: heard once is enough."""
        now = time.monotonic() if now is None else now
        out = []
        for role in self.types:
            last = self._last_seen.get(role)
            if role == "tf_static" and last is not None:
                continue
            ref = self._t0 if last is None else last
            if now - ref >= self.cfg.stale_after_s:
                out.append(f"no {role} on {self.topic(role)} for {now - ref:.0f} s")
        if self.stream.camera is None and "camera_info" in self.types and not any("camera_info" in m for m in out):
            out.append(f"no valid camera_info on {self.topic('camera_info')} yet")
        return out

    def stats(self) -> dict[str, Any]:
        with self._lock:
            counts = collections.Counter(self.rejected)
            counts.update(self.stream.counts())
            return {"frames": self._seq, "last_error": self.last_error, "rejected": dict(counts), "waiting_for_tf": self.stream.waiting(),
                    "pairing_queue": self.stream.pairer.pending(), "missing": self.missing(),
                    "frames_known": sorted(self.stream.tf.frames())}

    # ------------------------------------------------------------------------------------- goals
    def goal_query(self, raw: bytes, msgtype: str, map_id: str, robot: RobotState | None) -> GoalQuery:
        """A goal image from the ROS side as the query the gateway would send; raises
        :class:`RosDecodeError` for an unusable image."""
        msg = deserialize(raw, msgtype)
        rgb, _ = decode_image(msgtype, msg, "colour", self.cfg.depth_scale)
        try:
            return GoalQuery(request_id=uuid.uuid4().hex[:16], map_id=map_id, image=rgb,
                             robot_pose=robot.world_from_base if robot is not None else None)
        except ValidationError as exc:
            raise RosDecodeError("bad_goal_image", str(exc).splitlines()[-1]) from exc


# ----------------------------------------------------------------------------------- outputs
def twist_of(cmd: VelocityCommand) -> Any:
    """``geometry_msgs/Twist`` of a velocity command (zero for ``stop``). Camera pitch rate has no
    Twist field: a robot with a pan-tilt head takes it elsewhere."""
    return encode.twist_msg(0.0, 0.0) if cmd.stop else encode.twist_msg(cmd.linear_mps, cmd.angular_radps)


def goal_msgs(est: TargetEstimate, stamp_ns: int) -> tuple[Any, Any]:
    """``(goal camera, target)`` as ``geometry_msgs/PoseStamped`` in ``map``; the target keeps the goal
    camera's heading on the floor (what a navigator's goal needs besides the position)."""
    cam = est.goal_camera.matrix()
    tgt = np.eye(4)
    fwd = cam[:3, 2]
    yaw = float(np.arctan2(fwd[1], fwd[0]))
    tgt[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    tgt[:3, 3] = est.target_position
    return encode.pose_stamped_msg(cam, stamp_ns), encode.pose_stamped_msg(tgt, stamp_ns)


def path_of(path: PlannedPath, stamp_ns: int) -> Any:
    """``nav_msgs/Path`` of a planned path (floor waypoints, each facing the next)."""
    return encode.path_msg(encode.waypoint_poses(np.asarray(path.waypoints, float).reshape(-1, 2),
                                                 final_yaw=path.final_yaw_rad), stamp_ns)


def grid_of(g: OccupancyGrid) -> Any:
    """``nav_msgs/OccupancyGrid`` in ``map`` of the planner's grid (same cells, origin at the floor)."""
    return encode.occupancy_msg(g.cells, g.origin_xy, g.resolution_m, g.stamp_ns,
                                origin_z=g.floor_z if g.floor_z is not None else 0.0)


def robot_yaw(state: RobotState) -> float:
    return yaw_from_quat_xyzw(state.world_from_base.orientation)


def cloud_of(means: np.ndarray, sh_dc: np.ndarray, stamp_ns: int, max_points: int) -> Any:
    """``sensor_msgs/PointCloud2`` of Gaussian centres ``[N, 3]`` (m, map) coloured by their DC colour;
    an evenly strided subset when there are more than ``max_points``."""
    step = max(1, int(np.ceil(len(means) / max_points)))
    rgb = np.round(sh_dc_to_rgb(sh_dc[::step]) * 255).astype(np.uint8)
    return encode.point_cloud_msg(means[::step], rgb, stamp_ns)
