"""``gsm gateway bench``: goal requests against a ready map through the REST gateway, under load.

Every service runs as its own process on a loopback Zenoh mesh (:class:`services.eval.pipeline.Deployment`,
the same harness as ``gsm demo``), optionally with extra localization replicas beside it. The bench
prepares a small ready map itself (a generated home, explored by the simulated robot, built, lifted
and its scorer trained by the services) and caches a copy of it under ``--work`` (taken while the
services run), keyed by the home's settings, so a rerun starts the services on that copy and skips
straight to the load. Goal images are the real goal images of the simulator's
Instance ImageNav episodes of that home (512x512 PNG, each with its own HFOV and the episode's start
as the robot pose), sent round-robin as ``POST /v1/maps/{map_id}/goals``.

For every concurrency level (1, 4, 16 clients by default) each client sends ``--requests-per-client``
requests back to back; the level reports p50/p95/max latency (client side, HTTP included), throughput
(answered requests per second of the level's wall time), errors by HTTP status and code, and the peak
RSS of every process (psutil, children included) during the level. Cold requests (the first per goal
image, which build the per-map caches of each replica) are sent before the levels and reported apart.

Printed, never asserted; ``--json`` writes everything.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

MAP_ID = "bench"


# ------------------------------------------------------------------------------------------ the home
@dataclass(frozen=True)
class HomeSpec:
    """The small home the bench (and the end-to-end test) maps: ``gsm demo --quick``'s home (seed, rooms,
    area, camera), with its own budgets pinned here rather than read from ``DemoConfig.quick()`` -- the
    cached map (keyed by these fields) and the load numbers of docs/benchmarks.md stay comparable when the demo's
    budgets change (they did: 30 s training and sparser keyframes there since)."""

    seed: int = 7
    rooms: int = 2
    area_m2: float = 32.0
    explore_steps: int = 300
    sim_size: tuple[int, int] = (160, 120)
    train_budget_s: float = 40.0
    goals: int = 6
    train_steps: int | None = None  # a step count instead of the time budget (with machine_independent)
    machine_independent: bool = False  # budgets as counts only: the same map and scorer on any machine

    def key(self) -> str:
        d = asdict(self)
        d = {k: v for k, v in d.items() if k not in ("train_steps", "machine_independent") or v}  # old keys hold
        blob = json.dumps(d, sort_keys=True).encode()
        return hashlib.sha1(blob).hexdigest()[:10]

    def env(self) -> dict[str, str]:
        from services.eval.pipeline import service_env

        if self.machine_independent:
            # the step count is the budget; the time budget stays only as a guard against a hang
            return service_env(max(self.train_budget_s, 1800.0), train_steps=self.train_steps,
                               machine_independent=True)
        return service_env(self.train_budget_s, train_steps=self.train_steps)


@dataclass
class GoalImage:
    """One episode's goal image with what a client knows (robot start, HFOV, category) and the truth."""

    episode_id: str
    category: str | None
    png: bytes
    hfov_deg: float
    start_xyyaw: tuple[float, float, float]
    camera_position: list[float]  # ground truth: the goal camera's position (world)
    target_position: list[float]  # ground truth: the goal object's position (world)

    def form(self, with_category: bool) -> dict[str, str]:
        d = {"robot_x": str(self.start_xyyaw[0]), "robot_y": str(self.start_xyyaw[1]),
             "robot_yaw": str(self.start_xyyaw[2]), "hfov_deg": str(self.hfov_deg)}
        if with_category and self.category:
            d["category"] = self.category
        return d


