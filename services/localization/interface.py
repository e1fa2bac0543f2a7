"""What every goal localizer is: :class:`Localizer` ``.localize(goal) -> Estimate``.

:class:`Estimate` and :class:`CandidateScore` are built with keywords only. :class:`Timer` collects
the per-stage wall-clock timings every localizer reports.
"""

from __future__ import annotations

import abc
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.localization.errors import LocalizationError
from shared.geometry import matrix_to_pose


class UnknownMethodError(LocalizationError):
    """A method name that is not in the method table (``methods.METHODS``)."""

    code = "unknown_method"


@dataclass(kw_only=True)
class CandidateScore:
    """One candidate region of an estimate: where it is (world, m), its size, its scores."""

    region_id: int
    centroid: np.ndarray  # [3] world (m)
    extent: np.ndarray  # [3] box size (m)
    n_gaussians: int
    semantic_score: float
    #: the selection pass's score (share or share x prior); None when no pass scored it
    geometric_score: float | None = None
    #: the category whose global scoring found the region (open selection; ``None`` for a peak region
    #: and on the paper's path, where it is the estimate's category)
    category: str | None = None
    kind: str = "semantic"  # "semantic" | "peak"

    def to_dict(self) -> dict:
        return {"region_id": int(self.region_id), "centroid": [float(v) for v in self.centroid],
                "extent": [float(v) for v in self.extent], "n_gaussians": int(self.n_gaussians),
                "semantic_score": float(self.semantic_score),
                "geometric_score": None if self.geometric_score is None else float(self.geometric_score),
                "category": self.category, "kind": self.kind}


@dataclass(kw_only=True)
class Estimate:
    """A localization result: ``world_from_camera`` (4x4, OpenCV optical) of the goal camera, the
    target object's world position (m), a confidence in [0, 1], the chosen region and the candidates."""

    method: str
    category: str
    world_from_camera: np.ndarray
    target_position: np.ndarray
    confidence: float
    region_id: int | None = None
    candidates: list[CandidateScore] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)
    compute: dict[str, float] = field(default_factory=dict)  # work per goal (rays scored, views matched, ...)
    details: dict[str, Any] = field(default_factory=dict)
    # per-Gaussian scores [N] of this goal (for the score pictures); not serialised
    semantic_scores: np.ndarray | None = None
    geometric_scores: np.ndarray | None = None
    # what the pose came from (goal pixels [P, 2], world points [P, 3], confidence [P]); not serialised:
    # the focal search and the confidence model read it
    correspondences: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    # the goal image's global descriptor (backbone.Patches.descriptor) when a stage computed it; not serialised
    goal_descriptor: np.ndarray | None = None

    @property
    def position(self) -> np.ndarray:
        return np.asarray(self.world_from_camera, np.float64)[:3, 3]

    def to_dict(self) -> dict:
        p, q = matrix_to_pose(self.world_from_camera)
        return {"method": self.method, "category": self.category,
                "goal_camera": {"position": [float(v) for v in p], "orientation_xyzw": [float(v) for v in q],
                                "world_from_camera": np.asarray(self.world_from_camera, float).tolist()},
                "target_position": [float(v) for v in self.target_position], "confidence": float(self.confidence),
                "region_id": None if self.region_id is None else int(self.region_id),
                "candidates": [c.to_dict() for c in self.candidates],
                "timings_ms": {k: round(float(v), 3) for k, v in self.timings_ms.items()},
                "compute": dict(self.compute), "details": jsonable(self.details)}


def jsonable(x):
    """``x`` with numpy arrays and scalars turned into lists and Python numbers (dict keys into str)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    return x


class Timer:
    """Per-stage wall-clock timings in ms."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}
        self._t0 = time.perf_counter()

    @contextmanager
    def stage(self, name: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.ms[name] = self.ms.get(name, 0.0) + (time.perf_counter() - t) * 1e3

    def total(self) -> dict[str, float]:
        out = dict(self.ms)
        out["total"] = (time.perf_counter() - self._t0) * 1e3
        return out


class Localizer(abc.ABC):
    """Localizes a goal image in one map."""

    method: str = "abstract"

    @abc.abstractmethod
    def localize(self, goal_rgb: np.ndarray, category: str | None = None, robot_pose=None,
                 hfov_deg: float | None = None, *, oracle_position=None) -> Estimate:
        """The goal camera's pose and the target's position (see :class:`Estimate`). ``goal_rgb``
        [H, W, 3] uint8; ``category`` the caller's (None: the localizer decides); ``robot_pose`` a 4x4
        world_from_base or (x, y[, yaw]); ``hfov_deg`` the goal image's horizontal field of view;
        ``oracle_position`` [3] world (evaluation only: ``gt_region``)."""
