import numpy as np

from services.mapping.mapper import Mapper, merge_into, voxel_keys
from services.mapping.optimize import psnr
from shared.gaussians import GaussianMap
from shared.mapdir import MapDir
from shared.render import render_numpy


def test_builds_a_map_that_renders_held_out_frames(small_frames, fast_cfg):
    m = Mapper(fast_cfg)
    train = [f for i, f in enumerate(small_frames) if i % 4 != 2]
    for f in train:
        assert m.add_frame(f).accepted
    g = m.finish()
    st = m.stats()
    assert st["keyframes"] >= 3 and st["submaps"] >= 2 and len(g) > 1000
    assert np.all(np.diff(np.sort(g.ids)) > 0)  # ids unique across submaps
    for f in (small_frames[2], small_frames[6]):
        rgb, d, a = render_numpy(g, f.world_from_camera, f.K, f.width, f.height)
        v = (f.depth > 0) & (a > 0.5)
        assert psnr(rgb, f.rgb / 255.0) > 18.0
        # centre-depth splats render oblique floors a little too near at this tiny resolution
        # (one pixel row spans ~15 cm of floor); a wrong convention would be off by metres
        assert np.median(np.abs(d - f.depth)[v]) < 0.04 * np.median(f.depth[v])


def test_merge_drops_seam_duplicates():
    a = GaussianMap.from_activated(np.array([[0.001, 0.001, 0.001], [1.0, 1.0, 1.0]]), np.ones((2, 3)) * 0.5, 0.01)
    b = GaussianMap.from_activated(np.array([[0.005, 0.005, 0.005], [2.0, 2.0, 2.0]]), np.ones((2, 3)) * 0.5, 0.01)
    keys = np.unique(voxel_keys(a.means, 0.02))
    merged, keys2, dropped = merge_into(a, keys, b, 0.02)
    assert dropped == 1 and len(merged) == 3 and len(keys2) == 3
    assert len(np.unique(voxel_keys(np.array([[-0.01, 0, 0], [0.01, 0, 0]]), 0.02))) == 2


def _snapshotted(tmp_path, frames, cfg):
    """A map directory and its mapper after fusing ``frames`` and a snapshot."""
    md = MapDir.create(tmp_path / "m")
    m = Mapper(cfg, md)
    for f in frames:
        m.add_frame(f)
    m.snapshot()
    return md, m


def test_snapshot_restore_resumes_with_the_same_gaussians(tmp_path, small_frames, fast_cfg):
    md, m = _snapshotted(tmp_path, small_frames[:7], fast_cfg)
    g_before = m.global_map()
    stats = m.stats()
    # a restarted process
    m2 = Mapper.restore(MapDir.open(md.path), fast_cfg)
    assert m2.global_map().allclose(g_before)
    assert np.array_equal(m2.global_map().ids, g_before.ids)
    assert m2.stats()["keyframes"] == stats["keyframes"] and m2.last_stamp_ns == stats["last_stamp_ns"]
    assert MapDir.open(md.path).load_gaussians().allclose(g_before)
    # it keeps going: older stamps are refused, new frames fused
    assert not m2.add_frame(small_frames[3]).accepted
    for f in small_frames[7:]:
        assert m2.add_frame(f).accepted
    assert len(m2.finish()) > 0
    assert m2.num_keyframes > stats["keyframes"]


def test_keyframes_after_the_snapshot_are_refused_on_restore(tmp_path, small_frames, fast_cfg):
    md, m = _snapshotted(tmp_path, small_frames[:4], fast_cfg)
    n_snap = m.num_keyframes
    for f in small_frames[4:8]:
        m.add_frame(f)  # stored as keyframes, then the process dies before the next snapshot
    n_all = len(md.keyframe_ids())
    assert n_all > n_snap
    m2 = Mapper.restore(MapDir.open(md.path), fast_cfg)
    assert m2.num_keyframes == n_all
    assert m2.last_stamp_ns == md.keyframe_info(md.keyframe_ids()[-1]).stamp_ns


