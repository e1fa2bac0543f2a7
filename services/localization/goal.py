"""The goal's inputs as every localizer reads them: intrinsics from the field of view, the robot's floor
position, the goal's category (the caller's or the encoder's classification)."""

from __future__ import annotations

import numpy as np

from services.localization.errors import InvalidInputError, UnknownCategoryError
from shared.encoders.errors import EncoderError
from shared.encoders.errors import UnknownCategoryError as EncoderUnknownCategory
from shared.geometry import intrinsics_from_hfov

#: default goal-image field of view when the caller gives none (the middle of IIN's 60-120 deg)
DEFAULT_HFOV_DEG = 90.0


def goal_intrinsics(rgb: np.ndarray, hfov_deg: float | None) -> np.ndarray:
    """3x3 K of the goal image ``rgb`` [H, W, 3] with horizontal field of view ``hfov_deg`` (deg; None:
    :data:`DEFAULT_HFOV_DEG`)."""
    h, w = rgb.shape[:2]
    try:
        hf = DEFAULT_HFOV_DEG if hfov_deg is None else float(np.asarray(hfov_deg, np.float64).reshape(()))
    except (TypeError, ValueError):
        raise InvalidInputError(f"hfov_deg must be one number (degrees), got {hfov_deg!r}") from None
    if not (0.0 < hf < 180.0):
        raise InvalidInputError(f"hfov_deg must be in (0, 180), got {hfov_deg}")
    return intrinsics_from_hfov(w, h, hf)


def robot_xy(robot_pose) -> np.ndarray | None:
    """The robot's floor position [2] (world, m) from ``robot_pose``: a 4x4 world_from_base / camera
    matrix, a ``shared.messages.Pose``, or (x, y[, yaw]) / (x, y, z)."""
    if robot_pose is None:
        return None
    if hasattr(robot_pose, "matrix") and callable(robot_pose.matrix):  # a shared.messages.Pose
        robot_pose = robot_pose.matrix()
    try:
        a = np.asarray(robot_pose, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"robot_pose must be a 4x4 matrix or (x, y[, yaw]), got {type(robot_pose).__name__}") from None
    if a.shape == (4, 4):
        xy = a[:2, 3]
    elif a.ndim == 1 and a.size in (2, 3):
        xy = a[:2]
    else:
        raise InvalidInputError(f"robot_pose must be a 4x4 matrix or (x, y[, yaw]), got shape {a.shape}")
    if not np.all(np.isfinite(xy)):
        raise InvalidInputError("robot_pose is not finite")
    return xy


def goal_classification(encoder, rgb: np.ndarray, category: str | None):
    """The goal image's :class:`~shared.encoders.base.Classification`: the caller's category (source
    ``"caller"``), else the encoder's classification (its probabilities over the vocabulary)."""
    try:
        return encoder.goal_category(rgb, category)
    except EncoderUnknownCategory as exc:
        raise UnknownCategoryError(str(exc)) from None
    except EncoderError as exc:
        if category is None:
            raise InvalidInputError(f"the goal image's category cannot be determined ({exc}); pass category=") from None
        raise


def goal_category(encoder, rgb: np.ndarray, category: str | None) -> tuple[str, str]:
    """(category, source) of a goal image: the caller's, else the encoder's classification."""
    c = goal_classification(encoder, rgb, category)
    return c.category, c.source
