"""Rigid-body geometry in the project's conventions.

Conventions (``../shared/notes/ecosystem.md``):

* World frame REP-103: x forward, y left, z up, metres. Generated scenes have their floor at z = 0.
* Camera frames are *optical* (OpenCV): x right, y down, z forward.
* Transforms are 4x4 float64 matrices named by direction: ``world_from_camera`` maps camera-frame
  points into the world; ``camera_from_world = se3_inverse(world_from_camera)``.
* Quaternions are ``[x, y, z, w]`` everywhere in our APIs and on the wire; the 3DGS PLY and gsplat use
  ``[w, x, y, z]`` and convert through :func:`quat_xyzw_to_wxyz` / :func:`quat_wxyz_to_xyzw` only.
* Habitat's world is y-up (x right, y up, z backward: -z is Habitat's forward). It is converted here and
  only here.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

ArrayLike = np.ndarray | Sequence[float]


# --------------------------------------------------------------------------------------------- quaternions
def _as_quat(q: ArrayLike) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"quaternion must have 4 components, got shape {q.shape}")
    return q


def quat_normalize(q: ArrayLike) -> np.ndarray:
    """Unit quaternion(s) ``[..., 4]``; raises on a zero or non-finite quaternion."""
    q = _as_quat(q)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(n < 1e-12):
        raise ValueError("quaternion is zero or not finite")
    return q / n


def quat_xyzw_to_wxyz(q: ArrayLike) -> np.ndarray:
    """``[..., x, y, z, w] -> [..., w, x, y, z]`` (the 3DGS PLY / gsplat order)."""
    q = _as_quat(q)
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def quat_wxyz_to_xyzw(q: ArrayLike) -> np.ndarray:
    """``[..., w, x, y, z] -> [..., x, y, z, w]``."""
    q = _as_quat(q)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def quat_xyzw_to_rotmat(q: ArrayLike) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` of quaternions ``[..., 4]`` (x, y, z, w; normalised first)."""
    x, y, z, w = np.moveaxis(quat_normalize(q), -1, 0)
    r = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return r.reshape(r.shape[:-1] + (3, 3))


def rotmat_to_quat_xyzw(R: ArrayLike) -> np.ndarray:
    """Unit quaternions ``[..., 4]`` (x, y, z, w) with ``w >= 0`` of rotation matrices ``[..., 3, 3]``.

    Shepperd's method: pick the largest of the four diagonal combinations for numerical stability.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrix must be 3x3, got shape {R.shape}")
    m = R.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = np.argmax(cand, axis=1)
    for i in range(m.shape[0]):
        a = m[i]
        if k[i] == 0:
            s = 2.0 * np.sqrt(max(1.0 + tr[i], 1e-300))
            out[i] = [(a[2, 1] - a[1, 2]) / s, (a[0, 2] - a[2, 0]) / s, (a[1, 0] - a[0, 1]) / s, 0.25 * s]
        elif k[i] == 1:
            s = 2.0 * np.sqrt(max(1.0 + a[0, 0] - a[1, 1] - a[2, 2], 1e-300))
            out[i] = [0.25 * s, (a[0, 1] + a[1, 0]) / s, (a[0, 2] + a[2, 0]) / s, (a[2, 1] - a[1, 2]) / s]
        elif k[i] == 2:
            s = 2.0 * np.sqrt(max(1.0 + a[1, 1] - a[0, 0] - a[2, 2], 1e-300))
            out[i] = [(a[0, 1] + a[1, 0]) / s, 0.25 * s, (a[1, 2] + a[2, 1]) / s, (a[0, 2] - a[2, 0]) / s]
        else:
            s = 2.0 * np.sqrt(max(1.0 + a[2, 2] - a[0, 0] - a[1, 1], 1e-300))
            out[i] = [(a[0, 2] + a[2, 0]) / s, (a[1, 2] + a[2, 1]) / s, 0.25 * s, (a[1, 0] - a[0, 1]) / s]
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    out[out[:, 3] < 0] *= -1.0
    return out.reshape(R.shape[:-2] + (4,))


def quat_slerp_xyzw(qa: ArrayLike, qb: ArrayLike, s: float) -> np.ndarray:
    """Spherical-linear interpolation between unit xyzw quaternions ``(4,)`` at ``s`` in [0, 1] (the
    shorter arc; linear, renormalised, when they are nearly equal)."""
    qa, qb = quat_normalize(qa), quat_normalize(qb)
    if qa @ qb < 0:
        qb = -qb
    dot = float(np.clip(qa @ qb, -1.0, 1.0))
    if dot > 0.9995:
        q = (1 - s) * qa + s * qb
    else:
        th = np.arccos(dot)
        q = (np.sin((1 - s) * th) * qa + np.sin(s * th) * qb) / np.sin(th)
    return q / np.linalg.norm(q)


def quat_angle_deg(q1: ArrayLike, q2: ArrayLike) -> np.ndarray:
    """Geodesic angle in degrees between two (sets of) xyzw quaternions."""
    d = np.abs(np.sum(quat_normalize(q1) * quat_normalize(q2), axis=-1))
    return np.degrees(2.0 * np.arccos(np.clip(d, 0.0, 1.0)))


def rotation_angle_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    """Angle in degrees of the relative rotation ``R1^T R2``."""
    c = (np.trace(np.asarray(R1).T @ np.asarray(R2)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


# ------------------------------------------------------------------------------------------------- SE(3)
def is_rotation(R: ArrayLike, atol: float = 1e-5) -> bool:
    """True if ``R`` (3x3) is finite, orthonormal within ``atol`` and has determinant +1."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        return False
    return bool(np.allclose(R.T @ R, np.eye(3), atol=atol) and abs(np.linalg.det(R) - 1.0) < atol * 10)


