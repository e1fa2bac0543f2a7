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
    max_image_pixels: int = Field(4096 * 4096, gt=0, description="checked on the image header, before decoding")
    max_body_bytes: int = Field(11 * 1024 * 1024, gt=0, description="a larger request body is refused (413) "
                                                                    "before it is read: a goal image and its form")
    max_concurrent_decodes: int = Field(2, ge=1, description="goal images decoded at once (memory: each up to "
                                                             "max_image_pixels x 3 bytes)")
    decode_wait_s: float = Field(10.0, gt=0, description="an upload that waits longer for a decode slot gets 503")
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
