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


def test_seeds_are_denser_at_colour_edges():
    """A stride-2 grid everywhere, every pixel on the edge band: 4x the density there."""
    room = BoxRoom(hi=(2.5, 2.0, 3.0), boxes=[])
    T = look_at([0, 0, 1.5], [2.5, 0, 1.5])
    rgb, depth = render_room(room, T, K, W, H)
    rgb = np.full_like(rgb, 60)
    rgb[:, W // 2:] = 200  # one vertical colour edge on a flat wall
    cfg = SeedingConfig()
    g = seed_gaussians(rgb, depth, K, T, cfg, stride=2)
    uv = (g.means - T[:3, 3]) @ T[:3, :3]
    u = np.rint(K[0, 0] * uv[:, 0] / uv[:, 2] + K[0, 2]).astype(int)
    band = np.abs(u + 0.5 - W / 2) <= 1.0  # the two columns either side of the edge
    flat = np.abs(u - W / 4) <= 8
    dens_band = band.sum() / (2 * H)
    dens_flat = flat.sum() / (17 * H)
    assert 0.9 <= dens_band <= 1.0 and 0.2 <= dens_flat <= 0.3, (dens_band, dens_flat)
    # edge seeds keep their own pixel's colour, flat grid seeds the mean of their block
    col = g.colors()
    assert np.all(np.abs(col[band & (u < W // 2)] - 60 / 255) < 0.02)
    assert np.all(np.abs(col[band & (u >= W // 2)] - 200 / 255) < 0.02)


def test_isolated_seeds_are_pixel_sized_and_oblique_ones_stretched():
    """Scales come from the pixel footprint of the seed spacing: an isolated masked pixel does not
    grow to max_scale (it did with nearest-seed scales), and a floor seen at a grazing angle gets
    seeds elongated along the slope by ~1/cos(theta)."""
    room = BoxRoom()
    T = look_at([0, 0, 1.2], [2.5, 0, 0.0])
    w, h = 320, 240
    K = intrinsics_from_hfov(w, h, 70)
    rgb, depth = render_room(room, T, K, w, h)
    cfg = SeedingConfig()
    m = np.zeros((h, w), bool)
    m[::24, ::24] = True  # isolated pixels
    g = seed_gaussians(rgb, depth, K, T, cfg, mask=m, stride=2)
    assert len(g) > 10
    pc = (g.means.astype(np.float64) - T[:3, 3]) @ T[:3, :3]
    across = 2 * pc[:, 2] / K[0, 0]  # a stride-2 seed's footprint across the ray
    s = g.scales()
    np.testing.assert_allclose(s[:, 1], np.clip(cfg.footprint_factor * across, cfg.min_scale_m, cfg.max_scale_m),
                               rtol=1e-3)
    knn = seed_gaussians(rgb, depth, K, T, cfg.model_copy(update={"scale_from": "knn"}), mask=m, stride=2)
    assert np.median(knn.scales()[:, 0]) > 2 * np.median(s[:, 1]), (np.median(knn.scales()[:, 0]), np.median(s[:, 1]))
    # on the floor (z = 0): the long axis lies in the floor along the view direction, stretch ~ 1/cos
    R = quat_wxyz_to_rotmat(g.quats_wxyz.astype(np.float64))
    on_floor = np.abs(g.means[:, 2]) < 1e-3
    floor = on_floor & (np.abs(R[:, 2, 2]) > 0.999)  # normal = z (not at a crease)
    assert floor.sum() > 0.7 * on_floor.sum() and floor.sum() > 10
    ray = g.means[floor] - T[:3, 3]
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    cos = np.abs(ray[:, 2])
    stretch = s[floor, 0] / s[floor, 1]
    np.testing.assert_allclose(stretch, np.minimum(1 / cos, cfg.max_stretch), rtol=0.05)
    along = ray[:, :2] / np.linalg.norm(ray[:, :2], axis=1, keepdims=True)
    ax = R[floor][:, :2, 0]
    assert np.all(np.abs((ax * along).sum(1)) / np.linalg.norm(ax, axis=1) > 0.99)


def test_quats_frame():
    from services.mapping.seeding import quats_frame

    rng = np.random.default_rng(0)
    n = rng.normal(size=(200, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n[0], n[1] = [0, 0, -1], [0, 0, 1]
    t = rng.normal(size=(200, 3))
    t -= (t * n).sum(1, keepdims=True) * n
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    R = quat_wxyz_to_rotmat(quats_frame(n, t))
    np.testing.assert_allclose(R[:, :, 2], n, atol=1e-9)
    np.testing.assert_allclose(R[:, :, 0], t, atol=1e-9)
