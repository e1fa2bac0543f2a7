"""Settings shared by every process (environment prefix ``GSM_``), and the one Zenoh config builder.

Each service adds its own typed config in ``services/<name>/config.py`` (prefix ``GSM_<NAME>_``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict
from typing_extensions import Annotated


DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"


def _default_data_dir() -> Path:
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "gauscoremap"


def _split_list(v: object) -> object:
    # "tcp/127.0.0.1:7447,tcp/10.0.0.2:7447" or a JSON list, from the environment.
    if isinstance(v, str):
        s = v.strip()
        if s.startswith("["):
            return json.loads(s)
        return [p.strip() for p in s.split(",") if p.strip()]
    return v


class CommonSettings(BaseSettings):
    """Bus, storage and limits for every service. ``GSM_ZENOH_CONNECT=tcp/host:7447`` etc."""

    model_config = SettingsConfigDict(env_prefix="GSM_", extra="ignore")

    zenoh_mode: Literal["peer", "client", "router"] = Field(
        "peer", description="peer: talk peer-to-peer; client: go through the routers in zenoh_connect; "
        "router: route for clients (gsm router)"
    )
    zenoh_connect: Annotated[list[str], NoDecode] = Field(default_factory=list, description="endpoints to connect to")
    zenoh_listen: Annotated[list[str], NoDecode] = Field(default_factory=list, description="endpoints to listen on")
    zenoh_multicast: bool = Field(False, description="multicast scouting (off: explicit endpoints only)")
    zenoh_config_file: Path | None = Field(None, description="a Zenoh JSON5 config file, applied first")
    robot_id: str = "robot0"
    map_id: str = "default"
    data_dir: Path = Field(default_factory=_default_data_dir, description="maps and service state live here")
    max_message_bytes: int = Field(64 * 1024 * 1024, gt=0, description="larger payloads are rejected")
    query_timeout_s: float = Field(10.0, gt=0)
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    log_format: Literal["json", "text"] = "json"
    shutdown_grace_s: float = Field(4.0, gt=0, description="time SIGTERM leaves in-flight work to finish")

    @field_validator("zenoh_connect", "zenoh_listen", mode="before")
    @classmethod
    def _lists(cls, v: object) -> object:
        return _split_list(v)

    @field_validator("zenoh_connect", "zenoh_listen")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for e in v:
            if "/" not in e:
                raise ValueError(f"endpoint {e!r} must look like tcp/127.0.0.1:7447")
        return v


def zenoh_config(settings: CommonSettings):
    """The Zenoh config of these settings (the only place one is built)."""
    import zenoh

    from_file = settings.zenoh_config_file is not None
    if from_file:
        conf = zenoh.Config.from_file(str(settings.zenoh_config_file))
        _resolve_paths(conf, Path(settings.zenoh_config_file).resolve().parent)
    else:
        conf = zenoh.Config()
    # A config file's mode (a client's of gsm security init) stands unless GSM_ZENOH_MODE names one.
    if not from_file or "zenoh_mode" in settings.model_fields_set:
        conf.insert_json5("mode", json.dumps(settings.zenoh_mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.zenoh_multicast))
    if settings.zenoh_connect:
        conf.insert_json5("connect/endpoints", json.dumps(settings.zenoh_connect))
    if settings.zenoh_listen:
        conf.insert_json5("listen/endpoints", json.dumps(settings.zenoh_listen))
    elif not from_file and settings.zenoh_mode == "peer":
        # A peer that listens nowhere can still connect out; don't grab the default port 7447.
        conf.insert_json5("listen/endpoints", json.dumps([]))
    elif not from_file and settings.zenoh_mode == "router":
        # Zenoh's own default is every interface; a router is exposed only when told so.
        conf.insert_json5("listen/endpoints", json.dumps([DEFAULT_ROUTER_ENDPOINT]))
    return conf


# Config entries that name files: relative ones are relative to the config file's folder, so that a
# folder of credentials (gsm security init) works wherever it is mounted.
CONFIG_PATH_ENTRIES = (
    "transport/link/tls/root_ca_certificate", "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate", "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate", "transport/auth/usrpwd/dictionary_file",
)


def _resolve_paths(conf, folder: Path) -> None:
    for entry in CONFIG_PATH_ENTRIES:
        value = json.loads(conf.get_json(entry))
        if isinstance(value, str) and value and not Path(value).is_absolute():
            conf.insert_json5(entry, json.dumps(str(folder / value)))
