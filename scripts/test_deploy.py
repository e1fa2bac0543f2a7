"""``make test-deploy``: the image and ``compose.yaml`` built and run end to end, on this host's docker.

Steps (each timed and printed): docker itself (installed and started when missing, with host networking
only: ``dockerd --bridge=none``), the air-gapped inputs (``scripts/docker_offline.sh``: a Debian base and
a wheelhouse, cached under ``.cache/docker``), the image, a generated home and goal image (the quick
demo's), the secured bus's credentials (``gsm security init``), the stack of ``compose.yaml`` + ``docker/compose.host.yaml`` (every service on the host's network,
loopback ports) + ``docker/compose.gsm-router.yaml`` (no registry here for ``eclipse/zenoh``) with the
``sim`` profile; then: ready and healthy, secured (the router refuses a plain client, one without a
certificate and a wrong password; the gateway a request without an API key), explore, finalize (build,
lift, train), goal images through the gateway (each pose within 1 m, a path; latency p50/p95), one
localization replica killed (goals still answered), the whole stack
restarted (the map persisted in the volume answers again), and everything torn down (no container,
network or volume of the project left). Writes ``result.json`` and the services' logs under ``--work``.

    python scripts/test_deploy.py [--work .cache/deploy-e2e] [--online] [--goals 6]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import secrets
import shutil
import socket
import subprocess
import sys
import time
import traceback
from datetime import datetime
from pathlib import Path

import httpx
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.eval.demo import DemoConfig, localization_errors, prepare  # noqa: E402
from services.eval.pipeline import Deployment, PipelineError, service_env  # noqa: E402

IMAGE = "gauscoremap:cpu"
COMPOSE_FILES = ["compose.yaml", "docker/compose.host.yaml", "docker/compose.gsm-router.yaml"]
SERVICES = ["router", "mapping", "lifting", "localization", "planning", "gateway", "sim"]
MAP_ID = "default"
TRAIN_STEPS = 350  # the scorer's fine-tuning, as the end-to-end test of the services (tests/services/test_e2e.py)


class DeployError(RuntimeError):
    """A step of the deployment test failed (the message says which and why)."""


class Steps:
    """Times every step and prints it as it happens."""

    def __init__(self) -> None:
        self.times: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, name: str):
        print(f"[deploy] {name} ...", flush=True)
        t = time.perf_counter()
        yield
        self.times[name] = time.perf_counter() - t
        print(f"[deploy] {name}: {self.times[name]:.1f} s", flush=True)


def run(cmd: list[str], *, env: dict[str, str] | None = None, capture: bool = False, check: bool = True,
        timeout: float | None = None) -> subprocess.CompletedProcess:
    p = subprocess.run(cmd, cwd=REPO, env=env, text=True, timeout=timeout,
                       stdout=subprocess.PIPE if capture else None, stderr=subprocess.PIPE if capture else None)
    if check and p.returncode != 0:
        raise DeployError(f"{' '.join(cmd[:4])} ... exited {p.returncode}: {(p.stderr or '')[-2000:]}")
    return p


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------------------------------ docker
def ensure_docker(work: Path) -> subprocess.Popen | None:
    """docker and compose installed (Debian's packages) and a daemon answering; returns the daemon
    started here (stopped at the end), or None when one was running already."""
    if shutil.which("dockerd") is None or compose_cmd() is None:
        run(["apt-get", "update", "-qq"])
        run(["apt-get", "install", "-y", "-qq", "docker.io", "docker-compose"],
            env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"})
    if run(["docker", "info"], capture=True, check=False).returncode == 0:
        return None
    # No bridge, no iptables: containers get host networking only (all traffic on loopback).
    log = open(work / "dockerd.log", "ab")
    proc = subprocess.Popen(["dockerd", "--bridge=none", "--iptables=false", "--ip-masq=false"],
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    end = time.monotonic() + 60
    while time.monotonic() < end:
        if run(["docker", "info"], capture=True, check=False).returncode == 0:
            return proc
        if proc.poll() is not None:
            raise DeployError(f"dockerd exited {proc.returncode}; see {work / 'dockerd.log'}")
        time.sleep(0.5)
    raise DeployError("dockerd did not answer within 60 s")


def compose_cmd() -> list[str] | None:
    if shutil.which("docker") and subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"]
    return ["docker-compose"] if shutil.which("docker-compose") else None


def volumes() -> list[str]:
    return run(["docker", "volume", "ls", "-q"], capture=True).stdout.split()


def image_size_bytes(image: str) -> int:
    return int(run(["docker", "image", "inspect", "-f", "{{.Size}}", image], capture=True).stdout.strip())


def build_image(online: bool) -> dict:
    """The image of docker/Dockerfile: from the local base and wheelhouse, or (``online``) as users build it."""
    cmd = ["docker", "build", "--network", "host", "-f", "docker/Dockerfile", "-t", IMAGE]
    times = {}
    if not online:
        t = time.perf_counter()
        wheelhouse = os.environ.get("GSM_WHEELHOUSE", ".cache/docker/wheelhouse")
        base = run(["bash", "scripts/docker_offline.sh"], env={"PYTHON": sys.executable, **os.environ},
                   capture=True).stdout.strip().splitlines()[-1]
        times["offline_inputs_s"] = time.perf_counter() - t
        cmd += ["--build-arg", f"BASE_IMAGE={base}", "--build-arg", f"WHEELHOUSE={wheelhouse}"]
    t = time.perf_counter()
    run(cmd + ["."], env={**os.environ, "DOCKER_BUILDKIT": os.environ.get("DOCKER_BUILDKIT", "0")})
    return {**times, "build_s": time.perf_counter() - t}


# ----------------------------------------------------------------------------------------- compose
class Stack:
    """One compose project on the host network: render, up, down, its containers."""

    def __init__(self, work: Path, project: str, env: dict[str, str], overrides: dict) -> None:
        self.work, self.project, self.env = work, project, env
        self.compose = compose_cmd()
        (work / "compose.test.yaml").write_text(yaml.safe_dump(overrides, sort_keys=False))
        files = [str(REPO / f) for f in COMPOSE_FILES] + [str(work / "compose.test.yaml")]
        out = run([*self.compose, *sum((["-f", f] for f in files), []), "--profile", "sim", "config"],
                  env=env, capture=True).stdout
        cfg = yaml.safe_load(out)
        for name, svc in cfg["services"].items():
            if svc.get("network_mode") != "host":
                raise DeployError(f"service {name} is not on the host network: refusing to start it here")
            # published ports mean nothing on the host network (compose 1.29 rejects them there)
            svc.pop("ports", None)
        self.file = work / "compose.rendered.yaml"
        self.file.write_text(yaml.safe_dump(cfg, sort_keys=False))

    def __call__(self, *args: str, capture: bool = False, check: bool = True, timeout: float | None = 600):
        return run([*self.compose, "-p", self.project, "-f", str(self.file), "--profile", "sim", *args],
                   env=self.env, capture=capture, check=check, timeout=timeout)

    def containers(self, service: str | None = None, all_states: bool = False) -> list[str]:
        flt = ["--filter", f"label=com.docker.compose.project={self.project}"]
        if service:
            flt += ["--filter", f"label=com.docker.compose.service={service}"]
        out = run(["docker", "ps", "-q", *(["-a"] if all_states else []), *flt], capture=True).stdout
        return out.split()

    def inspect(self, ids: list[str]) -> list[dict]:
        return json.loads(run(["docker", "inspect", *ids], capture=True).stdout) if ids else []

    def dead(self) -> list[str]:
        """Containers of the project that exited (a crash during a step)."""
        return [c["Name"].lstrip("/") for c in self.inspect(self.containers(all_states=True))
                if c["State"]["Status"] in ("exited", "dead")]

    def leftovers(self, volumes_before: set[str]) -> dict[str, list[str]]:
        """Containers, networks and volumes of the project that still exist; volumes also without the
        project's label (anonymous ones of an image's VOLUME) made since ``volumes_before``."""
        flt = ["--filter", f"label=com.docker.compose.project={self.project}"]
        return {"containers": run(["docker", "ps", "-aq", *flt], capture=True).stdout.split(),
                "networks": run(["docker", "network", "ls", "-q", *flt], capture=True).stdout.split(),
                "volumes": sorted(set(volumes()) - volumes_before)}


class Client:
    """The gateway of the containers, driven by the demo's own stages (services.eval.pipeline)."""

    check = Deployment.check
    explore = Deployment.explore
    finalize_and_wait = Deployment.finalize_and_wait
    localize = Deployment.localize

    def __init__(self, port: int, api_key: str, stack: Stack) -> None:
        self.map_id, self.stack = MAP_ID, stack
        self.http = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=180.0, headers={"X-API-Key": api_key})

    def dead(self) -> list[str]:
        return self.stack.dead()

    def wait_ready(self, need: dict[str, int], timeout_s: float = 600.0) -> dict:
        """/readyz says ready with at least ``need[service]`` live instances of each, and the robot's
        state is on the bus (exploration starts from it)."""
        end, body = time.monotonic() + timeout_s, {}
        while time.monotonic() < end:
            with contextlib.suppress(httpx.HTTPError, ValueError):
                r = self.http.get("/readyz", timeout=5)
                body = r.json()
                if (r.status_code == 200 and all(len(body["alive"].get(s, [])) >= n for s, n in need.items())
                        and self.http.get("/v1/robots/robot0/state", timeout=5).status_code == 200):
                    return body
            if self.dead():
                raise DeployError(f"containers exited before ready: {', '.join(self.dead())}")
            time.sleep(1.0)
        raise DeployError(f"not ready within {timeout_s:.0f} s: {body}")


