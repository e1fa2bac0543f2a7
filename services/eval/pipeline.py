"""The whole system on one generated home, driven the way a user drives it: services as their own
processes on a loopback Zenoh mesh, the REST gateway for everything a client does, the bus only for
what a client of a simulator does (reset the robot to an episode's start, watch its state).

Used by ``gsm demo`` (one goal) and ``gsm eval iin`` (many episodes and methods per home).
"""

from __future__ import annotations

import contextlib
import logging
import secrets
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from services.configuration import settings_env
from services.gateway.config import GatewaySettings
from services.localization.config import LocalizationSettings
from services.mapping.config import MappingConfig
from services.sim.config import SimSettings
from services.up import Topology, free_base_port, launch
from shared import geometry, keys
from shared.messages import Pose, RobotState
from shared.runtime import Service
from shared.settings import CommonSettings

log = logging.getLogger("gsm.eval")
SERVICES = ["sim", "mapping", "lifting", "localization", "planning", "gateway"]


def service_env(train_budget_s: float | None = None, keyframe_translation_m: float | None = None,
                keyframe_rotation_deg: float | None = None, train_steps: int | None = None,
                machine_independent: bool = False) -> dict[str, str]:
    """Environment of the service processes for a run's budgets: the scorer's per-map fine-tuning (s, or
    ``train_steps`` steps) and the mapping service's keyframe spacing (m, deg); None leaves a service's own
    default. ``machine_independent``: no wall-clock cap in the live mapper and no frame dropped for a busy
    mapper either, and no live lifting previews, so that the map and the scorer do not depend on how fast
    or busy the machine is (tests; a robot wants the caps, bounded queues and live previews)."""
    loc = {"train.time_budget_s": train_budget_s, "train.iterations": train_steps}
    mapping = {"keyframes.min_translation_m": keyframe_translation_m,
               "keyframes.min_rotation_deg": keyframe_rotation_deg}
    if machine_independent:
        # fusion may lag the stream (a cold numba cache compiles for seconds): no wall-clock cap on its
        # steps and no frame dropped for a full queue, so that it catches up with the same map
        mapping.update({"optim.live_backlog_keyframes": 10**9, "fusion_queue_size": 10**6, "queue_size": 10**6})
    env = {**settings_env(LocalizationSettings, {k: v for k, v in loc.items() if v is not None}),
           **settings_env(MappingConfig, {k: v for k, v in mapping.items() if v is not None})}
    if machine_independent:
        from services.lifting.config import LiftingSettings

        # live previews come every live_interval_s of wall clock, and the final map's lift is a full pass
        # of its own: off, the live keyframes are only encoded ahead (work the final lift reuses)
        env.update(settings_env(LiftingSettings, {"live": False}))
    return env


class PipelineError(RuntimeError):
    """A stage of the pipeline failed or timed out (the message says which and why)."""


def process_cpu_seconds(pids: dict[str, int]) -> dict[str, float]:
    """CPU seconds (user + system, with the children they waited for) that each named process has used
    so far; a process that has exited is left out (its time cannot be read any more)."""
    import psutil

    out: dict[str, float] = {}
    for name, pid in pids.items():
        try:
            t = psutil.Process(pid).cpu_times()
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
        out[name] = float(t.user + t.system + t.children_user + t.children_system)
    return out


def free_ports(n: int) -> list[int]:
    socks, ports = [], []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


@dataclass
class Trajectory:
    """Robot base positions (world x, y) from the bus, in step order."""

    positions: list[tuple[float, float]] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    recording: bool = False
    last: RobotState | None = None

    def on_state(self, s: RobotState) -> None:
        with self.lock:
            if self.last is None or s.stamp_ns >= self.last.stamp_ns:
                self.last = s
            if self.recording and (not self.steps or s.step > self.steps[-1]):
                self.positions.append((float(s.world_from_base.position[0]), float(s.world_from_base.position[1])))
                self.steps.append(s.step)

    def start(self, xy: tuple[float, float], step: int) -> None:
        with self.lock:
            self.positions, self.steps, self.recording = [xy], [step], True

    def stop(self) -> np.ndarray:
        with self.lock:
            self.recording = False
            return np.asarray(self.positions, np.float64)


