"""Docker cannot run here, so compose.yaml and the Dockerfiles are checked statically against the code."""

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


def test_healthcheck_commands_exist():
    parser = build_parser()
    for name, svc in COMPOSE["services"].items():
        test = svc.get("healthcheck", {}).get("test")
        if test and test[1] == "gsm":
            parser.parse_args(test[2:])  # a real gsm command (exits on error)


def test_router_config_and_dockerfiles():
    conf = json.loads(re.sub(r"//.*", "", (REPO / "docker" / "zenohd.json5").read_text()))
    assert conf["mode"] == "router" and conf["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    boot = (REPO / "scripts" / "bootstrap.sh").read_text()
    pin = re.search(r"torch==([\d.]+)", boot).group(1)
    for df in ("Dockerfile", "Dockerfile.cuda"):
        text = (REPO / "docker" / df).read_text()
        assert f"TORCH_VERSION={pin}" in text, f"{df} pins another torch than bootstrap.sh"
        assert 'ENTRYPOINT ["gsm"]' in text and "libusb-1.0-0" in text
        for path in re.findall(r"^COPY (\S+)", text, re.M):
            assert (REPO / path).exists(), f"{df} copies missing {path}"
    assert "download.pytorch.org/whl/cpu" in (REPO / "docker" / "Dockerfile").read_text()
