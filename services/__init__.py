"""GauScoreMap's services: one package per service (``services/<name>/``), found by their folders."""

from __future__ import annotations

import pkgutil
from pathlib import Path


def service_names() -> list[str]:
    """Service folders under ``services/`` (each a package)."""
    return sorted(m.name for m in pkgutil.iter_modules(__path__) if m.ispkg)


def has_module(service: str, module: str) -> bool:
    """Whether ``services/<service>/<module>.py`` exists (``node``, ``cli``, ``config``)."""
    return (Path(__path__[0]) / service / f"{module}.py").exists()