class Deployment:
    """Every service of one home as processes, an HTTP client of the gateway and a bus observer."""

    def __init__(self, out: Path, scene_dir: Path, map_id: str, start_xyyaw: tuple[float, float, float],
                 sim_size: tuple[int, int] = (320, 240), sim_hfov: float = 79.0, extra_env: dict[str, str] | None = None):
        import httpx

        self.out, self.map_id = out, map_id
        self.api_key = secrets.token_urlsafe(24)
        (self.http_port,) = free_ports(1)
        base = free_base_port(len(SERVICES), avoid=(self.http_port,))
        env = {
            **settings_env(CommonSettings, {"data_dir": out / "data", "map_id": map_id, "robot_id": "robot0",
                                            "log_format": "json", "evaluation": True}),
            **settings_env(SimSettings, {"scene": scene_dir, "start_x": start_xyyaw[0], "start_y": start_xyyaw[1],
                                         "start_yaw": start_xyyaw[2], "width": sim_size[0], "height": sim_size[1],
                                         "hfov_deg": sim_hfov}),
            **settings_env(GatewaySettings, {"port": self.http_port, "api_keys": [self.api_key],
                                             "localize_timeout_s": 120}),
            # The simulated robot moves faster than real time; let fusion lag instead of dropping keyframes.
            **settings_env(MappingConfig, {"queue_size": 256, "fusion_queue_size": 4096}),
            "OMP_WAIT_POLICY": "PASSIVE",
            **(extra_env or {}),
        }
        self.env = env  # the services' environment beyond the launcher's (a restart reuses it)
        self.topology: Topology = launch(SERVICES, base_port=base, extra_env=env, log_dir=out / "logs")
        self.http = httpx.Client(base_url=f"http://127.0.0.1:{self.http_port}", timeout=180.0,
                                 headers={"X-API-Key": self.api_key})
        peers = [f"tcp/127.0.0.1:{p}" for p in self.topology.ports.values()]
        self.bus = Service("eval", CommonSettings(zenoh_listen=[self.topology.launcher_endpoint], zenoh_connect=peers))
        self.bus.open()
        self.trajectory = Trajectory()
        self.bus.subscribe(keys.key("robot.state", robot_id="robot0"), RobotState, self.trajectory.on_state,
                           queue_size=256)

    # -------------------------------------------------------------------------------- helpers
    def check(self, r, what: str) -> Any:
        """The body of response ``r`` (JSON decoded where it is JSON); a PipelineError naming ``what`` on HTTP >= 400."""
        if r.status_code >= 400:
            raise PipelineError(f"{what}: HTTP {r.status_code} {r.text[:500]}")
        return r.json() if r.headers.get("content-type", "").startswith("application/json") else r.content

    def dead(self) -> list[str]:
        """The services whose process has exited."""
        return [s for s, p in self.topology.procs.items() if p.poll() is not None]

    def cpu_seconds(self) -> dict[str, float]:
        """CPU seconds used so far by every service process and by this process (``eval``: the bus
        observer, goal images, coverage renders)."""
        import os

        return process_cpu_seconds({**{s: p.pid for s, p in self.topology.procs.items()}, "eval": os.getpid()})

    def wait_ready(self, timeout_s: float = 180.0) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.dead():
                raise PipelineError(f"services exited: {', '.join(self.dead())} (logs in {self.out / 'logs'})")
            with contextlib.suppress(Exception):
                if self.http.get("/readyz", timeout=5).status_code == 200 and self.trajectory.last is not None:
                    return
            time.sleep(0.5)
        raise PipelineError(f"services not ready within {timeout_s:.0f} s")

    # --------------------------------------------------------------------------------- stages
    def explore(self, budget_steps: int, progress: Callable[[dict], None] | None = None,
                timeout_s: float = 1800.0) -> dict:
        url = "/v1/robots/robot0/explore"
        self.check(self.http.post(url, json={"robot_id": "robot0", "action": "start", "budget_steps": budget_steps}),
                    "start exploration")
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            st = self.check(self.http.post(url, json={"robot_id": "robot0", "action": "status"}), "exploration status")
            if progress:
                progress(st)
            if not st["running"] and st["steps"] > 0:
                return st
            if self.dead():
                raise PipelineError(f"services exited during exploration: {', '.join(self.dead())}")
            time.sleep(1.0)
        self.http.post(url, json={"robot_id": "robot0", "action": "stop"})
        raise PipelineError(f"exploration did not finish within {timeout_s:.0f} s")

    def finalize_and_wait(self, progress: Callable[[dict], None] | None = None, timeout_s: float = 1800.0,
                          need_training: bool = True) -> dict:
        """Finalize the map, then wait for mapping and lifting (and the scorer's training, if needed)."""
        self.check(self.http.post(f"/v1/maps/{self.map_id}/finalize"), "finalize map")
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            info = self.check(self.http.get(f"/v1/maps/{self.map_id}"), "map info")
            if progress:
                progress(info)
            st = info["status"]
            stages = ("mapping", "lifting", "training") if need_training else ("mapping", "lifting")
            if any(st[k] == "failed" for k in stages):
                raise PipelineError(f"map {self.map_id} failed: {st}")
            if all(st[k] == "ready" for k in stages):
                return info
            if self.dead():
                raise PipelineError(f"services exited while the map was prepared: {', '.join(self.dead())}")
            time.sleep(1.0)
        raise PipelineError(f"map not ready within {timeout_s:.0f} s")

    def reset_robot(self, x: float, y: float, yaw: float, wait_s: float = 10.0) -> RobotState:
        """Put the simulated robot at ``(x, y, yaw)``; returns once its new state is on the bus (the
        planner drives from the state it hears, the trajectory is recorded from it), so that no
        state from before the reset is taken for the episode's first one (the sim counts steps
        from 0 again after a reset)."""
        pose = Pose(position=[x, y, 0.0], orientation=geometry.quat_xyzw_from_yaw(yaw).tolist())
        st = self.bus.query(keys.key("sim.reset", robot_id="robot0"), pose, RobotState, timeout=30)
        end = time.monotonic() + wait_s
        while time.monotonic() < end:
            last = self.trajectory.last
            if (last is not None and last.step == st.step and
                    abs(last.world_from_base.position[0] - st.world_from_base.position[0]) < 1e-3 and
                    abs(last.world_from_base.position[1] - st.world_from_base.position[1]) < 1e-3):
                return st
            time.sleep(0.05)
        raise PipelineError(f"the robot's state after the reset to ({x:.2f}, {y:.2f}) did not arrive within {wait_s} s")

    def localize(self, image_png: bytes, method: str = "gauscoremap", category: str | None = None,
                 robot_xyyaw: tuple[float, float, float] | None = None) -> dict:
        data: dict[str, str] = {"method": method}
        if category:
            data["category"] = category
        if robot_xyyaw is not None:
            data.update(robot_x=str(robot_xyyaw[0]), robot_y=str(robot_xyyaw[1]), robot_yaw=str(robot_xyyaw[2]))
        r = self.http.post(f"/v1/maps/{self.map_id}/goals", files={"image": ("goal.png", image_png, "image/png")},
                           data=data)
        return self.check(r, f"goal request ({method})")

    def navigate(self, goal: list[float], extent: list[float] | None, max_steps: int = 500,
                 timeout_s: float = 900.0) -> dict:
        url = "/v1/robots/robot0/navigate"
        body = {"robot_id": "robot0", "map_id": self.map_id, "action": "go", "goal": goal, "goal_is_object": True,
                "target_extent": extent, "max_steps": max_steps}
        self.check(self.http.post(url, json=body), "navigate")
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            st = self.check(self.http.post(url, json={"robot_id": "robot0", "map_id": self.map_id,
                                                       "action": "status"}), "navigation status")
            if st["state"] != "driving":
                time.sleep(0.5)  # the last state message (after STOP) lands
                return st
            time.sleep(0.5)
        self.http.post(url, json={"robot_id": "robot0", "map_id": self.map_id, "action": "cancel"})
        raise PipelineError(f"navigation did not finish within {timeout_s:.0f} s")

    def image(self, kind: str) -> bytes | None:
        r = self.http.get(f"/v1/maps/{self.map_id}/images/{kind}.png")
        return r.content if r.status_code == 200 else None

    def download_ply(self, path: Path) -> Path:
        path.write_bytes(self.check(self.http.get(f"/v1/maps/{self.map_id}/gaussians.ply"), "PLY download"))
        return path

    def close(self) -> dict[str, int]:
        with contextlib.suppress(Exception):
            self.http.close()
        with contextlib.suppress(Exception):
            self.bus.shutdown()
        return self.topology.stop(grace_s=20.0)

    def __enter__(self) -> "Deployment":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