def prepare_home(out: Path, spec: HomeSpec) -> tuple[Any, Any, list[GoalImage]]:
    """Generate the home (``out/scene``), sample its episodes (``out/episodes.json``) and render their
    goal images (``out/goals/<episode>.png``). Deterministic in ``spec``."""
    import cv2

    from services.sim import HomeConfig, generate_home, sample_episodes

    out.mkdir(parents=True, exist_ok=True)
    scene = generate_home(spec.seed, HomeConfig(rooms=spec.rooms, area_m2=spec.area_m2))
    scene.save(out / "scene")
    eps = sample_episodes(scene, count=spec.goals, seed=spec.seed)
    eps.save(out / "episodes.json")
    (out / "goals").mkdir(exist_ok=True)
    goals = []
    for ep in eps.episodes:
        ig = eps.image_goal_of(ep)
        ok, png = cv2.imencode(".png", ig.render(scene).rgb[:, :, ::-1])
        if not ok:
            raise RuntimeError(f"could not encode the goal image of episode {ep.episode_id}")
        (out / "goals" / f"{ep.episode_id}.png").write_bytes(png.tobytes())
        goals.append(GoalImage(
            episode_id=str(ep.episode_id), category=ep.object_category, png=png.tobytes(), hfov_deg=float(ig.hfov),
            start_xyyaw=(float(ep.start_position[0]), float(ep.start_position[1]), float(ep.start_yaw)),
            camera_position=[float(v) for v in ig.world_from_camera()[:3, 3]],
            target_position=[float(v) for v in eps.goal_of(ep).position]))
    return scene, eps, goals


def wait_map_ready(dep, timeout_s: float = 300.0) -> dict:
    """Map info once mapping, lifting and training all say ready (a cached map, restored by the services)."""
    from services.eval.pipeline import PipelineError

    end = time.monotonic() + timeout_s
    info: dict = {}
    while time.monotonic() < end:
        r = dep.http.get(f"/v1/maps/{dep.map_id}")
        if r.status_code == 200:
            info = r.json()
            st = info["status"]
            if any(st[k] == "failed" for k in ("mapping", "lifting", "training")):
                raise PipelineError(f"cached map {dep.map_id} failed: {st}")
            if all(st[k] == "ready" for k in ("mapping", "lifting", "training")):
                return info
        time.sleep(1.0)
    raise PipelineError(f"cached map {dep.map_id} not ready within {timeout_s:.0f} s: {info.get('status')}")


# -------------------------------------------------------------------------------------- replicas
class Replicas:
    """Extra localization processes joined to a Deployment's loopback mesh (the adapter the harness
    lacks: ``Deployment`` starts one process per service)."""

    def __init__(self, dep, n: int, env: dict[str, str], log_dir: Path):
        from services.eval.pipeline import free_ports
        from services.up import peer_env

        self.procs: list[subprocess.Popen] = []
        mesh = [int(dep.topology.launcher_endpoint.rsplit(":", 1)[1]), *dep.topology.ports.values()]
        own = free_ports(n)
        log_dir.mkdir(parents=True, exist_ok=True)
        for i, port in enumerate(own):
            ports = [*mesh, port]
            penv = peer_env(len(ports) - 1, ports, {**os.environ, **env})
            out = open(log_dir / f"localization-replica{i + 1}.log", "ab")
            self.procs.append(subprocess.Popen([sys.executable, "-m", "services.cli", "node", "localization"],
                                               env=penv, stdout=out, stderr=out, start_new_session=True))
            out.close()

    def stop(self, grace_s: float = 20.0) -> list[int]:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        codes = []
        deadline = time.monotonic() + grace_s
        for p in self.procs:
            try:
                codes.append(p.wait(timeout=max(0.1, deadline - time.monotonic())))
            except subprocess.TimeoutExpired:
                p.kill()
                codes.append(p.wait())
        return codes


