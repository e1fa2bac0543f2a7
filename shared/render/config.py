"""Renderer settings (environment prefix ``GSM_RENDER_``)."""

from __future__ import annotations

from functools import lru_cache
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from shared.settings import NESTED


class RenderSettings(BaseSettings):
    """Choices of the CPU renderer."""

    model_config = SettingsConfigDict(env_prefix="GSM_RENDER_", env_nested_delimiter=NESTED, extra="forbid")

    projection: Literal["numba", "torch"] = Field(
        "numba", description="EWA projection of the numba rasteriser on CPU tensors: the numba kernels, or the "
                             "torch autograd projection (the reference; slower)")


@lru_cache(maxsize=1)
def render_settings() -> RenderSettings:
    """The process's renderer settings, read once (``rasterize`` runs thousands of times per map)."""
    return RenderSettings()
