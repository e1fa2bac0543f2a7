"""compose.yaml, its overrides and the Dockerfiles checked against the code, without docker.

``make test-deploy`` (scripts/test_deploy.py) builds the image and runs the whole stack for real.
"""

import json
import re
from pathlib import Path

import yaml

from services import has_module, service_names
from services.cli import build_parser
from services.gateway.config import GatewaySettings
from shared.settings import CommonSettings

REPO = Path(__file__).resolve().parents[2]
COMPOSE = yaml.safe_load((REPO / "compose.yaml").read_text())
HOST = yaml.safe_load((REPO / "docker" / "compose.host.yaml").read_text())
GSM_ROUTER = yaml.safe_load((REPO / "docker" / "compose.gsm-router.yaml").read_text())
NODES = [s for s in service_names() if has_module(s, "node")]


def settings_env_names() -> set[str]:
    names = {f"GSM_{f.upper()}" for f in CommonSettings.model_fields}
    names |= {f"GSM_GATEWAY_{f.upper()}" for f in GatewaySettings.model_fields}
    for svc in service_names():
        if has_module(svc, "config"):
            import importlib
            from pydantic_settings import BaseSettings
            mod = importlib.import_module(f"services.{svc}.config")
            for obj in vars(mod).values():
                if isinstance(obj, type) and issubclass(obj, BaseSettings) and obj is not BaseSettings:
                    prefix = obj.model_config.get("env_prefix", "")
                    names |= {f"{prefix}{f}".upper() for f in obj.model_fields}
    return names


def defaults(value: str) -> str:
    """``value`` as compose reads it with no variable set (``${VAR:-default}`` -> default)."""
    return re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", str(value))


def stages(dockerfile: str) -> list[str]:
    """The text of each stage (from one FROM to the next)."""
    text = (REPO / "docker" / dockerfile).read_text()
    return re.split(r"^FROM ", text, flags=re.M)[1:]


def test_every_service_with_a_node_is_deployed():
    services = COMPOSE["services"]
    assert "router" in services
    for name in NODES:
        assert name in services, f"compose.yaml lacks {name}"
        assert services[name]["command"] == ["node", name]
    for name, svc in services.items():
        if name != "router":
            assert svc["command"][0] == "node" and svc["command"][1] in service_names(), name


def test_images_environment_and_volumes_consistent():
    known = settings_env_names()
    for name, svc in COMPOSE["services"].items():
        if name == "router":
            assert svc["image"].startswith("eclipse/zenoh:")
            continue
        assert svc["image"] == "gauscoremap:cpu" and svc["build"]["dockerfile"] == "docker/Dockerfile"
        env = svc["environment"]
        for k in env:
            assert k in known, f"{name}: {k} is no setting"
        assert env["GSM_ZENOH_MODE"] == "client" and env["GSM_ZENOH_CONNECT"] == "tls/router:7447"
        CommonSettings(**{k[4:].lower(): v for k, v in env.items() if k[4:].lower() in CommonSettings.model_fields})
        assert "maps:/data" in svc["volumes"] and env["GSM_DATA_DIR"] == "/data"
        assert "healthcheck" in svc and svc["healthcheck"]["test"][0] == "CMD"
    gw = COMPOSE["services"]["gateway"]
    assert gw["ports"] == [f"{gw['environment']['GSM_GATEWAY_PORT']}:8080"]
    assert "maps" in COMPOSE["volumes"]


def test_commands_and_healthchecks_are_real():
    parser = build_parser()
    for name, svc in [*COMPOSE["services"].items(), ("router (gsm)", GSM_ROUTER["services"]["router"])]:
        if svc.get("image", "gauscoremap:cpu") == "gauscoremap:cpu":
            parser.parse_args(svc["command"])  # exits on a command gsm does not have
        test = svc.get("healthcheck", {}).get("test")
        if test and test[1] == "gsm":
            parser.parse_args(test[2:])
        elif test and test[1] == "python":
            compile(test[3], f"{name} health check", "exec")
    # a gsm health check names a service that has a health queryable (every node and the router)
    for svc in COMPOSE["services"].values():
        test = svc.get("healthcheck", {}).get("test", [])
        if test[1:3] == ["gsm", "health"]:
            assert test[3] in NODES, test