# --------------------------------------------------------------------------------------- memory
class MemorySampler:
    """Peak RSS (bytes, children included) and CPU seconds of named processes, sampled on a thread."""

    def __init__(self, pids: dict[str, int], period_s: float = 0.25):
        import psutil

        self.procs = {name: psutil.Process(pid) for name, pid in pids.items()}
        self.period_s = period_s
        self.peak: dict[str, int] = {n: 0 for n in self.procs}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rss-sampler", daemon=True)

    def _sample(self) -> None:
        import psutil

        named = {p.pid for p in self.procs.values()}
        for name, p in self.procs.items():
            try:
                rss = p.memory_info().rss
                # children count with their parent, unless they are named themselves (the services are
                # children of the bench client), and then their own children are theirs too
                skip: set[int] = set()
                for c in p.children(recursive=True):
                    with contextlib.suppress(psutil.Error):
                        if c.pid in named or c.ppid() in skip:
                            skip.add(c.pid)
                            continue
                        rss += c.memory_info().rss
            except psutil.Error:
                continue
            with self._lock:
                self.peak[name] = max(self.peak[name], rss)

    def cpu_seconds(self) -> dict[str, float]:
        import psutil

        out = {}
        for name, p in self.procs.items():
            try:
                t = p.cpu_times()
                out[name] = t.user + t.system
            except psutil.Error:
                out[name] = float("nan")
        return out

    def reset_peaks(self) -> dict[str, int]:
        with self._lock:
            old, self.peak = self.peak, {n: 0 for n in self.procs}
        return old

    def _run(self) -> None:
        while not self._stop.is_set():
            self._sample()
            self._stop.wait(self.period_s)

    def __enter__(self) -> "MemorySampler":
        self._sample()
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


# ------------------------------------------------------------------------------------------ load
@dataclass
class Sample:
    client: int
    goal: str
    status: int
    code: str | None
    latency_s: float
    server_ms: dict[str, float] = field(default_factory=dict)  # the gateway's timings
    localizer_ms: dict[str, float] = field(default_factory=dict)  # the localizer's own stages
    reason: str | None = None


def post_goal(http, map_id: str, goal: GoalImage, with_category: bool, method: str) -> tuple[int, str | None, dict]:
    """One goal request: (HTTP status, error code or None, JSON body)."""
    r = http.post(f"/v1/maps/{map_id}/goals", files={"image": (f"{goal.episode_id}.png", goal.png, "image/png")},
                  data={**goal.form(with_category), "method": method})
    try:
        body = r.json()
    except ValueError:
        body = {}
    if r.status_code == 200:
        return 200, None, body
    return r.status_code, (body.get("error") or {}).get("code", "no_json_body"), body


def run_level(base_url: str, api_key: str, map_id: str, goals: list[GoalImage], clients: int, per_client: int,
              with_category: bool, method: str, timeout_s: float) -> tuple[list[Sample], float]:
    """``clients`` threads, one HTTP connection each, ``per_client`` requests each, started together."""
    import httpx

    samples: list[Sample] = []
    lock = threading.Lock()
    started: list[float] = []
    # the clock starts in the barrier's action, before any thread is released: a main thread that read
    # it after the wait could be scheduled after the first requests had already started
    barrier = threading.Barrier(clients + 1, action=lambda: started.append(time.perf_counter()))

    def client(cid: int) -> None:
        with httpx.Client(base_url=base_url, timeout=timeout_s, headers={"X-API-Key": api_key}) as http:
            barrier.wait()
            for i in range(per_client):
                g = goals[(cid * per_client + i) % len(goals)]
                t = time.perf_counter()
                try:
                    status, code, body = post_goal(http, map_id, g, with_category, method)
                except httpx.HTTPError as exc:
                    status, code, body = 0, f"client_{type(exc).__name__}", {"error": {"reason": str(exc)}}
                s = Sample(cid, g.episode_id, status, code, time.perf_counter() - t,
                           dict(body.get("timings_ms") or {}) if status == 200 else {},
                           dict((body.get("estimate") or {}).get("timings_ms") or {}) if status == 200 else {},
                           None if status == 200 else str((body.get("error") or {}).get("reason", ""))[:300])
                with lock:
                    samples.append(s)

    threads = [threading.Thread(target=client, args=(c,), daemon=True) for c in range(clients)]
    for t in threads:
        t.start()
    barrier.wait()
    for t in threads:
        t.join()
    return samples, time.perf_counter() - started[0]


