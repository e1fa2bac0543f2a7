"""rosbag2 recordings (MCAP and sqlite3) written with rosbags from real 7-Scenes frames read back
through the ROS pairing and TF lookup as the native reader's frames, and build the same map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from shared.datasets import DatasetError, detect_format, open_dataset
from shared.ros import encode
from shared.ros.bag import RosbagWriter, write_frames

DATA = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "7scenes-redkitchen-50"


def native(n: int):
    assert DATA.is_dir(), f"{DATA} is missing: the real-data tests need ../shared/data"
    return open_dataset(DATA, "7scenes")[:n]


@pytest.mark.parametrize("storage,depth", [("mcap", "32FC1"), ("sqlite3", "16UC1")])
def test_bag_reads_as_the_native_frames(tmp_path, storage, depth):
    frames = native(4)
    out = write_frames(frames, tmp_path / ("run.mcap" if storage == "mcap" else "run"), storage=storage, depth=depth)
    assert detect_format(out) == "rosbag2"
    ds = open_dataset(out, "rosbag2")
    assert len(ds) == 4 and ds.rejected == {} and ds.world_frame == "map"
    for a, b in zip(frames, ds):
        assert a.stamp_ns == b.stamp_ns and np.array_equal(a.rgb, b.rgb)
        assert np.abs(a.world_from_camera - b.world_from_camera).max() < 1e-6
        assert np.array_equal(a.K, b.K)
        tol = 0 if depth == "32FC1" else 5e-4  # millimetre rounding
        assert np.abs(a.depth - b.depth).max() <= tol + 1e-7


def test_topics_and_missing_topics(tmp_path):
    f = native(1)[0]
    out = tmp_path / "odd.mcap"
    with RosbagWriter(out) as w:
        w.write("/rgb", encode.image_msg(f.rgb, f.stamp_ns, "cam"), f.stamp_ns)
        w.write("/depth", encode.image_msg(f.depth, f.stamp_ns, "cam"), f.stamp_ns)
        w.write("/info", encode.camera_info_msg(f.K, f.width, f.height, f.stamp_ns, "cam"), f.stamp_ns)
        w.write("/tf", encode.tf_message([("odom", "cam", f.stamp_ns, f.world_from_camera)]), f.stamp_ns)
    with pytest.raises(DatasetError, match="no colour topic '/camera/color/image_raw'.*/rgb"):
        open_dataset(out, "rosbag2")
    ds = open_dataset(out, "rosbag2", topics="color=/rgb,depth=/depth,camera_info=/info")
    assert len(ds) == 1 and ds.world_frame == "odom"  # no map frame: the odometry frame is the world
    assert np.allclose(ds[0].world_from_camera, f.world_from_camera)
    with pytest.raises(DatasetError, match="ROLE=/topic"):
        open_dataset(out, "rosbag2", topics="rgb:/x")


def test_bag_builds_the_same_map_as_the_native_reader(tmp_path):
    from services.mapping.build import build_map
    from services.mapping.config import MappingConfig
    from shared.gaussians import load_ply

    frames = native(5)
    bag = write_frames(frames, tmp_path / "run.mcap")
    # Seeding, carving and merging only: Adam's first steps move each mean by about its learning rate
    # whatever the gradient's size, so 1e-16 of pose composition would show as 2e-4 m after a step.
    cfg = MappingConfig()
    cfg.optim.iters_per_keyframe = cfg.optim.iters_new_submap = cfg.optim.final_iters_per_keyframe = 0
    maps = {}
    for name, ds in (("native", frames), ("bag", open_dataset(bag))):
        rep = build_map(ds, tmp_path / name, cfg, progress=False)
        maps[name] = (rep, load_ply(tmp_path / name / "gaussians.ply"))
    (ra, ga), (rb, gb) = maps["native"], maps["bag"]
    assert len(ga) > 1000 and len(ga) == len(gb)
    assert (ra.frames_fused, ra.keyframes, ra.submaps) == (rb.frames_fused, rb.keyframes, rb.submaps) == (5, ra.keyframes, 1)
    assert np.abs(ga.means - gb.means).max() < 1e-5 and np.abs(ga.sh_dc - gb.sh_dc).max() < 1e-5
