"""``gsm bench chaos``: the demo's stack under a bounded client load while each service in turn is
killed with SIGKILL and restarted at once (a benchmark: printed, never asserted).

Setup: the quick demo's home explored, finalized, lifted and trained (map ``chaos``, robot0 the
simulator); the reference answers taken before any kill: the goal image's target and the map's
counts. Beside it a live map ``chaos-live``: a second mapping process fed by ``gsm replay`` of a real
RGB-D recording at 10 Hz as robot ``robot1`` (looped), so that a kill also hits a map being written.

Load, loopback only and bounded: one goal request in flight (every ``goal_period_s``), one map read
in flight (GET ``/v1/maps/chaos`` and ``/v1/maps`` in turn, every ``read_period_s``), the 10 Hz frames.
Chaos: every ``kill_period_s`` the next of ``ROTATION`` gets SIGKILL and is started again with the
same environment; its recovery time is how long until its health answers ``ready``.

Every HTTP request is one of: **correct** (200 and the reference answer: a target within
``goal_tolerance_m`` of the reference, the finalized map's counts), **503** (a 503 with an error code
and a reason), **wrong** (anything else that came back: another answer, another status, a 503 without
a reason), **refused** (no connection: the gateway itself was down) or **lost** (a connection that
got no answer). Frames: sent by the replay, received and accepted by the live mapping process (its
counters, summed over its restarts), keyframes of the committed map version before each of its kills
and after its recovery (a keyframe of a committed version missing afterwards is lost).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.eval.demo import DemoConfig, prepare
from services.eval.pipeline import Deployment
from services.up import launch, peer_env, start_node
from shared import keys, runtime
from shared.messages import Empty, HealthStatus
from shared.runtime import Service
from shared.settings import CommonSettings

ROTATION = ["sim", "mapping", "lifting", "localization", "planning", "gateway", "mapping-live"]
REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "7scenes-redkitchen-50"  # ../shared/data


@dataclass
class Tally:
    """Outcomes of one kind of request."""

    counts: dict[str, int] = field(default_factory=lambda: {k: 0 for k in ("correct", "503", "wrong", "refused",
                                                                           "lost")})
    examples: dict[str, list[str]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, outcome: str, note: str = "") -> None:
        with self.lock:
            self.counts[outcome] += 1
            ex = self.examples.setdefault(outcome, [])
            if note and outcome != "correct" and len(ex) < 5 and note not in ex:
                ex.append(note)


@dataclass(frozen=True)
class ChaosConfig:
    minutes: float = 10.0
    kill_period_s: float = 40.0
    goal_period_s: float = 6.0
    read_period_s: float = 1.0
    frame_rate_hz: float = 10.0
    goal_tolerance_m: float = 1.0
    explore_steps: int = 300
    recovery_timeout_s: float = 300.0  # a live map re-fuses its keyframes on restart (3 min for 107 here)
    real: Path = REAL  # a real RGB-D recording (7-Scenes layout) replayed into the live map


def classify(r, check) -> tuple[str, str]:
    """(outcome, note) of one HTTP response; ``check(json) -> None | str`` says what is wrong with a 200."""
    try:
        body = r.json()
    except ValueError:
        body = None
    if r.status_code == 200:
        problem = check(body)
        return ("correct", "") if problem is None else ("wrong", f"200 {problem}")
    err = body.get("error", {}) if isinstance(body, dict) else {}
    if r.status_code == 503 and err.get("code") and err.get("reason"):
        return "503", f"503 {err['code']}: {str(err['reason'])[:120]}"
    return "wrong", f"{r.status_code} {str(body)[:160]}"


def request(tally: Tally, fn, check) -> None:
    import httpx

    try:
        r = fn()
    except httpx.ConnectError as exc:
        tally.add("refused", type(exc).__name__)
        return
    except httpx.HTTPError as exc:
        tally.add("lost", f"{type(exc).__name__}: {str(exc)[:100]}")
        return
    tally.add(*classify(r, check))


class LiveMap:
    """The live map: one mapping process and a replay of real frames into it, on their own mesh."""

    def __init__(self, out: Path, real: Path, real_format: str = "7scenes", robot_id: str = "robot1",
                 map_id: str = "chaos-live", rate_hz: float = 10.0):
        if not real.exists():
            raise FileNotFoundError(f"{real} (real RGB-D frames for the live map) is not there")
        self.map_id = map_id
        self.data = out / "live-data"
        self.env = {"GSM_DATA_DIR": str(self.data), "GSM_MAP_ID": map_id, "GSM_ROBOT_ID": robot_id,
                    "GSM_LOG_FORMAT": "json", "OMP_WAIT_POLICY": "PASSIVE"}
        self.log_dir = out / "logs-live"
        from services.up import free_base_port

        self.topology = launch(["mapping"], base_port=free_base_port(1), extra_env=self.env, log_dir=self.log_dir)
        port = self.topology.ports["mapping"]
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.replay = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "replay", "--format", real_format, "--rate", str(rate_hz), "--loop",
             str(real)],
            env={**os.environ, **self.env, "GSM_ZENOH_CONNECT": f"tcp/127.0.0.1:{port}"},
            stdout=open(self.log_dir / "replay.log", "ab"), stderr=subprocess.STDOUT, start_new_session=True)
        self.bus = Service("chaos-live", CommonSettings(zenoh_listen=[self.topology.launcher_endpoint],
                                                         zenoh_connect=[f"tcp/127.0.0.1:{port}"]))
        self.bus.open()
        self.counters: dict[str, dict[str, int]] = {}  # instance -> last counters seen (they reset on restart)
        t_end = time.monotonic() + 120.0
        while self.sample("replay", timeout=2.0) is None:
            if self.replay.poll() is not None or time.monotonic() > t_end:
                self.close()
                raise RuntimeError(f"the replay did not start (see {self.log_dir / 'replay.log'})")

    def restart(self) -> None:
        ports = [int(self.topology.launcher_endpoint.rsplit(":", 1)[1]), self.topology.ports["mapping"]]
        self.topology.procs["mapping"] = start_node("mapping", peer_env(1, ports, {**os.environ, **self.env}),
                                                    self.log_dir)

    def sample(self, service: str = "mapping", timeout: float = 3.0) -> HealthStatus | None:
        try:
            h = runtime.query(self.bus.session, keys.key("service.health", service=service, instance="*"), Empty(),
                              HealthStatus, timeout=timeout)
        except Exception:  # noqa: BLE001 - down or starting: no sample
            return None
        if service == "mapping":
            self.counters[h.instance] = dict(h.counters)
        return h

    def committed(self) -> tuple[int, set[int]] | None:
        """(version, keyframe ids) of the map's committed state on disk, or None while unreadable."""
        from shared.mapdir import MapDir

        try:
            md = MapDir.open(self.data / "maps" / self.map_id)
            return md.version, set(md.keyframe_ids())
        except Exception:  # noqa: BLE001 - absent yet, or mid-write
            return None

    def totals(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for c in self.counters.values():
            for k, v in c.items():
                if k.startswith("frames.") or k.startswith("sub.rgbd"):
                    out[k] = out.get(k, 0) + v
        return out

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.replay.send_signal(signal.SIGTERM)
            self.replay.wait(timeout=15)
        if self.replay.poll() is None:
            self.replay.kill()
        with contextlib.suppress(Exception):
            self.bus.shutdown()
        self.topology.stop(grace_s=15.0)


def restart(dep: Deployment, name: str) -> None:
    """Start service ``name`` of ``dep`` again on its port, with the environment it had."""
    names = list(dep.topology.procs)
    ports = [int(dep.topology.launcher_endpoint.rsplit(":", 1)[1])] + [dep.topology.ports[n] for n in names]
    env = peer_env(names.index(name) + 1, ports, {**os.environ, **dep.env})
    dep.topology.procs[name] = start_node(name, env, dep.out / "logs")


def wait_ready(bus: Service, service: str, proc: subprocess.Popen, timeout_s: float) -> float | None:
    """Seconds until an instance of ``service`` with ``proc``'s pid says ready (None: not within the timeout)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if proc.poll() is not None:
            return None
        with contextlib.suppress(Exception):
            for reply in bus.session.get(keys.key("service.health", service=service, instance="*"), timeout=2.0):
                if reply.ok is None:
                    continue
                from shared import codec

                h = codec.decode(reply.ok.payload.to_bytes(), HealthStatus)
                if h.pid == proc.pid and h.state == "ready":
                    return time.monotonic() - t0
        time.sleep(0.5)
    return None


def run(out: Path, cfg: ChaosConfig, log=print) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    demo = DemoConfig.quick()
    scene, eps, ep, ig, goal_png = prepare(out, demo)
    start = (float(ep.start_position[0]), float(ep.start_position[1]), float(ep.start_yaw))
    result: dict = {"config": {k: str(v) if isinstance(v, Path) else v for k, v in cfg.__dict__.items()},
                    "kills": []}
    t_setup = time.monotonic()
    dep = Deployment(out, out / "scene", "chaos", start, sim_size=demo.sim_size, extra_env=demo.service_env())
    live = None
    try:
        dep.wait_ready()
        log(f"[chaos] services ready after {time.monotonic() - t_setup:.0f} s; exploring {cfg.explore_steps} steps")
        dep.explore(cfg.explore_steps)
        log(f"[chaos] explored after {time.monotonic() - t_setup:.0f} s; finalizing, lifting, training")
        info = dep.finalize_and_wait()
        ref = dep.localize(goal_png, robot_xyyaw=start)
        ref_target = np.asarray(ref["estimate"]["target_position"])
        counts = {k: info[k] for k in ("n_gaussians", "n_keyframes")}
        live = LiveMap(out, cfg.real, rate_hz=cfg.frame_rate_hz)
        result["setup_s"] = time.monotonic() - t_setup
        result["reference"] = {"target_position": ref_target.tolist(), **counts}
        log(f"[chaos] setup done in {result['setup_s']:.0f} s: map {counts}, reference target "
            f"{np.round(ref_target, 2).tolist()}")

        def goal_ok(body) -> str | None:
            d = float(np.linalg.norm(np.asarray(body["estimate"]["target_position"]) - ref_target))
            return None if d <= cfg.goal_tolerance_m else f"target {d:.2f} m from the reference"

        def info_ok(body) -> str | None:
            got = {k: body.get(k) for k in counts}
            return None if got == counts else f"map counts {got} != {counts}"

        def list_ok(body) -> str | None:
            ids = [m["map_id"] for m in body.get("maps", [])]
            return None if "chaos" in ids else f"map list {ids} lacks chaos"

        goals, reads = Tally(), Tally()
        stop = threading.Event()

        def goal_loop() -> None:
            while not stop.is_set():
                t = time.monotonic()
                request(goals, lambda: dep.http.post(
                    "/v1/maps/chaos/goals", files={"image": ("goal.png", goal_png, "image/png")},
                    data={"robot_x": str(start[0]), "robot_y": str(start[1]), "robot_yaw": str(start[2])},
                    timeout=150.0), goal_ok)
                stop.wait(max(0.0, cfg.goal_period_s - (time.monotonic() - t)))

        def read_loop() -> None:
            turn = 0
            while not stop.is_set():
                t = time.monotonic()
                if turn % 2 == 0:
                    request(reads, lambda: dep.http.get("/v1/maps/chaos", timeout=30.0), info_ok)
                else:
                    request(reads, lambda: dep.http.get("/v1/maps", timeout=30.0), list_ok)
                turn += 1
                stop.wait(max(0.0, cfg.read_period_s - (time.monotonic() - t)))

        def sample_loop() -> None:
            while not stop.is_set():
                live.sample()
                stop.wait(2.0)

        threads = [threading.Thread(target=f, daemon=True) for f in (goal_loop, read_loop, sample_loop)]
        for t in threads:
            t.start()
        t0 = time.monotonic()
        t_end = t0 + cfg.minutes * 60.0
        k = 0
        while time.monotonic() + 5.0 < t_end:
            stop.wait(min(cfg.kill_period_s, max(0.0, t_end - time.monotonic())))
            if time.monotonic() >= t_end:
                break
            name = ROTATION[k % len(ROTATION)]
            k += 1
            rec: dict = {"service": name, "at_s": round(time.monotonic() - t0, 1)}
            if name == "mapping-live":
                live.sample()
                rec["committed_before"] = _committed(live.committed())
                before = live.committed()
                proc = live.topology.procs["mapping"]
                proc.kill()
                proc.wait()
                live.restart()
                rec["recovery_s"] = wait_ready(live.bus, "mapping", live.topology.procs["mapping"],
                                               cfg.recovery_timeout_s)
                after = live.committed()
                rec["committed_after"] = _committed(after)
                if before is not None and after is not None:
                    rec["keyframes_lost"] = sorted(before[1] - after[1])
                    rec["version_went_back"] = after[0] < before[0]
            else:
                proc = dep.topology.procs[name]
                proc.kill()
                proc.wait()
                restart(dep, name)
                rec["recovery_s"] = wait_ready(dep.bus, name, dep.topology.procs[name], cfg.recovery_timeout_s)
            rs = "-" if rec["recovery_s"] is None else f"{rec['recovery_s']:.1f} s"
            log(f"[chaos] {rec['at_s']:6.1f} s  killed {name:13s} ready again after {rs}  goals {goals.counts}  "
                f"reads {reads.counts}")
            result["kills"].append(rec)
        stop.set()
        for t in threads:
            t.join(timeout=160)
        time.sleep(3.0)
        live.sample()
        h = live.sample("replay")
        final = live.committed()
        result["soak_s"] = time.monotonic() - t0
        result["goals"] = {"counts": goals.counts, "examples": goals.examples}
        result["reads"] = {"counts": reads.counts, "examples": reads.examples}
        result["frames"] = {"sent": (h.detail.get("sent") if h else None), **live.totals(),
                            "committed_at_end": _committed(final)}
        result["keyframes_lost"] = sum(len(r.get("keyframes_lost", [])) for r in result["kills"])
    finally:
        if live is not None:
            live.close()
        result["exit_codes"] = dep.close()
    (out / "chaos.json").write_text(json.dumps(result, indent=2, default=float))
    return result


def _committed(c: tuple[int, set[int]] | None) -> dict | None:
    return None if c is None else {"version": c[0], "keyframes": len(c[1])}


def print_summary(r: dict) -> None:
    print(f"chaos soak: {r.get('soak_s', 0) / 60:.1f} min after {r.get('setup_s', 0):.0f} s of setup, "
          f"{len(r['kills'])} kills (SIGKILL + restart)")
    for what in ("goals", "reads"):
        if what in r:
            c = r[what]["counts"]
            print(f"  {what:6s} correct {c['correct']:5d}  503+reason {c['503']:4d}  wrong {c['wrong']:3d}  "
                  f"refused (gateway down) {c['refused']:3d}  lost {c['lost']:3d}")
            for outcome, ex in r[what]["examples"].items():
                for e in ex:
                    print(f"      {outcome}: {e}")
    for rec in r["kills"]:
        extra = ""
        if rec["service"] == "mapping-live":
            extra = (f"  committed {rec.get('committed_before')} -> {rec.get('committed_after')}, "
                     f"keyframes lost {len(rec.get('keyframes_lost', []))}")
        rs = rec.get("recovery_s")
        print(f"  {rec['at_s']:7.1f} s  {rec['service']:13s} ready after {'-' if rs is None else f'{rs:.1f} s'}{extra}")
    if "frames" in r:
        print(f"  frames: {r['frames']}")
        print(f"  keyframes of committed versions lost: {r['keyframes_lost']}")
    print(f"  exit codes at the end: {r.get('exit_codes')}")


def main(args: argparse.Namespace) -> int:
    cfg = ChaosConfig(minutes=args.minutes, kill_period_s=args.kill_period, explore_steps=args.explore_steps,
                      real=args.real or REAL)
    r = run(args.out, cfg, log=lambda m: print(m, file=sys.stderr, flush=True))
    print_summary(r)
    return 0
