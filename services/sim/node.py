"""Zenoh wiring of the simulator (no logic here): the simulated robot and the replay publisher.

Simulated robot (service ``sim``), on the keys a real robot uses (``shared.keys``):

* publishes :class:`~shared.messages.RgbdFrame` on ``robot.rgbd`` (stamped at render time, the
  robot's reported camera pose) and :class:`~shared.messages.RobotState` on ``robot.state`` after every
  command, and every ``1 / idle_rate_hz`` s while no command comes; an idle frame is the last render
  sent again with a new stamp, as a still camera streams (the scene is static, so a new render of an
  unchanged pose would be the same image: at 360x640 a render costs ~100x its message);
* obeys :class:`~shared.messages.VelocityCommand` on ``robot.cmd_vel``: one command = one robot step
  of ``min(duration_s, max_command_s)`` at the commanded velocities, clamped to the embodiment's
  per-step limits (0.35 m, 60 deg); ``stop`` calls STOP (the next motion command resumes).

Replay (service ``replay``): publishes a recorded sequence (:func:`shared.datasets.open_dataset`)
on ``robot.rgbd`` at a fixed rate, restamped with the publishing time unless told otherwise.
"""

from __future__ import annotations

import logging
import math
import signal
import sys
import threading
import time

from services.sim.config import ReplaySettings, SimSettings
from shared import keys, robotid
from shared.log import setup_logging
from services.sim.robot import RobotError
from shared.messages import CameraIntrinsics, ErrorCode, Pose, RgbdFrame, RobotState, VelocityCommand
from shared.runtime import Service, ServiceError
from shared.settings import CommonSettings

log = logging.getLogger("gsm.sim")


def rgbd_message(rgb, depth, K, world_from_camera, stamp_ns: int, seq: int, robot_id: str) -> RgbdFrame:
    """An RgbdFrame of plain arrays (uint8 RGB, float32 metres, 3x3 K, 4x4 optical pose)."""
    h, w = depth.shape
    return RgbdFrame(stamp_ns=int(stamp_ns), seq=int(seq), robot_id=robot_id, rgb=rgb, depth=depth,
                     world_from_camera=Pose.from_matrix(world_from_camera), intrinsics=CameraIntrinsics.from_K(K, w, h))


class SimNode:
    """The simulated robot as a service (see the module docstring)."""

    def __init__(self, settings: SimSettings | None = None, common: CommonSettings | None = None, scene=None) -> None:
        from services.sim import Robot, generate_home, load_scene

        self.settings = settings or SimSettings()
        self.common = common or CommonSettings()
        if scene is None:
            s = self.settings
            scene = load_scene(s.scene, up=s.mesh_up) if s.scene is not None else generate_home(s.seed)
        self.scene = scene
        start = None
        if self.settings.start_x is not None and self.settings.start_y is not None:
            start = (self.settings.start_x, self.settings.start_y, self.settings.start_yaw)
        self.robot = Robot(scene, self.settings.robot_config(), start=start, start_ns=time.time_ns())
        self.service = Service("sim", self.common)
        self.robot_id = keys.check_chunk(self.common.robot_id, "robot_id")
        self._lock = threading.Lock()
        self._last_pub = 0.0
        self._collided = False
        self._last_obs = None  # the last render, sent again by idle publishing while the robot stays put
        self.renders = 0

    # ------------------------------------------------------------------------------ handlers
    def publish(self, idle: bool = False) -> None:
        """Send the robot's frame and state: rendered now, or with ``idle`` the last render again
        (only commands and resets move the robot, and both render anew)."""
        with self._lock:
            obs = self._last_obs if idle else None
            if obs is None:
                obs = self._last_obs = self.robot.observe(ids=False)
                self.renders += 1
                seq = obs.seq
            else:
                seq = self.robot.seq  # every frame sent has its own number
                self.robot.seq += 1
            stamp = time.time_ns()
            frame = rgbd_message(obs.rgb, obs.depth, obs.K, obs.world_from_camera, stamp, seq, self.robot_id)
            state = RobotState(stamp_ns=stamp, robot_id=self.robot_id,
                               world_from_base=Pose.from_matrix(self.robot.world_from_base(reported=True)),
                               camera_pitch_rad=self.robot.odom.pitch, step=self.robot.steps, collided=self._collided)
            self._last_pub = time.monotonic()
        self.pub_rgbd.put(frame)
        self.pub_state.put(state)

    def on_command(self, cmd: VelocityCommand) -> None:
        if cmd.robot_id != self.robot_id:
            self.service.counters.inc("cmd.other_robot")
            return
        with self._lock:
            if cmd.stop:
                if not self.robot.stopped:
                    self.robot.stop()
                self._collided = False
            else:
                if self.robot.stopped:
                    self.robot.stopped = False  # a new motion after STOP resumes
                dur = min(float(cmd.duration_s), self.settings.max_command_s)
                res = self.robot.apply_velocity(cmd.linear_mps, cmd.angular_radps, cmd.camera_pitch_radps, dur)
                self._collided = res.collided
                if res.collided:
                    self.service.counters.inc("cmd.collisions")
            self.service.counters.inc("cmd.applied")
        self.publish()

    def on_reset(self, pose: Pose, ctx) -> RobotState:
        """Simulator only: put the robot at ``pose`` (world_from_base; x, y and yaw are used)."""
        from shared.geometry import yaw_from_quat_xyzw

        x, y = float(pose.position[0]), float(pose.position[1])
        with self._lock:
            try:
                self.robot.reset(x, y, yaw_from_quat_xyzw(pose.orientation))
            except RobotError as exc:
                raise ServiceError(ErrorCode.bad_request, str(exc)) from None
            self._collided = False
            self.service.counters.inc("cmd.resets")
        self.publish()
        return RobotState(stamp_ns=time.time_ns(), robot_id=self.robot_id,
                          world_from_base=Pose.from_matrix(self.robot.world_from_base(reported=True)),
                          camera_pitch_rad=self.robot.odom.pitch, step=self.robot.steps)

    def _detail(self) -> dict:
        s = self.robot.state
        return {"scene": self.scene.name, "x": round(s.x, 3), "y": round(s.y, 3), "yaw": round(s.yaw, 4),
                "steps": self.robot.steps, "collisions": self.robot.collisions, "renders": self.renders}

    def _idle(self) -> None:
        period = 1.0 / self.settings.idle_rate_hz if self.settings.idle_rate_hz > 0 else math.inf
        while not self.service.stopping:
            time.sleep(min(0.05, period))
            if time.monotonic() - self._last_pub >= period:
                try:
                    self.publish(idle=True)
                except Exception:  # noqa: BLE001 - keep publishing; the bus may be shutting down
                    log.exception("idle publish failed")

    # ------------------------------------------------------------------------------ lifecycle
    def open(self) -> "SimNode":
        svc = self.service.open()
        try:  # one session per robot id: a second simulator of this robot is refused here
            self._claim = robotid.claim(svc.session, self.robot_id)
        except robotid.RobotIdTaken:
            svc.shutdown()
            raise
        self.pub_rgbd = svc.publisher(keys.key("robot.rgbd", robot_id=self.robot_id), RgbdFrame)
        self.pub_state = svc.publisher(keys.key("robot.state", robot_id=self.robot_id), RobotState)
        svc.subscribe(keys.key("robot.cmd_vel", robot_id=self.robot_id), VelocityCommand, self.on_command, queue_size=8)
        svc.queryable(keys.key("sim.reset", robot_id=self.robot_id), Pose, self.on_reset)
        svc.add_health_detail(self._detail)
        self._thread = threading.Thread(target=self._idle, name="sim-idle", daemon=True)
        self._thread.start()
        # a render still running when the interpreter exits ends the process with exit code 1
        svc.on_stop(lambda: self._thread.join(timeout=self.common.shutdown_grace_s))
        svc.ready()
        self.publish()
        return self

    def run(self) -> int:
        self.open()
        return self.service.run()

    def close(self) -> None:
        self.service.shutdown()


