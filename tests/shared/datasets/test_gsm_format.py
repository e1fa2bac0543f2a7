"""Our gsm recording format: write / read round trips and its guards."""

from __future__ import annotations

import json

import numpy as np
import pytest

from shared.datasets import DatasetError, Frame, GsmWriter, open_dataset, write_gsm
from shared.geometry import camera_pose_from_base


def frames(n: int = 4, ids: bool = True, w: int = 20, h: int = 12):
    rng = np.random.default_rng(0)
    K = np.array([[15.0, 0, 9.5], [0, 15.0, 5.5], [0, 0, 1]])
    out = []
    for i in range(n):
        depth = rng.uniform(0.3, 8.0, (h, w)).astype(np.float32)
        depth[0, :3] = 0.0
        depth[1, 0] = 70.0  # beyond 16-bit millimetres: stored as invalid
        out.append(Frame(rgb=rng.integers(0, 256, (h, w, 3), dtype=np.uint8), depth=depth, K=K,
                         world_from_camera=camera_pose_from_base(0.1 * i, -0.2 * i, 0.3 * i, 1.31, -0.1),
                         stamp_ns=1_700_000_000_000_000_000 + i * 33_333_333, seq=i,
                         instance=rng.integers(0, 40, (h, w)) if ids else None,
                         semantic=rng.integers(0, 20, (h, w)) if ids else None))
    return out


def test_round_trip(tmp_path):
    fs = frames()
    root = write_gsm(tmp_path / "rec", fs, source="unit test", meta={"scene": "none"})
    meta = json.loads((root / "meta.json").read_text())
    assert meta["format"] == "gsm-rgbd" and meta["frames"] == 4 and meta["complete"] and meta["has_ids"]
    ds = open_dataset(root, "gsm")
    assert len(ds) == 4 and np.allclose(ds.K, fs[0].K) and (ds.width, ds.height) == (20, 12)
    for a, b in zip(fs, ds):
        assert np.array_equal(a.rgb, b.rgb)
        good = a.depth < 60
        assert np.abs(a.depth[good] - b.depth[good]).max() <= 0.0005 + 1e-6
        assert b.depth[1, 0] == 0.0 and (b.depth[0, :3] == 0).all()
        assert np.allclose(a.world_from_camera, b.world_from_camera, atol=1e-12)
        assert a.stamp_ns == b.stamp_ns and b.seq == a.seq
        assert np.array_equal(a.instance, b.instance) and np.array_equal(a.semantic, b.semantic)
    # standard files: 16-bit mm depth PNGs
    import cv2

    raw = cv2.imread(str(root / "depth" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw[5, 5] == round(fs[1].depth[5, 5] * 1000)


def test_guards(tmp_path):
    fs = frames(2, ids=False)
    root = write_gsm(tmp_path / "rec", fs)
    with pytest.raises(DatasetError):
        write_gsm(root, fs)  # no silent overwrite
    write_gsm(root, frames(3, ids=False), overwrite=True)
    assert len(open_dataset(root)) == 3
    w = GsmWriter(tmp_path / "bad", fs[0].K, 20, 12)
    with pytest.raises(DatasetError):
        w.write(Frame(rgb=np.zeros((10, 10, 3), np.uint8), depth=np.zeros((10, 10), np.float32), K=fs[0].K,
                      world_from_camera=np.eye(4), stamp_ns=0, seq=0))
    w.write(fs[0])
    with pytest.raises(DatasetError):
        w.write(frames(1, ids=True)[0])  # ids appear mid-recording
    w.close()
    with pytest.raises(DatasetError):
        Frame(rgb=np.zeros((4, 4, 3), np.float32), depth=np.zeros((4, 4)), K=np.eye(3), world_from_camera=np.eye(4), stamp_ns=0, seq=0)


def test_interrupted_recording_is_readable_up_to_its_last_pose(tmp_path):
    fs = frames(3)
    w = GsmWriter(tmp_path / "cut", fs[0].K, 20, 12)
    for f in fs:
        w.write(f)
    w.flush()  # the process dies here: meta.json still says complete = false
    meta = json.loads((tmp_path / "cut" / "meta.json").read_text())
    assert meta["complete"] is False
    ds = open_dataset(tmp_path / "cut", "gsm")
    assert len(ds) == 3 and np.array_equal(ds[2].rgb, fs[2].rgb)
    w.close()
    (tmp_path / "cut" / "poses.jsonl").write_text("{broken\n")
    with pytest.raises(DatasetError):
        open_dataset(tmp_path / "cut", "gsm")
