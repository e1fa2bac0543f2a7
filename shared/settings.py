"""Settings shared by every process (environment prefix ``GSM_``), and the one Zenoh config builder.

Each service adds its own typed config in ``services/<name>/config.py`` (prefix ``GSM_<NAME>_``), in one
convention, :func:`settings_config` (:data:`NESTED` between a section and its field, unknown fields
refused, ``null`` for None; the shared model alone ignores the services' variables, which share its
prefix), and lists as :data:`EnvList`. Every ``GSM_``
variable must belong to a model: ``services/configuration.py`` finds them all and rejects the rest.
"""

from __future__ import annotations

import json
import os
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import BeforeValidator, Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict
from typing_extensions import Annotated

#: between a settings section and its field: ``GSM_MAPPING_OPTIM__MAX_SCALE_M``
NESTED = "__"


DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"


def _default_data_dir() -> Path:
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "gauscoremap"


def split_list(v: object) -> object:
    """A list from the environment: ``"a,b"`` (blanks dropped) or a JSON list; anything else as it is."""
    if isinstance(v, str):
        s = v.strip()
        if s.startswith("["):
            return json.loads(s)
        return [p.strip() for p in s.split(",") if p.strip()]
    return v


#: the one list parser of every settings model: ``Annotated[list[str], NoDecode, EnvList]``
EnvList = BeforeValidator(split_list)


def settings_config(prefix: str, **overrides: object) -> SettingsConfigDict:
    """The one convention of every settings model: ``prefix``, :data:`NESTED` between a section and its
    field, unknown fields refused, ``null`` for None (``GSM_LOCALIZATION_RAYS__VIEW_PASSES=null``)."""
    conf: dict[str, object] = {"env_prefix": prefix, "env_nested_delimiter": NESTED, "extra": "forbid",
                               "env_parse_none_str": "null", **overrides}
    return SettingsConfigDict(**conf)  # type: ignore[typeddict-item]


class CommonSettings(BaseSettings):
    """Bus, storage and limits for every service. ``GSM_ZENOH_CONNECT=tcp/host:7447`` etc."""

    # the services' variables share this prefix: they are checked by services/configuration.py instead
    model_config = settings_config("GSM_", extra="ignore")

    zenoh_mode: Literal["peer", "client", "router"] = Field(
        "peer", description="peer: talk peer-to-peer; client: go through the routers in zenoh_connect; "
        "router: route for clients (gsm router)"
    )
    zenoh_connect: Annotated[list[str], NoDecode, EnvList] = Field(default_factory=list,
                                                                   description="endpoints to connect to")
    zenoh_listen: Annotated[list[str], NoDecode, EnvList] = Field(default_factory=list,
                                                                  description="endpoints to listen on")
    zenoh_multicast: bool = Field(False, description="multicast scouting (off: explicit endpoints only)")
    zenoh_timestamping: bool = Field(False, description="stamp samples (needed by advanced publishers' caches: "
                                                        "the ROS adapter's latched topics)")
    zenoh_config_file: Path | None = Field(None, description="a Zenoh JSON5 config file, applied first")
    robot_id: str = "robot0"
    map_id: str = "default"
    data_dir: Path = Field(default_factory=_default_data_dir, description="maps and service state live here")
    maps_dir: Path | None = Field(None, description="one directory per map id, for every service (default: "
                                                    "<data_dir>/maps)")
    max_message_bytes: int = Field(64 * 1024 * 1024, gt=0, description="larger payloads are rejected")
    query_timeout_s: float = Field(10.0, gt=0, description="a query between services without its own timeout "
                                                           "gives up after this")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    log_format: Literal["json", "text"] = "json"
    shutdown_grace_s: float = Field(4.0, gt=0, description="time SIGTERM leaves in-flight work to finish")
    evaluation: bool = Field(False, description="an evaluation deployment (gsm eval, gsm demo): requests may carry "
                                                "the simulator's ground truth (GoalQuery.oracle_position), which "
                                                "every other deployment refuses")
    worker_recovery_s: float = Field(30.0, gt=0, description="a restarted worker that runs this long without dying "
                                                             "makes the service healthy again")

    @property
    def maps_path(self) -> Path:
        """Where every service keeps its maps: ``maps_dir``, else ``<data_dir>/maps``."""
        return self.maps_dir if self.maps_dir is not None else self.data_dir / "maps"

    @field_validator("zenoh_connect", "zenoh_listen")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for e in v:
            if "/" not in e:
                raise ValueError(f"endpoint {e!r} must look like tcp/127.0.0.1:7447")
        return v


class RenderSettings(BaseSettings):
    """Choices of the CPU renderer (``shared.render``; prefix ``GSM_RENDER_``)."""

    model_config = settings_config("GSM_RENDER_")

    projection: Literal["numba", "torch"] = Field(
        "numba", description="EWA projection of the numba rasteriser on CPU tensors: the numba kernels, or the "
                             "torch autograd projection (the reference; slower)")


@lru_cache(maxsize=1)
def render_settings() -> RenderSettings:
    """The process's renderer settings, read once (``rasterize`` runs thousands of times per map)."""
    return RenderSettings()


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
    if settings.zenoh_timestamping:
        conf.insert_json5("timestamping/enabled", "true")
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
