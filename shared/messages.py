"""Typed messages for everything that crosses a process boundary (bus and REST).

Every message derives from :class:`Message`, which carries a registry name and a schema version;
``shared.codec`` encodes them into a stable binary layout and ``api_schemas/`` holds their committed JSON
Schemas (``gsm schemas --check``). Conventions: REP-103 world, optical cameras, xyzw quaternions, SI
units, int64 ns timestamps (``../shared/notes/ecosystem.md``).
"""

from __future__ import annotations

import time
from enum import Enum
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from shared import geometry
from shared.ndarray import NdArray

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Vec2 = Annotated[list[float], Field(min_length=2, max_length=2)]
QuatXYZW = Annotated[list[float], Field(min_length=4, max_length=4, description="x, y, z, w")]

# A goal camera's horizontal field of view outside this (degrees) is a mistake, not a lens.
HFOV_RANGE_DEG = (10.0, 170.0)
# Tolerance on a received quaternion's norm: anything further from 1 is a producer bug, not rounding.
_QUAT_NORM_TOL = 1e-2


def now_ns() -> int:
    """Wall-clock time in int64 nanoseconds since the Unix epoch."""
    return time.time_ns()


class Message(BaseModel):
    """Base of all bus messages: strict fields, a registry name and a schema version."""

    model_config = ConfigDict(extra="forbid", frozen=False, arbitrary_types_allowed=True)
    msg_type: ClassVar[str] = "Message"
    msg_version: ClassVar[int] = 1

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.msg_type = cls.__name__
        if cls.__name__ in REGISTRY and REGISTRY[cls.__name__] is not cls:
            raise TypeError(f"duplicate message type {cls.__name__}")
        REGISTRY[cls.__name__] = cls


REGISTRY: dict[str, type[Message]] = {}


# ----------------------------------------------------------------------------------------------- basics
class CameraIntrinsics(Message):
    """Pinhole intrinsics as in ``sensor_msgs/CameraInfo`` (K row-major, pixels)."""

    width: int = Field(gt=0, le=16384)
    height: int = Field(gt=0, le=16384)
    K: Annotated[list[list[float]], Field(min_length=3, max_length=3)]
    distortion_model: Literal["none", "plumb_bob", "rational_polynomial"] = "none"
    distortion: list[float] = Field(default_factory=list, max_length=14)
    depth_scale: float = Field(
        0.001, gt=0, description="metres per unit of integer (16UC1) depth; float depth is metres"
    )

    @field_validator("K")
    @classmethod
    def _check_K(cls, K: list[list[float]]) -> list[list[float]]:
        a = np.asarray(K, dtype=np.float64)
        if a.shape != (3, 3) or not np.isfinite(a).all():
            raise ValueError("K must be a finite 3x3 matrix")
        if a[0, 0] <= 0 or a[1, 1] <= 0 or not np.allclose(a[2], [0, 0, 1]) or a[1, 0] != 0:
            raise ValueError("K must be upper-triangular with positive focal lengths and last row 0 0 1")
        return a.tolist()

    def K_matrix(self) -> np.ndarray:
        return np.asarray(self.K, dtype=np.float64)

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int, **kw: Any) -> "CameraIntrinsics":
        return cls(K=np.asarray(K, dtype=np.float64).tolist(), width=width, height=height, **kw)


class Pose(Message):
    """A rigid pose: ``parent_from_child`` as position (m) and unit xyzw quaternion."""

    position: Vec3
    orientation: QuatXYZW = Field(default_factory=lambda: [0.0, 0.0, 0.0, 1.0])
    frame_id: str = Field("world", max_length=128)

    @field_validator("position")
    @classmethod
    def _finite_position(cls, p: list[float]) -> list[float]:
        if not np.isfinite(p).all():
            raise ValueError("position must be finite")
        return p

    @field_validator("orientation")
    @classmethod
    def _unit_quaternion(cls, q: list[float]) -> list[float]:
        a = np.asarray(q, dtype=np.float64)
        if not np.isfinite(a).all():
            raise ValueError("orientation must be finite")
        n = float(np.linalg.norm(a))
        if abs(n - 1.0) > _QUAT_NORM_TOL:
            raise ValueError(f"orientation must be a unit quaternion (x, y, z, w), norm is {n:.4f}")
        # Leave already-unit quaternions bit-exact (codec round trips); renormalise rounding drift.
        return q if abs(n - 1.0) < 1e-12 else (a / n).tolist()

    def matrix(self) -> np.ndarray:
        return geometry.pose_to_matrix(self.position, self.orientation)

    @classmethod
    def from_matrix(cls, T: np.ndarray, frame_id: str = "world", atol: float = 1e-4) -> "Pose":
        """Pose of a 4x4 rigid transform; rejects non-finite, non-orthonormal or reflecting rotations."""
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError("pose must be a finite 4x4 matrix")
        if not np.allclose(T[3], [0, 0, 0, 1]):
            raise ValueError("pose matrix last row must be 0 0 0 1")
        if not geometry.is_rotation(T[:3, :3], atol=atol):
            raise ValueError("pose rotation is not orthonormal with determinant +1")
        p, q = geometry.matrix_to_pose(T)
        return cls(position=p.tolist(), orientation=q.tolist(), frame_id=frame_id)


