"""Our own RGB-D recording format (``gsm``): a folder anyone can open with standard tools.

Layout::

    REC/
      meta.json            {"format": "gsm-rgbd", "version": 1, "frames": N, "width": W, "height": H,
                            "depth_scale": 0.001, "world": "REP-103", "camera": "optical",
                            "has_ids": bool, "has_true_poses": bool, "source": "...", ...}
      intrinsics.json      {"width": W, "height": H, "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
                            "distortion_model": "none", "distortion": [], "depth_scale": 0.001}
      poses.jsonl          one line per frame, in order:
                           {"seq": i, "stamp_ns": t, "position": [x, y, z], "orientation": [x, y, z, w]}
                           (world_from_camera: optical camera in the REP-103 world, metres, xyzw)
      poses_true.jsonl     optional, same form: ground truth when poses.jsonl is a noisy estimate
      rgb/NNNNNN.png       8-bit RGB
      depth/NNNNNN.png     16-bit depth in millimetres (value * depth_scale = metres), 0 = invalid
      ids/instance/NNNNNN.png, ids/semantic/NNNNNN.png   optional 16-bit id images

``meta.json`` is written first with ``"complete": false`` and rewritten on :meth:`GsmWriter.close`,
so an interrupted recording is recognisable and still readable up to its last pose line.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from shared.datasets.frame import DatasetError, Frame, RgbdDataset, read_depth_u16, read_rgb
from shared.fsutil import format_mismatch
from shared.geometry import matrix_to_pose, pose_to_matrix

FORMAT = "gsm-rgbd"
VERSION = 1
DEPTH_SCALE = 0.001  # metres per unit of the 16-bit depth PNGs


def _write_png(path: Path, img: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise DatasetError(f"could not write {path}")


def _pose_line(seq: int, stamp_ns: int, T: np.ndarray) -> str:
    p, q = matrix_to_pose(T)
    return json.dumps({"seq": int(seq), "stamp_ns": int(stamp_ns), "position": [float(v) for v in p],
                       "orientation": [float(v) for v in q]}) + "\n"


class GsmWriter:
    """Writes a ``gsm`` recording frame by frame (a context manager).

    Args:
        root: the folder to create (must not hold a recording unless ``overwrite``).
        K: float [3, 3] intrinsics of every frame; ``width``/``height`` their image size.
        source: free text saying where the frames come from.
        meta: extra JSON-serialisable entries for ``meta.json`` (scene, robot config, ...).
    """

    def __init__(self, root: str | Path, K: np.ndarray, width: int, height: int, source: str = "",
                 meta: dict[str, Any] | None = None, overwrite: bool = False) -> None:
        self.root = Path(root)
        if (self.root / "meta.json").exists() and not overwrite:
            raise DatasetError(f"{self.root} already holds a recording (pass overwrite=True to replace it)")
        self.K = np.asarray(K, dtype=np.float64)
        if self.K.shape != (3, 3):
            raise DatasetError("K must be 3x3")
        self.width, self.height = int(width), int(height)
        self.n = 0
        self.has_ids = False
        self.has_true = False
        self.meta = {"format": FORMAT, "version": VERSION, "width": self.width, "height": self.height,
                     "depth_scale": DEPTH_SCALE, "world": "REP-103 (x forward, y left, z up), metres",
                     "camera": "optical (x right, y down, z forward)", "source": source,
                     "created_ns": time.time_ns(), **(meta or {})}
        for sub in ("rgb", "depth"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        if overwrite:
            for f in ("poses.jsonl", "poses_true.jsonl"):
                (self.root / f).unlink(missing_ok=True)
        (self.root / "intrinsics.json").write_text(json.dumps(
            {"width": self.width, "height": self.height, "K": self.K.tolist(), "distortion_model": "none",
             "distortion": [], "depth_scale": DEPTH_SCALE}, indent=2) + "\n")
        self._write_meta(complete=False)
        self._poses = open(self.root / "poses.jsonl", "w")
        self._true = None

    def _write_meta(self, complete: bool) -> None:
        m = dict(self.meta, frames=self.n, has_ids=self.has_ids, has_true_poses=self.has_true, complete=complete)
        (self.root / "meta.json").write_text(json.dumps(m, indent=2, default=str) + "\n")

    def write(self, frame: Frame, true_world_from_camera: np.ndarray | None = None) -> int:
        """Append one frame (its ``seq`` is replaced by the running index); returns that index."""
        if frame.width != self.width or frame.height != self.height:
            raise DatasetError(f"frame is {frame.width}x{frame.height}, recording is {self.width}x{self.height}")
        if not np.allclose(frame.K, self.K, atol=1e-6):
            raise DatasetError("frame intrinsics differ from the recording's")
        i = self.n
        name = f"{i:06d}.png"
        _write_png(self.root / "rgb" / name, np.ascontiguousarray(frame.rgb[:, :, ::-1]))
        mm = np.round(np.nan_to_num(frame.depth, nan=0.0) / DEPTH_SCALE)
        mm[(mm < 0) | (mm > 65535)] = 0  # beyond 65.5 m: invalid rather than clipped
        _write_png(self.root / "depth" / name, mm.astype(np.uint16))
        if frame.instance is not None or frame.semantic is not None:
            if i > 0 and not self.has_ids:
                raise DatasetError("id images must be given for every frame or none")
            self.has_ids = True
            for nm, a in (("instance", frame.instance), ("semantic", frame.semantic)):
                if a is None:
                    raise DatasetError(f"frame {i} has no {nm} ids while the recording has ids")
                if a.min() < 0 or a.max() > 65535:
                    raise DatasetError(f"{nm} ids must be in 0..65535")
                _write_png(self.root / "ids" / nm / name, a.astype(np.uint16))
        elif self.has_ids:
            raise DatasetError(f"frame {i} has no ids while the recording has ids")
        self._poses.write(_pose_line(i, frame.stamp_ns, frame.world_from_camera))
        if true_world_from_camera is not None:
            if self._true is None:
                if i > 0:
                    raise DatasetError("true poses must be given for every frame or none")
                self._true = open(self.root / "poses_true.jsonl", "w")
                self.has_true = True
            self._true.write(_pose_line(i, frame.stamp_ns, true_world_from_camera))
        elif self._true is not None:
            raise DatasetError(f"frame {i} has no true pose while the recording has them")
        self.n += 1
        return i

    def flush(self) -> None:
        """Push the poses written so far to the files: a recording cut here (the process dies, meta
        still says incomplete) reads up to its last pose."""
        for f in (self._poses, self._true):
            if f is not None:
                f.flush()

    def close(self) -> Path:
        if self._poses is not None:
            self._poses.close()
            self._poses = None
        if self._true is not None:
            self._true.close()
            self._true = None
        self._write_meta(complete=True)
        return self.root

    def __enter__(self) -> "GsmWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def write_gsm(root: str | Path, frames: Iterable[Frame], source: str = "", meta: dict[str, Any] | None = None,
              overwrite: bool = False) -> Path:
    """Write frames (all with the same K and size) as a ``gsm`` recording."""
    it = iter(frames)
    try:
        first = next(it)
    except StopIteration:
        raise DatasetError("no frames to write") from None
    with GsmWriter(root, first.K, first.width, first.height, source=source, meta=meta, overwrite=overwrite) as w:
        w.write(first)
        for f in it:
            w.write(f)
    return Path(root)


def _read_poses(path: Path) -> tuple[np.ndarray, np.ndarray, list[int]]:
    Ts, stamps, seqs = [], [], []
    for ln, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            T = pose_to_matrix(d["position"], d["orientation"])
            stamps.append(int(d["stamp_ns"]))
            seqs.append(int(d["seq"]))
        except (json.JSONDecodeError, KeyError, ValueError, TypeError) as exc:
            raise DatasetError(f"{path} line {ln}: {exc}") from exc
        Ts.append(T)
    return np.asarray(Ts).reshape(-1, 4, 4), np.asarray(stamps, np.int64), seqs


class GsmDataset(RgbdDataset):
    """Reader of a ``gsm`` recording (see the module docstring)."""

    fmt = "gsm"

    def __init__(self, root: str | Path) -> None:
        root = Path(root)
        try:
            meta = json.loads((root / "meta.json").read_text())
            intr = json.loads((root / "intrinsics.json").read_text())
        except FileNotFoundError as exc:
            raise DatasetError(f"{root} is not a gsm recording: {exc.filename} is missing") from exc
        except json.JSONDecodeError as exc:
            raise DatasetError(f"{root}: broken JSON ({exc})") from exc
        if why := format_mismatch(meta, FORMAT, VERSION, root / "meta.json"):
            raise DatasetError(why)
        super().__init__(root, np.asarray(intr["K"], dtype=np.float64), intr["width"], intr["height"], "z-up")
        self.meta = meta
        self.depth_scale = float(intr.get("depth_scale", DEPTH_SCALE))
        self._poses, self._stamps, seqs = _read_poses(root / "poses.jsonl")
        if seqs != list(range(len(seqs))):
            raise DatasetError(f"{root / 'poses.jsonl'}: seq numbers are not 0..N-1 in order")
        n = len(seqs)
        if meta.get("complete") and int(meta.get("frames", n)) != n:
            raise DatasetError(f"{root}: meta.json says {meta.get('frames')} frames, poses.jsonl has {n}")
        self._names = [f"{i:06d}" for i in range(n)]
        self.has_ids = bool(meta.get("has_ids"))
        self.true_poses = None
        if (root / "poses_true.jsonl").is_file():
            self.true_poses, _, _ = _read_poses(root / "poses_true.jsonl")

    def _images(self, i: int):
        name = f"{i:06d}.png"
        rgb = read_rgb(self.root / "rgb" / name)
        depth = read_depth_u16(self.root / "depth" / name).astype(np.float32) * np.float32(self.depth_scale)
        inst = sem = None
        if self.has_ids:
            inst = read_depth_u16(self.root / "ids" / "instance" / name).astype(np.int32)
            sem = read_depth_u16(self.root / "ids" / "semantic" / name).astype(np.int32)
        return rgb, depth, inst, sem
