"""A small analytic RGB-D scene (a textured box room with box furniture), ray-cast exactly.

Used by the mapping tests and by ``gsm map bench`` when no recording is given: the geometry is
known in closed form, so seeding and depth accuracy can be checked against the truth.
World REP-103 (z up, floor z = 0); cameras optical.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shared.geometry import camera_pose_from_base, intrinsics_from_hfov

from .frames import MapFrame


@dataclass
class Box:
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    color: tuple[float, float, float]
    period: float = 0.25


@dataclass
class BoxRoom:
    """Room interior [lo, hi] (seen from inside) and solid boxes inside it (seen from outside)."""

    lo: tuple[float, float, float] = (-2.5, -2.0, 0.0)
    hi: tuple[float, float, float] = (2.5, 2.0, 2.5)
    boxes: list[Box] = field(default_factory=lambda: [
        Box((0.8, -1.2, 0.0), (1.6, -0.4, 0.8), (0.8, 0.3, 0.2), 0.2),
        Box((-1.8, 0.6, 0.0), (-1.0, 1.6, 0.5), (0.2, 0.5, 0.8), 0.3),
    ])


def _texture(p: np.ndarray, face: np.ndarray, base: np.ndarray, period: np.ndarray) -> np.ndarray:
    """Colour of world points p (N,3) on faces (N,) with base colours (N,3): checker + stripes."""
    c = np.floor(p / period[:, None]).astype(np.int64)
    checker = ((c[:, 0] + c[:, 1] + c[:, 2]) & 1).astype(np.float64)
    stripes = 0.5 + 0.5 * np.sin(p @ np.array([7.0, 5.0, 11.0]) + face * 1.3)
    shade = 0.55 + 0.25 * checker + 0.2 * stripes
    return np.clip(base * shade[:, None] + 0.1 * (face[:, None] % 3 == np.arange(3)), 0.0, 1.0)


def render_room(room: BoxRoom, world_from_camera: np.ndarray, K: np.ndarray, width: int, height: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """(rgb uint8 HxWx3, depth float32 HxW z-metres) of the room from an optical camera."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    dc = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    R, o = world_from_camera[:3, :3], world_from_camera[:3, 3]
    d = dc @ R.T  # not unit: t is then z-depth
    n = d.shape[0]
    best = np.full(n, np.inf)
    face = np.zeros(n, np.int64)
    base = np.zeros((n, 3))
    period = np.full(n, 0.5)
    lo, hi = np.array(room.lo), np.array(room.hi)
    with np.errstate(divide="ignore", invalid="ignore"):
        # interior walls: exit distance along each axis
        for ax in range(3):
            t_hi = (hi[ax] - o[ax]) / d[:, ax]
            t_lo = (lo[ax] - o[ax]) / d[:, ax]
            t = np.where(d[:, ax] > 0, t_hi, t_lo)
            upd = (t > 0) & (t < best)
            best[upd] = t[upd]
            f = 2 * ax + (d[:, ax] > 0).astype(np.int64)
            face[upd] = f[upd]
        wall_cols = np.array([[0.85, 0.8, 0.7], [0.7, 0.8, 0.85], [0.8, 0.75, 0.8], [0.75, 0.85, 0.7],
                              [0.6, 0.45, 0.3], [0.9, 0.9, 0.9]])
        base[:] = wall_cols[face]
        for bi, b in enumerate(room.boxes):
            blo, bhi = np.array(b.lo), np.array(b.hi)
            t1 = (blo - o) / d
            t2 = (bhi - o) / d
            tmin = np.nanmax(np.minimum(t1, t2), axis=1)
            tmax = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (tmax >= tmin) & (tmin > 0) & (tmin < best)
            best[hit] = tmin[hit]
            face[hit] = 10 + bi
            base[hit] = b.color
            period[hit] = b.period
    p = o + d * best[:, None]
    rgb = _texture(p, face, base, period)
    depth = best.reshape(height, width).astype(np.float32)
    depth[~np.isfinite(depth)] = 0
    return (rgb.reshape(height, width, 3) * 255 + 0.5).astype(np.uint8), depth


def room_trajectory(n_frames: int, room: BoxRoom | None = None, camera_height: float = 1.2,
                    radius: float = 0.9, turns: float = 1.0, pitch: float = 0.25) -> list[np.ndarray]:
    """Camera poses (world_from_camera, optical) walking a circle in the room and looking outwards."""
    poses = []
    for i in range(n_frames):
        a = 2 * np.pi * turns * i / max(n_frames, 1)
        x, y = radius * np.cos(a), 0.6 * radius * np.sin(a)
        yaw = a + 0.6 * np.sin(3 * a)
        poses.append(camera_pose_from_base(x, y, yaw, camera_height, pitch=pitch))
    return poses


def room_frames(n_frames: int, width: int = 160, height: int = 120, hfov_deg: float = 70.0,
                room: BoxRoom | None = None, start_ns: int = 1_000_000_000, **traj) -> list[MapFrame]:
    room = room or BoxRoom()
    K = intrinsics_from_hfov(width, height, hfov_deg)
    out = []
    for i, T in enumerate(room_trajectory(n_frames, room, **traj)):
        rgb, depth = render_room(room, T, K, width, height)
        out.append(MapFrame(rgb, depth, K.copy(), T, start_ns + i * 100_000_000, i))
    return out