class RgbdFrame(Message):
    """One RGB-D observation with the camera's pose, stamped at acquisition.

    ``rgb`` is ``rgb8`` (HxWx3 uint8, RGB order); ``depth`` is z-depth, ``float32`` metres (``32FC1``) or
    ``uint16`` in units of ``intrinsics.depth_scale`` (``16UC1``); 0 marks an invalid pixel (NaN or
    negative depth is rejected). ``world_from_camera`` is the optical camera frame in the world.
    """

    stamp_ns: int = Field(ge=0)
    seq: int = Field(ge=0)
    frame_id: str = Field("camera_optical", max_length=128)
    robot_id: str = Field("robot0", max_length=64)
    rgb: Annotated[np.ndarray, NdArray(("uint8",), (None, None, 3))]
    depth: Annotated[np.ndarray, NdArray(("float32", "uint16"), (None, None), finite=True, nonnegative=True)]
    world_from_camera: Pose
    intrinsics: CameraIntrinsics

    @model_validator(mode="after")
    def _consistent_sizes(self) -> "RgbdFrame":
        h, w = self.rgb.shape[:2]
        if self.depth.shape != (h, w):
            raise ValueError(f"depth shape {self.depth.shape} differs from rgb {(h, w)}")
        if (self.intrinsics.width, self.intrinsics.height) != (w, h):
            raise ValueError(
                f"intrinsics size {self.intrinsics.width}x{self.intrinsics.height} differs from image {w}x{h}"
            )
        return self

    def depth_m(self) -> np.ndarray:
        """Depth in metres as float32 (0 = invalid)."""
        if self.depth.dtype == np.uint16:
            return self.depth.astype(np.float32) * np.float32(self.intrinsics.depth_scale)
        return self.depth


class RobotState(Message):
    """The robot's base pose (``world_from_base``, REP-103 base_link) and camera pitch."""

    stamp_ns: int = Field(ge=0)
    robot_id: str = Field("robot0", max_length=64)
    world_from_base: Pose
    camera_pitch_rad: float = 0.0
    step: int = Field(0, ge=0)
    collided: bool = False


class VelocityCommand(Message):
    """A velocity command held for ``duration_s`` (a simulator applies it as one step of that length).

    Limits follow the 2023 IIN continuous action space: 0.35 m and 60 deg per 1 s step at most.
    """

    stamp_ns: int = Field(ge=0)
    robot_id: str = Field("robot0", max_length=64)
    linear_mps: float = Field(0.0, ge=-10, le=10)
    angular_radps: float = Field(0.0, ge=-20, le=20)
    camera_pitch_radps: float = Field(0.0, ge=-20, le=20)
    duration_s: float = Field(1.0, gt=0, le=10)
    stop: bool = False


# ------------------------------------------------------------------------------------------------ maps
class MapStage(str, Enum):
    empty = "empty"
    running = "running"
    ready = "ready"
    failed = "failed"


class MapStatus(Message):
    mapping: MapStage = MapStage.empty
    lifting: MapStage = MapStage.empty
    training: MapStage = MapStage.empty
    message: str = ""


