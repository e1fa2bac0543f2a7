"""Readers of the real samples in ../shared/data: frame counts, poses, depth, conventions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from shared.datasets import DEFAULT_WORLD, WORLD_FROM_SOURCE, DatasetError, detect_format, open_dataset
from shared.geometry import backproject_depth, quat_xyzw_to_rotmat

def world(fmt: str) -> np.ndarray:
    W = np.eye(4)
    W[:3, :3] = WORLD_FROM_SOURCE[DEFAULT_WORLD[fmt]]
    return W


def reprojection_error(fa, fb, step: int = 8) -> float:
    """Median |z_pred - z_b| of frame a's depth moved into frame b (m)."""
    pa = backproject_depth(fa.depth[::step, ::step], _scaled(fa.K, step))
    pts = pa.reshape(-1, 3)
    pts = pts[np.isfinite(pts[:, 2])]
    T = np.linalg.inv(fb.world_from_camera) @ fa.world_from_camera
    q = pts @ T[:3, :3].T + T[:3, 3]
    K = fb.K
    u = np.round(K[0, 0] * q[:, 0] / q[:, 2] + K[0, 2]).astype(int)
    v = np.round(K[1, 1] * q[:, 1] / q[:, 2] + K[1, 2]).astype(int)
    ok = (q[:, 2] > 0.1) & (u >= 0) & (u < fb.width) & (v >= 0) & (v < fb.height)
    zb = fb.depth[v[ok], u[ok]]
    good = zb > 0
    return float(np.median(np.abs(q[ok, 2][good] - zb[good])))


def _scaled(K, s):
    K = K.copy()
    K[:2] /= s
    return K


def test_sun3d_studyroom(shelf):
    root = shelf("sun3d-studyroom")
    ds = open_dataset(root, "sun3d")
    assert len(ds) == 5 and ds.names == ["frame-000000", "frame-000001", "frame-000002", "frame-000116", "frame-000422"]
    assert np.allclose(ds.K, [[570.342205, 0, 320], [0, 570.342205, 240], [0, 0, 1]])
    src = np.loadtxt(root / "seq-01" / "frame-000116.pose.txt")
    assert np.allclose(ds.poses[3], world("sun3d") @ src)
    f = ds[0]
    assert f.rgb.shape == (480, 640, 3) and f.rgb.dtype == np.uint8
    assert f.depth.max() == pytest.approx(7.835, abs=1e-6) and f.depth.min() == 0.0
    # stamps follow the frame numbers (30 Hz)
    assert ds.stamps_ns[4] - ds.stamps_ns[0] == round(422 / 30 * 1e9)
    # y-up -> z-up: the camera height (about 1.1 m in world y) becomes world z
    srcs = [np.loadtxt(p) for p in sorted((root / "seq-01").glob("*.pose.txt"))]
    assert np.allclose(ds.poses[:, 2, 3], [s[1, 3] for s in srcs])
    assert (ds.poses[:, :3, 1] @ [0, 0, 1] < -0.8).all()  # camera "down" points down
    assert reprojection_error(ds[0], ds[1]) < 0.03


