"""Fixtures of the planning tests: a known box scene rendered with open3d's raycaster, hand-made grids."""

from __future__ import annotations

import numpy as np
import pytest


def box_triangles(lo, hi):
    """Vertices [8, 3] and triangles [12, 3] of an axis-aligned box."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    V = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    # vertex index = 4*ix + 2*iy + iz
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    T = []
    for a, b, c, d in quads:
        T += [(a, b, c), (a, c, d)]
    return V, np.array(T)


class BoxScene:
    """A closed room (floor at ``floor_z``, walls, no ceiling) with axis-aligned boxes inside, and a
    pinhole depth camera that renders it exactly (open3d RaycastingScene)."""

    def __init__(self, room=(-2.0, -2.0, 2.0, 2.0), floor_z=0.0, boxes=(), wall_h=2.5):
        import open3d as o3d

        x0, y0, x1, y1 = room
        parts = [box_triangles((x0 - 1, y0 - 1, floor_z - 0.1), (x1 + 1, y1 + 1, floor_z))]
        t = 0.1
        parts += [
            box_triangles((x0 - t, y0 - t, floor_z), (x0, y1 + t, floor_z + wall_h)),
            box_triangles((x1, y0 - t, floor_z), (x1 + t, y1 + t, floor_z + wall_h)),
            box_triangles((x0, y0 - t, floor_z), (x1, y0, floor_z + wall_h)),
            box_triangles((x0, y1, floor_z), (x1, y1 + t, floor_z + wall_h)),
        ]
        self.boxes = [(np.asarray(lo, float), np.asarray(hi, float)) for lo, hi in boxes]
        parts += [box_triangles(lo, hi) for lo, hi in self.boxes]
        V, T, off = [], [], 0
        for v, tr in parts:
            V.append(v)
            T.append(tr + off)
            off += len(v)
        self.V = np.concatenate(V).astype(np.float32)
        self.T = np.concatenate(T).astype(np.uint32)
        self.rc = o3d.t.geometry.RaycastingScene()
        self.rc.add_triangles(o3d.core.Tensor(self.V), o3d.core.Tensor(self.T))
        self.room = room
        self.floor_z = floor_z

    def render_depth(self, K, width, height, world_from_camera, max_depth=np.inf):
        import open3d as o3d

        u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
        d = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
        d = (world_from_camera[:3, :3] @ d).T  # unit z in the camera frame: t_hit = z-depth
        rays = np.concatenate([np.broadcast_to(world_from_camera[:3, 3], d.shape), d], 1).astype(np.float32)
        t = self.rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        t = np.where(np.isfinite(t) & (t <= max_depth), t, 0.0)
        return t.reshape(height, width).astype(np.float32)


@pytest.fixture
def box_scene_factory():
    return BoxScene


BOX = (np.array([0.52, -0.31, 0.0]), np.array([1.03, 0.33, 0.6]))


def make_box_map(path, scene_cls=BoxScene):
    """A map directory of the box scene: 18 depth keyframes from three places and Gaussians on the
    box's vertical faces and the floor."""
    import math

    from shared.gaussians import GaussianMap
    from shared.geometry import camera_pose_from_base, intrinsics_from_hfov
    from shared.mapdir import MapDir

    scene = scene_cls(boxes=[BOX])
    md = MapDir.create(path)
    K = intrinsics_from_hfov(160, 120, 79.0)
    for i, (x, y) in enumerate([(-1.2, 0.0), (-1.0, 1.3), (1.6, -1.5)]):
        for yaw in np.radians(np.arange(0, 360, 60)):
            T = camera_pose_from_base(x, y, yaw, 1.31, math.radians(-25))
            d = scene.render_depth(K, 160, 120, T, max_depth=5.0)
            md.add_keyframe(np.zeros((120, 160, 3), np.uint8), d, K, T, stamp_ns=i)
    rng = np.random.default_rng(0)
    n = 3000
    lo, hi = BOX
    pts = lo + rng.random((n, 3)) * (hi - lo)
    ax = rng.integers(0, 2, n)
    side = rng.integers(0, 2, n)
    pts[np.arange(n), ax] = np.where(side == 1, hi[ax], lo[ax])  # on the four vertical faces
    fl = np.c_[rng.uniform(-2, 2, 5000), rng.uniform(-2, 2, 5000), np.zeros(5000)]
    g = GaussianMap.from_activated(np.r_[pts, fl], np.full((n + 5000, 3), 0.5),
                                   np.r_[np.full((n, 3), 0.015), np.tile([0.03, 0.03, 0.004], (5000, 1))], 0.85)
    md.save_gaussians(g)
    return md


@pytest.fixture
def box_map_factory():
    return make_box_map