class MapInfo(Message):
    map_id: str = Field(max_length=128)
    n_gaussians: int = Field(0, ge=0)
    n_keyframes: int = Field(0, ge=0)
    bounds_min: Vec3 | None = None
    bounds_max: Vec3 | None = None
    status: MapStatus = Field(default_factory=MapStatus)
    frames_received: int = Field(0, ge=0)
    frames_dropped: int = Field(0, ge=0)
    frames_rejected: int = Field(0, ge=0)
    encoder: str | None = None
    updated_ns: int = Field(0, ge=0)


class MapList(Message):
    maps: list[MapInfo] = Field(default_factory=list)


class MapRequest(Message):
    """A query about one map (info, Gaussians within optional bounds)."""

    map_id: str = Field(max_length=128)
    bounds_min: Vec3 | None = None
    bounds_max: Vec3 | None = None
    max_gaussians: int | None = Field(None, gt=0)


class MapUpdated(Message):
    """Event: a map gained keyframes and/or Gaussians."""

    map_id: str = Field(max_length=128)
    stamp_ns: int = Field(ge=0)
    n_gaussians: int = Field(ge=0)
    n_keyframes: int = Field(ge=0)
    new_keyframes: list[int] = Field(default_factory=list)


class Progress(Message):
    """Event: progress of long work (mapping, lifting, training, exploration)."""

    service: str
    map_id: str | None = None
    stage: str
    fraction: float = Field(ge=0.0, le=1.0)
    message: str = ""
    stamp_ns: int = Field(ge=0)


class GaussianSet(Message):
    """Gaussians in world metres: means, xyzw rotations, log scales, opacity logits, SH DC colour."""

    map_id: str = Field(max_length=128)
    means: Annotated[np.ndarray, NdArray(("float32",), (None, 3), finite=True)]
    quats_xyzw: Annotated[np.ndarray, NdArray(("float32",), (None, 4), finite=True)]
    log_scales: Annotated[np.ndarray, NdArray(("float32",), (None, 3), finite=True)]
    opacity_logits: Annotated[np.ndarray, NdArray(("float32",), (None,), finite=True)]
    sh_dc: Annotated[np.ndarray, NdArray(("float32",), (None, 3), finite=True)]
    ids: Annotated[np.ndarray, NdArray(("int64",), (None,))] | None = None

    @model_validator(mode="after")
    def _same_length(self) -> "GaussianSet":
        n = self.means.shape[0]
        for name in ("quats_xyzw", "log_scales", "opacity_logits", "sh_dc"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"{name} has {getattr(self, name).shape[0]} rows, means has {n}")
        if self.ids is not None and self.ids.shape[0] != n:
            raise ValueError("ids length differs from means")
        return self


class RenderRequest(Message):
    map_id: str = Field(max_length=128)
    world_from_camera: Pose
    intrinsics: CameraIntrinsics


class RenderReply(Message):
    rgb: Annotated[np.ndarray, NdArray(("uint8",), (None, None, 3))]
    depth: Annotated[np.ndarray, NdArray(("float32",), (None, None))]
    alpha: Annotated[np.ndarray, NdArray(("float32",), (None, None))]


class ImageRequest(Message):
    """Ask for a picture of a map (top-down occupancy / score map), as PNG bytes."""

    map_id: str = Field(max_length=128)
    kind: Literal["topdown", "scores", "occupancy"] = "topdown"
    request_id: str | None = None


class ImageReply(Message):
    png: bytes
    width: int = Field(gt=0)
    height: int = Field(gt=0)


# ------------------------------------------------------------------------------------------ semantics
class ScoreRequest(Message):
    """Score a map's Gaussians against a category (or free text, with a text-capable encoder)."""

    map_id: str = Field(max_length=128)
    query: str = Field(min_length=1, max_length=200)
    gaussian_ids: Annotated[np.ndarray, NdArray(("int64",), (None,))] | None = None


class ScoreReply(Message):
    map_id: str
    query: str
    encoder: str
    scores: Annotated[np.ndarray, NdArray(("float32",), (None,))]