def test_host_override_puts_everything_on_loopback():
    over = HOST["services"]
    assert set(over) == set(COMPOSE["services"]), "every service of compose.yaml goes on the host network"
    for name, svc in over.items():
        assert svc["network_mode"] == "host", name
        assert svc["pid"] == "host", f"{name}: instances need distinct PIDs under one hostname"
        for k, v in svc.get("environment", {}).items():
            if k in ("GSM_ZENOH_CONNECT", "GSM_ZENOH_LISTEN"):
                assert re.fullmatch(r"tls/127\.\d+\.\d+\.\d+:\d+", defaults(v)), (name, k, v)
    assert over["gateway"]["environment"]["GSM_GATEWAY_HOST"] == "127.0.0.1"
    router_cmd = [defaults(a) for a in over["router"]["command"]]
    assert re.fullmatch(r"tls/127\.\d+\.\d+\.\d+:\d+", router_cmd[router_cmd.index("--listen") + 1])


def test_router_config_and_dockerfiles():
    conf = json.loads(re.sub(r"//.*", "", (REPO / "docker" / "zenohd.json5").read_text()))
    assert conf["mode"] == "router" and conf["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    boot = (REPO / "scripts" / "bootstrap.sh").read_text()
    pin = re.search(r"torch==([\d.]+)", boot).group(1)
    ignore = (REPO / ".dockerignore").read_text().split()
    for df in ("Dockerfile", "Dockerfile.cuda"):
        text = (REPO / "docker" / df).read_text()
        assert f"TORCH_VERSION={pin}" in text, f"{df} pins another torch than bootstrap.sh"
        assert "libusb-1.0-0" in text
        args = dict(re.findall(r"^ARG (\w+)=(\S+)", text, re.M))
        for path in re.findall(r"^COPY (?!--from)(\S+)", text, re.M):
            path = re.sub(r"\$\{(\w+)\}", lambda m: args[m.group(1)], path)
            assert (REPO / path).exists(), f"{df} copies missing {path}"
            assert f"!{path.rstrip('/')}/" in ignore or f"!{path}" in ignore, f".dockerignore keeps {path} out"
        final = stages(df)[-1]
        assert re.search(r"^USER (?!root)\w+", final, re.M), f"{df}: the final stage runs as root"
        assert final.rstrip().splitlines()[-2:] == ['ENTRYPOINT ["gsm"]', 'CMD ["node", "gateway"]']
    cpu = stages("Dockerfile")
    assert "download.pytorch.org/whl/cpu" in "".join(cpu)
    assert "gcc" not in cpu[0] and "gcc" not in cpu[-1], "a compiler in the runtime base or the final image"
    assert cpu[-1].startswith("python") and "COPY --from=deps /opt/venv /opt/venv" in cpu[-1]


def test_host_variables_of_compose_and_the_build_pass_the_start_up_check():
    """What a user exports for compose or scripts/docker_offline.sh never makes `gsm` refuse to start."""
    from services.configuration import check_environment

    texts = [(REPO / f).read_text() for f in ("compose.yaml", "docker/compose.host.yaml",
                                              "docker/compose.gsm-router.yaml", "scripts/docker_offline.sh")]
    host = set(re.findall(r"\$\{(GSM_\w+)", "".join(texts)))
    assert {"GSM_BUS_CREDENTIALS", "GSM_ROUTER_PORT", "GSM_WHEELHOUSE", "GSM_WHEELHOUSE_STORE"} <= host
    check_environment({name: "x" for name in host})


def test_no_service_leaves_an_anonymous_volume():
    """The image declares VOLUME /data: a service without a mount there gets an anonymous volume that a
    `down` without -v leaves behind (seen after make test-deploy's restart)."""
    for name, svc in COMPOSE["services"].items():
        if svc.get("image") == "gauscoremap:cpu":
            assert any(str(v).split(":")[1] == "/data" for v in svc["volumes"]), name
    assert "/data" in GSM_ROUTER["services"]["router"]["tmpfs"]
