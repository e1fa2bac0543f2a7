"""The simulated robot: HM3D v2 Instance ImageNav embodiment, actions, collisions, sensors, noise.

Embodiment (defaults, Habitat Navigation Challenge 2023): a rigid cylinder of radius 0.17 m and
height 1.41 m with zero turning radius; a forward-facing RGB-D camera 1.31 m above the floor;
RGB 640x360, HFOV 42 deg; depth range 0.5-5 m. Here RGB and depth share one pinhole camera (one
``K``, registered), whose size and HFOV are configurable.

State: base position ``(x, y)`` on the floor (REP-103 world, metres), heading ``yaw`` (rad about +z,
0 looks along +x) and camera ``pitch`` (rad, positive looks up). The camera pose is
``shared.geometry.camera_pose_from_base(x, y, yaw, camera_height, pitch)`` (optical frame).

Actions:

* discrete (Habitat v1 action space): ``stop``, ``move_forward`` (0.25 m), ``turn_left`` /
  ``turn_right`` (30 deg), ``look_up`` / ``look_down`` (30 deg);
* continuous (the 2023 challenge's velocity action): ``linear``, ``angular``, ``camera_pitch`` and
  ``stop`` in [-1, 1], mapped linearly like habitat-lab's ``VelocityAction``
  (``(a + 1) / 2 * (max - min) + min``) onto ranges of at most 0.35 m and 60 deg per step; ``stop > 0``
  ends the episode; speeds below ``min_abs_lin`` / ``min_abs_ang_deg`` do nothing;
* :meth:`Robot.apply_velocity` for a :class:`shared.messages.VelocityCommand`-like command in SI
  units (m/s, rad/s for ``duration_s``), clamped to the same per-step limits.

Collisions: every motion is integrated in sub-steps of at most a quarter cell; a sub-step whose end
is not on the scene's free space (:meth:`services.sim.scene.Scene.free_space` at the robot radius)
is refused; with ``allow_sliding`` the robot then tries the sub-step's x and y components alone
(it slides along walls), as Habitat's navmesh does.

Noise (optional): :class:`DepthNoise` (Kinect-like axial noise growing with depth, random and
edge dropouts, quantisation) and :class:`PoseNoise` (the *reported* pose integrates noisy odometry;
the true pose stays available as ``Observation.true_world_from_camera``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from shared.geometry import camera_pose_from_base, intrinsics_from_hfov

if TYPE_CHECKING:  # pragma: no cover
    from services.sim.scene import Scene

DISCRETE_ACTIONS = ("stop", "move_forward", "turn_left", "turn_right", "look_up", "look_down")


class RobotError(ValueError):
    """Bad action, bad pose, or a start position the robot cannot occupy."""


@dataclass
class DepthNoise:
    """Depth sensor noise: ``sigma(z) = sigma_base + sigma_quad * (z - 0.4)^2`` metres (Kinect v1-like),
    ``dropout`` fraction of random invalid pixels, invalid pixels at depth jumps larger than
    ``edge_jump_m``, values rounded to ``quantize_m``."""

    sigma_base: float = 0.0012
    sigma_quad: float = 0.0019
    dropout: float = 0.005
    edge_jump_m: float = 0.25
    quantize_m: float = 0.001

    def apply(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        d = depth.astype(np.float32).copy()
        valid = d > 0
        z = d[valid]
        sig = self.sigma_base + self.sigma_quad * (z - 0.4) ** 2
        d[valid] = z + rng.standard_normal(z.shape).astype(np.float32) * sig.astype(np.float32)
        if self.edge_jump_m > 0:
            gx = np.abs(np.diff(depth, axis=1, prepend=depth[:, :1]))
            gy = np.abs(np.diff(depth, axis=0, prepend=depth[:1, :]))
            d[(gx > self.edge_jump_m) | (gy > self.edge_jump_m)] = 0.0
        if self.dropout > 0:
            d[rng.random(d.shape) < self.dropout] = 0.0
        if self.quantize_m > 0:
            d = np.round(d / self.quantize_m) * np.float32(self.quantize_m)
        d[d < 0] = 0.0
        return d.astype(np.float32)


@dataclass
class PoseNoise:
    """Odometry noise of the reported pose: per step, Gaussian errors with standard deviation
    ``trans_per_m`` x distance moved (+ ``trans_per_step``) along and across the motion, and
    ``rot_per_rad`` x angle turned (+ ``rot_per_step``) on the heading."""

    trans_per_m: float = 0.02
    rot_per_rad: float = 0.02
    trans_per_step: float = 0.0
    rot_per_step: float = 0.0


@dataclass
class RobotConfig:
    """Embodiment, camera and action parameters (defaults: HM3D v2 IIN, 2023 challenge)."""

    radius: float = 0.17
    height: float = 1.41
    camera_height: float = 1.31
    image_width: int = 640
    image_height: int = 360
    hfov_deg: float = 42.0
    min_depth: float = 0.5
    max_depth: float = 5.0
    forward_step_m: float = 0.25
    turn_angle_deg: float = 30.0
    tilt_angle_deg: float = 30.0
    lin_range_m: tuple[float, float] = (0.0, 0.35)
    ang_range_deg: tuple[float, float] = (-60.0, 60.0)
    pitch_range_deg: tuple[float, float] = (-30.0, 30.0)
    pitch_limits_deg: tuple[float, float] = (-60.0, 45.0)
    min_abs_lin: float = 0.025
    min_abs_ang_deg: float = 1.0
    time_step_s: float = 1.0
    max_steps: int = 1000
    allow_sliding: bool = True
    cell_size: float = 0.05
    step_height: float = 0.10
    depth_noise: DepthNoise | None = None
    pose_noise: PoseNoise | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if not (0 < self.radius < 2 and 0 < self.camera_height <= self.height):
            raise RobotError("need 0 < radius < 2 and 0 < camera_height <= height")
        if self.image_width <= 0 or self.image_height <= 0 or not (0 < self.hfov_deg < 180):
            raise RobotError("bad camera size or hfov")
        if self.max_depth <= self.min_depth or self.min_depth < 0:
            raise RobotError("need 0 <= min_depth < max_depth")
        if self.lin_range_m[0] > self.lin_range_m[1] or self.ang_range_deg[0] > self.ang_range_deg[1]:
            raise RobotError("action ranges must be (min, max)")

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsics of the RGB-D camera."""
        return intrinsics_from_hfov(self.image_width, self.image_height, self.hfov_deg)

    @property
    def max_linear_m(self) -> float:
        return max(abs(self.lin_range_m[0]), abs(self.lin_range_m[1]))

    @property
    def max_angular_rad(self) -> float:
        return math.radians(max(abs(self.ang_range_deg[0]), abs(self.ang_range_deg[1])))

    @property
    def max_pitch_rate_rad(self) -> float:
        return math.radians(max(abs(self.pitch_range_deg[0]), abs(self.pitch_range_deg[1])))


