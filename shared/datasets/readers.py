"""Readers of public RGB-D formats, converted to the project's conventions.

Every reader returns an :class:`~shared.datasets.frame.RgbdDataset`; poses are camera-to-world
(``T_world_cam``) with optical cameras in all these sources (see ``../shared/data/*/PROVENANCE.md``),
so only the *world* side is rotated (:data:`~shared.datasets.frame.WORLD_FROM_SOURCE`):

============  =====================================================  ==========  =====================
format        layout                                                 depth       source world
============  =====================================================  ==========  =====================
``7scenes``   ``[seq-XX/]frame-NNNNNN.{color.png|jpg,depth.png,pose.txt}`` mm (/1000) ``y-down`` (first cam)
``sun3d``     same names (3DMatch form) + ``camera-intrinsics.txt``   mm (/1000)  ``y-up``
``tum``       ``rgb.txt``, ``depth.txt``, ``groundtruth.txt``         /5000       ``z-up`` (mocap)
``replica``   ``results/frameNNNNNN.jpg``, ``depthNNNNNN.png``,       /scale      ``z-up``
              ``traj.txt``, ``cam_params.json`` (here or one up)
``nyu``       ``color/N.png``, ``depth/N.pgm``, ``pose.txt``          mm (/1000)  ``y-down`` (first cam)
============  =====================================================  ==========  =====================

Notes: 7-Scenes colour and depth are not pixel-registered (12-16 px) and only the depth camera's K
exists; its rotations drift from orthonormal (det ~0.9998) and are re-orthonormalised; 65535 marks
invalid depth. The slambook NYU frames have no intrinsics file (K from the book's code, 518/519/
325.5/253.5). A ``y-down`` conversion is a fixed axis change, not a gravity estimate: the world keeps
the first camera's tilt. Pass ``world=`` to override a format's default.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from shared.datasets.frame import (
    DatasetError,
    RgbdDataset,
    depth_to_metres,
    read_depth_u16,
    read_rgb,
    synthetic_stamps,
)
from shared.geometry import orthonormalize, quat_slerp_xyzw, quat_xyzw_to_rotmat

_FRAME_RE = re.compile(r"frame-(\d+)\.pose\.txt$")


def _read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    try:
        a = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"cannot parse {path}: {exc}") from exc
    if a.size != shape[0] * shape[1]:
        raise DatasetError(f"{path} holds {a.size} numbers, expected a {shape[0]}x{shape[1]} matrix")
    a = a.reshape(shape)
    if not np.all(np.isfinite(a)):
        raise DatasetError(f"{path} holds non-finite values")
    return a


def _check_pose(T: np.ndarray, where: str, fix: bool) -> np.ndarray:
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise DatasetError(f"{where}: last row of the pose is {T[3].tolist()}, expected 0 0 0 1")
    R = T[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > (5e-3 if fix else 1e-4) or np.linalg.det(R) <= 0:
        raise DatasetError(f"{where}: rotation is not orthonormal (max |R^T R - I| = {err:.2e})")
    if fix:
        T = T.copy()
        T[:3, :3] = orthonormalize(R)
    return T


def _find_up(root: Path, name: str, levels: int = 2) -> Path | None:
    p = root
    for _ in range(levels + 1):
        if (p / name).is_file():
            return p / name
        p = p.parent
    return None


# ------------------------------------------------------------------------------ 7-Scenes / SUN3D
class FramePoseDataset(RgbdDataset):
    """``frame-NNNNNN.{color.png,depth.png,pose.txt}`` folders: 7-Scenes and SUN3D (3DMatch form).

    Frames are found in ``root`` and its sub-folders (``seq-XX``, ``rgbd-frames``), ordered by folder
    then frame number. Stamps are synthetic: frame number at 30 Hz, each further folder continuing
    after the previous one.
    """

    def __init__(self, root: Path, fmt: str, default_K: tuple[float, float, float, float] | None,
                 source_world: str, K: np.ndarray | None = None, max_depth_m: float | None = None) -> None:
        root = Path(root)
        if not root.is_dir():
            raise DatasetError(f"{root} is not a folder")
        files = sorted(root.rglob("frame-*.pose.txt"))
        if not files:
            raise DatasetError(f"{root} has no frame-NNNNNN.pose.txt files ({fmt} layout)")
        groups: dict[Path, list[tuple[int, Path]]] = {}
        for f in files:
            m = _FRAME_RE.search(f.name)
            if m:
                groups.setdefault(f.parent, []).append((int(m.group(1)), f))
        if K is None:
            kf = _find_up(root, "camera-intrinsics.txt")
            if kf is not None:
                K = _read_matrix(kf, (3, 3))
            elif default_K is not None:
                fx, fy, cx, cy = default_K
                K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
            else:
                raise DatasetError(f"{root}: no camera-intrinsics.txt found (here or up to two folders above)")
        first = sorted(groups)[0]
        probe = first / f"frame-{groups[first][0][0]:06d}.depth.png"
        h, w = read_depth_u16(probe).shape
        super().__init__(root, K, w, h, source_world)
        self.fmt = fmt
        self._max_depth = max_depth_m
        poses, stamps, names, self._paths = [], [], [], []
        offset = 0
        for folder in sorted(groups):
            items = sorted(groups[folder])
            for num, f in items:
                stem = f.name[: -len(".pose.txt")]
                d = folder / f"{stem}.depth.png"
                # colour is PNG in 7-Scenes / 3DMatch, JPEG where tsdf-fusion-python ships the frames
                c = next((folder / f"{stem}.color.{e}" for e in ("png", "jpg") if (folder / f"{stem}.color.{e}").is_file()),
                         folder / f"{stem}.color.png")
                if not c.is_file() or not d.is_file():
                    raise DatasetError(f"{f}: missing {c.name} (or .color.jpg) or {d.name}")
                poses.append(_check_pose(_read_matrix(f, (4, 4)), str(f), fix=True))
                stamps.append(num + offset)
                names.append(f"{folder.name}/{stem}" if len(groups) > 1 else stem)
                self._paths.append((c, d))
            offset += items[-1][0] + 1
        self._poses = np.asarray(poses)
        self._stamps = synthetic_stamps(stamps)
        self._names = names

    def _images(self, i: int):
        c, d = self._paths[i]
        rgb = read_rgb(c)
        raw = read_depth_u16(d)
        if rgb.shape[:2] != raw.shape:
            raise DatasetError(f"{c} is {rgb.shape[1]}x{rgb.shape[0]} but {d} is {raw.shape[1]}x{raw.shape[0]}")
        return rgb, depth_to_metres(raw, 1000.0, invalid_values=(65535,), max_m=self._max_depth), None, None


def open_7scenes(root: Path, world: str = "y-down", K: np.ndarray | None = None) -> RgbdDataset:
    """Microsoft 7-Scenes (also the tsdf-fusion demo layout). Depth beyond 8 m is invalid."""
    return FramePoseDataset(root, "7scenes", (585.0, 585.0, 320.0, 240.0), world, K, max_depth_m=8.0)


def open_sun3d(root: Path, world: str = "y-up", K: np.ndarray | None = None) -> RgbdDataset:
    """SUN3D in 3DMatch form (``camera-intrinsics.txt`` in the folder or one/two above)."""
    return FramePoseDataset(root, "sun3d", None, world, K)


# ------------------------------------------------------------------------------------------ TUM
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
TUM_DEFAULT_K = (525.0, 525.0, 319.5, 239.5)


def _read_tum_list(path: Path) -> list[list[str]]:
    if not path.is_file():
        raise DatasetError(f"missing {path}")
    rows = []
    for ln, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        rows.append(parts)
    if not rows:
        raise DatasetError(f"{path} lists no entries")
    return rows


class TumDataset(RgbdDataset):
    """TUM RGB-D: ``rgb.txt`` / ``depth.txt`` (``timestamp filename``) and ``groundtruth.txt``
    (``timestamp tx ty tz qx qy qz qw``, camera-to-world of the colour camera's optical centre).

    Each colour frame takes the nearest depth frame within ``max_dt`` seconds and a pose
    interpolated (linear position, spherical-linear rotation) between the two ground-truth samples
    around it, when both lie within ``max_gt_gap`` seconds; other frames are skipped. Depth is
    registered to colour in TUM's data (one K): the ``freiburgN`` calibration when the folder name says
    which camera, else the ROS default 525/525/319.5/239.5.
    """

    fmt = "tum"

    def __init__(self, root: Path, world: str = "z-up", K: np.ndarray | None = None, max_dt: float = 0.02,
                 max_gt_gap: float = 0.1) -> None:
        root = Path(root)
        rgb = _read_tum_list(root / "rgb.txt")
        dep = _read_tum_list(root / "depth.txt")
        gt = _read_tum_list(root / "groundtruth.txt")
        try:
            rgb_t = np.array([float(r[0]) for r in rgb])
            dep_t = np.array([float(r[0]) for r in dep])
            gt_a = np.array([[float(v) for v in r[:8]] for r in gt])
        except (ValueError, IndexError) as exc:
            raise DatasetError(f"{root}: malformed TUM list ({exc})") from exc
        if gt_a.ndim != 2 or gt_a.shape[1] != 8:
            raise DatasetError(f"{root / 'groundtruth.txt'}: rows must be 'timestamp tx ty tz qx qy qz qw'")
        gt_a = gt_a[np.argsort(gt_a[:, 0])]
        order = np.argsort(dep_t)
        dep_t, dep = dep_t[order], [dep[k] for k in order]
        if K is None:
            key = next((k for k in TUM_INTRINSICS if k in root.name.lower() or k in str(root).lower()), None)
            fx, fy, cx, cy = TUM_INTRINSICS[key] if key else TUM_DEFAULT_K
            K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        poses, stamps, names, self._paths = [], [], [], []
        for (t, fname) in zip(rgb_t, (r[1] for r in rgb)):
            k = int(np.searchsorted(dep_t, t))
            cands = [j for j in (k - 1, k) if 0 <= j < len(dep_t)]
            j = min(cands, key=lambda j: abs(dep_t[j] - t))
            if abs(dep_t[j] - t) > max_dt:
                continue
            T = self._pose_at(gt_a, t, max_gt_gap)
            if T is None:
                continue
            poses.append(T)
            stamps.append(int(round(t * 1e9)))
            names.append(Path(fname).stem)
            self._paths.append((root / fname, root / dep[j][1]))
        if not poses:
            raise DatasetError(f"{root}: no colour frame has both a depth frame and a ground-truth pose")
        h, w = read_depth_u16(self._paths[0][1]).shape
        super().__init__(root, K, w, h, world)
        self._poses, self._stamps, self._names = np.asarray(poses), np.asarray(stamps, np.int64), names

    @staticmethod
    def _pose_at(gt: np.ndarray, t: float, max_gap: float) -> np.ndarray | None:
        k = int(np.searchsorted(gt[:, 0], t))
        if k < len(gt) and abs(gt[k, 0] - t) < 1e-9:
            a = b = k
        elif 0 < k < len(gt):
            a, b = k - 1, k
        else:
            return None
        if gt[b, 0] - gt[a, 0] > max_gap:
            return None
        s = 0.0 if a == b else (t - gt[a, 0]) / (gt[b, 0] - gt[a, 0])
        p = (1 - s) * gt[a, 1:4] + s * gt[b, 1:4]
        T = np.eye(4)
        T[:3, :3] = quat_xyzw_to_rotmat(quat_slerp_xyzw(gt[a, 4:8], gt[b, 4:8], s))
        T[:3, 3] = p
        return T

    def _images(self, i: int):
        c, d = self._paths[i]
        return read_rgb(c), depth_to_metres(read_depth_u16(d), 5000.0), None, None


# -------------------------------------------------------------------------------------- Replica
class ReplicaDataset(RgbdDataset):
    """Replica as NICE-SLAM packages it: ``results/frameNNNNNN.jpg`` + ``depthNNNNNN.png``, one
    ``traj.txt`` row (row-major 4x4 camera-to-world) per frame, ``cam_params.json``
    (``{"camera": {w, h, fx, fy, cx, cy, scale}}``) in the folder or one above. Only frames with
    both images are listed (``traj.txt`` may hold more poses)."""

    fmt = "replica"

    def __init__(self, root: Path, world: str = "z-up", K: np.ndarray | None = None) -> None:
        root = Path(root)
        res = root / "results"
        traj = root / "traj.txt"
        if not res.is_dir() or not traj.is_file():
            raise DatasetError(f"{root} needs results/ and traj.txt (NICE-SLAM Replica layout)")
        cp = _find_up(root, "cam_params.json", levels=1)
        if cp is None:
            raise DatasetError(f"{root}: cam_params.json not found here or one folder up")
        try:
            cam = json.loads(cp.read_text())["camera"]
            w, h = int(cam["w"]), int(cam["h"])
            self.depth_scale_units = float(cam["scale"])
            Kc = np.array([[float(cam["fx"]), 0, float(cam["cx"])], [0, float(cam["fy"]), float(cam["cy"])], [0, 0, 1.0]])
        except (KeyError, ValueError, TypeError, json.JSONDecodeError) as exc:
            raise DatasetError(f"{cp}: not a NICE-SLAM cam_params.json ({exc})") from exc
        super().__init__(root, Kc if K is None else K, w, h, world)
        rows = _number_rows(traj, 16, "hold 16 numbers (a row-major 4x4)")
        nums = sorted(int(m.group(1)) for p in res.glob("frame*.jpg") if (m := re.match(r"frame(\d+)\.jpg$", p.name)))
        nums = [n for n in nums if (res / f"depth{n:06d}.png").is_file()]
        if not nums:
            raise DatasetError(f"{res} holds no frameNNNNNN.jpg with a depthNNNNNN.png")
        if nums[-1] >= len(rows):
            raise DatasetError(f"{traj} has {len(rows)} poses but frame {nums[-1]} exists")
        self._poses = np.asarray([_check_pose(rows[n].reshape(4, 4), f"{traj} line {n + 1}", fix=False) for n in nums])
        self._stamps = synthetic_stamps(nums)
        self._names = [f"frame{n:06d}" for n in nums]
        self._paths = [(res / f"frame{n:06d}.jpg", res / f"depth{n:06d}.png") for n in nums]

    def _images(self, i: int):
        c, d = self._paths[i]
        return read_rgb(c), depth_to_metres(read_depth_u16(d), self.depth_scale_units), None, None


def _number_rows(path: Path, ncols: int, layout: str) -> np.ndarray:
    """The whitespace-separated numbers of a text file, ``(rows, ncols)`` float64; the rows must
    ``layout`` (said in the error)."""
    try:
        rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise DatasetError(f"{path}: {exc}") from exc
    if rows.shape[1] != ncols:
        raise DatasetError(f"{path}: rows must {layout}, got {rows.shape[1]} numbers")
    return rows


# ------------------------------------------------------------------------------- NYU (slambook)
class NyuSlambookDataset(RgbdDataset):
    """The slambook2 ``ch5/rgbd`` layout: ``color/N.png``, ``depth/N.pgm`` (16-bit, mm) and
    ``pose.txt`` (line i: ``tx ty tz qx qy qz qw`` of frame i+1, camera-to-world)."""

    fmt = "nyu"
    DEFAULT_K = (518.0, 519.0, 325.5, 253.5)

    def __init__(self, root: Path, world: str = "y-down", K: np.ndarray | None = None) -> None:
        root = Path(root)
        pf = root / "pose.txt"
        if not pf.is_file() or not (root / "color").is_dir() or not (root / "depth").is_dir():
            raise DatasetError(f"{root} needs color/, depth/ and pose.txt (slambook layout)")
        rows = _number_rows(pf, 7, "be 'tx ty tz qx qy qz qw'")
        if K is None:
            fx, fy, cx, cy = self.DEFAULT_K
            K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        self._paths, poses = [], []
        for i, r in enumerate(rows):
            c = root / "color" / f"{i + 1}.png"
            d = root / "depth" / f"{i + 1}.pgm"
            if not c.is_file() or not d.is_file():
                raise DatasetError(f"{root}: pose line {i + 1} has no color/{i + 1}.png or depth/{i + 1}.pgm")
            q = r[3:7]
            if abs(np.linalg.norm(q) - 1.0) > 1e-3:
                raise DatasetError(f"{pf} line {i + 1}: quaternion norm {np.linalg.norm(q):.4f} is not 1")
            T = np.eye(4)
            T[:3, :3] = quat_xyzw_to_rotmat(q)
            T[:3, 3] = r[:3]
            poses.append(T)
            self._paths.append((c, d))
        h, w = read_depth_u16(self._paths[0][1]).shape
        super().__init__(root, K, w, h, world)
        self._poses = np.asarray(poses)
        self._stamps = synthetic_stamps(range(1, len(poses) + 1))
        self._names = [str(i + 1) for i in range(len(poses))]

    def _images(self, i: int):
        c, d = self._paths[i]
        return read_rgb(c), depth_to_metres(read_depth_u16(d), 1000.0), None, None
