"""Build the configured encoder: :func:`load_encoder` (cached per settings and role)."""

from __future__ import annotations

import json
import threading
from typing import Literal

from shared.encoders.base import ImageEncoder
from shared.encoders.config import EncoderSettings
from shared.encoders.errors import EncoderUnavailableError

__all__ = ["load_encoder", "encoder_name_for", "clear_encoder_cache", "Role"]

Role = Literal["dense", "patch", "classifier"]

_CACHE: dict[str, ImageEncoder] = {}
_LOCK = threading.Lock()


def encoder_name_for(settings: EncoderSettings, role: Role = "dense") -> str:
    """Which encoder a role uses: ``dense`` = ``name``; ``patch`` = ``patch_encoder`` or DINOv2 when
    ``dinov2_path`` is set, else ``name``; ``classifier`` = ``classifier`` or ``name``."""
    if role == "dense":
        return settings.name
    if role == "patch":
        if settings.patch_encoder is not None:
            return settings.patch_encoder
        return "dinov2" if settings.dinov2_path is not None else settings.name
    if role == "classifier":
        return settings.classifier or settings.name
    raise ValueError(f"unknown encoder role {role!r} (dense | patch | classifier)")


def _build(name: str, s: EncoderSettings) -> ImageEncoder:
    if name == "efficientnet-lite0":
        from shared.encoders.efficientnet import EfficientNetLiteEncoder

        return EfficientNetLiteEncoder(
            s.efficientnet_weights,
            long_side=s.efficientnet_long_side,
            output_stride=s.efficientnet_output_stride,
            negatives=s.efficientnet_negatives,
            patch_long_side=s.efficientnet_patch_long_side,
            classify_output_stride=s.efficientnet_classify_output_stride,
            vocabulary=s.vocabulary,
            device=s.device,
        )
    if name in ("clip", "siglip"):
        from shared.encoders.hf import HFClipEncoder

        path = s.clip_path if name == "clip" else s.siglip_path
        return HFClipEncoder(
            path, name, long_side=s.hf_long_side, patch_long_side=s.hf_patch_long_side,
            prompt_template=s.prompt_template, negatives=s.negatives, temperature=s.relevancy_temperature,
            vocabulary=s.vocabulary, device=s.device,
        )
    if name == "dinov2":
        from shared.encoders.hf import HFDinov2Encoder

        return HFDinov2Encoder(s.dinov2_path, long_side=s.hf_long_side, patch_long_side=s.hf_patch_long_side,
                               device=s.device)
    if name == "oracle":
        if not s.oracle_allowed:
            raise EncoderUnavailableError(
                "the oracle encoder reads the simulator's ground-truth semantics and is for evaluation only",
                "GSM_ENCODER_ORACLE_ALLOWED=true",
            )
        from shared.categories import SEMANTIC_CLASSES
        from shared.encoders.oracle import OracleEncoder

        vocab = [c for c in s.vocabulary if c in SEMANTIC_CLASSES] or None
        return OracleEncoder(SEMANTIC_CLASSES, vocabulary=vocab)
    raise EncoderUnavailableError(f"unknown encoder {name!r}", "GSM_ENCODER_NAME")


def load_encoder(settings: EncoderSettings | None = None, role: Role = "dense", *, cache: bool = True) -> ImageEncoder:
    """The encoder that ``settings`` (default: from the environment) configure for ``role``.

    Raises :class:`EncoderUnavailableError` (with the setting to change) when it cannot be built."""
    s = settings if settings is not None else EncoderSettings()
    name = encoder_name_for(s, role)
    if s.torch_threads:
        import torch

        torch.set_num_threads(s.torch_threads)
    key = name + "|" + json.dumps(s.model_dump(mode="json"), sort_keys=True)
    if cache:
        with _LOCK:
            if key in _CACHE:
                return _CACHE[key]
    enc = _build(name, s)
    if cache:
        with _LOCK:
            _CACHE[key] = enc
    return enc


def clear_encoder_cache() -> None:
    with _LOCK:
        _CACHE.clear()
