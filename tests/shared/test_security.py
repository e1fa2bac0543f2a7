"""The secured bus: credentials from ``gsm security init``, a real ``gsm router`` process with the
generated router config, real client sessions (and a robot in its own process) with the generated
client configs. Access control is the router's: what it refuses never reaches the other side."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import textwrap
import time

import pytest
import zenoh

from shared import acl, keys, robotid, security
from shared.settings import CommonSettings, zenoh_config
from tests.conftest import REPO, free_port, wait_until

ROBOTS = ["robot0", "robot1"]


@pytest.fixture(scope="module")
def bus(tmp_path_factory):
    """Credentials for two robots, a router listening on a free loopback TLS port, its endpoint."""
    out = tmp_path_factory.mktemp("sec") / "bus"
    endpoint = f"tls/127.0.0.1:{free_port()}"
    gen = security.init(out, ROBOTS, listen=(endpoint,), connect=(endpoint,))
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "GSM_LOG_FORMAT": "text"}
    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--config", str(gen.router_config)],
                              cwd=REPO, env=env)
    try:
        t_end = time.monotonic() + 30
        while True:
            h = subprocess.run([sys.executable, "-m", "services.cli", "health", "router", "--timeout", "2"], cwd=REPO,
                               env={**env, "GSM_ZENOH_CONFIG_FILE": str(gen.client_configs["router"])},
                               capture_output=True, text=True, timeout=30)
            if h.returncode == 0:
                break
            assert time.monotonic() < t_end and router.poll() is None, h.stderr
            time.sleep(0.5)
        yield gen, endpoint
    finally:
        router.terminate()
        assert router.wait(timeout=20) == 0


def session(gen: security.Generated, name: str) -> zenoh.Session:
    return zenoh.open(zenoh_config(CommonSettings(zenoh_config_file=gen.client_configs[name])))


def collect(sess: zenoh.Session, key: str) -> tuple[list[bytes], object]:
    got: list[bytes] = []
    return got, sess.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))


def answers(sess: zenoh.Session, key: str, settle_s: float = 0.0) -> list[bytes]:
    """The answers to ``key``, asked ``settle_s`` after the queryables were declared."""
    time.sleep(settle_s)
    return [r.ok.payload.to_bytes() for r in sess.get(key, timeout=2.0) if r.ok is not None]


def run_robot(gen: security.Generated, script: str) -> None:
    """Run ``script`` in its own process with robot0's credentials (``s`` is its open session)."""
    code = textwrap.dedent(f"""
        import time, zenoh
        from shared.settings import CommonSettings, zenoh_config
        s = zenoh.open(zenoh_config(CommonSettings(zenoh_config_file={str(gen.client_configs['robot.robot0'])!r})))
        time.sleep(0.5)
    """) + textwrap.dedent(script) + "\ntime.sleep(0.5)\ns.close()\n"
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


# ------------------------------------------------------------------------------------- refused
def test_a_client_without_credentials_cannot_open_a_session(bus):
    _, endpoint = bus
    host_port = endpoint.split("/", 1)[1]
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_config(CommonSettings(zenoh_mode="client", zenoh_connect=[f"tcp/{host_port}"])))
    with pytest.raises(zenoh.ZError):  # TLS that trusts the CA but shows no certificate and no password
        conf = zenoh_config(CommonSettings(zenoh_mode="client", zenoh_connect=[endpoint]))
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(bus[0].out / "ca" / "ca.pem")))
        zenoh.open(conf)


