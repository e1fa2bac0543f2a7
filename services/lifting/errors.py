"""Typed errors of the lifting service. The lifted field's own errors live with its format
(``shared.field``), which localization reads too; lifting raises and catches them under these names."""

from __future__ import annotations

from shared.field import FieldError, FieldFormatError, FieldInputError, FieldMismatchError, FieldNotFoundError

__all__ = ["FieldFormatError", "FieldMismatchError", "FieldNotFoundError", "LiftInputError", "LiftingError",
           "RendererUnavailableError"]

#: every lifting error, the field's included
LiftingError = FieldError
#: contributions, features or Gaussian ids that do not fit together (the message says how)
LiftInputError = FieldInputError


class RendererUnavailableError(LiftingError):
    """The per-pixel contributions renderer (``shared.render``) is not available."""
