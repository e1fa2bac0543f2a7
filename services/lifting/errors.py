"""Typed errors of the lifting service."""

from __future__ import annotations

from shared.encoders.errors import EncoderMismatchError


class LiftingError(RuntimeError):
    """Base class of the lifting errors."""


class LiftInputError(LiftingError, ValueError):
    """Contributions, features or Gaussian ids that do not fit together (the message says how)."""


class FieldNotFoundError(LiftingError, FileNotFoundError):
    """The map has no lifted feature field yet (run ``gsm map lift --map MAPDIR``)."""


class FieldFormatError(LiftingError, ValueError):
    """A stored feature field that cannot be read (wrong format version, missing arrays)."""


class FieldMismatchError(LiftingError, EncoderMismatchError):
    """A field lifted with one encoder queried with another, or a field that no longer fits the map."""


class RendererUnavailableError(LiftingError):
    """The per-pixel contributions renderer (``shared.render``) is not available."""