def test_a_wrong_password_or_a_foreign_certificate_is_refused(bus, tmp_path):
    gen, _ = bus
    src = gen.client_configs["gateway"].parent
    bad = json.loads(gen.client_configs["gateway"].read_text())
    bad["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"
    for f in ("ca.pem", "cert.pem", "key.pem"):
        (tmp_path / f).write_bytes((src / f).read_bytes())
    (tmp_path / "bus.json5").write_text(json.dumps(bad))
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_config(CommonSettings(zenoh_config_file=tmp_path / "bus.json5")))
    # robot0's certificate with the gateway's password: the subject needs both to be one name
    right = json.loads(gen.client_configs["gateway"].read_text())
    for f in ("cert.pem", "key.pem"):
        (tmp_path / f).write_bytes((gen.client_configs["robot.robot0"].parent / f).read_bytes())
    (tmp_path / "bus.json5").write_text(json.dumps(right))
    with zenoh.open(zenoh_config(CommonSettings(zenoh_config_file=gen.client_configs["mapping"]))) as m:
        q = m.declare_queryable(keys.key("map.info", map_id="mixed"), lambda q: q.reply(q.key_expr, b"info"))
        try:
            mixed = zenoh.open(zenoh_config(CommonSettings(zenoh_config_file=tmp_path / "bus.json5")))
        except zenoh.ZError:
            return  # refused at the handshake: fine too
        with mixed:
            assert answers(mixed, keys.key("map.info", map_id="mixed"), settle_s=0.5) == []
        q.undeclare()


def test_a_robot_cannot_drive_itself_impersonate_another_robot_or_read_maps(bus):
    gen, _ = bus
    with session(gen, "sim") as sim, session(gen, "mapping") as mapping:
        cmd, s1 = collect(sim, keys.key("robot.cmd_vel", robot_id="robot0"))
        own, s2 = collect(mapping, keys.key("robot.rgbd", robot_id="robot0"))
        other, s3 = collect(mapping, keys.key("robot.rgbd", robot_id="robot1"))
        info = mapping.declare_queryable(keys.key("map.info", map_id="default"), lambda q: q.reply(q.key_expr, b"info"))
        time.sleep(0.5)
        run_robot(gen, f"""
            s.put({keys.key("robot.cmd_vel", robot_id="robot0")!r}, b"evil")
            s.put({keys.key("robot.rgbd", robot_id="robot1")!r}, b"fake")
            s.put({keys.key("robot.rgbd", robot_id="robot0")!r}, b"frame")
            got = [r.ok for r in s.get({keys.key("map.info", map_id="default")!r}, timeout=2.0) if r.ok is not None]
            assert got == [], "a robot read a map"
        """)
        wait_until(lambda: own, 3.0)
        assert own == [b"frame"]  # the robot's own frames pass: the refusals below are the rules'
        assert cmd == [] and other == []
        for d in (s1, s2, s3, info):
            d.undeclare()


def test_a_robot_cannot_serve_a_service_key(bus):
    gen, _ = bus
    with session(gen, "robot.robot0") as robot, session(gen, "gateway") as gw:
        q = robot.declare_queryable(keys.key("map.localize", map_id="default"), lambda q: q.reply(q.key_expr, b"lie"))
        assert answers(gw, keys.key("map.localize", map_id="default"), settle_s=0.5) == []
        q.undeclare()


def test_a_robot_claims_only_its_own_id(bus):
    gen, _ = bus
    with session(gen, "mapping") as mapping, session(gen, "robot.robot0") as robot:
        claims = robotid.RobotClaims.watch(mapping)
        token = robotid.claim(robot, "robot0", wait_s=0.5)
        forged = robot.liveliness().declare_token(keys.key("robot.alive", robot_id="robot1", instance="f00d"))
        wait_until(lambda: claims.snapshot().get("robot0"), 3.0)
        assert claims.snapshot() == {"robot0": [str(robot.info.zid())]}
        for d in (token, forged):
            d.undeclare()
        claims.close()


