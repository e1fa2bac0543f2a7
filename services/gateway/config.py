"""Gateway settings (environment prefix ``GSM_GATEWAY_``)."""

from __future__ import annotations

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, NoDecode
from typing_extensions import Annotated

from shared.settings import EnvList, settings_config


class GatewaySettings(BaseSettings):
    """The REST gateway: address, API keys, limits and one timeout per kind of request."""

    model_config = settings_config("GSM_GATEWAY_")

    host: str = "127.0.0.1"
    port: int = Field(8080, gt=0, lt=65536)
    api_keys: Annotated[list[SecretStr], NoDecode, EnvList] = Field(
        default_factory=list,
        description="accepted API keys (comma-separated); empty: a key is generated into data_dir/gateway/api_key",
    )
    cors_origins: Annotated[list[str], NoDecode, EnvList] = Field(default_factory=list, description="CORS is off when empty")
    max_image_bytes: int = Field(10 * 1024 * 1024, gt=0)
    max_image_pixels: int = Field(4096 * 4096, gt=0)
    localize_timeout_s: float = Field(20.0, gt=0, description="a slower localization answers 503")
    plan_timeout_s: float = Field(30.0, gt=0, description="the first plan on a new map version builds its occupancy "
                                                          "grid: 4.6-5+ s measured on loaded 2-core machines")
    info_timeout_s: float = Field(5.0, gt=0, description="map info, map lists, pictures, exploration and "
                                                          "navigation commands")
    ply_timeout_s: float = Field(30.0, gt=0, description="a whole map's Gaussians for the PLY download")
    required_services: Annotated[list[str], NoDecode, EnvList] = Field(
        default_factory=lambda: ["mapping", "lifting", "localization", "planning"],
        description="services /readyz waits for",
    )