# ------------------------------------------------------------------------------------------- goals
class GoalQuery(Message):
    """A goal image to localize in a map, optionally with its category and the robot's pose."""

    request_id: str = Field(min_length=1, max_length=64)
    map_id: str = Field(max_length=128)
    image: Annotated[np.ndarray, NdArray(("uint8",), (None, None, 3))]
    category: str | None = Field(None, max_length=64)
    robot_pose: Pose | None = None
    method: str = Field("gauscoremap", max_length=64)
    hfov_deg: float | None = Field(None, ge=HFOV_RANGE_DEG[0], le=HFOV_RANGE_DEG[1],
                                   description="the goal camera's horizontal field of view (deg); None: unknown, "
                                               "estimated with the pose")
    hfov_source: Literal["caller", "exif"] | None = Field(None, description="where hfov_deg came from (caller "
                                                                             "when None)")
    oracle_position: Vec3 | None = Field(
        None, description="EVALUATION ONLY (simulator ground truth): the goal object's position, read by the "
                          "gt_region ablation; a deployment that is not an evaluation (GSM_EVALUATION) refuses a "
                          "query that carries it (bad_request)")

    @field_validator("image")
    @classmethod
    def _image_size(cls, im: np.ndarray) -> np.ndarray:
        if min(im.shape[:2]) < 16 or max(im.shape[:2]) > 8192:
            raise ValueError(f"goal image size {im.shape[1]}x{im.shape[0]} outside 16..8192 pixels")
        return im


class Candidate(Message):
    region_id: int
    centroid: Vec3
    extent: Vec3
    n_gaussians: int = Field(ge=0)
    semantic_score: float
    geometric_score: float | None = None
    category: str | None = Field(None, max_length=64, description="the category whose global scoring found the "
                                                                  "region (None: the estimate's, or a class-agnostic region)")
    kind: Literal["semantic", "peak"] = Field("semantic", description="semantic: a global-scoring region; peak: a "
                                                                      "class-agnostic region around an attention peak")


class TargetEstimate(Message):
    """Where the goal image was taken (``world_from_camera``, optical) and where its object is."""

    request_id: str
    map_id: str
    method: str
    category: str
    goal_camera: Pose
    target_position: Vec3
    confidence: float = Field(ge=0.0, le=1.0, description="estimated probability that the goal camera is within "
                                                         "0.5 m and the target on the goal instance")
    confidence_reason: str | None = Field(None, max_length=400, description="why the confidence is low (e.g. the "
                                                                            "goal may not be in this map: keep exploring)")
    hfov_deg: float | None = Field(None, description="the goal image's field of view the estimate used (deg)")
    hfov_source: Literal["caller", "exif", "pose", "prior"] | None = Field(
        None, description="where it came from: given, the photo's EXIF, estimated with the pose, or the prior")
    region_id: int | None = None
    candidates: list[Candidate] = Field(default_factory=list)
    timings_ms: dict[str, float] = Field(default_factory=dict)


class GoalLocalized(Message):
    """Event: a goal image the localization service answered, with its estimate (for recorders and
    viewers: the answer itself goes to the caller as a query reply)."""

    stamp_ns: int = Field(ge=0, description="when the estimate was answered")
    map_id: str = Field(max_length=128)
    request_id: str = Field(max_length=64)
    image: Annotated[np.ndarray, NdArray(("uint8",), (None, None, 3))]
    robot_pose: Pose | None = None
    estimate: TargetEstimate


class PlanRequest(Message):
    """Plan from a start (x, y on the floor) to a goal point; ``goal_is_object`` plans to a viewpoint."""

    request_id: str = Field(min_length=1, max_length=64)
    map_id: str = Field(max_length=128)
    start: Vec2
    goal: Vec3
    goal_is_object: bool = True
    target_extent: Vec3 | None = Field(None, description="object size (m) along world x, y, z, if known")
    success_radius_m: float = Field(1.0, gt=0, le=10)


class PlannedPath(Message):
    request_id: str
    map_id: str
    reachable: bool
    reason: str | None = None
    waypoints: list[Vec2] = Field(default_factory=list, description="world x, y in metres, start to goal")
    final_yaw_rad: float | None = None
    length_m: float = Field(0.0, ge=0)
    planning_ms: float = Field(0.0, ge=0)


class PathPlanned(Message):
    """Event: a path the planner answered (``plan``: a ``map.plan`` query) or the driving loop planned
    (``navigate``), from ``start`` to ``goal`` (world metres)."""

    stamp_ns: int = Field(ge=0)
    source: Literal["plan", "navigate"]
    start: Vec2
    goal: Vec3
    path: PlannedPath


# the ROS convention of nav_msgs/OccupancyGrid cells
CELL_UNKNOWN, CELL_FREE, CELL_OCCUPIED = -1, 0, 100


