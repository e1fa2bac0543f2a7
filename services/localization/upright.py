"""Upright goal cameras: PnP with the roll fixed at zero.

Image goals are photos: taken upright (the camera's x axis is horizontal; Instance ImageNav's goal
cameras have no roll, and neither does a handheld or robot camera held level), at a height a person
or a robot holds a camera (Instance ImageNav v3: 0.78-1.56 m above the floor). Free 6-DoF PnP on the
attention's coarse patch correspondences does not know either and, with a few wrong correspondences,
slides along its weakest direction: on a small generated home the wrong poses sat 0.5-0.8 m too low,
tilted up and rolled by up to 50 deg while every true goal camera had zero roll.

:func:`upright_refine` takes a PnP hypothesis, removes its roll and polishes the 5 remaining degrees
of freedom (position, yaw, pitch) by robust least squares on the correspondences; :func:`choose_pose`
says which of the two stands. A hard constraint would be wrong for cameras that do roll: on 7-Scenes
(handheld Kinect) the level pose kept 22-76 % of the free pose's inliers and the error went from
0.02 m to 0.59 m. So the level pose wins where it explains the correspondences nearly as well, or
where the free pose rolls further than a photo plausibly does. Fixing the roll also took most wrong
poses' heights back up; those left below the floor are mirror images in a planar object's surface,
which the height band of :func:`services.localization.pose.pnp_from_attention` handles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.localization.errors import InvalidInputError
from services.localization.rays import project_to_camera
from shared.geometry import cross3


@dataclass(frozen=True)
class UprightRule:
    """When the level (zero-roll) pose replaces the free PnP pose."""

    min_support: float = 0.8  # the level pose keeps at least this share of the free pose's inliers ...
    max_free_roll_deg: float = 25.0  # ... or the free pose rolls further than this


def choose_pose(T_free: np.ndarray, inliers_free: int, inliers_upright: int, min_inliers: int,
                rule: UprightRule) -> str:
    """Which pose stands: ``"upright"``, ``"free"`` or ``"neither"`` (the free pose ``T_free``,
    world_from_camera, rolls further than a photo plausibly does and no level pose has
    ``min_inliers``: the hypothesis is dropped)."""
    rolled = abs(roll_deg(np.asarray(T_free)[:3, :3])) > rule.max_free_roll_deg
    if inliers_upright >= min_inliers and (rolled or inliers_upright >= rule.min_support * max(1, inliers_free)):
        return "upright"
    return "neither" if rolled else "free"


def upright_rotation(yaw: float, pitch: float) -> np.ndarray:
    """world_from_camera rotation ``[3, 3]`` of an optical camera (x right, y down, z forward) with no
    roll, looking along ``(cos p cos y, cos p sin y, sin p)`` in a z-up world (radians)."""
    cp, sp, cy, sy = math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    f = np.array([cp * cy, cp * sy, sp])
    r = np.array([sy, -cy, 0.0])  # the camera's +x: horizontal, to the right of the view
    return np.stack([r, cross3(f, r), f], axis=1)


def yaw_pitch_of(R: np.ndarray) -> tuple[float, float]:
    """Yaw and pitch (radians) of a world_from_camera rotation's optical axis (its roll is dropped)."""
    f = np.asarray(R, np.float64)[:, 2]
    return math.atan2(f[1], f[0]), math.asin(float(np.clip(f[2], -1.0, 1.0)))


def roll_deg(R: np.ndarray) -> float:
    """Rotation (deg) about the optical axis away from level (0 = the camera's x axis horizontal and
    its y axis pointing down), from a world_from_camera rotation; any pitch."""
    R = np.asarray(R, np.float64)
    return math.degrees(math.atan2(-R[2, 0], -R[2, 1]))


_ANY = 1 << 30  # image size for projections that need no in-image test