def test_7scenes_redkitchen(shelf):
    root = shelf("7scenes-redkitchen-50")
    ds = open_dataset(root, "7scenes")
    assert len(ds) == 50 and ds.names[0] == "frame-000150" and ds.names[-1] == "frame-000199"
    assert np.allclose(ds.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    src = np.loadtxt(root / "rgbd-frames" / "frame-000175.pose.txt")
    P = ds.poses[25]
    assert np.allclose(P[:3, 3], (world("7scenes") @ src)[:3, 3])
    assert np.allclose(P[:3, :3], WORLD_FROM_SOURCE["y-down"] @ src[:3, :3], atol=5e-4)  # re-orthonormalised
    assert abs(np.linalg.det(P[:3, :3]) - 1) < 1e-9
    f = ds[13]  # frame 163 holds 38 pixels of 65535: invalid, not 65 m
    assert f.depth.max() < 8.0
    assert (ds.poses[:, :3, 1] @ [0, 0, 1] < -0.8).all()
    assert reprojection_error(ds[0], ds[25]) < 0.03


def test_replica_office0(shelf):
    root = shelf("replica-office0")
    ds = open_dataset(root / "office0", "replica")
    assert len(ds) == 4 and (ds.width, ds.height) == (1200, 680)
    assert np.allclose(ds.K, [[600, 0, 599.5], [0, 600, 339.5], [0, 0, 1]])
    traj = np.loadtxt(root / "office0" / "traj.txt")
    assert np.allclose(ds.poses[2], traj[2].reshape(4, 4))
    assert ds[0].rgb.shape == (680, 1200, 3)
    v = np.concatenate([f.depth[f.depth > 0] for f in ds])  # PROVENANCE: 1.064-3.627 m over the 4 frames
    assert 1.06 < v.min() < 1.07 and 3.62 < v.max() < 3.63
    assert reprojection_error(ds[0], ds[3]) < 0.01


def test_nyu_dining(shelf):
    root = shelf("nyu-dining-5")
    ds = open_dataset(root)  # auto
    assert ds.fmt == "nyu" and len(ds) == 5
    row = np.loadtxt(root / "pose.txt")[1]
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_rotmat(row[3:])
    T[:3, 3] = row[:3]
    assert np.allclose(ds.poses[1], world("nyu") @ T)
    f = ds[0]
    # PGM samples are big-endian: compare with a hand decode of the file
    raw = (root / "depth" / "1.pgm").read_bytes()
    hand = np.frombuffer(raw[17:], dtype=">u2").reshape(480, 640)
    assert np.allclose(f.depth, hand / 1000.0, atol=1e-6)
    assert f.depth.max() == pytest.approx(9.823, abs=1e-6)
    assert (ds.poses[:, :3, 1] @ [0, 0, 1] < -0.8).all()


def test_format_detection_and_errors(shelf, tmp_path):
    root = shelf("sun3d-studyroom")
    with pytest.raises(DatasetError, match="pass the format"):
        open_dataset(root)
    with pytest.raises(DatasetError):
        open_dataset(tmp_path, "7scenes")
    with pytest.raises(DatasetError):
        open_dataset(tmp_path / "nope", "tum")
    with pytest.raises(DatasetError):
        open_dataset(root, "kitti")
    with pytest.raises(DatasetError):
        detect_format(tmp_path)
    assert detect_format(shelf("replica-office0") / "office0") == "replica"


def _write_tum(root: Path, n: int = 6):
    """A tiny TUM folder from simulator renders: gt at 100 Hz, colour at 30 Hz, depth offset 5 ms."""
    import cv2

    from services.sim.scene import scene_from_arrays
    from shared.geometry import camera_pose_from_base, rotmat_to_quat_xyzw

    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    V = np.array([[3, -5, -1], [3, 5, -1], [3, 5, 4], [3, -5, 4]], float)
    scene = scene_from_arrays(V, np.array([[0, 1, 2], [0, 2, 3]]))
    K = np.array([[131.25, 0, 79.5], [0, 131.25, 59.5], [0, 0, 1]])  # a small image keeps the test fast
    t0 = 1305031102.0
    gt_lines, rgb_lines, dep_lines, truth = [], [], [], []
    pose = lambda t: camera_pose_from_base(0.5 * (t - t0), 0.0, 0.2 * (t - t0), 1.0)  # noqa: E731
    for k in range(0, 300):
        t = t0 + k * 0.01
        T = pose(t)
        q = rotmat_to_quat_xyzw(T[:3, :3])
        gt_lines.append(f"{t:.4f} " + " ".join(f"{v:.9f}" for v in (*T[:3, 3], *q)))
    for k in range(n):
        t = t0 + 0.0333 * k + 0.0017
        T = pose(t)
        r = scene.render(K, 160, 120, T)
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), r.rgb[:, :, ::-1])
        cv2.imwrite(str(root / "depth" / f"{t + 0.005:.6f}.png"), np.round(r.depth * 5000).astype(np.uint16))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep_lines.append(f"{t + 0.005:.6f} depth/{t + 0.005:.6f}.png")
        truth.append(T)
    hdr = "# tiny TUM-format folder written by the test\n# timestamp ...\n# \n"
    (root / "groundtruth.txt").write_text(hdr + "\n".join(gt_lines) + "\n")
    (root / "rgb.txt").write_text(hdr + "\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text(hdr + "\n".join(dep_lines) + "\n")
    return K, truth, scene


def test_tum_reader_associates_and_interpolates(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg1_test"
    K, truth, scene = _write_tum(root)
    ds = open_dataset(root)
    assert ds.fmt == "tum" and len(ds) == 6
    assert np.allclose(ds.K[0, 0], 517.3)  # freiburg1 calibration chosen from the folder name
    ds = open_dataset(root, "tum", K=K)
    for k in range(6):
        assert np.allclose(ds.poses[k], truth[k], atol=2e-4)  # interpolated between 100 Hz samples
    f = ds[2]
    ref = scene.render(K, 160, 120, truth[2], rgb=False).depth
    assert f.depth.max() > 2.0 and np.abs(f.depth - ref).max() <= 0.5 / 5000 + 1e-6  # depth units of 1/5000 m
    assert ds.stamps_ns[1] - ds.stamps_ns[0] == pytest.approx(0.0333e9, abs=2e3)
    # a colour frame without depth nearby is skipped
    lines = (root / "depth.txt").read_text().splitlines()
    (root / "depth.txt").write_text("\n".join(lines[:-1]) + "\n")
    assert len(open_dataset(root, "tum")) == 5


def test_world_override(shelf, tmp_path):
    root = shelf("nyu-dining-5")
    raw = open_dataset(root, "nyu", world="z-up")
    conv = open_dataset(root, "nyu")
    assert np.allclose(conv.poses, np.einsum("ij,njk->nik", world("nyu"), raw.poses))
    with pytest.raises(DatasetError):
        open_dataset(root, "nyu", world="x-up")
    # the json intrinsics of our own format can't be rotated
    with pytest.raises(DatasetError):
        open_dataset(tmp_path, "gsm", world="y-up")


def test_7scenes_jpeg_colour(shelf):
    """tsdf-fusion-python's layout: ``frames/frame-NNNNNN.color.jpg``."""
    root = shelf("7scenes-redkitchen-400")
    ds = open_dataset(root, "7scenes")
    assert len(ds) == 400 and ds.names[0] == "frame-000000" and ds.names[-1] == "frame-000399"
    assert np.allclose(ds.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    f = ds[200]
    assert f.rgb.shape == (480, 640, 3) and f.rgb.dtype == np.uint8 and f.rgb.std() > 10
    src = np.loadtxt(root / "frames" / "frame-000200.pose.txt")
    assert np.allclose(ds.poses[200][:3, 3], (world("7scenes") @ src)[:3, 3])
    assert reprojection_error(ds[196], ds[200]) < 0.03