class OccupancyGrid(Message):
    """Event: the occupancy grid the planner plans on, in the REP-103 world (the ROS ``map`` frame), laid
    out as ``nav_msgs/OccupancyGrid``: ``cells`` int8 ``[rows, cols]``, row-major from the origin (row
    ``i`` covers world y in ``origin_xy[1] + [i, i + 1) * resolution_m``, column ``j`` world x alike),
    100 occupied, 0 free, -1 unknown. Obstacles as observed, not inflated by the robot's radius."""

    stamp_ns: int = Field(ge=0)
    map_id: str = Field(max_length=128)
    frame_id: str = Field("world", max_length=128)
    resolution_m: float = Field(gt=0, le=10, description="side of a square cell (m)")
    origin_xy: Vec2 = Field(description="world x, y (m) of the outer corner (min x, min y) of cell (0, 0)")
    floor_z: float | None = Field(None, description="the floor's height (m), if known")
    version: int = Field(0, ge=0, description="the occupancy's version: it grows with each change")
    cells: Annotated[np.ndarray, NdArray(("int8",), (None, None))]

    @field_validator("cells")
    @classmethod
    def _cell_values(cls, c: np.ndarray) -> np.ndarray:
        bad = ~np.isin(c, (CELL_UNKNOWN, CELL_FREE, CELL_OCCUPIED))
        if bad.any():
            raise ValueError(f"{int(bad.sum())} cells are not -1 (unknown), 0 (free) or 100 (occupied)")
        return c


class NavigateCommand(Message):
    """Drive a robot to a goal on a map (``go``), stop it (``cancel``), or ask how it goes (``status``)."""

    robot_id: str = Field("robot0", max_length=64)
    map_id: str = Field(max_length=128)
    action: Literal["go", "cancel", "status"]
    request_id: str | None = Field(None, max_length=64)
    goal: Vec3 | None = None
    goal_is_object: bool = True
    target_extent: Vec3 | None = None
    success_radius_m: float = Field(1.0, gt=0, le=10)
    max_steps: int = Field(500, gt=0, le=100000)

    @model_validator(mode="after")
    def _goal_for_go(self) -> "NavigateCommand":
        if self.action == "go" and self.goal is None:
            raise ValueError("action go needs a goal")
        return self


class NavigateStatus(Message):
    robot_id: str
    map_id: str | None = None
    request_id: str | None = None
    state: Literal["idle", "driving", "arrived", "stopped", "failed"]
    steps: int = Field(0, ge=0)
    path_length_m: float = Field(0.0, ge=0, description="distance driven so far")
    remaining_m: float | None = Field(None, description="planned distance still to go")
    reason: str | None = None


class ExploreCommand(Message):
    robot_id: str = Field("robot0", max_length=64)
    action: Literal["start", "stop", "status"]
    budget_steps: int = Field(1500, gt=0, le=100000)


class ExploreStatus(Message):
    robot_id: str
    running: bool
    steps: int = Field(ge=0)
    coverage_m2: float = Field(0.0, ge=0)
    frontiers: int = Field(0, ge=0)
    done_reason: str | None = None


# ------------------------------------------------------------------------------------- service plumbing
class ErrorCode(str, Enum):
    bad_request = "bad_request"
    malformed = "malformed"
    unsupported_encoding = "unsupported_encoding"
    too_large = "too_large"
    not_found = "not_found"
    not_ready = "not_ready"
    unknown_category = "unknown_category"
    unreadable_image = "unreadable_image"
    unreachable = "unreachable"
    timeout = "timeout"
    unavailable = "unavailable"
    shutting_down = "shutting_down"
    internal = "internal"


class ErrorReply(Message):
    """The typed error every queryable answers with instead of a result."""

    code: ErrorCode
    reason: str = Field(max_length=4000)
    service: str | None = None
    request_id: str | None = None


class Empty(Message):
    """A request with no fields (health, list)."""


class HealthStatus(Message):
    service: str
    instance: str
    version: str
    pid: int
    state: Literal["starting", "ready", "unhealthy", "stopping"]
    reason: str | None = Field(None, description="why the state is unhealthy")
    uptime_s: float = Field(ge=0)
    counters: dict[str, int] = Field(default_factory=dict)
    queues: dict[str, int] = Field(default_factory=dict, description="current depth of each bounded queue")
    detail: dict[str, Any] = Field(default_factory=dict)
