import numpy as np
import pytest

from services.mapping.config import InputConfig
from services.mapping.frames import FrameRejected, MapFrame, validate_frame
from services.mapping.mapper import Mapper
from shared.mapdir import MapDir


def good(f, **kw):
    d = dict(rgb=f.rgb.copy(), depth=f.depth.copy(), K=f.K.copy(), world_from_camera=f.world_from_camera.copy(),
             stamp_ns=f.stamp_ns, seq=f.seq)
    d.update(kw)
    return MapFrame(**d)


def bad_frames(f):
    shear = f.world_from_camera.copy()
    shear[:3, :3] = shear[:3, :3] @ np.array([[1, 0.2, 0], [0, 1, 0], [0, 0, 1]])
    neg = f.depth.copy()
    neg[3, 4] = -1
    nan = np.full_like(f.depth, np.nan)
    badK = f.K.copy()
    badK[0, 2] = 500
    return {
        "size_mismatch": good(f, depth=f.depth[:, :-2]),
        "bad_rgb": good(f, rgb=f.rgb.astype(np.float32)),
        "bad_depth": good(f, depth=(f.depth * 1000).astype(np.uint16)),
        "negative_depth": good(f, depth=neg),
        "no_depth": good(f, depth=nan),
        "missing_intrinsics": good(f, K=None),
        "bad_intrinsics": good(f, K=badK),
        "non_rigid_pose": good(f, world_from_camera=shear),
        "bad_pose": good(f, world_from_camera=np.full((4, 4), np.nan)),
    }


def test_validate_reasons(small_frames):
    f = small_frames[0]
    cfg = InputConfig()
    out = validate_frame(good(f), cfg)
    assert out.depth.dtype == np.float32
    for code, bf in bad_frames(f).items():
        with pytest.raises(FrameRejected) as e:
            validate_frame(bf, cfg)
        assert e.value.code == code, (code, str(e.value))
    with pytest.raises(FrameRejected, match="out_of_order"):
        validate_frame(good(f), cfg, last_stamp_ns=f.stamp_ns + 1)
    with pytest.raises(FrameRejected, match="duplicate_stamp"):
        validate_frame(good(f), cfg, last_stamp_ns=f.stamp_ns)
    with pytest.raises(FrameRejected, match="size_changed"):
        validate_frame(good(f), cfg, expect_size=(320, 240))
    # NaN pixels are invalid depth (convention), not a reason to reject the frame
    part = f.depth.copy()
    part[:5] = np.nan
    assert np.all(validate_frame(good(f, depth=part), cfg).depth[:5] == 0)


def test_bad_frames_rejected_counted_and_map_untouched(tmp_path, small_frames, fast_cfg):
    md = MapDir.create(tmp_path / "m")
    m = Mapper(fast_cfg, md)
    assert m.add_frame(small_frames[0]).keyframe
    m.snapshot()
    before = m.global_map()
    n_kf = len(md.keyframe_ids())
    bads = list(bad_frames(small_frames[1]).values())
    bads.append(good(small_frames[1], stamp_ns=small_frames[0].stamp_ns - 5))  # out of order
    for bf in bads:
        r = m.add_frame(bf)
        assert not r.accepted and r.reason
    assert m.rejections.total == len(bads)
    assert m.rejections.counts["out_of_order"] == 1 and m.rejections.counts["negative_depth"] == 1
    assert m.global_map().allclose(before) and len(md.keyframe_ids()) == n_kf
    assert m.stats()["rejected"]["total"] == len(bads)
    # still accepts good frames afterwards
    assert m.add_frame(small_frames[1]).accepted