def wait_healthy(stack: Stack, timeout_s: float = 300.0) -> dict[str, float]:
    """Every container's health check passes; returns, per container, the seconds from its start to
    its first passing check (the checks run every 15 s: an upper bound of its cold start)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        info = stack.inspect(stack.containers())
        states = {c["Name"].lstrip("/"): c["State"].get("Health", {}).get("Status") for c in info}
        if states and all(s == "healthy" for s in states.values()):
            out = {}
            for c in info:
                started = _ts(c["State"]["StartedAt"])
                ok = [_ts(h["End"]) for h in c["State"]["Health"]["Log"] if h["ExitCode"] == 0]
                out[c["Name"].lstrip("/")] = min(ok) - started
            return out
        if stack.dead():
            raise DeployError(f"containers exited: {stack.dead()}")
        time.sleep(2.0)
    raise DeployError(f"not every container healthy within {timeout_s:.0f} s: {states}")


def _ts(s: str) -> float:
    """Seconds since the epoch of docker's RFC 3339 time (nanoseconds, a zone)."""
    m = re.fullmatch(r"(\S{19})(\.\d+)?(Z|[+-]\d\d:\d\d)", s.strip())
    if m is None:
        raise DeployError(f"unexpected time from docker: {s!r}")
    frac = (m.group(2) or ".0")[:7]
    return datetime.fromisoformat(m.group(1) + frac + ("+00:00" if m.group(3) == "Z" else m.group(3))).timestamp()


