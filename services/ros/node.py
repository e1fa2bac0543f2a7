"""Zenoh wiring of the ROS 2 adapter (no logic here: see ``adapter.py`` and ``shared/ros``).

* subscribes to the robot's topics on the configured layouts (``layout.py``): rmw_zenoh keys with the
  type hash wildcarded (attachments parsed: sequence gaps counted as lost) and zenoh-bridge-ros2dds
  keys; ``/tf_static`` on rmw_zenoh through an advanced subscriber that queries the publishers'
  cache (TRANSIENT_LOCAL), on the bridge with one query at start; one bounded queue, oldest dropped
  and counted;
* publishes :class:`~shared.messages.RgbdFrame` on ``robot.rgbd`` and :class:`~shared.messages.RobotState`
  on ``robot.state`` of ``GSM_ROBOT_ID``;
* speaks back in ROS 2 types: ``cmd_vel`` Twist from ``robot.cmd_vel`` (repeated for the command's
  duration, then zero), ``PointCloud2`` of the Gaussians after every ``map.updated``,
  ``OccupancyGrid`` of the planner's grid from every ``map.occupancy``, the goal camera and target
  (PoseStamped) of every goal answered on the map (``map.localized``: REST, evaluation and ROS goals
  alike) and the Path of every reachable path planned on it (``map.planned``), all latched; a goal
  image on the goal topic is localized (``map.localize``) and planned (``map.plan``) like a REST goal,
  its answers published through those events (so once);
* declares rmw_zenoh's liveliness tokens of its node, subscriptions and publishers;
* health detail ``ros``: frames, refusals by reason, what is missing.
"""

from __future__ import annotations

import collections
import logging
import os
import threading
import time
from typing import Any

import numpy as np
import zenoh
import zenoh.ext

from shared import keys, robotid
from shared.log import setup_logging
from shared.messages import (GaussianSet, GoalLocalized, MapRequest, MapUpdated, OccupancyGrid, PathPlanned, PlannedPath,
                             PlanRequest, RobotState, RgbdFrame, TargetEstimate, VelocityCommand)
from shared.ros.msgs import (COMPRESSED_IMAGE, IMAGE, OCCUPANCY_GRID, PATH, POINT_CLOUD2, POSE_STAMPED, TWIST, RosDecodeError,
                             serialize)
from shared.runtime import BoundedQueue, RemoteError, Service, ServiceTimeout
from shared.settings import CommonSettings

from . import layout
from .adapter import RosAdapter, cloud_of, goal_msgs, grid_of, path_of, twist_of
from .config import RosConfig

log = logging.getLogger("gsm.ros")
NODE_NAME = "gauscoremap"


class RosPublisher:
    """One ROS 2 topic out, on every configured layout (latched ones keep their last sample for late
    subscribers: rmw_zenoh's TRANSIENT_LOCAL through an advanced publisher's cache)."""

    def __init__(self, session: zenoh.Session, cfg: RosConfig, topic: str, msgtype: str, latched: bool = False):
        self.topic, self.msgtype = topic, msgtype
        self._rmw = self._bridge = None
        self._seq = 0
        self._gid = os.urandom(layout.GID_LEN)
        if cfg.layout in ("rmw_zenoh", "both"):
            k = layout.rmw_key(cfg.domain_id, topic, msgtype)
            self._rmw = (zenoh.ext.declare_advanced_publisher(session, k, cache=zenoh.ext.CacheConfig(max_samples=1))
                         if latched else session.declare_publisher(k, reliability=zenoh.Reliability.RELIABLE))
        if cfg.layout in ("bridge", "both"):
            self._bridge = session.declare_publisher(layout.bridge_key(cfg.bridge_namespace, topic),
                                                     reliability=zenoh.Reliability.RELIABLE)
        self.qos = layout.QOS_TRANSIENT_LOCAL if latched else layout.QOS_DEFAULT

    def put(self, msg: Any) -> None:
        raw = serialize(msg, self.msgtype)
        if self._rmw is not None:
            self._seq += 1
            att = layout.Attachment(self._seq, time.time_ns(), self._gid).encode()
            self._rmw.put(raw, attachment=att)
        if self._bridge is not None:
            self._bridge.put(raw)

    def undeclare(self) -> None:
        for p in (self._rmw, self._bridge):
            if p is not None:
                try:
                    p.undeclare()
                except Exception:  # noqa: BLE001 - gone with the session
                    pass