# ------------------------------------------------------------------------------------- allowed
def test_service_credentials_work_for_what_each_service_does(bus):
    gen, _ = bus
    with (session(gen, "mapping") as mapping, session(gen, "gateway") as gw, session(gen, "planning") as planning,
          session(gen, "sim") as sim, session(gen, "robot.robot0") as robot):
        info = mapping.declare_queryable(keys.key("map.info", map_id="default"), lambda q: q.reply(q.key_expr, b"info"))
        replica_key = keys.replica_key(keys.key("map.info", map_id="default"), "m-1")
        replica = mapping.declare_queryable(replica_key, lambda q: q.reply(q.key_expr, b"replica"))
        token = mapping.liveliness().declare_token(keys.key("service.alive", service="mapping", instance="m-1"))
        cmd, s1 = collect(sim, keys.key("robot.cmd_vel", robot_id="robot0"))
        cmd_robot, s2 = collect(robot, keys.key("robot.cmd_vel", robot_id="robot0"))
        frames, s3 = collect(mapping, keys.key("robot.rgbd", robot_id="*"))
        assert answers(gw, keys.key("map.info", map_id="default"), settle_s=0.5) == [b"info"]
        assert answers(gw, replica_key) == [b"replica"]
        alive = [str(r.ok.key_expr) for r in gw.liveliness().get(keys.wildcard("service.alive"), timeout=2.0) if r.ok]
        assert keys.key("service.alive", service="mapping", instance="m-1") in alive
        planning.put(keys.key("robot.cmd_vel", robot_id="robot0"), b"go")
        sim.put(keys.key("robot.rgbd", robot_id="robot0"), b"simframe")
        wait_until(lambda: cmd and cmd_robot and frames, 3.0)
        assert cmd == [b"go"] and cmd_robot == [b"go"] and frames == [b"simframe"]
        for d in (info, replica, token, s1, s2, s3):
            d.undeclare()


def test_the_recorder_hears_robots_and_map_events_and_cannot_drive_forge_or_serve(bus):
    gen, _ = bus
    with (session(gen, "record") as rec, session(gen, "planning") as planning, session(gen, "localization") as loc,
          session(gen, "sim") as sim, session(gen, "mapping") as mapping, session(gen, "gateway") as gw,
          session(gen, "record") as rogue):  # the recorder's credential, its own session (none of its puts is local)
        heard = {name: collect(rec, keys.key(name, robot_id="robot0", map_id="default"))
                 for name in ("robot.rgbd", "robot.state", "robot.cmd_vel", "map.localized", "map.planned",
                              "map.occupancy")}
        cmd, s1 = collect(sim, keys.key("robot.cmd_vel", robot_id="robot0"))
        states, s2 = collect(planning, keys.key("robot.state", robot_id="robot0"))
        gauss = mapping.declare_queryable(keys.key("map.gaussians", map_id="default"),
                                          lambda q: q.reply(q.key_expr, b"gaussians"))
        info = mapping.declare_queryable(keys.key("map.info", map_id="default"), lambda q: q.reply(q.key_expr, b"info"))
        lie = rogue.declare_queryable(keys.key("map.localize", map_id="default"), lambda q: q.reply(q.key_expr, b"lie"))
        time.sleep(0.5)
        loc.put(keys.key("map.localized", map_id="default"), b"goal")
        planning.put(keys.key("map.planned", map_id="default"), b"path")
        planning.put(keys.key("map.occupancy", map_id="default"), b"grid")
        planning.put(keys.key("robot.cmd_vel", robot_id="robot0"), b"go")
        sim.put(keys.key("robot.rgbd", robot_id="robot0"), b"frame")
        sim.put(keys.key("robot.state", robot_id="robot0"), b"state")
        # what the recorder may not do: drive the robot, forge an event or a robot's state, serve a service key
        rogue.put(keys.key("robot.cmd_vel", robot_id="robot0"), b"evil")
        rogue.put(keys.key("robot.state", robot_id="robot0"), b"forged")
        rogue.put(keys.key("map.localized", map_id="default"), b"forged")
        assert answers(rec, keys.key("map.gaussians", map_id="default")) == [b"gaussians"]  # what it asks at stop
        assert answers(rec, keys.key("map.info", map_id="default")) == []  # and nothing else
        assert answers(gw, keys.key("map.localize", map_id="default")) == []
        wait_until(lambda: all(got for got, _ in heard.values()) and cmd and states, 3.0)
        time.sleep(0.3)
        assert {n: got for n, (got, _) in heard.items()} == {
            "robot.rgbd": [b"frame"], "robot.state": [b"state"], "robot.cmd_vel": [b"go"],
            "map.localized": [b"goal"], "map.planned": [b"path"], "map.occupancy": [b"grid"]}
        assert cmd == [b"go"] and states == [b"state"]
        for d in (s1, s2, gauss, info, lie, *(sub for _, sub in heard.values())):
            d.undeclare()