def summarize(samples: list[Sample], wall_s: float) -> dict:
    lat = np.asarray([s.latency_s for s in samples if s.status == 200], np.float64)
    errors: dict[str, int] = {}
    reasons: dict[str, str] = {}
    for s in samples:
        if s.status != 200:
            k = f"{s.status} {s.code}"
            errors[k] = errors.get(k, 0) + 1
            reasons.setdefault(k, s.reason or "")
    loc = [s.server_ms.get("localize_ms") for s in samples if s.server_ms.get("localize_ms") is not None]
    comp = [s.localizer_ms["total"] for s in samples if "total" in s.localizer_ms]
    return {
        "requests": len(samples), "ok": int(len(lat)), "errors": int(len(samples) - len(lat)), "error_kinds": errors,
        "error_reasons": reasons,
        "p50_s": float(np.percentile(lat, 50)) if len(lat) else None,
        "p95_s": float(np.percentile(lat, 95)) if len(lat) else None,
        "max_s": float(lat.max()) if len(lat) else None,
        "mean_s": float(lat.mean()) if len(lat) else None,
        "server_localize_p50_ms": float(np.median(loc)) if loc else None,
        "localizer_compute_p50_ms": float(np.median(comp)) if comp else None,
        "wall_s": float(wall_s), "throughput_rps": float(len(lat) / wall_s) if wall_s > 0 else None,
    }


def machine() -> dict:
    return {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "processor": platform.processor() or platform.machine()}


def _fmt(v: float | None, unit: str = "s", digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f} {unit}".strip()