def cold_starts(stack: Stack, router_port: int, creds: Path, timeout_s: float = 600.0) -> dict[str, float]:
    """Seconds from each container's start to its service answering health ``ready`` on the bus
    (polled every 0.5 s from the host, with the gateway's credentials: it may ask anyone's health).
    Instances are ``<hostname>-<pid>`` with the host's PIDs."""
    import zenoh

    from shared import keys, runtime
    from shared.messages import Empty, HealthStatus
    from shared.settings import CommonSettings, zenoh_config

    info = {c["State"]["Pid"]: c for c in stack.inspect(stack.containers())}
    out: dict[str, float] = {}
    conf = zenoh_config(CommonSettings(zenoh_mode="client", zenoh_connect=[f"tls/127.0.0.1:{router_port}"],
                                       zenoh_config_file=creds / "gateway" / "bus.json5"))
    end = time.monotonic() + timeout_s
    while True:  # the router container may not listen yet
        try:
            session = zenoh.open(conf)
            break
        except zenoh.ZError:
            if time.monotonic() > end or stack.dead():
                raise DeployError(f"the router on port {router_port} did not answer; dead: {stack.dead()}") from None
            time.sleep(0.5)
    with session:
        while len(out) < len(info) and time.monotonic() < end:
            for svc, inst in runtime.alive(session):
                with contextlib.suppress(runtime.ServiceTimeout, runtime.RemoteError):
                    h = runtime.query(session, keys.key("service.health", service=svc, instance=inst), Empty(),
                                      HealthStatus, timeout=2.0)
                    c = info.get(h.pid)
                    if h.state == "ready" and c is not None and c["Name"] not in out:
                        out[c["Name"]] = time.time() - _ts(c["State"]["StartedAt"])
            time.sleep(0.5)
    return {k.lstrip("/"): v for k, v in sorted(out.items())}


