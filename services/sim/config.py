"""Settings of the simulator node and the replay node (environment prefixes ``GSM_SIM_`` / ``GSM_REPLAY_``).

Examples: ``GSM_SIM_SCENE=runs/home42`` (a scene folder or a mesh file), ``GSM_SIM_SEED=7`` (a
procedural home when no scene is given), ``GSM_SIM_WIDTH=320 GSM_SIM_HEIGHT=240 GSM_SIM_HFOV_DEG=79``,
``GSM_SIM_DEPTH_NOISE=true``, ``GSM_REPLAY_PATH=../shared/data/sun3d-studyroom GSM_REPLAY_FORMAT=sun3d``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings

from services.sim.robot import DepthNoise, PoseNoise, RobotConfig
from shared.settings import settings_config


class SimSettings(BaseSettings):
    """The simulated robot as a service."""

    model_config = settings_config("GSM_SIM_")

    scene: Path | None = Field(None, description="scene folder (gsm sim scene) or mesh file; None: a procedural home")
    seed: int = Field(0, ge=0, description="seed of the procedural home used when no scene is given")
    mesh_up: Literal["z", "y"] = Field("z", description="up axis of a mesh file scene")
    width: int = Field(640, gt=0, le=4096)
    height: int = Field(360, gt=0, le=4096)
    hfov_deg: float = Field(42.0, gt=0, lt=180)
    min_depth: float = Field(0.5, ge=0)
    max_depth: float = Field(5.0, gt=0)
    depth_noise: bool = Field(False, description="Kinect-like depth noise and dropouts")
    pose_noise: bool = Field(False, description="publish odometry-drifted poses instead of the truth")
    allow_sliding: bool = True
    start_x: float | None = None
    start_y: float | None = None
    start_yaw: float = 0.0
    idle_rate_hz: float = Field(2.0, ge=0, description="frames per second while no command comes (0: only after commands)")
    max_command_s: float = Field(1.0, gt=0, le=10, description="longest duration one command may move the robot")
    noise_seed: int = 0

    def robot_config(self) -> RobotConfig:
        return RobotConfig(image_width=self.width, image_height=self.height, hfov_deg=self.hfov_deg,
                           min_depth=self.min_depth, max_depth=self.max_depth, allow_sliding=self.allow_sliding,
                           depth_noise=DepthNoise() if self.depth_noise else None,
                           pose_noise=PoseNoise() if self.pose_noise else None, seed=self.noise_seed)


class ReplaySettings(BaseSettings):
    """Publishing a recorded RGB-D sequence as a robot stream."""

    model_config = settings_config("GSM_REPLAY_")

    path: Path | None = None
    format: str = Field("auto", description="7scenes, sun3d, tum, replica, nyu, gsm, rosbag2 or auto")
    topics: str | None = Field(None, description="rosbag2: ROLE=/topic,... over the RealSense defaults")
    rate_hz: float = Field(10.0, ge=0, description="frames per second (0: as fast as the bus takes them)")
    loop: bool = False
    restamp: bool = Field(True, description="stamp frames with the publishing time (False: the source's stamps)")
    max_frames: int | None = Field(None, gt=0)
