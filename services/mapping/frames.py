"""Input frames of the mapper and their validation (bad frames are rejected with a reason)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from shared.datasets.frame import RgbSized
from shared.geometry import orthonormalize
from shared.mapdir import rigid_pose_problem

from .config import InputConfig


class FrameRejected(ValueError):
    """A frame the mapper will not fuse. ``code`` is a short stable reason key for counters."""

    def __init__(self, code: str, reason: str):
        super().__init__(f"{code}: {reason}")
        self.code = code
        self.reason = reason


@dataclass
class MapFrame(RgbSized):
    """One RGB-D frame in our conventions: rgb uint8 HxWx3 (RGB), depth float32 HxW metres
    (0 / NaN = invalid), K 3x3, world_from_camera 4x4 (optical camera), stamp int64 ns."""

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray | None
    world_from_camera: np.ndarray
    stamp_ns: int
    seq: int = -1


@dataclass
class RejectionStats:
    """Counts of rejected frames by reason code, and the last reason."""

    counts: Counter = field(default_factory=Counter)
    last: str | None = None

    def add(self, e: FrameRejected) -> None:
        self.counts[e.code] += 1
        self.last = str(e)

    @property
    def total(self) -> int:
        return int(sum(self.counts.values()))

    def as_dict(self) -> dict:
        return {"total": self.total, "by_reason": dict(self.counts), "last": self.last}


def validate_frame(f: MapFrame, cfg: InputConfig, last_stamp_ns: int | None = None,
                   expect_size: tuple[int, int] | None = None) -> MapFrame:
    """Check a frame; return a cleaned copy (depth float32 with invalid = 0, pose re-orthonormalised)
    or raise :class:`FrameRejected`. ``expect_size`` = (width, height) of the stream so far."""
    rgb = f.rgb
    if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise FrameRejected("bad_rgb", f"rgb must be HxWx3, got {getattr(rgb, 'shape', type(rgb).__name__)}")
    if rgb.dtype != np.uint8:
        raise FrameRejected("bad_rgb", f"rgb must be uint8, got {rgb.dtype}")
    h, w = rgb.shape[:2]
    if h < 8 or w < 8 or h * w > cfg.max_image_pixels:
        raise FrameRejected("bad_size", f"image size {w}x{h} is out of range")
    d = f.depth
    if not isinstance(d, np.ndarray) or d.ndim != 2:
        raise FrameRejected("bad_depth", f"depth must be HxW, got {getattr(d, 'shape', type(d).__name__)}")
    if d.shape != (h, w):
        raise FrameRejected("size_mismatch", f"depth is {d.shape[1]}x{d.shape[0]}, rgb is {w}x{h}")
    if not np.issubdtype(d.dtype, np.floating):
        raise FrameRejected("bad_depth", f"depth must be float metres, got {d.dtype} (convert mm with /1000)")
    if expect_size is not None and (w, h) != tuple(expect_size):
        raise FrameRejected("size_changed", f"frame is {w}x{h}, the stream so far was {expect_size[0]}x{expect_size[1]}")
    if f.K is None:
        raise FrameRejected("missing_intrinsics", "no camera intrinsics")
    K = np.asarray(f.K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise FrameRejected("bad_intrinsics", f"K must be a finite 3x3 matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or abs(K[1, 0]) > 1e-9 or abs(K[2, 0]) > 1e-9:
        raise FrameRejected("bad_intrinsics", "K must be [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
    if not (-0.5 <= K[0, 2] <= w - 0.5 and -0.5 <= K[1, 2] <= h - 0.5):
        raise FrameRejected("bad_intrinsics", f"principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) is outside the {w}x{h} image")
    T = np.asarray(f.world_from_camera, dtype=np.float64)
    problem = rigid_pose_problem(T, cfg.rotation_atol)
    if problem is not None:
        bad_shape = T.shape != (4, 4) or not np.all(np.isfinite(T))
        raise FrameRejected("bad_pose" if bad_shape else "non_rigid_pose", f"world_from_camera {problem}")
    T = T.copy()
    T[:3, :3] = orthonormalize(T[:3, :3])
    stamp = int(f.stamp_ns)
    if stamp < 0:
        raise FrameRejected("bad_stamp", f"negative stamp {stamp}")
    if last_stamp_ns is not None:
        if stamp == last_stamp_ns:
            raise FrameRejected("duplicate_stamp", f"stamp {stamp} equals the last accepted frame's")
        if stamp < last_stamp_ns:
            raise FrameRejected("out_of_order", f"stamp {stamp} is older than the last accepted {last_stamp_ns}")
    dd = d.astype(np.float32, copy=False)
    with np.errstate(invalid="ignore"):
        if np.any(dd < 0):
            raise FrameRejected("negative_depth", f"{int(np.count_nonzero(dd < 0))} pixels have negative depth")
        valid = np.isfinite(dd) & (dd >= cfg.min_depth_m) & (dd <= cfg.max_depth_m)
    frac = float(valid.mean())
    if frac < cfg.min_valid_depth_fraction:
        raise FrameRejected("no_depth", f"only {frac:.1%} of the pixels have valid depth "
                                        f"({cfg.min_depth_m}-{cfg.max_depth_m} m)")
    depth = np.where(valid, dd, np.float32(0)).astype(np.float32)
    return MapFrame(np.ascontiguousarray(rgb), depth, K, T, stamp, f.seq)