def level_pose(p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = upright_rotation(p[3], p[4])
    T[:3, 3] = p[:3]
    return T


def project_with_jacobian(p: np.ndarray, X: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels ``uv [N, 2]``, depths ``z [N]`` and the Jacobian ``d uv / d p [N, 2, 5]`` of the points
    ``X [N, 3]`` seen by the upright camera ``p = (x, y, z, yaw, pitch)`` (:func:`upright_rotation`)."""
    cy, sy, cp, sp = math.cos(p[3]), math.sin(p[3]), math.cos(p[4]), math.sin(p[4])
    f = np.array([cp * cy, cp * sy, sp])
    r = np.array([sy, -cy, 0.0])
    d = cross3(f, r)
    f_y, f_p = np.array([-cp * sy, cp * cy, 0.0]), np.array([-sp * cy, -sp * sy, cp])
    r_y = np.array([cy, sy, 0.0])
    d_y, d_p = cross3(f_y, r) + cross3(f, r_y), cross3(f_p, r)
    Y = X - p[:3]
    xc, yc, zc = Y @ r, Y @ d, Y @ f
    fx, fy = K[0, 0], K[1, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = 1.0 / zc
        uv = np.stack([fx * xc * iz + K[0, 2], fy * yc * iz + K[1, 2]], axis=1)
        # derivatives of (xc, yc, zc) by the 5 parameters: [N, 3 coords, 5]
        dc = np.empty((len(X), 3, 5))
        dc[:, 0, :3], dc[:, 1, :3], dc[:, 2, :3] = -r, -d, -f
        dc[:, 0, 3], dc[:, 1, 3], dc[:, 2, 3] = Y @ r_y, Y @ d_y, Y @ f_y
        dc[:, 0, 4], dc[:, 1, 4], dc[:, 2, 4] = 0.0, Y @ d_p, Y @ f_p
        J = np.empty((len(X), 2, 5))
        J[:, 0] = fx * (dc[:, 0] - (xc * iz)[:, None] * dc[:, 2]) * iz[:, None]
        J[:, 1] = fy * (dc[:, 1] - (yc * iz)[:, None] * dc[:, 2]) * iz[:, None]
    return uv, zc, J


def upright_refine(T0: np.ndarray, X: np.ndarray, px: np.ndarray, K: np.ndarray, *, scale_px: float,
                   rounds: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Upright world_from_camera near hypothesis ``T0`` and its inlier indices into ``X``.

    ``X [N, 3]`` world points (m) seen at pixels ``px [N, 2]`` of a camera with intrinsics ``K``.
    The pose starts at ``T0``'s centre, yaw and pitch and minimises the Cauchy-robust reprojection
    error (scale ``scale_px``: ``sum s^2 log(1 + (r / s)^2)``) over those 5 degrees of freedom, with
    the projection's analytic Jacobian (:func:`project_with_jacobian`; a finite-difference one cost
    six residual evaluations per step); a point behind the camera costs a constant. The inliers
    (reprojection below ``scale_px``, in front of the camera) are re-selected and the pose polished
    ``rounds`` times."""
    from scipy.optimize import least_squares

    X = np.asarray(X, np.float64)
    px = np.asarray(px, np.float64)
    K = np.asarray(K, np.float64)
    if X.ndim != 2 or X.shape[1] != 3 or px.shape != (X.shape[0], 2) or X.shape[0] < 3:
        raise InvalidInputError(f"upright_refine needs >= 3 points [N, 3] with pixels [N, 2]; got {X.shape}, {px.shape}")
    s = float(scale_px)
    memo: dict = {}

    def project(p: np.ndarray, idx: np.ndarray):
        key = (p.tobytes(), id(idx))
        if memo.get("key") != key:
            memo["key"], memo["val"] = key, project_with_jacobian(p, X[idx], K)
        return memo["val"]

    def residuals(p: np.ndarray, idx: np.ndarray) -> np.ndarray:
        uv, z, _ = project(p, idx)
        r = (uv - px[idx]).ravel()
        front = np.repeat(z, 2) > 0.05
        return np.where(front, r, 10.0 * s)  # behind the camera: a constant large cost

    def jacobian(p: np.ndarray, idx: np.ndarray) -> np.ndarray:
        _, z, J = project(p, idx)
        J = J.reshape(-1, 5).copy()
        J[~(np.repeat(z, 2) > 0.05)] = 0.0
        return J

    def inliers(p: np.ndarray) -> np.ndarray:
        uv, z, _ = project_to_camera(X, level_pose(p), K, _ANY, _ANY)
        return np.flatnonzero((z > 0.05) & (np.linalg.norm(uv - px, axis=1) < s))

    yaw, pitch = yaw_pitch_of(np.asarray(T0)[:3, :3])
    p = np.array([*np.asarray(T0)[:3, 3], yaw, pitch], dtype=np.float64)
    idx = np.arange(len(X))
    for _ in range(max(1, rounds)):
        p = least_squares(residuals, p, jac=jacobian, args=(idx,), loss="cauchy", f_scale=s, max_nfev=200).x
        inl = inliers(p)
        if inl.size < 3:
            break
        idx = inl
    return level_pose(p), inliers(p)
