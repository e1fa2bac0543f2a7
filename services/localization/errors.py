"""Typed errors of the localization service.

Every error carries a stable ``code`` (what the Zenoh node puts in its error reply and the CLI prints)
and a human-readable reason. They subclass :class:`ValueError` so that plain callers can catch them
without importing this module.
"""

from __future__ import annotations


class LocalizationError(ValueError):
    """Base class; ``code`` names the failure for machines, ``str(err)`` explains it to people."""

    code = "localization_error"

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


class InvalidInputError(LocalizationError):
    """An argument has the wrong shape, dtype or a non-finite value."""

    code = "invalid_input"


class DegenerateRaysError(LocalizationError):
    """The rays given to the line intersection do not determine a point (too few or all parallel)."""

    code = "degenerate_rays"


class NoMapError(LocalizationError):
    """There is no map (directory missing, or no Gaussians in it)."""

    code = "no_map"


class NotLiftedError(LocalizationError):
    """The map has no per-Gaussian features yet (run ``gsm map lift``)."""

    code = "not_lifted"


class NotTrainedError(LocalizationError):
    """The map has no trained scorer yet (run ``gsm map train``)."""

    code = "not_trained"


class UnknownCategoryError(LocalizationError):
    """The requested category is not in the encoder's vocabulary."""

    code = "unknown_category"


class UnreadableImageError(LocalizationError):
    """The goal image cannot be decoded or has an unusable size."""

    code = "unreadable_image"


class TrainingStopped(Exception):
    """The caller asked a training to stop (its ``should_stop`` said so); nothing is persisted."""


class NoCandidatesError(LocalizationError):
    """Global scoring found no region of the requested category."""

    code = "no_candidates"