class RosNode:
    def __init__(self, cfg: RosConfig | None = None, common: CommonSettings | None = None):
        self.cfg = cfg or RosConfig()
        # latched topics come from advanced publishers, whose caches need timestamped samples
        self.common = (common or CommonSettings()).model_copy(update={"zenoh_timestamping": True})
        self.robot_id = keys.check_chunk(self.common.robot_id, "robot_id")
        self.map_id = keys.check_chunk(self.common.map_id, "map_id")
        self.service = Service("ros", self.common)
        self.adapter = RosAdapter(self.cfg, self.robot_id)
        self._inputs = BoundedQueue(self.cfg.queue_size * len(self.adapter.types))
        self._goals = BoundedQueue(2)
        self._held: list[Any] = []  # subscribers, tokens: undeclared at stop
        self._pubs: dict[str, RosPublisher] = {}
        self._last_seq: dict[bytes, int] = {}
        self._state: RobotState | None = None
        self._cmd: tuple[Any, float] | None = None  # (Twist, until monotonic)
        self._cmd_lock = threading.Lock()
        # from the arrival of a pair's last sample to its frame published (the adapter's own latency)
        self._pair_ms: collections.deque[float] = collections.deque(maxlen=1000)

    # ---------------------------------------------------------------------------------- wiring
    def start(self) -> "RosNode":
        svc = self.service.open()
        s = svc.session
        try:  # the adapter speaks for its robot id: a second one of this robot is refused here
            self._held.append(robotid.claim(s, self.robot_id))
        except robotid.RobotIdTaken:
            svc.shutdown()
            raise
        cfg, t = self.cfg, self.cfg.topics
        self._pub_rgbd = svc.publisher(keys.key("robot.rgbd", robot_id=self.robot_id), RgbdFrame)
        self._pub_state = svc.publisher(keys.key("robot.state", robot_id=self.robot_id), RobotState)
        zid = str(s.info.zid())
        ns = cfg.namespace
        tokens = [layout.node_token(cfg.domain_id, zid, 0, ns, NODE_NAME)]
        eid = 1
        for role, msgtype in self.adapter.types.items():
            self._subscribe(role, self.adapter.topic(role), msgtype)
            tokens.append(layout.entity_token("MS", cfg.domain_id, zid, 0, eid, ns, NODE_NAME, self.adapter.topic(role),
                                              msgtype, layout.QOS_TRANSIENT_LOCAL if role == "tf_static" else layout.QOS_DEFAULT))
            eid += 1
        goal_type = COMPRESSED_IMAGE if t.goal_transport == "compressed" else IMAGE
        if t.goal_image:
            self._subscribe("goal", cfg.resolve(t.goal_image), goal_type)
            tokens.append(layout.entity_token("MS", cfg.domain_id, zid, 0, eid, ns, NODE_NAME, cfg.resolve(t.goal_image),
                                              goal_type))
            eid += 1
        outs = {"cmd_vel": (TWIST, False), "plan": (PATH, True), "goal_camera": (POSE_STAMPED, True),
                "target": (POSE_STAMPED, True), "occupancy": (OCCUPANCY_GRID, True), "gaussians": (POINT_CLOUD2, True)}
        for name, (msgtype, latched) in outs.items():
            topic = cfg.resolve(getattr(t, name))
            if topic:
                self._pubs[name] = RosPublisher(s, cfg, topic, msgtype, latched)
                tokens.append(layout.entity_token("MP", cfg.domain_id, zid, 0, eid, ns, NODE_NAME, topic, msgtype,
                                                  self._pubs[name].qos))
                eid += 1
        if cfg.layout in ("rmw_zenoh", "both"):
            self._held += [s.liveliness().declare_token(k) for k in tokens]
        svc.subscribe(keys.key("robot.cmd_vel", robot_id=self.robot_id), VelocityCommand, self._on_cmd, name="cmd_vel")
        if "gaussians" in self._pubs:
            svc.subscribe(keys.key("map.updated", map_id=self.map_id), MapUpdated, self._on_map_updated,
                          queue_size=1, name="map_updated")
        if "occupancy" in self._pubs:
            svc.subscribe(keys.key("map.occupancy", map_id=self.map_id), OccupancyGrid, self._on_grid, queue_size=1,
                          name="occupancy")
        if "goal_camera" in self._pubs or "target" in self._pubs:
            svc.subscribe(keys.key("map.localized", map_id=self.map_id), GoalLocalized, self._on_localized,
                          queue_size=4, name="localized")
        if "plan" in self._pubs:
            svc.subscribe(keys.key("map.planned", map_id=self.map_id), PathPlanned, self._on_planned, queue_size=4,
                          name="planned")
        for target, name in ((self._work_inputs, "inputs"), (self._work_goals, "goals"), (self._drive, "cmd_vel")):
            threading.Thread(target=target, name=f"ros-{name}", daemon=True).start()
        svc.add_health_detail(lambda: {"ros": {**self.adapter.stats(), "layout": cfg.layout, **self._latency(),
                                               "inputs": {r: self.adapter.topic(r) for r in self.adapter.types}}})
        svc.on_stop(self._stop)
        svc.ready()
        return self

    def _latency(self) -> dict[str, float]:
        a = np.asarray(self._pair_ms)
        return {"pair_ms_p50": float(np.percentile(a, 50)), "pair_ms_p99": float(np.percentile(a, 99))} if a.size else {}

    def _subscribe(self, role: str, topic: str, msgtype: str) -> None:
        s, cfg = self.service.session, self.cfg
        q = self._goals if role == "goal" else self._inputs
        c = self.service.counters

        def on_sample(sample: zenoh.Sample, rmw: bool) -> None:
            c.inc(f"in.{role}.received")
            if rmw:
                self._check_attachment(role, None if sample.attachment is None else sample.attachment.to_bytes())
            if not q.put((role, msgtype, sample.payload.to_bytes(), time.perf_counter())):
                c.inc("in.dropped")

        if cfg.layout in ("rmw_zenoh", "both"):
            k = layout.rmw_key(cfg.domain_id, topic, msgtype, "*")
            if role == "tf_static":
                self._held.append(zenoh.ext.declare_advanced_subscriber(
                    s, k, lambda smp: on_sample(smp, True),
                    history=zenoh.ext.HistoryConfig(detect_late_publishers=True)))
            else:
                self._held.append(s.declare_subscriber(k, lambda smp: on_sample(smp, True)))
        if cfg.layout in ("bridge", "both"):
            k = layout.bridge_key(cfg.bridge_namespace, topic)
            self._held.append(s.declare_subscriber(k, lambda smp: on_sample(smp, False)))
            if role == "tf_static":  # the bridge answers queries on TRANSIENT_LOCAL topics from its cache
                threading.Thread(target=self._query_latched, args=(k, on_sample), daemon=True).start()

    def _query_latched(self, key: str, on_sample) -> None:
        try:
            for reply in self.service.session.get(key, timeout=2.0):
                if reply.ok is not None:
                    on_sample(reply.ok, False)
        except Exception:  # noqa: BLE001 - session closing
            pass

    def _check_attachment(self, role: str, raw: bytes | None) -> None:
        c = self.service.counters
        if raw is None:
            c.inc(f"in.{role}.no_attachment")
            return
        try:
            a = layout.Attachment.parse(raw)
        except ValueError:
            c.inc(f"in.{role}.bad_attachment")
            return
        last = self._last_seq.get(a.gid)
        if last is not None and a.sequence > last + 1:
            c.inc(f"in.{role}.lost", a.sequence - last - 1)
        self._last_seq[a.gid] = a.sequence

    def run(self) -> int:
        self.start()
        return self.service.run()

    def _stop(self) -> None:
        self._inputs.close()
        self._goals.close()
        for h in self._held + list(self._pubs.values()):
            try:
                h.undeclare()
            except Exception:  # noqa: BLE001
                pass

    # ---------------------------------------------------------------------------------- inputs
    def _work_inputs(self) -> None:
        c = self.service.counters
        while True:
            item = self._inputs.get(timeout=0.5)
            if item is None:
                if self._inputs.closed:
                    return
                continue
            try:
                role, _, raw, t_in = item
                for p in self.adapter.on_sample(role, raw):
                    self._pub_rgbd.put(p.frame)
                    c.inc("frames.published")
                    self._pair_ms.append((time.perf_counter() - t_in) * 1e3)
                    if p.state is not None:
                        self._state = p.state
                        self._pub_state.put(p.state)
            except Exception:  # noqa: BLE001 - bad input is counted in the adapter; this is a bug: log, go on
                c.inc("in.internal_errors")
                log.exception("input handling failed")
            finally:
                self._inputs.task_done()

    # ----------------------------------------------------------------------------------- goals
    def _work_goals(self) -> None:
        while True:
            item = self._goals.get(timeout=0.5)
            if item is None:
                if self._goals.closed:
                    return
                continue
            try:
                _, msgtype, raw, _ = item
                self._goal(msgtype, raw)
            except Exception:  # noqa: BLE001 - a bug: log it, keep serving goals
                self.service.counters.inc("goal.internal_errors")
                log.exception("goal handling failed")
            finally:
                self._goals.task_done()

    def _goal(self, msgtype: str, raw: bytes) -> None:
        c, svc = self.service.counters, self.service
        try:
            q = self.adapter.goal_query(raw, msgtype, self.map_id, self._state)
            est = svc.query(keys.key("map.localize", map_id=self.map_id), q, TargetEstimate,
                            timeout=self.cfg.goal_timeout_s)
        except RosDecodeError as exc:
            c.inc(f"goal.{exc.reason}")
            self.adapter.last_error = f"goal image: {exc}"
            return
        except (RemoteError, ServiceTimeout) as exc:
            c.inc("goal.localize_failed")
            self.adapter.last_error = f"goal localization: {exc}"
            return
        c.inc("goal.localized")  # its pose goes out with the localizer's map.localized event, as every goal's
        if q.robot_pose is None or "plan" not in self._pubs:
            return
        region = next((k for k in est.candidates if k.region_id == est.region_id), None)
        try:
            path = svc.query(keys.key("map.plan", map_id=self.map_id),
                             PlanRequest(request_id=q.request_id, map_id=self.map_id, start=q.robot_pose.position[:2],
                                         goal=est.target_position, goal_is_object=True,
                                         target_extent=region.extent if region is not None else None),
                             PlannedPath, timeout=self.cfg.plan_timeout_s)
        except (RemoteError, ServiceTimeout) as exc:
            c.inc("goal.plan_failed")
            self.adapter.last_error = f"goal plan: {exc}"
            return
        if path.reachable:  # its Path goes out with the planner's map.planned event
            c.inc("goal.planned")
        else:
            c.inc("goal.unreachable")

    # ------------------------------------------------------------------------------- outputs
    def _on_cmd(self, cmd: VelocityCommand) -> None:
        if "cmd_vel" not in self._pubs or cmd.robot_id != self.robot_id:
            return
        with self._cmd_lock:
            self._cmd = (twist_of(cmd), time.monotonic() + (0.0 if cmd.stop else cmd.duration_s))
        self._pubs["cmd_vel"].put(self._cmd[0])

    def _drive(self) -> None:
        """Repeat the current command at ``cmd_vel_rate_hz`` until its duration ends, then stop the robot."""
        from shared.ros.encode import twist_msg

        period = 1.0 / self.cfg.cmd_vel_rate_hz
        while not self.service.stopping:
            time.sleep(period)
            with self._cmd_lock:
                cmd = self._cmd
                if cmd is not None and time.monotonic() >= cmd[1]:
                    self._cmd = None
            if cmd is None:
                continue
            self._pubs["cmd_vel"].put(cmd[0] if time.monotonic() < cmd[1] else twist_msg(0.0, 0.0))

    def _on_grid(self, g: OccupancyGrid) -> None:
        self._pubs["occupancy"].put(grid_of(g))
        self.service.counters.inc("occupancy.published")

    def _on_localized(self, ev: GoalLocalized) -> None:
        """Goal camera and target of a goal answered on our map, stamped when it was answered."""
        cam, tgt = goal_msgs(ev.estimate, ev.stamp_ns)
        for name, m in (("goal_camera", cam), ("target", tgt)):
            if name in self._pubs:
                self._pubs[name].put(m)
        self.service.counters.inc("goal_pose.published")

    def _on_planned(self, ev: PathPlanned) -> None:
        """The Path of a path planned on our map (a query's or the drive's); an unreachable one has none."""
        if ev.path.reachable:
            self._pubs["plan"].put(path_of(ev.path, ev.stamp_ns))
            self.service.counters.inc("plan.published")

    def _on_map_updated(self, ev: MapUpdated) -> None:
        try:
            g = self.service.query(keys.key("map.gaussians", map_id=self.map_id),
                                   MapRequest(map_id=self.map_id, max_gaussians=self.cfg.max_cloud_points), GaussianSet)
        except (RemoteError, ServiceTimeout) as exc:
            self.service.counters.inc("gaussians.query_failed")
            self.adapter.last_error = f"gaussians: {exc}"
            return
        self._pubs["gaussians"].put(cloud_of(g.means, g.sh_dc, ev.stamp_ns, self.cfg.max_cloud_points))