@dataclass
class RobotState:
    x: float
    y: float
    yaw: float
    pitch: float = 0.0

    def copy(self) -> "RobotState":
        return RobotState(self.x, self.y, self.yaw, self.pitch)


@dataclass
class StepResult:
    """What one action did: ``moved_m`` (translation actually made), ``turned_rad``, ``collided``
    (some motion was refused), ``stopped`` (the episode ended with STOP), ``step`` (count after it)."""

    moved_m: float
    turned_rad: float
    collided: bool
    stopped: bool
    step: int


@dataclass
class Observation:
    """One RGB-D observation.

    Attributes:
        rgb: uint8 ``[H, W, 3]`` RGB.
        depth: float32 ``[H, W]`` z-depth metres (0 = invalid / out of range).
        K: float64 ``[3, 3]`` intrinsics.
        world_from_camera: float64 ``[4, 4]`` *reported* optical camera pose (noisy if pose noise on).
        true_world_from_camera: float64 ``[4, 4]`` ground-truth camera pose.
        stamp_ns: simulated acquisition time, int ns.
        seq: observation counter.
        instance, semantic: int32 ``[H, W]`` id images (ground truth; None if not rendered).
    """

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    world_from_camera: np.ndarray
    true_world_from_camera: np.ndarray
    stamp_ns: int
    seq: int
    instance: np.ndarray | None = None
    semantic: np.ndarray | None = None

    def to_frame(self):
        """This observation as a :class:`shared.datasets.Frame`."""
        from shared.datasets import Frame

        return Frame(rgb=self.rgb, depth=self.depth, K=self.K, world_from_camera=self.world_from_camera,
                     stamp_ns=self.stamp_ns, seq=self.seq, instance=self.instance, semantic=self.semantic)


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


