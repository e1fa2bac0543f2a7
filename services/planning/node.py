"""Zenoh wiring of the planning service (the logic lives in the other modules of this package).

Service ``planning`` (``shared.runtime.Service``), keys from ``shared.keys``:

* answers ``map/<id>/plan`` (:class:`~shared.messages.PlanRequest` -> :class:`~shared.messages.PlannedPath`)
  for any map in ``GSM_MAPS_DIR`` (default ``<GSM_DATA_DIR>/maps``): occupancy from the map
  directory (cached, incremental: ``services.planning.maps``), Fast Marching path, 3-D line of sight
  for object goals. No path is a *typed answer*, not an error: ``reachable=false`` with
  ``reason="<code>: <why>"`` (codes: ``services.planning.planner.FAILURE_CODES``). Errors:
  ``bad_request`` (malformed numbers, bad map id), ``not_found`` (no such map), ``not_ready`` (a map
  without Gaussians or keyframes);
* answers ``map/<id>/image`` (:class:`~shared.messages.ImageRequest` kinds ``topdown`` / ``occupancy``
  -> :class:`~shared.messages.ImageReply` PNG): occupancy with the last planned path, the robot and the
  target; for the map being explored, the exploration's live occupancy and frontiers. ``scores`` is
  the localization service's picture: ``bad_request`` here;
* subscribes ``map/*/updated``: that map's occupancy is brought up to date on the next request;
* publishes, for recorders and viewers, every path it plans (:class:`~shared.messages.PathPlanned` on
  ``map/<id>/planned``: answered plan queries and the driving loop's plans) and the occupancy grid it
  plans on (:class:`~shared.messages.OccupancyGrid` on ``map/<id>/occupancy``) when it changed: with
  each plan query, and from the driving and exploration loops at most every ``grid_period_s``;
* answers ``robot/<GSM_ROBOT_ID>/explore`` (:class:`~shared.messages.ExploreCommand` start / stop /
  status -> :class:`~shared.messages.ExploreStatus`): frontier exploration that consumes
  ``robot/<id>/rgbd`` and ``robot/<id>/state`` and publishes
  :class:`~shared.messages.VelocityCommand` on ``robot/<id>/cmd_vel``, one command per robot step
  (it waits for the robot's next state, ``step_timeout_s`` at most, so a robot that does not count
  steps is driven at that period);
* answers ``robot/<GSM_ROBOT_ID>/navigate`` (:class:`~shared.messages.NavigateCommand` go / cancel /
  status): drives the robot to a goal with the same loop (:class:`~services.planning.navigation.Navigator`:
  replans on map change and deviation, faces the target, sends ``stop``). A plan request only plans:
  driving is always its own request.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.planning.config import PlanningSettings
from services.planning.exploration import Explorer
from services.planning.maps import load_occupancy
from services.planning.navigation import Navigator, NavStatus
from services.planning.occupancy import OccupancyError, OccupancyMap
from services.planning.planner import PlanningFailure, plan
from services.planning.render import encode_png, topdown_image
from shared import geometry, keys
from shared.events import MapEvents
from shared.log import setup_logging
from shared.messages import (
    ErrorCode,
    ExploreCommand,
    ExploreStatus,
    ImageReply,
    ImageRequest,
    NavigateCommand,
    NavigateStatus,
    MapUpdated,
    OccupancyGrid,
    PathPlanned,
    PlannedPath,
    PlanRequest,
    Progress,
    RgbdFrame,
    RobotState,
    VelocityCommand,
    now_ns,
)
from shared.runtime import Service, ServiceError
from shared.settings import CommonSettings

log = logging.getLogger("gsm.planning")


_IMAGE_WAIT_S = 3.0  # a picture of the explorer's map waits this long for the running step (s)


@dataclass
class _MapEntry:
    occupancy: OccupancyMap | None = None
    dirty: bool = True
    lock: threading.Lock = field(default_factory=threading.Lock)
    last_path: np.ndarray | None = None
    last_target: list[float] | None = None
    last_goal: np.ndarray | None = None


class PlanningNode:
    """The planning service (see the module docstring)."""

    def __init__(self, settings: PlanningSettings | None = None, common: CommonSettings | None = None):
        self.settings = settings or PlanningSettings()
        self.common = common or CommonSettings()
        self.maps_dir = self.common.maps_path
        self.robot_id = keys.check_chunk(self.common.robot_id, "robot_id")
        self.service = Service("planning", self.common)
        self._maps: dict[str, _MapEntry] = collections.defaultdict(_MapEntry)
        self._maps_lock = threading.Lock()
        self._cv = threading.Condition()
        self._state: RobotState | None = None
        self._frames: collections.deque[RgbdFrame] = collections.deque(maxlen=4)
        self._loop: threading.Thread | None = None
        self._loop_stop = threading.Event()
        self._loop_kind: str | None = None
        self.explorer: Explorer | None = None
        # the explore loop mutates the explorer's map; picture queries read it from other threads under
        # this lock, status queries read what the loop wrote after its last step (never wait for a step:
        # the first one compiles numba kernels, seconds on a fresh machine)
        self._explore_lock = threading.Lock()
        self._explore_coverage_m2 = 0.0
        self.navigator: Navigator | None = None
        self._explore_status = ExploreStatus(robot_id=self.robot_id, running=False, steps=0)
        self._pub_cmd = None
        self._pub_progress = None
        self._nav_map: str | None = None
        self._nav_request: str | None = None
        self._paths = MapEvents(self.service, "map.planned", PathPlanned)
        self._grids = MapEvents(self.service, "map.occupancy", OccupancyGrid)
        self._grid_sent: dict[str, tuple[Any, float]] = {}  # map id -> (layers last published, when)
        self._grid_lock = threading.Lock()

    # ------------------------------------------------------------------------------ maps
    def _entry(self, map_id: str) -> _MapEntry:
        try:
            keys.check_chunk(map_id, "map_id")
        except ValueError as exc:
            raise ServiceError(ErrorCode.bad_request, str(exc)) from None
        with self._maps_lock:
            return self._maps[map_id]

    def occupancy(self, map_id: str) -> OccupancyMap:
        """The map's occupancy, brought up to date if the map changed (typed errors otherwise)."""
        from shared.mapdir import MapDirError

        e = self._entry(map_id)
        path = self.maps_dir / map_id
        with e.lock:
            if e.occupancy is not None and not e.dirty:
                return e.occupancy
            if not (path / "meta.json").is_file():
                raise ServiceError(ErrorCode.not_found, f"no map {map_id!r} in {self.maps_dir}")
            try:
                e.occupancy = load_occupancy(path, self.settings.occupancy)
            except MapDirError as exc:
                raise ServiceError(ErrorCode.not_found, str(exc)) from None
            except OccupancyError as exc:
                raise ServiceError(ErrorCode.not_ready, str(exc)) from None
            e.dirty = False
            return e.occupancy

    def _check_map(self, map_id: str) -> None:
        """Typed ``not_found`` / ``not_ready`` for a map that cannot be planned on, without building its
        occupancy (that can take many seconds on a large map: the driving loop builds it, so the
        ``go`` answer comes at once)."""
        from shared.mapdir import MapDir, MapDirError

        e = self._entry(map_id)
        if e.occupancy is not None and not e.dirty:
            return
        path = self.maps_dir / map_id
        if not (path / "meta.json").is_file():
            raise ServiceError(ErrorCode.not_found, f"no map {map_id!r} in {self.maps_dir}")
        try:
            md = MapDir.open(path)
        except MapDirError as exc:
            raise ServiceError(ErrorCode.not_found, str(exc)) from None
        if not md.has_gaussians() and not md.keyframe_ids():
            raise ServiceError(ErrorCode.not_ready, f"map {map_id!r} has neither Gaussians nor keyframes yet")

    def _on_updated(self, msg: MapUpdated) -> None:
        with self._maps_lock:
            if msg.map_id in self._maps:
                self._maps[msg.map_id].dirty = True

    def is_stale(self, map_id: str) -> bool:
        """Whether the cached occupancy of ``map_id`` waits for a rebuild (a map.updated came since it was built)."""
        with self._maps_lock:
            return map_id in self._maps and self._maps[map_id].dirty

    # ------------------------------------------------------------------------------ planning
    def _on_plan(self, req: PlanRequest, ctx: Any) -> PlannedPath:
        t0 = time.perf_counter()
        self._prepare_events(req.map_id)
        om = self.occupancy(req.map_id)
        L = om.layers()
        oc, pc = self.settings.occupancy, self.settings.planner
        goal = list(req.goal)
        vis = om.visibility(goal, pc.camera_height, None, pc.object_radius) if req.goal_is_object else None
        e = self._entry(req.map_id)
        try:
            p = plan(L.grid, L.occupied, L.traversable(pc.unknown_is_traversable), req.start, goal,
                     goal_is_object=req.goal_is_object, config=pc, inflation_radius=oc.inflation_radius,
                     robot_radius=oc.robot_radius, success_radius=req.success_radius_m, unknown=L.unknown,
                     speed=L.speed(pc, oc.inflation_radius) if pc.travel_time else None, visibility=vis,
                     target_extent=req.target_extent)
        except PlanningFailure as exc:
            if exc.code == "bad_request":
                raise ServiceError(ErrorCode.bad_request, exc.reason) from None
            e.last_path, e.last_target, e.last_goal = None, goal, None
            self.service.counters.inc("plan.unreachable")
            out = PlannedPath(request_id=req.request_id, map_id=req.map_id, reachable=False,
                              reason=f"{exc.code}: {exc.reason}", planning_ms=(time.perf_counter() - t0) * 1e3)
        else:
            e.last_path, e.last_target, e.last_goal = p.waypoints, goal, p.goal_xy
            self.service.counters.inc("plan.reachable")
            out = PlannedPath(request_id=req.request_id, map_id=req.map_id, reachable=True,
                              waypoints=[[float(x), float(y)] for x, y in p.waypoints],
                              final_yaw_rad=p.final_yaw, length_m=float(p.length_m),
                              planning_ms=(time.perf_counter() - t0) * 1e3)
        self._announce_grid(req.map_id, L, rate_limited=False)
        self._announce_path("plan", list(req.start), goal, out)
        return out

    def _on_image(self, req: ImageRequest, ctx: Any) -> ImageReply:
        if req.kind == "scores":
            raise ServiceError(ErrorCode.bad_request, "planning draws 'topdown' and 'occupancy' pictures; 'scores' "
                                                      "come from the localization service")
        robot = self._robot_pose()
        ex = self.explorer
        img = None
        if ex is not None and req.map_id == self.common.map_id:
            if not self._explore_lock.acquire(timeout=_IMAGE_WAIT_S):
                raise ServiceError(ErrorCode.unavailable, "the explorer is busy with a step; ask again")
            try:
                if ex.map.grid is not None:
                    img = ex.image(robot)
            finally:
                self._explore_lock.release()
        if img is None:
            om = self.occupancy(req.map_id)
            L = om.layers()
            e = self._entry(req.map_id)
            show = req.kind == "topdown"
            img = topdown_image(L.grid, L.state, L.inflated, path_xy=e.last_path if show else None,
                                robot=robot if show else None, target_xyz=e.last_target if show else None,
                                goal_xy=e.last_goal if show else None, max_px=self.settings.image_max_px)
        return ImageReply(png=encode_png(img), width=int(img.shape[1]), height=int(img.shape[0]))

    # ------------------------------------------------------------------------------ robot input
    def on_state(self, msg: RobotState) -> None:
        """The robot's latest state (the ``robot.state`` subscription)."""
        if msg.robot_id != self.robot_id:
            return
        with self._cv:
            self._state = msg
            self._cv.notify_all()

    def on_frame(self, msg: RgbdFrame) -> None:
        """Queue one of the robot's RGB-D frames (the ``robot.rgbd`` subscription)."""
        if msg.robot_id != self.robot_id:
            return
        with self._cv:
            self._frames.append(msg)
            self._cv.notify_all()

    def _robot_pose(self) -> tuple[float, float, float] | None:
        s = self._state
        if s is None:
            return None
        p = s.world_from_base
        return (float(p.position[0]), float(p.position[1]), geometry.yaw_from_quat_xyzw(p.orientation))

    def next_observation(self, after_step: int | None, after_stamp: int | None) -> tuple[RobotState, RgbdFrame | None] | None:
        """The robot's state after the last command (a higher step count, or a newer stamp after
        ``step_timeout_s``) and the frame published with it (same stamp; else the newest one, after
        waiting up to ``frame_wait_s`` for one at least as new as the state)."""
        deadline = time.monotonic() + self.settings.step_timeout_s
        with self._cv:
            while not self._loop_stop.is_set():
                s = self._state
                if s is not None and (after_step is None or s.step > after_step):
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    if s is not None and (after_stamp is None or s.stamp_ns > after_stamp):
                        break
                    return None
                self._cv.wait(min(left, 0.2))
            else:
                return None
            # The frame and the state travel on two keys, so the state can arrive first: wait (briefly)
            # for a frame at least as new as the state, else the map would be built from the previous
            # step's depth and the route would depend on thread timing.
            frame_deadline = time.monotonic() + self.settings.frame_wait_s
            while not self._loop_stop.is_set():
                if self._frames and self._frames[-1].stamp_ns >= s.stamp_ns:
                    break
                left = frame_deadline - time.monotonic()
                if left <= 0:
                    break
                self._cv.wait(left)
            frame = next((f for f in reversed(self._frames) if f.stamp_ns == s.stamp_ns), None)
            if frame is None and self._frames:
                frame = self._frames[-1]
            return s, frame

    def _send(self, linear: float, angular: float, pitch: float, stop: bool = False) -> None:
        dt = self.settings.controller.step_s
        self._pub_cmd.put(VelocityCommand(stamp_ns=now_ns(), robot_id=self.robot_id, linear_mps=linear / dt,
                                          angular_radps=angular / dt, camera_pitch_radps=pitch / dt, duration_s=dt,
                                          stop=stop))

    # ------------------------------------------------------------------------------ exploration
    def _on_explore(self, cmd: ExploreCommand, ctx: Any) -> ExploreStatus:
        if cmd.robot_id != self.robot_id:
            raise ServiceError(ErrorCode.bad_request, f"this planner drives {self.robot_id}, not {cmd.robot_id}")
        if cmd.action == "start":
            if self._loop is not None and self._loop.is_alive():
                if self._loop_kind != "explore":
                    raise ServiceError(ErrorCode.unavailable, f"the robot is busy ({self._loop_kind})")
            else:
                st = self.settings
                ex_cfg = st.exploration.model_copy(update={"budget_steps": cmd.budget_steps})
                self.explorer = Explorer(OccupancyMap(st.occupancy), ex_cfg, st.controller, st.planner)
                self._explore_coverage_m2 = 0.0
                self._start_loop("explore", self._explore_loop)
        elif cmd.action == "stop":
            self._stop_loop("stopped")
        return self.explore_status()

    def explore_status(self) -> ExploreStatus:
        ex = self.explorer
        if ex is None:
            return ExploreStatus(robot_id=self.robot_id, running=False, steps=0)
        running = self._loop is not None and self._loop.is_alive() and self._loop_kind == "explore" and ex.running
        return ExploreStatus(robot_id=self.robot_id, running=running, steps=ex.steps,
                             coverage_m2=self._explore_coverage_m2, frontiers=ex.num_frontiers,
                             done_reason=None if running else (ex.done_reason or None))

    def _explore_loop(self) -> None:
        ex = self.explorer
        assert ex is not None
        self._prepare_events(self.common.map_id)
        last_step = last_stamp = None
        waited = 0
        while not self._loop_stop.is_set() and ex.running:
            obs = self.next_observation(last_step, last_stamp)
            if obs is None:
                waited += 1
                if waited * self.settings.step_timeout_s > 30.0:
                    ex.stop("no robot state")
                    break
                continue
            waited = 0
            s, f = obs
            x, y, yaw = self._xyyaw(s)
            with self._explore_lock:
                if f is not None:
                    res = ex.step(x, y, yaw, s.camera_pitch_rad, f.depth_m(), f.intrinsics.K_matrix(),
                                  f.world_from_camera.matrix())
                else:
                    res = ex.step(x, y, yaw, s.camera_pitch_rad)
                if ex.map.grid is not None:
                    L = ex.map.layers()
                    self._explore_coverage_m2 = float(L.free.sum() * ex.map.config.cell_size**2)
                    self._announce_grid(self.common.map_id, L)
            last_step, last_stamp = s.step, s.stamp_ns
            if not res.running:
                break
            c = res.command
            self._send(c.linear, c.angular, c.pitch)
            if ex.steps % 10 == 0:
                self._progress("exploration", min(1.0, ex.steps / max(1, ex.config.budget_steps)),
                               f"{ex.steps} steps, {ex.num_frontiers} frontiers")
        if ex.map.grid is not None:  # the explored map as it ends
            self._announce_grid(self.common.map_id, ex.map.layers(), rate_limited=False)
        self._progress("exploration", 1.0, f"done: {ex.done_reason}")

    @staticmethod
    def _xyyaw(s: RobotState) -> tuple[float, float, float]:
        p = s.world_from_base
        return float(p.position[0]), float(p.position[1]), geometry.yaw_from_quat_xyzw(p.orientation)

    # ------------------------------------------------------------------------------ navigation
    def start_navigation(self, map_id: str, goal: list[float], goal_is_object: bool = True,
                         success_radius: float | None = None, target_extent: list[float] | None = None,
                         request_id: str | None = None, max_steps: int | None = None) -> None:
        """Drive the robot to ``goal`` on map ``map_id`` (the driving loop runs on its own thread)."""
        self._stop_loop("replaced by a new goal")
        st = self.settings
        nav_cfg = st.navigation if max_steps is None else st.navigation.model_copy(update={"max_steps": max_steps})
        nav = Navigator(st.planner, st.controller, nav_cfg, st.occupancy)
        nav.set_goal(goal, goal_is_object, success_radius, target_extent=target_extent)
        self.navigator = nav
        self._nav_map, self._nav_request = map_id, request_id
        self._start_loop("navigate", lambda: self._navigate_loop(map_id))

    def _on_navigate(self, cmd: NavigateCommand, ctx: Any) -> NavigateStatus:
        if cmd.robot_id != self.robot_id:
            raise ServiceError(ErrorCode.bad_request, f"this planner drives {self.robot_id}, not {cmd.robot_id}")
        if cmd.action == "go":
            self._check_map(cmd.map_id)  # typed not_found / not_ready before the robot moves
            if self._loop is not None and self._loop.is_alive() and self._loop_kind == "explore":
                raise ServiceError(ErrorCode.unavailable, "the robot is exploring: stop exploration first")
            self.start_navigation(cmd.map_id, list(cmd.goal), cmd.goal_is_object, cmd.success_radius_m,
                                  cmd.target_extent, cmd.request_id, cmd.max_steps)
        elif cmd.action == "cancel" and self._loop_kind == "navigate":
            self._stop_loop("cancelled")
        return self.navigate_status()

    def navigate_status(self) -> NavigateStatus:
        nav = self.navigator
        if nav is None:
            return NavigateStatus(robot_id=self.robot_id, state="idle")
        state = {NavStatus.idle: "idle", NavStatus.driving: "driving", NavStatus.arrived: "arrived",
                 NavStatus.failed: "failed"}[nav.status]
        if state == "failed" and nav.reason in ("cancelled", "shutting down", "replaced by a new goal"):
            state = "stopped"
        remaining = float(nav.plan.length_m) if getattr(nav, "plan", None) is not None else None
        return NavigateStatus(robot_id=self.robot_id, map_id=self._nav_map, request_id=self._nav_request,
                              state=state, steps=nav.steps, path_length_m=float(nav.travelled_m),
                              remaining_m=remaining, reason=nav.reason)

    def _navigate_loop(self, map_id: str) -> None:
        nav = self.navigator
        assert nav is not None
        self._prepare_events(map_id)
        last_step = last_stamp = None
        while not self._loop_stop.is_set() and nav.status == NavStatus.driving:
            obs = self.next_observation(last_step, last_stamp)
            if obs is None:
                continue
            s, _ = obs
            try:
                om = self.occupancy(map_id)
            except ServiceError as exc:
                nav.cancel(exc.reason)
                break
            x, y, yaw = self._xyyaw(s)
            pc = self.settings.planner
            goal = nav.goal
            nav.visibility = om.visibility(goal, pc.camera_height, None, pc.object_radius) if goal is not None else None
            L = om.layers()
            res = nav.step(x, y, yaw, L, collided=s.collided)
            last_step, last_stamp = s.step, s.stamp_ns
            self._announce_grid(map_id, L)
            if res.replanned and res.plan is not None:
                p = res.plan
                self._announce_path("navigate", [x, y], [float(v) for v in goal], PlannedPath(
                    request_id=self._nav_request or "navigate", map_id=map_id, reachable=True,
                    waypoints=[[float(a), float(b)] for a, b in p.waypoints], final_yaw_rad=p.final_yaw,
                    length_m=float(p.length_m), planning_ms=float(p.planning_ms)))
            c = res.command
            if res.status == NavStatus.arrived:
                self._send(0.0, 0.0, 0.0, stop=True)
                break
            if res.status == NavStatus.failed:
                log.warning("navigation failed", extra={"reason": res.reason})
                break
            self._send(c.linear, c.angular, c.pitch)

    # ------------------------------------------------------------------------------ loops
    def _start_loop(self, kind: str, target: Any) -> None:
        self._loop_stop.clear()
        self._loop_kind = kind
        self._loop = threading.Thread(target=self._run_loop, args=(target,), name=f"planning-{kind}", daemon=True)
        self._loop.start()

    def _run_loop(self, target: Any) -> None:
        try:
            target()
        except Exception:  # noqa: BLE001 - a failed loop stops the robot, the service keeps serving
            log.exception("driving loop failed")
            if self.explorer is not None and self._loop_kind == "explore":
                self.explorer.stop("internal error")

    def _stop_loop(self, reason: str) -> None:
        if self._loop is None:
            return
        self._loop_stop.set()
        with self._cv:
            self._cv.notify_all()
        self._loop.join(timeout=10.0)
        if self._loop_kind == "explore" and self.explorer is not None:
            self.explorer.stop(reason)
        if self._loop_kind == "navigate" and self.navigator is not None:
            self.navigator.cancel(reason)
        self._loop = None

    # ------------------------------------------------------------------------------ events
    def _prepare_events(self, map_id: str) -> None:
        self._paths.prepare(map_id)
        self._grids.prepare(map_id)

    def _announce_grid(self, map_id: str, L: Any, rate_limited: bool = True) -> None:
        """Publish the layers planned on (``map.occupancy``) if they are not the ones last published for
        this map; a driving loop's (``rate_limited``) at most every ``grid_period_s`` (a later step
        publishes what changed meanwhile)."""
        now = time.monotonic()
        with self._grid_lock:
            last = self._grid_sent.get(map_id)
            if last is not None and (last[0] is L or (rate_limited and now - last[1] < self.settings.grid_period_s)):
                return
            self._grid_sent[map_id] = (L, now)
        self._grids.put(map_id, L.message(map_id, now_ns()))

    def _announce_path(self, source: str, start: list[float], goal: list[float], path: PlannedPath) -> None:
        self._paths.put(path.map_id, PathPlanned(stamp_ns=now_ns(), source=source, start=start[:2], goal=goal,
                                                 path=path))

    def _progress(self, stage: str, fraction: float, message: str) -> None:
        if self._pub_progress is None:
            return
        try:
            self._pub_progress.put(Progress(service="planning", map_id=self.common.map_id, stage=stage,
                                            fraction=float(min(max(fraction, 0.0), 1.0)), message=message[:500],
                                            stamp_ns=now_ns()))
        except Exception:  # noqa: BLE001 - progress is best effort
            log.debug("progress publish failed", exc_info=True)

    # ------------------------------------------------------------------------------ lifecycle
    def start(self) -> "PlanningNode":
        svc = self.service.open()
        rid = self.robot_id
        self._pub_cmd = svc.publisher(keys.key("robot.cmd_vel", robot_id=rid), VelocityCommand)
        self._pub_progress = svc.publisher(keys.key("map.progress", map_id=keys.check_chunk(self.common.map_id)),
                                           Progress, block=False)
        svc.subscribe(keys.key("robot.state", robot_id=rid), RobotState, self.on_state, queue_size=4, name="state")
        svc.subscribe(keys.key("robot.rgbd", robot_id=rid), RgbdFrame, self.on_frame, queue_size=2, name="rgbd")
        svc.subscribe(keys.key("map.updated", map_id="*"), MapUpdated, self._on_updated, queue_size=16, name="updated")
        svc.queryable(keys.key("map.plan", map_id="*"), PlanRequest, self._on_plan, workers=1, name="plan")
        for kind in ("topdown", "occupancy"):  # "scores" pictures come from localization
            svc.queryable(keys.key("map.image", map_id="*", kind=kind), ImageRequest, self._on_image, workers=1,
                          name=f"image-{kind}")
        svc.queryable(keys.key("robot.explore", robot_id=rid), ExploreCommand, self._on_explore, workers=1,
                      name="explore")
        svc.queryable(keys.key("robot.navigate", robot_id=rid), NavigateCommand, self._on_navigate, workers=1,
                      name="navigate")
        svc.add_health_detail(self._detail)
        svc.on_stopping(lambda: self._stop_loop("shutting down"))  # no new commands while in-flight work drains
        svc.ready()
        return self

    def _detail(self) -> dict[str, Any]:
        st = self.explore_status()
        d = {"maps_dir": str(self.maps_dir), "maps_cached": sorted(self._maps), "driving": self._loop_kind
             if self._loop is not None and self._loop.is_alive() else None, "explore_steps": st.steps}
        if self.navigator is not None:
            d["navigation"] = {"status": self.navigator.status.value, "reason": self.navigator.reason,
                               "steps": self.navigator.steps}
        return d

    def close(self) -> None:
        self.service.shutdown()


def main() -> int:
    """``gsm node planning``: serve until SIGTERM / SIGINT."""
    common = CommonSettings()
    setup_logging(common.log_level, common.log_format, service="planning")
    node = PlanningNode(PlanningSettings(), common)
    node.start()
    return node.service.run()


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