def cross3(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """``a x b`` of two 3-vectors ``[3]``. For single vectors in inner loops: ``np.cross`` costs ~20 us a
    call in axis handling (the level-camera solver's Jacobian takes four a step)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def make_se3(R: ArrayLike, t: ArrayLike) -> np.ndarray:
    """4x4 transform from rotation ``R`` (3x3) and translation ``t`` (3,)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def se3_inverse(T: ArrayLike) -> np.ndarray:
    """Inverse of a rigid transform (4x4), using ``R^T`` rather than a general matrix inverse."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    return make_se3(R.T, -R.T @ t)


def transform_points(T: ArrayLike, pts: ArrayLike) -> np.ndarray:
    """Apply the 4x4 transform ``T`` to points ``[N, 3]`` (or ``[..., 3]``)."""
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(pts, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def pose_to_matrix(position: ArrayLike, quat_xyzw: ArrayLike) -> np.ndarray:
    """4x4 transform of a position (3,) and an xyzw quaternion (4,)."""
    return make_se3(quat_xyzw_to_rotmat(quat_xyzw), position)


def matrix_to_pose(T: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """``(position (3,), quat_xyzw (4,))`` of a 4x4 rigid transform."""
    T = np.asarray(T, dtype=np.float64)
    return T[:3, 3].copy(), rotmat_to_quat_xyzw(T[:3, :3])


def orthonormalize(R: ArrayLike) -> np.ndarray:
    """Nearest rotation matrix (SVD), for inputs that drifted (e.g. 7-Scenes' det ~0.9998 poses)."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


# ------------------------------------------------------------------------------------- Habitat y-up edge
# Habitat world: x right, y up, z backward (agent forward is -z). REP-103: x forward, y left, z up.
# A Habitat point (xh, yh, zh) is the REP-103 point (x = -zh, y = -xh, z = yh).
REP103_FROM_HABITAT = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
HABITAT_FROM_REP103 = REP103_FROM_HABITAT.T.copy()


def habitat_to_rep103_points(p: ArrayLike) -> np.ndarray:
    """Points ``[..., 3]`` from Habitat's y-up world to REP-103."""
    return np.asarray(p, dtype=np.float64) @ REP103_FROM_HABITAT.T


def rep103_to_habitat_points(p: ArrayLike) -> np.ndarray:
    """Points ``[..., 3]`` from REP-103 to Habitat's y-up world."""
    return np.asarray(p, dtype=np.float64) @ HABITAT_FROM_REP103.T


def habitat_to_rep103_matrix(T: ArrayLike) -> np.ndarray:
    """Change the *world* frame of a ``world_from_X`` transform from Habitat to REP-103.

    Only the world side is converted; the body frame X keeps its own axes.
    """
    C = make_se3(REP103_FROM_HABITAT, np.zeros(3))
    return C @ np.asarray(T, dtype=np.float64)


def rep103_to_habitat_matrix(T: ArrayLike) -> np.ndarray:
    """Inverse of :func:`habitat_to_rep103_matrix`."""
    C = make_se3(HABITAT_FROM_REP103, np.zeros(3))
    return C @ np.asarray(T, dtype=np.float64)


# Habitat's agent body frame: x right, y up, z backward; ours (REP-103 base_link): x fwd, y left, z up.
# With the world converted by REP103_FROM_HABITAT, an agent rotation q_h (habitat world from habitat body)
# becomes REP103_FROM_HABITAT @ R_h @ HABITAT_FROM_REP103 (rep world from rep body).
def habitat_to_rep103_quat_xyzw(q: ArrayLike) -> np.ndarray:
    """Agent orientation from Habitat (y-up world and body) to REP-103 (z-up world, x-forward body)."""
    R = quat_xyzw_to_rotmat(q)
    return rotmat_to_quat_xyzw(REP103_FROM_HABITAT @ R @ HABITAT_FROM_REP103)


def rep103_to_habitat_quat_xyzw(q: ArrayLike) -> np.ndarray:
    """Inverse of :func:`habitat_to_rep103_quat_xyzw`."""
    R = quat_xyzw_to_rotmat(q)
    return rotmat_to_quat_xyzw(HABITAT_FROM_REP103 @ R @ REP103_FROM_HABITAT)


def yaw_from_quat_xyzw(q: ArrayLike) -> float:
    """Heading (rotation about world z, radians) of a REP-103 body orientation."""
    R = quat_xyzw_to_rotmat(q)
    return float(np.arctan2(R[1, 0], R[0, 0]))


def quat_xyzw_from_yaw(yaw: float) -> np.ndarray:
    """xyzw quaternion of a rotation by ``yaw`` radians about world z."""
    return np.array([0.0, 0.0, np.sin(yaw / 2.0), np.cos(yaw / 2.0)])


# ----------------------------------------------------------------------------------------- camera frames
# Columns are the optical axes expressed in the body frame (x fwd, y left, z up): optical x (right) is
# body -y, optical y (down) is body -z, optical z (forward) is body x. This matrix maps optical -> body;
# OPTICAL_FROM_BODY is its transpose (maps body vectors into the optical frame).
BODY_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
OPTICAL_FROM_BODY = BODY_FROM_OPTICAL.T.copy()


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> np.ndarray:
    """``world_from_camera`` (optical) of a camera at ``eye`` looking at ``target`` with ``up`` roughly up."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    n = np.linalg.norm(z)
    if n < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    z /= n
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_se3(np.stack([x, y, z], axis=1), eye)


def camera_pose_from_base(
    x: float, y: float, yaw: float, camera_height: float, pitch: float = 0.0
) -> np.ndarray:
    """``world_from_camera`` (optical) of a camera on a robot at ``(x, y)`` on the floor (z = 0).

    ``yaw`` (radians) turns about world z (0 looks along +x); ``pitch`` (radians) tilts the camera,
    positive looks up. The camera sits ``camera_height`` metres above the floor.
    """
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    R_yaw = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    # Pitch about body y (left axis): positive pitch raises the forward axis (a rotation by -pitch).
    R_pitch = np.array([[cp, 0.0, -sp], [0.0, 1.0, 0.0], [sp, 0.0, cp]])
    R = R_yaw @ R_pitch @ BODY_FROM_OPTICAL
    return make_se3(R, [x, y, camera_height])


def intrinsics_from_hfov(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """Pinhole K (3x3) with square pixels and the principal point at the image centre."""
    if not (0.0 < hfov_deg < 180.0):
        raise ValueError(f"hfov must lie in (0, 180) degrees, got {hfov_deg}")
    f = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def scaled_K(K: ArrayLike, width: int, height: int, w: int, h: int) -> np.ndarray:
    """Intrinsics ``K`` of a ``width x height`` camera for the same camera at ``w x h`` (pixel centres
    at integer coordinates, OpenCV)."""
    K = np.asarray(K, dtype=np.float64)
    sx, sy = w / width, h / height
    out = K.copy()
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


def backproject_depth(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame (optical) points ``[H, W, 3]`` of a z-depth image ``[H, W]`` in metres.

    Pixel (u, v) has its centre at integer coordinates (OpenCV). Invalid depth (<= 0 or NaN) gives NaN.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be HxW, got shape {depth.shape}")
    H, W = depth.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    z = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan)
    return np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=-1)


def project_points(K: np.ndarray, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``[N, 2]`` (u, v) and depths ``[N]`` of camera-frame points ``[N, 3]``.

    Points at or behind the camera (z <= 0) get NaN pixel coordinates.
    """
    p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]], axis=1)
    uv[z <= 0] = np.nan
    return uv, z