class Robot:
    """A robot in a scene (see the module docstring).

    Args:
        scene: the :class:`~services.sim.scene.Scene` to live in.
        config: :class:`RobotConfig` (default: HM3D v2 IIN embodiment).
        start: ``(x, y, yaw)``; default: the free cell farthest from obstacles.
        start_ns: simulated clock at step 0 (int ns since epoch).
    """

    def __init__(self, scene: "Scene", config: RobotConfig | None = None, start: tuple[float, float, float] | None = None,
                 start_ns: int = 0) -> None:
        self.scene = scene
        self.config = config or RobotConfig()
        self.free = scene.free_space(cell_size=self.config.cell_size, radius=self.config.radius,
                                     height=self.config.height, step=self.config.step_height)
        self._rng = np.random.default_rng(self.config.seed)
        self.start_ns = int(start_ns)
        self.seq = 0
        if start is None:
            region = self.free.largest_component()
            clr = np.where(region, self.free.clearance(), -1)
            r, c = np.unravel_index(int(np.argmax(clr)), clr.shape)
            xy = self.free.grid.cell_to_world(r, c)
            start = (float(xy[0]), float(xy[1]), 0.0)
        self.reset(*start)

    # -------------------------------------------------------------------------------- state
    def reset(self, x: float, y: float, yaw: float = 0.0, pitch: float = 0.0) -> None:
        """Put the robot at ``(x, y, yaw)`` (must be free), camera at ``pitch``; clears counters."""
        if not bool(self.free.is_free(np.array([x, y]))):
            raise RobotError(f"({x:.3f}, {y:.3f}) is not free space for a robot of radius {self.config.radius} m")
        self.state = RobotState(float(x), float(y), _wrap(float(yaw)), self._clamp_pitch(pitch))
        self.odom = self.state.copy()
        self.steps = 0
        self.stopped = False
        self.path_length = 0.0
        self.collisions = 0

    @property
    def clock_ns(self) -> int:
        return self.start_ns + int(round(self.steps * self.config.time_step_s * 1e9))

    def _clamp_pitch(self, p: float) -> float:
        lo, hi = (math.radians(v) for v in self.config.pitch_limits_deg)
        return float(min(hi, max(lo, p)))

    def world_from_camera(self, reported: bool = False) -> np.ndarray:
        s = self.odom if reported else self.state
        return camera_pose_from_base(s.x, s.y, s.yaw, self.config.camera_height, s.pitch)

    def world_from_base(self, reported: bool = False) -> np.ndarray:
        s = self.odom if reported else self.state
        c, sn = math.cos(s.yaw), math.sin(s.yaw)
        T = np.eye(4)
        T[:2, :2] = [[c, -sn], [sn, c]]
        T[:2, 3] = [s.x, s.y]
        T[2, 3] = self.scene.floor_z
        return T

    # ------------------------------------------------------------------------------ motion
    def move(self, distance_m: float, turn_rad: float, pitch_rad: float = 0.0) -> StepResult:
        """One step: turn by ``turn_rad`` while moving ``distance_m`` along the heading (an arc, both
        spread over the step), and tilt the camera by ``pitch_rad``. Clamped to the per-step limits."""
        if self.stopped:
            raise RobotError("the episode was stopped; call reset() first")
        cfg = self.config
        d = float(np.clip(distance_m, -cfg.max_linear_m, cfg.max_linear_m))
        th = float(np.clip(turn_rad, -cfg.max_angular_rad, cfg.max_angular_rad))
        if not (math.isfinite(d) and math.isfinite(th) and math.isfinite(pitch_rad)):
            raise RobotError("motion must be finite")
        n = max(1, int(math.ceil(abs(d) / (cfg.cell_size * 0.25))), int(math.ceil(abs(th) / math.radians(5))))
        s = self.state
        x0, y0, yaw0 = s.x, s.y, s.yaw
        collided = False
        for i in range(n):
            s.yaw = _wrap(s.yaw + th / n)
            dx, dy = d / n * math.cos(s.yaw), d / n * math.sin(s.yaw)
            if self._free(s.x + dx, s.y + dy):
                s.x, s.y = s.x + dx, s.y + dy
                continue
            collided = True
            if cfg.allow_sliding:
                if abs(dx) > 1e-12 and self._free(s.x + dx, s.y):
                    s.x += dx
                elif abs(dy) > 1e-12 and self._free(s.x, s.y + dy):
                    s.y += dy
        s.pitch = self._clamp_pitch(s.pitch + pitch_rad)
        moved = math.hypot(s.x - x0, s.y - y0)
        turned = _wrap(s.yaw - yaw0)
        self._odometry(s.x - x0, s.y - y0, yaw0, turned, s.pitch)
        self.path_length += moved
        self.steps += 1
        self.collisions += int(collided)
        return StepResult(moved, turned, collided, False, self.steps)

    def _free(self, x: float, y: float) -> bool:
        return bool(self.free.is_free(np.array([x, y])))

    def _odometry(self, dx: float, dy: float, yaw0: float, turned: float, pitch: float) -> None:
        pn = self.config.pose_noise
        o = self.odom
        if pn is None:
            o.x, o.y, o.yaw, o.pitch = self.state.x, self.state.y, self.state.yaw, pitch
            return
        # the motion in the robot's frame at the step start, corrupted, re-applied to the estimate
        c, s = math.cos(yaw0), math.sin(yaw0)
        fwd, lat = c * dx + s * dy, -s * dx + c * dy
        dist = math.hypot(fwd, lat)
        sig_t = pn.trans_per_m * dist + pn.trans_per_step
        sig_r = pn.rot_per_rad * abs(turned) + pn.rot_per_step
        fwd += sig_t * self._rng.standard_normal()
        lat += sig_t * self._rng.standard_normal()
        dth = turned + sig_r * self._rng.standard_normal()
        c2, s2 = math.cos(o.yaw), math.sin(o.yaw)
        o.x += c2 * fwd - s2 * lat
        o.y += s2 * fwd + c2 * lat
        o.yaw = _wrap(o.yaw + dth)
        o.pitch = pitch

    def stop(self) -> StepResult:
        """Call STOP: the episode ends (a step that counts)."""
        if self.stopped:
            raise RobotError("the episode was already stopped")
        self.steps += 1
        self.stopped = True
        return StepResult(0.0, 0.0, False, True, self.steps)

    def step_discrete(self, action: str) -> StepResult:
        """Habitat v1 discrete action (:data:`DISCRETE_ACTIONS`)."""
        cfg = self.config
        if action == "stop":
            return self.stop()
        if action == "move_forward":
            return self.move(cfg.forward_step_m, 0.0)
        if action == "turn_left":
            return self.move(0.0, math.radians(cfg.turn_angle_deg))
        if action == "turn_right":
            return self.move(0.0, -math.radians(cfg.turn_angle_deg))
        if action == "look_up":
            return self.move(0.0, 0.0, math.radians(cfg.tilt_angle_deg))
        if action == "look_down":
            return self.move(0.0, 0.0, -math.radians(cfg.tilt_angle_deg))
        raise RobotError(f"unknown discrete action {action!r}; expected one of {DISCRETE_ACTIONS}")

    def step_continuous(self, linear: float, angular: float, camera_pitch: float = 0.0, stop: float = -1.0) -> StepResult:
        """The 2023 continuous action: four numbers in [-1, 1] (see the module docstring).

        ``camera_pitch`` maps symmetrically onto ``pitch_range_deg`` (0 = keep the pitch)."""
        vals = np.array([linear, angular, camera_pitch, stop], dtype=np.float64)
        if not np.all(np.isfinite(vals)):
            raise RobotError("continuous action must be finite")
        linear, angular, camera_pitch, stop = np.clip(vals, -1.0, 1.0)
        if stop > 0:
            return self.stop()
        cfg = self.config
        lo, hi = cfg.lin_range_m
        d = lo + (linear + 1.0) / 2.0 * (hi - lo)
        alo, ahi = (math.radians(v) for v in cfg.ang_range_deg)
        th = alo + (angular + 1.0) / 2.0 * (ahi - alo)
        plo, phi = (math.radians(v) for v in cfg.pitch_range_deg)
        p = plo + (camera_pitch + 1.0) / 2.0 * (phi - plo)
        if abs(d) < cfg.min_abs_lin:
            d = 0.0
        if abs(th) < math.radians(cfg.min_abs_ang_deg):
            th = 0.0
        return self.move(d, th, p)

    def apply_velocity(self, linear_mps: float, angular_radps: float, camera_pitch_radps: float = 0.0,
                       duration_s: float | None = None, stop: bool = False) -> StepResult:
        """A velocity command in SI units held for ``duration_s`` (default: one step), as one step."""
        if stop:
            return self.stop()
        dt = self.config.time_step_s if duration_s is None else float(duration_s)
        if not (dt > 0 and math.isfinite(dt)):
            raise RobotError("duration must be positive")
        return self.move(linear_mps * dt, angular_radps * dt, camera_pitch_radps * dt)

    # ------------------------------------------------------------------------------ sensing
    def observe(self, ids: bool = True, rgb: bool = True) -> Observation:
        """Render the camera at the current pose (with the configured noise). ``rgb=False`` skips the
        colours (``Observation.rgb`` is then all zeros) for depth-only users, about 3x faster."""
        cfg = self.config
        K = cfg.K
        T = self.world_from_camera()
        r = self.scene.render(K, cfg.image_width, cfg.image_height, T, ids=ids, rgb=rgb,
                              min_depth=cfg.min_depth, max_depth=cfg.max_depth)
        if r.rgb is None:
            r.rgb = np.zeros((cfg.image_height, cfg.image_width, 3), np.uint8)
        depth = r.depth
        if cfg.depth_noise is not None:
            depth = cfg.depth_noise.apply(depth, self._rng)
        obs = Observation(rgb=r.rgb, depth=depth, K=K, world_from_camera=self.world_from_camera(reported=True),
                          true_world_from_camera=T, stamp_ns=self.clock_ns, seq=self.seq,
                          instance=r.instance, semantic=r.semantic)
        self.seq += 1
        return obs


__all__ = ["Robot", "RobotConfig", "RobotState", "StepResult", "Observation", "DepthNoise", "PoseNoise",
           "RobotError", "DISCRETE_ACTIONS"]