# ------------------------------------------------------------------------------ rules and files
def test_every_key_has_a_producer_named_in_the_key_table():
    served = {}
    for role_name, role in acl.ROLES.items():
        for use in (*role.publish, *role.serve):
            name = use if isinstance(use, str) else use[0]
            served.setdefault(name, set()).add(role_name)
    served.setdefault("service.health", set()).update(acl.SERVICE_ROLES)
    served.setdefault("service.alive", set()).update(acl.SERVICE_ROLES)
    for role_name, role in acl.ROLES.items():
        for name in role.token:
            served.setdefault(name, set()).add(role_name)
    assert set(served) == set(keys.KEYS), "a key without a role that produces it is unusable on a secured bus"
    for name, roles in served.items():
        producer = keys.KEYS[name].producer
        if producer in ("any", "every service"):
            continue
        for r in roles:
            # ros bridges a robot: it produces what a robot produces
            assert r in producer or (r == "ros" and "robot" in producer), (name, r, producer)


def test_only_planning_may_publish_cmd_vel_and_robots_only_their_own_keys():
    principals = security.default_principals(ROBOTS)
    cmd = keys.key("robot.cmd_vel", robot_id="robot0")
    for p in principals:
        caps = acl.capabilities(p)
        pubs = caps.get("publish", [])
        assert (cmd in pubs or keys.key("robot.cmd_vel", robot_id="*") in pubs) == (p.role == "planning"), p
        if p.role == "robot":
            rid = p.robot_ids[0]
            everything = [k for ks in caps.values() for k in ks]
            assert everything and all(k.startswith(f"{keys.PREFIX}/robot/{rid}/") for k in everything), caps
            assert set(caps) == {"publish", "subscribe", "token", "watch"}
        if "query" in caps:
            map_queries = [k for k in caps["query"] if k.startswith(f"{keys.PREFIX}/map")]
            assert not map_queries or p.role in ("gateway", "ros", "record"), p
        if p.role == "record":  # it listens: it serves its health only, publishes nothing
            assert "publish" not in caps and caps["serve"] == [keys.key("service.health", service="record", instance="*")]


def test_init_writes_private_files_and_keeps_the_ca(tmp_path):
    out = tmp_path / "bus"
    r = subprocess.run([sys.executable, "-m", "services.cli", "security", "init", "--out", str(out), "--robots", "r7"],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    ca = (out / "ca" / "ca.pem").read_bytes()
    for d in [out / "ca", out / "router", out / "robot.r7", out / "gateway"]:
        assert stat.S_IMODE(d.stat().st_mode) == 0o700
        for f in d.iterdir():
            assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    users = (out / "router" / "users.txt").read_text()
    assert "robot.r7:" in users and "gateway:" in users
    assert users.split("gateway:")[1].split()[0] not in r.stdout  # passwords are never printed
    security.init(out, ["r7"])
    assert (out / "ca" / "ca.pem").read_bytes() == ca
    bad = subprocess.run([sys.executable, "-m", "services.cli", "security", "init", "--out", str(tmp_path / "x"),
                          "--robots", "Bad/Id"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert bad.returncode != 0 and "robot id" in bad.stderr


def test_config_paths_are_relative_to_the_config_file(tmp_path):
    (tmp_path / "bus.json5").write_text(json.dumps({"mode": "client", "transport": {"link": {"tls": {
        "root_ca_certificate": "ca.pem", "connect_certificate": "/abs/cert.pem"}}}}))
    conf = zenoh_config(CommonSettings(zenoh_config_file=tmp_path / "bus.json5"))
    assert json.loads(conf.get_json("transport/link/tls/root_ca_certificate")) == str(tmp_path / "ca.pem")
    assert json.loads(conf.get_json("transport/link/tls/connect_certificate")) == "/abs/cert.pem"
    assert json.loads(conf.get_json("mode")) == "client"  # the file's mode stands: no setting named one
    conf = zenoh_config(CommonSettings(zenoh_config_file=tmp_path / "bus.json5", zenoh_mode="peer"))
    assert json.loads(conf.get_json("mode")) == "peer"
