"""Typed errors of the image encoders (every one carries a human-readable reason)."""

from __future__ import annotations


class EncoderError(RuntimeError):
    """Base class of every encoder error."""


class EncoderUnavailableError(EncoderError):
    """The configured encoder cannot be built (missing weights, missing package, bad directory).

    ``setting`` names the environment variable / settings field to change.
    """

    def __init__(self, reason: str, setting: str | None = None):
        self.reason = reason
        self.setting = setting
        msg = reason if setting is None else f"{reason} (change the setting {setting})"
        super().__init__(msg)


class EncoderCapabilityError(EncoderError):
    """The encoder cannot do what was asked (e.g. a text query on DINOv2, which has no text tower)."""


class EncoderInputError(EncoderError, ValueError):
    """An image (or semantic image) with the wrong shape, dtype or value range."""


class UnknownCategoryError(EncoderError, KeyError):
    """A category that the encoder's vocabulary / class mapping does not know."""

    def __init__(self, category: str, known: list[str] | tuple[str, ...]):
        self.category = category
        self.known = list(known)
        super().__init__(f"unknown category {category!r}; known: {', '.join(self.known)}")

    def __str__(self) -> str:  # KeyError would repr() the message
        return self.args[0]


class EncoderMismatchError(EncoderError):
    """Features made by one encoder compared with a query or features of another."""