class ReplayNode:
    """Publishes a recorded sequence as a robot stream (see the module docstring)."""

    def __init__(self, settings: ReplaySettings, common: CommonSettings | None = None) -> None:
        from shared.datasets import DatasetError, open_dataset

        if settings.path is None:
            raise DatasetError("replay needs a dataset path (GSM_REPLAY_PATH or gsm replay DIR)")
        self.settings = settings
        self.common = common or CommonSettings()
        self.dataset = open_dataset(settings.path, settings.format, topics=settings.topics)
        self.service = Service("replay", self.common)
        self.robot_id = keys.check_chunk(self.common.robot_id, "robot_id")
        self.sent = 0

    def run(self, install_signals: bool = True) -> int:
        s = self.settings
        svc = self.service.open()
        if install_signals and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, svc.request_stop)
            signal.signal(signal.SIGINT, svc.request_stop)
        try:  # a recording speaks for its robot id like a robot (shared.robotid)
            self._claim = robotid.claim(svc.session, self.robot_id)
        except robotid.RobotIdTaken:
            svc.shutdown()
            raise
        pub = svc.publisher(keys.key("robot.rgbd", robot_id=self.robot_id), RgbdFrame)
        svc.add_health_detail(lambda: {"dataset": str(self.dataset.root), "sent": self.sent, "frames": len(self.dataset)})
        svc.ready()
        period = 1.0 / s.rate_hz if s.rate_hz > 0 else 0.0
        nxt = time.monotonic()
        try:
            while not svc.stopping:
                for f in self.dataset:
                    if svc.stopping or (s.max_frames is not None and self.sent >= s.max_frames):
                        break
                    stamp = time.time_ns() if s.restamp else f.stamp_ns
                    pub.put(rgbd_message(f.rgb, f.depth, f.K, f.world_from_camera, stamp, self.sent, self.robot_id))
                    self.sent += 1
                    nxt += period
                    while not svc.stopping and time.monotonic() < nxt:
                        time.sleep(min(0.05, max(0.0, nxt - time.monotonic())))
                if not s.loop or (s.max_frames is not None and self.sent >= s.max_frames):
                    break
        finally:
            svc.shutdown()
        log.info("replay done", extra={"sent": self.sent, "dataset": str(self.dataset.root)})
        return 0


def main(settings: SimSettings | None = None, common: CommonSettings | None = None) -> int:
    """``gsm node sim`` / ``gsm sim run``: the simulated robot until SIGTERM / SIGINT."""
    common = common or CommonSettings()
    setup_logging(common.log_level, common.log_format, service="sim")
    return robotid.run_refused_if_taken("gsm sim", SimNode(settings or SimSettings(), common).run)


def replay_main(settings: ReplaySettings | None = None, common: CommonSettings | None = None) -> int:
    """``gsm replay``: publish a recorded sequence, then exit (or loop until SIGINT)."""
    from shared.datasets import DatasetError

    common = common or CommonSettings()
    setup_logging(common.log_level, common.log_format, service="replay")
    try:
        node = ReplayNode(settings or ReplaySettings(), common)
    except DatasetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return robotid.run_refused_if_taken("gsm replay", node.run)