def main(cfg: RosConfig | None = None, common: CommonSettings | None = None) -> int:
    """``gsm node ros``: the ROS 2 adapter until SIGTERM / SIGINT."""
    common = common or CommonSettings()
    setup_logging(common.log_level, common.log_format, service="ros")
    return robotid.run_refused_if_taken("gsm node ros", RosNode(cfg or RosConfig(), common).run)


# ------------------------------------------------------------------------------------- recording
# what a recording hears: (key table name, message, McapRecorder method); the ``record`` role of
# shared/acl.py lets exactly these through a secured bus (and the map.gaussians query)
RECORDED = (("robot.rgbd", RgbdFrame, "frame"), ("robot.state", RobotState, "state"),
            ("robot.cmd_vel", VelocityCommand, "command"), ("map.localized", GoalLocalized, "goal"),
            ("map.planned", PathPlanned, "plan"), ("map.occupancy", OccupancyGrid, "occupancy"))


def attach_recorder(service: Service, rec, robot_id: str, map_id: str) -> None:
    """Feed ``rec`` (:class:`~services.ros.record.McapRecorder`) from the bus: the robot's frames,
    states and velocity commands; the map's answered goals, planned paths and occupancy grids."""
    for name, msg_type, method in RECORDED:
        service.subscribe(keys.key(name, robot_id=robot_id, map_id=map_id), msg_type, getattr(rec, method),
                          queue_size=64, name=f"rec_{name.split('.')[1]}")