def secured(stack: Stack, router_port: int, gateway_port: int, creds: Path) -> dict:
    """The stack is the secured one: every node reaches the router over TLS with its own credentials
    only, the router listens on TLS alone and refuses a plain client, a TLS client without a
    certificate, and a wrong password; the gateway refuses a request without an API key."""
    import zenoh

    from shared.settings import CommonSettings, zenoh_config

    cfg = yaml.safe_load(stack.file.read_text())["services"]
    for name, svc in cfg.items():
        mounts = [v if isinstance(v, str) else f"{v['source']}:{v['target']}{':ro' if v.get('read_only') else ''}"
                  for v in svc.get("volumes", [])]
        own = [m for m in mounts if m.startswith(str(creds))]
        want = creds / ("router" if name == "router" else name)
        if len(own) != 1 or not own[0].startswith(f"{want}:") or not own[0].endswith(":ro"):
            raise DeployError(f"{name} does not mount exactly its own credentials read-only: {own}")
        if name != "router" and not svc["environment"]["GSM_ZENOH_CONNECT"].startswith("tls/"):
            raise DeployError(f"{name} connects without TLS: {svc['environment']['GSM_ZENOH_CONNECT']}")
    refused = {}
    plain = CommonSettings(zenoh_mode="client", zenoh_connect=[f"tcp/127.0.0.1:{router_port}"])
    no_cert = zenoh_config(CommonSettings(zenoh_mode="client", zenoh_connect=[f"tls/127.0.0.1:{router_port}"]))
    no_cert.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(creds / "ca" / "ca.pem")))
    bad = json.loads((creds / "gateway" / "bus.json5").read_text())
    bad["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"
    wrong = creds / "gateway" / "wrong-password.json5"
    wrong.write_text(json.dumps(bad))
    try:
        for what, conf in (("plain tcp", zenoh_config(plain)), ("tls without a certificate", no_cert),
                           ("a wrong password", zenoh_config(CommonSettings(zenoh_config_file=wrong)))):
            try:
                zenoh.open(conf).close()
            except zenoh.ZError as exc:
                refused[what] = str(exc).split("!", 1)[0][:120]  # zenoh's reason, without its source location
                continue
            raise DeployError(f"the router accepted a client with {what}")
    finally:
        wrong.unlink()
    r = httpx.get(f"http://127.0.0.1:{gateway_port}/v1/maps/{MAP_ID}", timeout=10)
    if r.status_code != 401:
        raise DeployError(f"the gateway answered {r.status_code} to a request without an API key")
    refused["gateway without an API key"] = f"HTTP {r.status_code}"
    for what, why in refused.items():
        print(f"[deploy]   refused: {what} ({why})", flush=True)
    return refused


def percentile(xs: list[float], q: float) -> float:
    """The ``q``-th percentile (0-100) of ``xs`` by linear interpolation between order statistics."""
    ys = sorted(xs)
    k = (len(ys) - 1) * q / 100
    i = int(k)
    return ys[i] + (ys[min(i + 1, len(ys) - 1)] - ys[i]) * (k - i)


# ------------------------------------------------------------------------------------------- steps
def goal(client: Client, png: bytes, ig, start: tuple[float, float, float], what: str) -> dict:
    t = time.perf_counter()
    r = client.localize(png, "gauscoremap", None, start)
    wall_ms = (time.perf_counter() - t) * 1e3
    err = localization_errors(r["estimate"], ig)
    path = r.get("path") or {}
    print(f"[deploy]   {what}: position error {err['position_error_m']:.2f} m, {err['rotation_error_deg']:.1f} deg; "
          f"path {'reachable' if path.get('reachable') else 'none'} {path.get('length_m', 0):.2f} m "
          f"({len(path.get('waypoints', []))} waypoints); {wall_ms:.0f} ms through the gateway", flush=True)
    if err["position_error_m"] > 1.0:
        raise DeployError(f"{what}: goal pose {err['position_error_m']:.2f} m from the truth (> 1 m)")
    if not path.get("reachable") or len(path.get("waypoints", [])) < 2:
        raise DeployError(f"{what}: no path with the goal: {r.get('path_error') or path}")
    return {"wall_ms": wall_ms, "timings_ms": r["timings_ms"], **err, "path_length_m": path["length_m"]}


def overrides(work: Path, start: tuple[float, float, float], cfg: DemoConfig) -> dict:
    """The test's own settings on top of the compose files: the quick demo's home and keyframe spacing;
    the map and the scorer independent of the host's load (a fixed number of training steps, no
    wall-clock cap in the live mapper, no frame dropped: on the loaded 2-core host 30 s of training made
    31 steps and a goal 1.4 m off)."""
    env = {**service_env(1800.0, cfg.keyframe_translation_m, cfg.keyframe_rotation_deg, train_steps=TRAIN_STEPS,
                         machine_independent=True),
           # mapping answered map info after the default 5 s while it built on the loaded host
           "GSM_GATEWAY_LOCALIZE_TIMEOUT_S": "120", "GSM_GATEWAY_INFO_TIMEOUT_S": "30",
           "GSM_GATEWAY_REQUIRED_SERVICES": "mapping,lifting,localization,planning,sim"}
    sim_env = {"GSM_SIM_SCENE": "/scene", "GSM_SIM_START_X": str(start[0]), "GSM_SIM_START_Y": str(start[1]),
               "GSM_SIM_START_YAW": str(start[2]), "GSM_SIM_WIDTH": str(cfg.sim_size[0]),
               "GSM_SIM_HEIGHT": str(cfg.sim_size[1]), "GSM_SIM_HFOV_DEG": "79"}
    services = {s: {"environment": dict(env)} for s in SERVICES if s != "router"}
    services["sim"]["environment"].update(sim_env)
    services["sim"]["volumes"] = [f"{work / 'scene'}:/scene:ro"]
    return {"services": services}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=REPO / ".cache" / "deploy-e2e")
    ap.add_argument("--online", action="store_true", help="build as users do (registry base, package index)")
    ap.add_argument("--goals", type=int, default=6, help="goal requests timed through the containers")
    args = ap.parse_args(argv)
    work = args.work.resolve()
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    steps, result = Steps(), {"commit": run(["git", "rev-parse", "--short", "HEAD"], capture=True, check=False).stdout.strip()}
    dockerd = None
    stack: Stack | None = None
    volumes_before: set[str] = set()
    try:
        with steps("docker daemon"):
            dockerd = ensure_docker(work)
        with steps("image (base, wheelhouse, build)"):
            result["build"] = build_image(args.online)
            result["build"]["image_bytes"] = image_size_bytes(IMAGE)
            print(f"[deploy]   {IMAGE}: {result['build']['image_bytes'] / 1e9:.2f} GB", flush=True)
        cfg = DemoConfig.quick()
        with steps("home and goal image"):
            scene, eps, ep, ig, png = prepare(work, cfg)
        start = (float(ep.start_position[0]), float(ep.start_position[1]), float(ep.start_yaw))
        router_port, gateway_port = free_port(), free_port()
        api_key = secrets.token_urlsafe(24)
        with steps("bus credentials (gsm security init)"):
            creds = work / "bus-credentials"
            endpoint = f"tls/127.0.0.1:{router_port}"
            run([sys.executable, "-m", "services.cli", "security", "init", "--out", str(creds), "--robots", "robot0",
                 "--uid", "10001", "--hosts", "localhost,127.0.0.1", "--listen", endpoint, "--connect", endpoint],
                capture=True)
        env = {**os.environ, "GSM_ROUTER_PORT": str(router_port), "GSM_GATEWAY_PORT": str(gateway_port),
               "GSM_GATEWAY_API_KEYS": api_key, "GSM_BUS_CREDENTIALS": str(creds)}
        stack = Stack(work, f"gsm-e2e-{secrets.token_hex(3)}", env, overrides(work, start, cfg))
        client = Client(gateway_port, api_key, stack)
        need = {"localization": 2, "mapping": 1, "lifting": 1, "planning": 1, "sim": 1}

        volumes_before = set(volumes())
        with steps("up"):
            stack("up", "-d", "--no-build")
        with steps("ready (/readyz)"):
            result["cold_start_s"] = cold_starts(stack, router_port, creds)
            client.wait_ready(need)
        for name, s in result["cold_start_s"].items():
            print(f"[deploy]   {name:<32} ready {s:5.1f} s after its start", flush=True)
        with steps("healthy (docker health checks)"):
            result["healthy_after_s"] = wait_healthy(stack)
        with steps("secured (TLS, mutual TLS, passwords, API keys)"):
            result["refused"] = secured(stack, router_port, gateway_port, creds)

        with steps("explore"):
            result["exploration"] = client.explore(cfg.explore_steps)
        with steps("finalize (build, lift, train)"):
            info = client.finalize_and_wait()
            result["map"] = {k: info[k] for k in ("n_gaussians", "n_keyframes")}
        with steps("goals through the gateway"):
            result["goals"] = [goal(client, png, ig, start, f"goal {i + 1}") for i in range(args.goals)]
            ms = [g["wall_ms"] for g in result["goals"]]
            result["goal_ms"] = {"p50": percentile(ms, 50), "p95": percentile(ms, 95), "n": len(ms)}
            print(f"[deploy]   goal latency through the containers: p50 {result['goal_ms']['p50']:.0f} ms, "
                  f"p95 {result['goal_ms']['p95']:.0f} ms over {len(ms)} goals", flush=True)

        with steps("kill one localization replica"):
            victim = stack.containers("localization")[0]
            run(["docker", "kill", victim], capture=True)
            result["goals_after_kill"] = [goal(client, png, ig, start, f"goal {i + 1} with one replica killed")
                                          for i in range(2)]
            result["killed_replica"] = {"state": stack.inspect([victim])[0]["State"]["Status"],
                                        "localization_alive": len(stack.containers("localization"))}

        with steps("restart the stack"):
            restart = {}
            t = time.perf_counter()
            stack("down")
            restart["down_s"] = time.perf_counter() - t
            stack("up", "-d", "--no-build")
            restart["up_s"] = time.perf_counter() - t - restart["down_s"]
            result["cold_start_after_restart_s"] = cold_starts(stack, router_port, creds)
            client.wait_ready(need)
            restart["ready_s"] = time.perf_counter() - t - restart["down_s"]
            result["restart"] = restart
        for name, s in result["cold_start_after_restart_s"].items():
            print(f"[deploy]   {name:<32} ready {s:5.1f} s after its restart", flush=True)
        with steps("map from the volume"):
            info = client.check(client.http.get(f"/v1/maps/{MAP_ID}"), "map info")
            if not all(info["status"][k] == "ready" for k in ("mapping", "lifting")):
                raise DeployError(f"the map did not come back from the volume: {info['status']}")
            result["goal_after_restart"] = goal(client, png, ig, start, "goal after the restart")
    except Exception as exc:  # noqa: BLE001 - any failure is reported, and the stack still goes
        if not isinstance(exc, (DeployError, PipelineError)):
            traceback.print_exc()
        print(f"[deploy] FAILED: {exc}", file=sys.stderr, flush=True)
        result["error"] = f"{type(exc).__name__}: {exc}"
    finally:
        if stack is not None:
            with steps("teardown"):
                with open(work / "services.log", "w") as f:
                    subprocess.run([*stack.compose, "-p", stack.project, "-f", str(stack.file), "--profile", "sim",
                                    "logs", "--no-color", "-t"], cwd=REPO, env=stack.env, stdout=f, stderr=f)
                stack("down", "-v", "--remove-orphans", check=False)
                left = stack.leftovers(volumes_before)
                if any(left.values()):
                    result.setdefault("error", f"left behind: {left}")
                    print(f"[deploy] FAILED: left behind {left}", file=sys.stderr, flush=True)
        # the build's replaced images (untagged) go too
        run(["docker", "image", "prune", "-f", "--filter", "label=org.opencontainers.image.title=gauscoremap"],
            capture=True, check=False)
        if dockerd is not None:
            dockerd.terminate()
            dockerd.wait(timeout=30)
    result["steps_s"] = steps.times
    (work / "result.json").write_text(json.dumps(result, indent=2, default=float))
    print("[deploy] steps:")
    for k, v in steps.times.items():
        print(f"[deploy]   {k:<36} {v:7.1f} s")
    print(f"[deploy] {'FAILED' if 'error' in result else 'passed'}; {work / 'result.json'}")
    return 1 if "error" in result else 0


if __name__ == "__main__":
    sys.exit(main())