def print_table(result: dict) -> None:
    names = list(result["processes"])
    print(f"Load: POST /v1/maps/{{id}}/goals, {result['replicas']} localization replica(s), method "
          f"{result['method']}, category {'given' if result['with_category'] else 'not given'}, "
          f"{result['goal_images']} goal images (512x512 PNG) round-robin")
    print(f"machine: {result['machine']['cpus']} CPUs, {result['machine']['platform']}")
    cold = result["cold"]
    print(f"cold (first request per goal image): {cold['requests']} requests, p50 {_fmt(cold['p50_s'])}, "
          f"max {_fmt(cold['max_s'])}, errors {cold['errors']} {cold['error_kinds'] or ''}".rstrip())
    print()
    print("| clients | requests | p50 | p95 | max | throughput | errors | localizer compute p50 | load avg (1 min) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for lv in result["levels"]:
        s = lv["summary"]
        err = str(s["errors"]) + (f" ({', '.join(f'{k}: {v}' for k, v in s['error_kinds'].items())})"
                                  if s["error_kinds"] else "")
        print(f"| {lv['clients']} | {s['requests']} | {_fmt(s['p50_s'])} | {_fmt(s['p95_s'])} | {_fmt(s['max_s'])} | "
              f"{_fmt(s['throughput_rps'], 'req/s')} | {err} | {_fmt(s['localizer_compute_p50_ms'], 'ms', 0)} | "
              f"{lv['loadavg_before'][0]:.2f} -> "
              f"{lv['loadavg_after'][0]:.2f} |")
    print()
    print("| process | " + " | ".join(f"peak RSS @ {lv['clients']} clients" for lv in result["levels"])
          + " | CPU s (all levels) |")
    print("| --- | " + " | ".join("---" for _ in result["levels"]) + " | --- |")
    for n in names:
        cells = [f"{lv['peak_rss_mb'].get(n, 0):.0f} MB" for lv in result["levels"]]
        print(f"| {n} | " + " | ".join(cells) + f" | {result['cpu_s'].get(n, float('nan')):.1f} |")
    print()
    t = next((lv for lv in result["levels"] if lv["clients"] == 4), None)
    if t is not None:
        s = t["summary"]
        ok = s["p95_s"] is not None and s["p95_s"] <= 2.0 and s["errors"] == 0
        print(f"target p95 <= 2 s at 4 clients with zero errors: {'met' if ok else 'MISSED'} "
              f"(p95 {_fmt(s['p95_s'])}, {s['errors']} errors)")


def run(args: argparse.Namespace) -> dict:
    from services.eval.pipeline import Deployment

    spec = HomeSpec(seed=args.seed, rooms=args.rooms, area_m2=args.area, explore_steps=args.explore_steps,
                    sim_size=tuple(args.sim_size), train_budget_s=args.train_budget, goals=args.goals)
    home = Path(args.work) / f"home-{spec.key()}"
    marker = home / "ready.json"
    cache = home / "cache" / MAP_ID
    cached = (marker.is_file() and (cache / "meta.json").is_file()
              and json.loads(marker.read_text()).get("spec") == json.loads(json.dumps(asdict(spec))))
    # Every run starts from a copy of the ready map taken while the services ran: a service that writes
    # the map again when it stops (a new map version) must not make the cached lifting/training stale.
    live = home / "data" / "maps" / MAP_ID
    if live.exists():
        shutil.rmtree(live)
    if cached:
        shutil.copytree(cache, live)
    log = lambda m: print(f"[bench] {m}", file=sys.stderr, flush=True)  # noqa: E731
    t0 = time.perf_counter()
    _, _, goals = prepare_home(home, spec)
    start = goals[0].start_xyyaw
    log(f"home {home} ({'cached map' if cached else 'building the map'}); goals: "
        f"{', '.join(f'{g.episode_id}:{g.category}' for g in goals)}")
    dep = Deployment(home, home / "scene", MAP_ID, start, sim_size=spec.sim_size, extra_env=spec.env())
    reps = None
    result: dict = {"spec": asdict(spec), "cached_map": cached, "replicas": args.replicas, "method": args.method,
                    "with_category": args.with_category, "goal_images": len(goals), "machine": machine(),
                    "requests_per_client": args.requests_per_client}
    try:
        dep.wait_ready()
        if cached:
            info = wait_map_ready(dep)
        else:
            t = time.perf_counter()
            dep.explore(spec.explore_steps)
            info = dep.finalize_and_wait()
            result["build_s"] = time.perf_counter() - t
            tmp = cache.with_name(cache.name + ".tmp")
            if tmp.exists():
                shutil.rmtree(tmp)
            shutil.copytree(live, tmp)
            if cache.exists():
                shutil.rmtree(cache)
            tmp.rename(cache)
            marker.write_text(json.dumps({"spec": asdict(spec), "map": {k: info[k] for k in ("n_gaussians",
                                                                                            "n_keyframes")}}))
        result["map"] = {k: info[k] for k in ("n_gaussians", "n_keyframes")}
        result["prepare_s"] = time.perf_counter() - t0
        log(f"map ready: {info['n_gaussians']} Gaussians, {info['n_keyframes']} keyframes "
            f"({result['prepare_s']:.0f} s)")
        pids = {name: p.pid for name, p in dep.topology.procs.items()}
        if args.replicas > 1:
            from services.configuration import settings_env
            from shared.settings import CommonSettings

            env = {**settings_env(CommonSettings, {"data_dir": home / "data", "map_id": MAP_ID, "robot_id": "robot0",
                                                   "log_format": "json", "evaluation": True}),
                   "OMP_WAIT_POLICY": "PASSIVE", **spec.env()}
            reps = Replicas(dep, args.replicas - 1, env, home / "logs")
            for i, p in enumerate(reps.procs):
                pids[f"localization replica {i + 2}"] = p.pid
            end = time.monotonic() + 180
            while time.monotonic() < end:
                alive = dep.http.get("/readyz").json().get("alive", {}).get("localization", [])
                if len(alive) >= args.replicas:
                    break
                time.sleep(0.5)
            else:
                raise RuntimeError(f"only {len(alive)} of {args.replicas} localization replicas came up")
            pids = {("localization replica 1" if k == "localization" else k): v for k, v in pids.items()}
        pids["bench client"] = os.getpid()
        base_url = str(dep.http.base_url).rstrip("/")
        timeout = 300.0
        with MemorySampler(pids) as mem:
            cpu0 = mem.cpu_seconds()
            # Cold: every goal image once, as many at a time as there are replicas (caches warm up).
            log("cold requests (every goal image once)")
            cold, wall = run_level(base_url, dep.api_key, MAP_ID, goals, max(1, args.replicas),
                                   -(-len(goals) // max(1, args.replicas)), args.with_category, args.method, timeout)
            result["cold"] = summarize(cold, wall)
            result["cold"]["peak_rss_mb"] = {k: v / 2**20 for k, v in mem.reset_peaks().items()}
            result["levels"] = []
            for c in args.clients:
                la0 = os.getloadavg()
                log(f"{c} client(s) x {args.requests_per_client} requests (load average {la0[0]:.2f})")
                samples, wall = run_level(base_url, dep.api_key, MAP_ID, goals, c, args.requests_per_client,
                                          args.with_category, args.method, timeout)
                s = summarize(samples, wall)
                result["levels"].append({
                    "clients": c, "summary": s, "loadavg_before": list(la0), "loadavg_after": list(os.getloadavg()),
                    "peak_rss_mb": {k: v / 2**20 for k, v in mem.reset_peaks().items()},
                    "samples": [asdict(x) for x in samples]})
                log(f"  p50 {_fmt(s['p50_s'])}, p95 {_fmt(s['p95_s'])}, {_fmt(s['throughput_rps'], 'req/s')}, "
                    f"{s['errors']} errors {s['error_reasons'] or ''}")
            cpu1 = mem.cpu_seconds()
        result["processes"] = list(pids)
        result["cpu_s"] = {k: cpu1[k] - cpu0[k] for k in pids}
    finally:
        if reps is not None:
            result["replica_exit_codes"] = reps.stop()
        result["service_exit_codes"] = dep.close()
    return result


def main(args: argparse.Namespace) -> int:
    from services.eval.pipeline import PipelineError

    bad = [f"{n} must be >= 1" for n, v in (("--replicas", args.replicas), ("--requests-per-client",
                                             args.requests_per_client), ("--goals", args.goals)) if v < 1]
    if not args.clients or min(args.clients) < 1:
        bad.append("--clients must be positive integers")
    if bad:
        print(f"gateway bench: {'; '.join(bad)}", file=sys.stderr)
        return 2
    try:
        result = run(args)
    except (PipelineError, RuntimeError) as exc:
        print(f"gateway bench failed: {exc}", file=sys.stderr)
        return 1
    print_table(result)
    path = Path(args.json) if args.json else Path(args.work) / "bench_load.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2, default=float))
    print(f"saved: {path}")
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = HomeSpec()
    p.add_argument("--work", type=Path, default=Path("out/bench-load"),
                   help="home, map (cached: reruns skip the build) and logs go here")
    p.add_argument("--json", type=Path, default=None, help="results (default WORK/bench_load.json)")
    p.add_argument("--clients", type=lambda s: [int(v) for v in s.split(",")], default=[1, 4, 16],
                   help="comma-separated concurrency levels")
    p.add_argument("--requests-per-client", type=int, default=3)
    p.add_argument("--replicas", type=int, default=1, help="localization processes serving the map")
    p.add_argument("--method", default="gauscoremap")
    p.add_argument("--with-category", action="store_true", help="send each goal's category with the image")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--rooms", type=int, default=d.rooms)
    p.add_argument("--area", type=float, default=d.area_m2)
    p.add_argument("--explore-steps", type=int, default=d.explore_steps)
    p.add_argument("--sim-size", type=lambda s: [int(v) for v in s.lower().split("x")], default=list(d.sim_size),
                   help="WxH of the robot camera")
    p.add_argument("--train-budget", type=float, default=d.train_budget_s, help="scorer fine-tuning budget (s)")
    p.add_argument("--goals", type=int, default=d.goals, help="episodes (goal images) of the home")
