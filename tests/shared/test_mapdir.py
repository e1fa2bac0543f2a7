import json

import numpy as np
import pytest

from shared.gaussians import GaussianMap
from shared.mapdir import MapDir, MapDirError, atomic_output, atomic_write_bytes


def gmap(n=30, seed=0):
    rng = np.random.default_rng(seed)
    return GaussianMap(rng.normal(size=(n, 3)), rng.normal(size=(n, 4)), rng.normal(-3, 1, (n, 3)),
                       rng.normal(size=n), rng.normal(size=(n, 3)), ids=np.arange(n),
                       extra={"source": np.arange(n, dtype=np.int32) % 3})


def frame(seed=0, h=12, w=16):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 5.0, (h, w)).astype(np.float32)
    depth[0, 0] = 0
    depth[0, 1] = np.nan
    K = np.array([[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    return rgb, depth, K, T


def test_create_save_load(tmp_path):
    md = MapDir.create(tmp_path / "m", map_id="home")
    g = gmap()
    assert md.save_gaussians(g) == 1
    md2 = MapDir.open(tmp_path / "m")
    assert md2.meta["num_gaussians"] == 30 and md2.version == 1 and md2.map_id == "home"
    h = md2.load_gaussians()
    assert h.allclose(g) and np.array_equal(h.ids, g.ids) and np.array_equal(h.extra["source"], g.extra["source"])
    with pytest.raises(MapDirError):
        MapDir.create(tmp_path / "m")
    with pytest.raises(MapDirError, match="no map"):
        MapDir.open(tmp_path / "nothing")


def test_keyframes_round_trip(tmp_path):
    md = MapDir.create(tmp_path / "m")
    rgb, depth, K, T = frame()
    i = md.add_keyframe(rgb, depth, K, T, stamp_ns=123, submap=2)
    j = md.add_keyframe(rgb, depth, K, T, stamp_ns=124)
    assert (i, j) == (0, 1) and md.meta["num_keyframes"] == 2
    kf = MapDir.open(md.path).keyframe(0)
    assert np.array_equal(kf.rgb, rgb)
    valid = np.isfinite(depth) & (depth > 0)
    np.testing.assert_allclose(kf.depth[valid], depth[valid], atol=5e-4 + 1e-6)
    assert kf.depth[0, 0] == 0 and kf.depth[0, 1] == 0
    assert np.array_equal(kf.K, K) and np.array_equal(kf.world_from_camera, T) and kf.submap == 2
    assert kf.stamp_ns == 123 and len(list(md.keyframes())) == 2
    bad = T.copy()
    bad[:3, :3] *= 2
    with pytest.raises(MapDirError, match="rigid"):
        md.add_keyframe(rgb, depth, K, bad, 1)
    with pytest.raises(MapDirError, match="shape"):
        md.add_keyframe(rgb, depth[:5], K, T, 1)
    assert md.keyframe_ids() == [0, 1]


def test_export_import_exact(tmp_path):
    md = MapDir.create(tmp_path / "m")
    md.save_gaussians(gmap())
    md.add_keyframe(*frame(), stamp_ns=5)
    md.write_artifact_npz("lifting/features.npz", f=np.ones((3, 2), np.float32))
    md.write_artifact_json("localization/info.json", {"a": 1})
    md.set_status("lifting", "done", features="lifting/features.npz")
    for name in ("x.tar", "x.tar.gz"):
        arc = md.export_archive(tmp_path / name)
        md2 = MapDir.import_archive(arc, tmp_path / ("imp_" + name))
        assert md.files() == md2.files()
        for rel in md.files():
            assert (md.path / rel).read_bytes() == (md2.path / rel).read_bytes(), rel
    assert md2.read_artifact_json("localization/info.json") == {"a": 1}
    with pytest.raises(MapDirError, match="not empty"):
        MapDir.import_archive(arc, tmp_path / "m")


def test_status_and_staleness(tmp_path):
    md = MapDir.create(tmp_path / "m")
    md.set_status("lifting", "done")
    assert md.status("lifting") == "done"
    md.save_gaussians(gmap())
    assert md.status("lifting") == "stale"
    with pytest.raises(MapDirError):
        md.set_status("lifting", "bogus")
    with pytest.raises(MapDirError, match="artifact"):
        md.artifact_path("../escape")
    with pytest.raises(MapDirError, match="artifact"):
        md.artifact_path("/abs")


def test_atomic_output_leaves_old_file_on_error(tmp_path):
    p = tmp_path / "a.bin"
    atomic_write_bytes(p, b"old")
    with pytest.raises(RuntimeError):
        with atomic_output(p) as tmp:
            tmp.write_bytes(b"partial")
            raise RuntimeError("crash")
    assert p.read_bytes() == b"old"
    assert [x.name for x in tmp_path.iterdir()] == ["a.bin"]
    # meta stays valid json
    md = MapDir.create(tmp_path / "m")
    json.loads((md.path / "meta.json").read_text())


def test_rigid_pose_problem_is_the_one_pose_check():
    from shared.mapdir import rigid_pose_problem

    assert rigid_pose_problem(np.eye(4)) is None
    refl = np.diag([1.0, 1.0, -1.0, 1.0])
    shear = np.eye(4)
    shear[0, 1] = 0.1
    last = np.eye(4)
    last[3, 0] = 1.0
    for bad in (refl, shear, last, np.full((4, 4), np.nan), np.eye(3)):
        assert rigid_pose_problem(bad) is not None
    # the tolerance is the caller's (the mapper's input validation passes its own)
    tiny = np.eye(4)
    tiny[0, 1] = 5e-4
    assert rigid_pose_problem(tiny, atol=1e-3) is None and rigid_pose_problem(tiny, atol=1e-4) is not None
