"""Gateway settings (environment prefix ``GSM_GATEWAY_``)."""

from __future__ import annotations

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict
from typing_extensions import Annotated


class GatewaySettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="GSM_GATEWAY_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8080, gt=0, lt=65536)
    api_keys: Annotated[list[SecretStr], NoDecode] = Field(
        default_factory=list,
        description="accepted API keys (comma-separated); empty: a key is generated into data_dir/gateway/api_key",
    )
    cors_origins: Annotated[list[str], NoDecode] = Field(default_factory=list, description="CORS is off when empty")
    max_image_bytes: int = Field(10 * 1024 * 1024, gt=0)
    max_image_pixels: int = Field(4096 * 4096, gt=0)
    localize_timeout_s: float = Field(20.0, gt=0, description="a slower localization answers 503")
    plan_timeout_s: float = Field(30.0, gt=0, description="the first plan on a new map version builds its occupancy "
                                                          "grid: 4.6-5+ s measured on loaded 2-core machines")
    query_timeout_s: float = Field(5.0, gt=0, description="map info, lists, images")
    ply_timeout_s: float = Field(30.0, gt=0)
    required_services: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["mapping", "lifting", "localization", "planning"],
        description="services /readyz waits for",
    )

    @field_validator("api_keys", "cors_origins", "required_services", mode="before")
    @classmethod
    def _split(cls, v: object) -> object:
        if isinstance(v, str):
            return [p.strip() for p in v.split(",") if p.strip()]
        return v
