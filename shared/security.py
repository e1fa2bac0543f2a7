"""Credentials and Zenoh configs of a secured bus (``gsm security init``).

One folder per principal (:mod:`shared.acl`), each self-contained so that a deployment mounts only the
folder a process needs::

    OUT/ca/ca.pem, ca.key          the bus's certificate authority (keep ca.key offline)
    OUT/router/zenohd.json5        the router: TLS listener with mutual TLS, user/password dictionary,
                                   the access-control rules of every principal
    OUT/router/users.txt, cert.pem, key.pem, ca.pem, bus.json5 (its own health check's client)
    OUT/<name>/bus.json5           a client (mode client, TLS to the router, its certificate and password)
    OUT/<name>/cert.pem, key.pem, ca.pem

Paths inside the configs are relative to the config's folder (:func:`shared.settings.zenoh_config`
resolves them so; ``zenohd`` resolves them against its working directory, so run it there). Private
keys, passwords and configs are written 0600 in 0700 folders, optionally owned by ``--uid`` (the
container user). Certificates are made with the ``openssl`` command line (EC P-256, SHA-256).
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from shared import acl, keys

DEFAULT_HOSTS = ("localhost", "127.0.0.1", "router")
DEFAULT_LISTEN = ("tls/0.0.0.0:7447",)
DEFAULT_CONNECT = "tls/router:7447"
# The ROS 2 key space of domain 0 (rmw_zenoh data keys and discovery tokens) that the ros adapter uses.
DEFAULT_ROS_KEYS = ("0/**", "@ros2_lv/0/**")
ROUTER_CONFIG = "zenohd.json5"  # the name the router images look for
CLIENT_CONFIG = "bus.json5"


class SecurityError(Exception):
    """Credentials could not be made (no openssl, a folder that is not ours, bad names)."""


# ------------------------------------------------------------------------------------- certificates
def _openssl(*args: str, cwd: Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise SecurityError("the openssl command is needed to make certificates (apt-get install openssl)")
    r = subprocess.run([exe, *args], cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SecurityError(f"openssl {args[0]} failed: {r.stderr.strip()[-400:]}")


def make_ca(folder: Path, days: int = 3650) -> None:
    """``folder/ca.pem`` and ``folder/ca.key``: a self-signed EC P-256 CA that signs only certificates."""
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-sha256",
             "-keyout", "ca.key", "-out", "ca.pem", "-days", str(days), "-subj", "/CN=gauscoremap bus CA",
             "-addext", "basicConstraints=critical,CA:TRUE,pathlen:0",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=folder)


def _san(hosts: tuple[str, ...]) -> str:
    out = []
    for h in hosts:
        try:
            ipaddress.ip_address(h)
            out.append(f"IP:{h}")
        except ValueError:
            out.append(f"DNS:{h}")
    return ",".join(out)


def make_leaf(folder: Path, ca: Path, common_name: str, hosts: tuple[str, ...], server: bool, days: int = 825) -> None:
    """``folder/cert.pem`` and ``folder/key.pem`` signed by the CA in ``ca``: common name
    ``common_name`` (the principal's name, which access control matches), subject alternative names
    ``hosts`` (a server is verified by them), client and/or server use."""
    usage = "serverAuth,clientAuth" if server else "clientAuth"
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        (t / "ext.cnf").write_text(
            f"basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
            f"extendedKeyUsage={usage}\nsubjectAltName={_san(hosts)}\n")
        _openssl("req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                 "-keyout", str(folder / "key.pem"), "-out", "req.csr", "-subj", f"/CN={common_name}", cwd=t)
        _openssl("x509", "-req", "-in", "req.csr", "-CA", str(ca / "ca.pem"), "-CAkey", str(ca / "ca.key"),
                 "-set_serial", str(secrets.randbits(63)), "-days", str(days), "-sha256", "-extfile", "ext.cnf",
                 "-out", str(folder / "cert.pem"), cwd=t)
    shutil.copyfile(ca / "ca.pem", folder / "ca.pem")


# ------------------------------------------------------------------------------------------ configs
def _tls(mtls_side: str) -> dict:
    return {"root_ca_certificate": "ca.pem", f"{mtls_side}_private_key": "key.pem",
            f"{mtls_side}_certificate": "cert.pem", "enable_mtls": True}


def router_config(principals: list[acl.Principal], listen: list[str]) -> dict:
    """The router's Zenoh config: TLS only, mutual TLS, the user/password dictionary, access control."""
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"protocols": ["tls"], "tls": _tls("listen")},
                      "auth": {"usrpwd": {"dictionary_file": "users.txt"}}},
        "access_control": acl.acl_config(principals),
    }