def record_gaussians(service: Service, rec, map_id: str, max_points: int) -> bool:
    """The map's Gaussians into the recording, if a mapping service answers."""
    try:
        g = service.query(keys.key("map.gaussians", map_id=map_id), MapRequest(map_id=map_id, max_gaussians=max_points),
                          GaussianSet)
    except (RemoteError, ServiceTimeout) as exc:
        log.warning("no Gaussians recorded", extra={"reason": str(exc)})
        return False
    rec.gaussians(g.means, g.sh_dc)
    return True


def record_main(out, run_for: float | None = None, common: CommonSettings | None = None) -> int:
    """``gsm record``: record the bus as ROS 2 messages in MCAP until SIGINT / SIGTERM (or ``run_for`` s)."""
    from .record import McapRecorder

    common = common or CommonSettings()
    setup_logging(common.log_level, common.log_format, service="record")
    rec = McapRecorder(out)
    svc = Service("record", common).open()
    attach_recorder(svc, rec, keys.check_chunk(common.robot_id, "robot_id"), keys.check_chunk(common.map_id, "map_id"))
    svc.on_stop(lambda: (record_gaussians(svc, rec, common.map_id, 200_000), rec.close()))
    if run_for is not None:
        threading.Timer(run_for, svc.request_stop).start()
    rc = svc.run()
    print(f"recorded {sum(rec.counts.values())} messages into {rec.out}: "
          + ", ".join(f"{k} {v}" for k, v in sorted(rec.counts.items())))
    return rc
