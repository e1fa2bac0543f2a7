import cv2
import numpy as np

from services.mapping.config import SeedingConfig
from services.mapping.seeding import edge_mask, quats_z_to, seed_gaussians
from services.mapping.synthetic import BoxRoom, render_room
from shared.gaussians import quat_wxyz_to_rotmat
from shared.geometry import intrinsics_from_hfov, look_at
from shared.render import render_numpy

W, H = 96, 72
K = intrinsics_from_hfov(W, H, 70)


def surface_distance(room: BoxRoom, p: np.ndarray) -> np.ndarray:
    """Distance of points to the nearest surface of the room (walls or box faces)."""
    lo, hi = np.array(room.lo), np.array(room.hi)
    d = np.minimum(np.abs(p - lo), np.abs(p - hi)).min(axis=1)
    for b in room.boxes:
        blo, bhi = np.array(b.lo), np.array(b.hi)
        inside = np.all((p >= blo - 1e-3) & (p <= bhi + 1e-3), axis=1)
        db = np.minimum(np.abs(p - blo), np.abs(p - bhi)).min(axis=1)
        d = np.where(inside, np.minimum(d, db), d)
    return d


def test_seeds_lie_on_the_known_surfaces_and_render_its_depth():
    room = BoxRoom()
    # a box face-on in front of a wall, and an oblique view of floor, walls and a box
    for T, tol_mean in [(look_at([0, -0.8, 0.4], [2.5, -0.8, 0.4]), 0.01), (look_at([0, 0, 1.2], [2.5, -0.8, 0.4]), 0.015)]:
        rgb, depth = render_room(room, T, K, W, H)
        g = seed_gaussians(rgb, depth, K, T, SeedingConfig())
        assert len(g) > (W * H) // 4
        assert np.all(surface_distance(room, g.means.astype(np.float64)) < 1e-3)
        _, d, a = render_numpy(g, T, K, W, H)
        # away from depth discontinuities (3 px), the rendered depth is the true depth
        interior = (cv2.dilate(depth, np.ones((7, 7))) - cv2.erode(depth, np.ones((7, 7)))) < 0.1 * depth + 0.02
        v = interior & (a > 0.5)
        assert v.mean() > 0.6 and a.mean() > 0.9
        err = np.abs(d - depth)[v]
        assert np.median(err) < 0.01 and err.mean() < tol_mean, (np.median(err), err.mean())


def test_frontal_plane_depth_under_1cm():
    room = BoxRoom(hi=(2.5, 2.0, 3.0), boxes=[])  # tall: no ceiling crease in view
    T = look_at([0, 0, 1.5], [2.5, 0, 1.5])  # straight at the x = 2.5 wall, 2.5 m away
    rgb, depth = render_room(room, T, K, W, H)
    g = seed_gaussians(rgb, depth, K, T, SeedingConfig())
    _, d, a = render_numpy(g, T, K, W, H)
    inner = np.zeros_like(a, bool)
    inner[4:-4, 4:-4] = True
    assert np.abs(d - depth)[inner].max() < 0.01


def test_orientation_scale_and_edges():
    n = np.array([[0, 0, 1.0], [1, 0, 0], [0, -1, 0], [0, 0, -1]])
    R = quat_wxyz_to_rotmat(quats_z_to(n))
    np.testing.assert_allclose(R[:, :, 2], n, atol=1e-9)
    rgb = np.zeros((20, 20, 3), np.uint8)
    rgb[:, 10:] = 255
    e = edge_mask(rgb, np.ones((20, 20), bool), 0.5)
    assert e[:, 9:11].all() and not e[:, :7].any()
    # mask restricts; scales within bounds
    room = BoxRoom()
    T = look_at([0, 0, 1.2], [2.5, 0, 1.0])
    rgb, depth = render_room(room, T, K, W, H)
    m = np.zeros((H, W), bool)
    m[:, : W // 2] = True
    cfg = SeedingConfig()
    g = seed_gaussians(rgb, depth, K, T, cfg, mask=m, first_id=100, source=3)
    uv = (g.means - T[:3, 3]) @ T[:3, :3]
    u = K[0, 0] * uv[:, 0] / uv[:, 2] + K[0, 2]
    assert np.all(u < W // 2 + 0.5)
    s = g.scales()
    assert s[:, :2].min() >= cfg.min_scale_m * cfg.scale_factor * 0.999 and s.max() <= cfg.max_scale_m * 1.001
    assert g.ids[0] == 100 and np.all(g.extra["source"] == 3)
