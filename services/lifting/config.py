"""Lifting settings (environment prefix ``GSM_LIFTING_``); the encoder has its own (``GSM_ENCODER_``)."""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import BaseSettings

from shared.settings import settings_config


class LiftingSettings(BaseSettings):
    """Lifting keyframe features onto a map's Gaussians (the renderer's contributions, the stored field)."""

    model_config = settings_config("GSM_LIFTING_")

    render_long_side: int = Field(
        160, ge=16, le=4096,
        description="contributions are rendered at this longer side (K scaled); 160 = 4 px per OS-16 cell at 640",
    )
    max_per_pixel: int = Field(0, ge=0, description="keep only the N largest weights per pixel (0 = all)")
    projection_dim: int = Field(
        128, ge=0, le=4096, description="PCA dimension of the stored field (0 = keep the encoder's dimension)"
    )
    pca_keyframes: int = Field(8, ge=1, le=256, description="keyframes whose cells fit the PCA basis")
    pca_samples: int = Field(20000, ge=100, description="at most this many cells fit the PCA")
    min_weight: float = Field(
        0.05, ge=0.0, description="Gaussians with less summed alpha*T weight are flagged invalid"
    )
    feature_cache_mb: float = Field(512.0, ge=0, description="node: keep the keyframes' encoder features (fp16) of "
                                                            "maps being mapped, up to this many MB, so that the final "
                                                            "full lift does not encode them again (0: off)")
    live: bool = Field(True, description="node: lift maps still being mapped (live previews for goals asked during "
                                         "exploration); False: only final maps are lifted, live keyframes are "
                                         "only encoded ahead into the feature cache")
    live_interval_s: float = Field(30.0, ge=0, description="node: a map still being mapped is lifted at most once per "
                                                            "this many seconds after its last live lift (its newest "
                                                            "snapshot; the updates in between coalesce); a final map "
                                                            "at once")
    keep_state: bool = Field(True, description="store the running sums (float32) for incremental lifting")
    numba_threads: int | None = Field(None, ge=1, description="numba threads of the renderer (default: numba's)")
    torch_threads: int = Field(1, ge=1, description="torch threads while lifting (numba renders beside it)")
    seed: int = Field(0, description="seed of the PCA cell sampling")