def test_free_space_carves_what_the_sensor_sees_through():
    from services.mapping.config import CarveConfig
    from services.mapping.mapper import free_space
    from shared.geometry import intrinsics_from_hfov

    K = intrinsics_from_hfov(64, 48, 70)
    T = np.eye(4)  # camera at the origin looking down +z (optical)
    depth = np.full((48, 64), 2.0, np.float32)
    depth[:, :8] = 0.0  # no return on the left
    cfg = CarveConfig()
    pts = np.array([
        [0.0, 0.0, 1.0],    # 1 m in front of a surface at 2 m: floater
        [0.0, 0.0, 1.97],   # on the surface (within the margin)
        [0.0, 0.0, 3.0],    # behind it (occluded, unknown)
        [-1.3, 0.0, 1.0],   # in front, but over the pixels without depth
        [0.0, 0.0, -1.0],   # behind the camera
        [5.0, 0.0, 1.0],    # outside the image
    ])
    np.testing.assert_array_equal(free_space(pts, depth, K, T, cfg), [True, False, False, False, False, False])
    # a thin near object: the nearest depth in the window protects its edge
    d2 = depth.copy()
    d2[:, 30:33] = 1.0
    u_next = K[0, 2] + 2  # a point 2 px right of the pole's edge, at the pole's depth
    p = np.array([[(u_next - K[0, 2]) / K[0, 0] * 1.0 + 0.0, 0.0, 1.0]])
    assert not free_space(p, d2, K, T, cfg)[0]
    assert free_space(p, d2, K, T, cfg.model_copy(update={"window": 1}))[0]


def test_mapper_carves_a_floater_of_a_closed_submap(small_frames, fast_cfg):
    m = Mapper(fast_cfg)
    for f in small_frames[:7]:  # more than one submap: frames 0-5 closed
        m.add_frame(f)
    assert m.closed_submaps >= 1
    f = small_frames[8]
    T = f.world_from_camera
    # a floater 0.5 m in front of the camera, in the middle of the view of a later frame
    floater = GaussianMap.from_activated((T[:3, :3] @ [0, 0, 0.5] + T[:3, 3])[None], np.array([[1.0, 0, 0]]), 0.02,
                                         ids=np.array([10 ** 9]), extra={"source": np.zeros(1, np.int32)})
    m.frozen = GaussianMap.concat([m.frozen, floater])
    n0 = m.carved
    m.add_frame(f, force_keyframe=True)
    assert 10 ** 9 not in set(m.global_map().ids.tolist())
    assert m.carved > n0
    # with carving off it stays
    m2 = Mapper(fast_cfg.model_copy(update={"carve": fast_cfg.carve.model_copy(update={"enabled": False})}))
    for fr in small_frames[:7]:
        m2.add_frame(fr)
    m2.frozen = GaussianMap.concat([m2.frozen, floater])
    m2.add_frame(f, force_keyframe=True)
    assert 10 ** 9 in set(m2.global_map().ids.tolist())


def test_own_pixels_at_a_lower_render_resolution(small_frames, fast_cfg):
    """The closed submaps rendered smaller for the seeding decision: the same answer away from
    the coverage's borders."""
    m = Mapper(fast_cfg)
    for f in small_frames[:7]:
        m.add_frame(f)
    f = small_frames[9]
    own_full, seed_full = m.own_pixels(f)
    m.cfg.seeding.own_render_max_width = 32
    own_half, seed_half = m.own_pixels(f)
    assert own_full.shape == own_half.shape == f.depth.shape
    assert (own_full == own_half).mean() > 0.9
    assert own_full.any() and own_half.any()  # frame 9 sees beyond the closed submaps


def test_a_robot_at_rest_adds_no_keyframes(small_frames, fast_cfg):
    """Frames of an unchanged pose are skipped, not counted: else keyframes (every max_gap_frames) and
    submaps (every max_frames) would depend on how long the robot stood still."""
    from services.mapping.frames import MapFrame

    m = Mapper(fast_cfg)
    f0 = small_frames[0]
    assert m.add_frame(f0).keyframe
    for i in range(1, 2 * fast_cfg.keyframes.max_gap_frames):
        r = m.add_frame(MapFrame(f0.rgb, f0.depth, f0.K, f0.world_from_camera, f0.stamp_ns + i, f0.seq + i))
        assert not r.accepted and "static" in r.reason
    st = m.stats()
    assert st["keyframes"] == 1 and st["frames_accepted"] == 1 and st["static_frames"] == 2 * fast_cfg.keyframes.max_gap_frames - 1
    later = small_frames[1]
    moved = MapFrame(later.rgb, later.depth, later.K, later.world_from_camera, f0.stamp_ns + 10_000, later.seq)
    assert m.add_frame(moved).accepted