def client_config(principal: acl.Principal, password: str, connect: list[str]) -> dict:
    """A client's Zenoh config: TLS to the router with its certificate, its username and password."""
    return {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"protocols": ["tls"], "tls": _tls("connect")},
                      "auth": {"usrpwd": {"user": principal.name, "password": password}}},
    }


def default_principals(robot_ids: list[str], ros_keys: tuple[str, ...] = DEFAULT_ROS_KEYS) -> list[acl.Principal]:
    """Every service role once (sim and ros drive ``robot_ids``; ``router`` is the router's own
    client), and one principal per robot."""
    out = []
    for role in acl.SERVICE_ROLES:
        scoped = acl.ROLES[role].robot_scoped
        extra = tuple(ros_keys) if role == "ros" else ()
        out.append(acl.Principal(role, role, tuple(robot_ids) if scoped else (), extra))
    return out + [acl.robot_principal(r) for r in robot_ids]


# ------------------------------------------------------------------------------------------ writing
def _private_dir(path: Path) -> Path:
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(path, 0o700)
    return path


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)


@dataclass
class Generated:
    out: Path
    principals: list[acl.Principal]
    router_config: Path
    client_configs: dict[str, Path]


def init(out: Path, robot_ids: list[str], hosts: tuple[str, ...] = DEFAULT_HOSTS,
         listen: tuple[str, ...] = DEFAULT_LISTEN, connect: tuple[str, ...] = (DEFAULT_CONNECT,),
         ros_keys: tuple[str, ...] = DEFAULT_ROS_KEYS, uid: int | None = None) -> Generated:
    """Make (or remake) every credential and config under ``out``; an existing CA is kept, so robots
    that already hold certificates stay valid. Returns where everything went."""
    if not robot_ids:
        raise SecurityError("name at least one robot id (--robots robot0)")
    principals = default_principals(robot_ids, ros_keys)
    out = _private_dir(out)
    ca = _private_dir(out / "ca")
    if not (ca / "ca.pem").exists() or not (ca / "ca.key").exists():
        make_ca(ca)
    passwords = {p.name: secrets.token_urlsafe(24) for p in principals}
    clients = {}
    for p in principals:
        d = _private_dir(out / p.name)
        # the router's certificate serves its listener and its own health check's client session
        is_router = p.role == "router"
        make_leaf(d, ca, p.name, tuple(hosts) if is_router else (p.name,), server=is_router)
        clients[p.name] = d / CLIENT_CONFIG
        _write_private(clients[p.name], json.dumps(client_config(p, passwords[p.name], connect), indent=2) + "\n")
    router = out / "router"
    _write_private(router / "users.txt", "".join(f"{n}:{pw}\n" for n, pw in passwords.items()))
    _write_private(router / ROUTER_CONFIG, json.dumps(router_config(principals, listen), indent=2) + "\n")
    for d in [ca, *(out / p.name for p in principals)]:
        for f in d.iterdir():
            os.chmod(f, 0o600)
        if uid is not None and d != ca:
            for f in [d, *d.iterdir()]:
                os.chown(f, uid, -1)
    return Generated(out, principals, router / ROUTER_CONFIG, clients)


def main(args: argparse.Namespace) -> int:
    try:
        robots = [keys.check_chunk(r.strip(), "robot id") for r in args.robots.split(",") if r.strip()]
        g = init(args.out, robots, tuple(h.strip() for h in args.hosts.split(",") if h.strip()),
                 [e.strip() for e in args.listen.split(",") if e.strip()],
                 [e.strip() for e in args.connect.split(",") if e.strip()], uid=args.uid)
    except (SecurityError, ValueError, OSError) as exc:
        print(f"gsm security init: {exc}", file=sys.stderr)
        return 2
    print(f"{'router':14s} gsm router --config {g.router_config}")
    for name, path in g.client_configs.items():
        print(f"{name:14s} GSM_ZENOH_CONFIG_FILE={path}")
    print(f"keep {g.out / 'ca' / 'ca.key'} offline; never commit {g.out}")
    return 0


def print_roles(args: argparse.Namespace) -> int:
    """``gsm security roles``: every principal's capabilities, keys relative to the prefix."""
    robots = [r.strip() for r in args.robots.split(",") if r.strip()]
    for p in default_principals(robots):
        print(f"{p.name} ({p.role})")
        for cap, kexprs in acl.capabilities(p).items():
            shown = [k.removeprefix(keys.PREFIX + "/") for k in kexprs if not k.endswith("/**")]
            print(f"  {cap:9s} {', '.join(shown)}")
        if p.extra_keys:
            print(f"  {'all':9s} {', '.join(p.extra_keys)}")
    return 0
