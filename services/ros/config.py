"""Typed configuration of the ROS 2 adapter (environment prefix ``GSM_ROS_``, ``__`` between nested
names, e.g. ``GSM_ROS_TOPICS__COLOUR=/cam/rgb``, ``GSM_ROS_LAYOUT=bridge``).

Topic defaults are those of the RealSense / Orbbec ROS 2 drivers (depth registered to colour).
Relative names resolve under ``namespace`` as in ROS; absolute ones (``/x``) are used as they are.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field
from pydantic_settings import BaseSettings

from shared.ros.rgbd import StreamSettings
from shared.settings import settings_config


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class TopicConfig(_Section):
    """What the robot publishes (inputs) and where we answer (outputs); an empty name switches it off."""

    colour: str = "camera/color/image_raw"
    colour_transport: Literal["raw", "compressed"] = Field("raw", description="raw: sensor_msgs/Image; "
                                                           "compressed: sensor_msgs/CompressedImage (jpeg / png)")
    depth: str = "camera/aligned_depth_to_color/image_raw"
    depth_transport: Literal["raw", "compressed"] = Field("raw", description="compressed: compressedDepth (png)")
    camera_info: str = "camera/color/camera_info"
    tf: str = "/tf"
    tf_static: str = "/tf_static"
    odom: str = Field("odom", description="nav_msgs/Odometry, read when pose_source is odometry")
    goal_image: str = Field("gsm/goal_image", description="an image here is localized like a REST goal")
    goal_transport: Literal["raw", "compressed"] = "raw"
    cmd_vel: str = Field("cmd_vel", description="geometry_msgs/Twist from our velocity commands")
    plan: str = Field("gsm/plan", description="nav_msgs/Path of the planned path")
    goal_camera: str = Field("gsm/goal_camera", description="geometry_msgs/PoseStamped of the goal camera")
    target: str = Field("gsm/target", description="geometry_msgs/PoseStamped of the target object")
    occupancy: str = Field("gsm/occupancy", description="nav_msgs/OccupancyGrid of the map's floor")
    gaussians: str = Field("gsm/gaussians", description="sensor_msgs/PointCloud2 of the Gaussian centres")


class RosConfig(BaseSettings):
    """Everything the adapter needs; ``RosConfig()`` gives a RealSense robot on rmw_zenoh, domain 0."""

    model_config = settings_config("GSM_ROS_")

    enabled: bool = Field(False, description="gsm up starts the adapter only when true (it waits for a robot)")
    topics: TopicConfig = Field(default_factory=TopicConfig)
    namespace: str = Field("/", pattern=r"^/([A-Za-z0-9_]+(/[A-Za-z0-9_]+)*)?$",
                           description="the robot's ROS namespace (relative topics resolve under it)")
    layout: Literal["rmw_zenoh", "bridge", "both"] = Field(
        "both", description="rmw_zenoh: <domain>/<topic>/<type>/<hash> keys; bridge: zenoh-bridge-ros2dds "
                            "<bridge_namespace>/<topic> keys; both: listen on both, answer on both")
    domain_id: int = Field(0, ge=0, le=232, description="ROS_DOMAIN_ID (rmw_zenoh keys)")
    bridge_namespace: str = Field("", pattern=r"^([A-Za-z0-9_]+(/[A-Za-z0-9_]+)*)?$",
                                  description="zenoh-bridge-ros2dds' 'namespace' setting, if it has one")
    slop_s: float = Field(0.02, ge=0, le=1, description="colour and depth pair when their stamps differ by at most "
                                                      "this (message_filters' ApproximateTime slop)")
    depth_scale: float = Field(0.001, gt=0, description="metres per unit of 16UC1 depth (RealSense / Orbbec: mm)")
    world_frames: list[str] = Field(default_factory=lambda: ["map", "odom"],
                                    description="the first of these TF connects to the camera is the world")
    base_frame: str = Field("base_link", description="the robot's base (REP-105), for its state")
    pose_source: Literal["tf", "odometry"] = Field("tf", description="odometry: odom -> base from nav_msgs/"
                                                   "Odometry (the rest of the chain still from TF)")
    undistort: bool = Field(True, description="undistort plumb_bob / rational_polynomial images (False: refuse)")
    tf_wait_s: float = Field(0.5, ge=0, description="a pair waits this long for its transform to arrive")
    tf_tolerance_s: float = Field(0.0, ge=0, description="extrapolate TF at most this far beyond its samples")
    stale_after_s: float = Field(5.0, gt=0, description="health names an input silent for this long")
    cmd_vel_rate_hz: float = Field(10.0, gt=0, description="a velocity command is repeated at this rate for its "
                                                           "duration, then a zero Twist stops the robot")
    goal_timeout_s: float = Field(120.0, gt=0, description="localization of a goal image from the ROS side")
    plan_timeout_s: float = Field(120.0, gt=0, description="the first plan on a new map version builds its occupancy")
    max_cloud_points: int = Field(200_000, gt=0, description="Gaussian centres published at most")
    queue_size: int = Field(8, ge=1, description="samples buffered per input topic (oldest dropped, counted)")

    def resolve(self, name: str) -> str:
        """A fully qualified topic name (``/ns/name``) of a relative or absolute name."""
        if not name or name.startswith("/"):
            return name
        ns = self.namespace.rstrip("/")
        return f"{ns}/{name}"

    def stream(self) -> StreamSettings:
        return StreamSettings(slop_ns=int(self.slop_s * 1e9), depth_scale=self.depth_scale,
                              world_frames=tuple(self.world_frames), undistort=self.undistort,
                              tf_wait_ns=int(self.tf_wait_s * 1e9), tf_tolerance_ns=int(self.tf_tolerance_s * 1e9))
