"""Furniture parts between points: rods, bars and swept profiles on a :class:`MeshBuilder`.

The primitives of :mod:`services.sim.mesh` are placed by centre and rotation; furniture is easier to
describe by where a part starts and ends (a leg from the floor to the seat, a tube from the seat to
the top of the back, a rocker along an arc). These helpers compute the rotation and call the
primitives. All points are in the object's frame (metres, +x front, +y left, +z up).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from services.sim.mesh import MeshBuilder

__all__ = ["frame_along", "rod", "bar", "sweep"]


def frame_along(direction, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """A rotation whose columns are (x', y', z'): x' along ``direction``, y' horizontal (perpendicular
    to x' and ``up``; any perpendicular when x' is vertical), z' = x' x y'."""
    x = np.asarray(direction, dtype=np.float64)
    n = float(np.linalg.norm(x))
    if n < 1e-12:
        raise ValueError("a part needs two distinct end points")
    x = x / n
    y = np.cross(np.asarray(up, dtype=np.float64), x)
    if np.linalg.norm(y) < 1e-9:  # vertical part: keep the world y axis
        y = np.array([0.0, 1.0, 0.0]) - x * x[1]
        if np.linalg.norm(y) < 1e-9:
            y = np.array([1.0, 0.0, 0.0])
    y = y / np.linalg.norm(y)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=1)


def rod(b: MeshBuilder, p0, p1, radius: float, material, segments: int = 8, radius_end: float | None = None,
        caps=(True, True)) -> None:
    """A round rod (cylinder, or frustum with ``radius_end``) from ``p0`` to ``p1``."""
    p0 = np.asarray(p0, dtype=np.float64)
    d = np.asarray(p1, dtype=np.float64) - p0
    L = float(np.linalg.norm(d))
    R = frame_along(d)
    # the cylinder grows along its local z: map local z onto the rod's direction
    Rc = np.stack([R[:, 1], R[:, 2], R[:, 0]], axis=1)
    b.cylinder(radius, L, p0, material, segments=segments, radius_top=radius_end, caps=caps, R=Rc)


def bar(b: MeshBuilder, p0, p1, width: float, thickness: float, material, up=(0.0, 0.0, 1.0),
        overshoot: float = 0.0) -> None:
    """A rectangular bar from ``p0`` to ``p1``: ``width`` across (horizontal where possible),
    ``thickness`` in the remaining direction; ``overshoot`` lengthens it at both ends (joints)."""
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    R = frame_along(p1 - p0, up)
    L = float(np.linalg.norm(p1 - p0)) + 2 * overshoot
    b.box((L, width, thickness), 0.5 * (p0 + p1), material, R=R)


def sweep(b: MeshBuilder, profile_xz: Sequence[Sequence[float]], width: float, thickness: float, material,
          y0: float = 0.0) -> None:
    """A thin shell along a side profile: consecutive points ``(x, z)`` joined by bars ``width``
    wide (along y, centred on ``y0``) and ``thickness`` thick; the joints overlap so that the
    shell has no gaps (a moulded seat, a curved back, a rocker)."""
    pts = np.asarray(profile_xz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
        raise ValueError("a profile needs at least two (x, z) points")
    for (x0, z0), (x1, z1) in zip(pts[:-1], pts[1:]):
        d = np.array([x1 - x0, 0.0, z1 - z0])
        L = float(np.linalg.norm(d))
        if L < 1e-6:
            continue
        # local y' is the world y (the shell's width), x' runs along the profile
        xa = d / L
        ya = np.array([0.0, 1.0, 0.0])
        za = np.cross(xa, ya)
        R = np.stack([xa, ya, za], axis=1)
        c = np.array([(x0 + x1) / 2, y0, (z0 + z1) / 2])
        b.box((L + thickness * 0.9, width, thickness), c, material, R=R)
