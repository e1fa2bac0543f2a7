"""The one frame type of every RGB-D source, and the base of all readers.

Conventions (``../shared/notes/ecosystem.md``): world REP-103 (x forward, y left, z up, metres) when
the source's up axis is known, optical cameras (x right, y down, z forward), ``world_from_camera``
4x4 float64, RGB uint8 ``[H, W, 3]`` in RGB order, depth float32 metres with 0 = invalid, K 3x3
(pixel centres at integer coordinates), time int64 nanoseconds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, overload

import numpy as np

from shared.geometry import BODY_FROM_OPTICAL, REP103_FROM_HABITAT

# Rotations taking a source world's axes to REP-103 (world side only; cameras stay optical).
#  z-up:   the source is already z-up (Replica, TUM's motion-capture frame, our own recordings).
#  y-up:   y is up (SUN3D / 3DMatch); rotated like Habitat's y-up world: x = -z_src, y = -x_src, z = y_src.
#  y-down: the world is an optical camera frame (x right, y down, z forward), as when a sequence's
#          first camera defines the world (7-Scenes, the slambook NYU poses): x = z_src, y = -x_src, z = -y_src.
WORLD_FROM_SOURCE: dict[str, np.ndarray] = {
    "z-up": np.eye(3),
    "y-up": REP103_FROM_HABITAT.copy(),
    "y-down": BODY_FROM_OPTICAL.copy(),
}


class DatasetError(ValueError):
    """A dataset folder or file that cannot be read (the message says which and why)."""


class RgbSized:
    """``width`` and ``height`` (pixels) of a record's ``rgb`` image [H, W, 3] (frames, keyframes)."""

    rgb: np.ndarray

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])


@dataclass
class Frame(RgbSized):
    """One RGB-D frame in the project's conventions.

    Attributes:
        rgb: uint8 ``[H, W, 3]``, RGB order.
        depth: float32 ``[H, W]`` z-depth in metres; 0 = invalid.
        K: float64 ``[3, 3]`` pinhole intrinsics of both images (depth registered to colour, or as
            the source provides it: see each reader).
        world_from_camera: float64 ``[4, 4]`` optical camera pose.
        stamp_ns: acquisition time, int ns (synthetic from the frame number at 30 Hz when the
            source has no clock).
        seq: index of the frame in its dataset.
        instance, semantic: optional int32 ``[H, W]`` ground-truth id images (simulator recordings).
        name: the source's name of the frame (file stem).
    """

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    world_from_camera: np.ndarray
    stamp_ns: int
    seq: int
    instance: np.ndarray | None = None
    semantic: np.ndarray | None = None
    name: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.rgb, np.ndarray) or self.rgb.dtype != np.uint8 or self.rgb.ndim != 3 or self.rgb.shape[2] != 3:
            raise DatasetError(f"rgb must be uint8 HxWx3, got {getattr(self.rgb, 'dtype', type(self.rgb))} {getattr(self.rgb, 'shape', '')}")
        h, w = self.rgb.shape[:2]
        self.depth = np.asarray(self.depth)
        if self.depth.shape != (h, w):
            raise DatasetError(f"depth shape {self.depth.shape} differs from rgb {(h, w)}")
        if self.depth.dtype != np.float32:
            self.depth = self.depth.astype(np.float32)
        self.K = np.asarray(self.K, dtype=np.float64)
        if self.K.shape != (3, 3) or not np.all(np.isfinite(self.K)) or self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise DatasetError(f"K must be a finite 3x3 intrinsics matrix, got {self.K.tolist()}")
        self.world_from_camera = np.asarray(self.world_from_camera, dtype=np.float64)
        if self.world_from_camera.shape != (4, 4) or not np.all(np.isfinite(self.world_from_camera)):
            raise DatasetError("world_from_camera must be a finite 4x4 matrix")
        for nm in ("instance", "semantic"):
            a = getattr(self, nm)
            if a is not None:
                a = np.asarray(a)
                if a.shape != (h, w):
                    raise DatasetError(f"{nm} shape {a.shape} differs from rgb {(h, w)}")
                setattr(self, nm, a.astype(np.int32, copy=False))
        self.stamp_ns = int(self.stamp_ns)
        self.seq = int(self.seq)


class RgbdDataset(Sequence):
    """A random-access sequence of :class:`Frame` (lazy: images load on access).

    Attributes:
        fmt: format name.
        root: the dataset folder.
        K: float64 [3, 3] intrinsics shared by all frames.
        width, height: image size in pixels.
        source_world: the source's world convention (a key of :data:`WORLD_FROM_SOURCE`).
        world_from_source: float64 [4, 4] applied to the source's poses (``T = world_from_source @ T_src``).
    """

    fmt: str = ""

    def __init__(self, root: Path, K: np.ndarray, width: int, height: int, source_world: str) -> None:
        if source_world not in WORLD_FROM_SOURCE:
            raise DatasetError(f"unknown world convention {source_world!r}; expected one of {sorted(WORLD_FROM_SOURCE)}")
        self.root = Path(root)
        self.K = np.asarray(K, dtype=np.float64)
        self.width, self.height = int(width), int(height)
        self.source_world = source_world
        self.world_from_source = np.eye(4)
        self.world_from_source[:3, :3] = WORLD_FROM_SOURCE[source_world]
        self._poses: np.ndarray = np.zeros((0, 4, 4))
        self._stamps: np.ndarray = np.zeros(0, np.int64)
        self._names: list[str] = []

    # subclasses fill _poses (source frame), _stamps, _names and implement _images(i)
    def _images(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
        raise NotImplementedError

    def __len__(self) -> int:
        return len(self._names)

    @property
    def poses(self) -> np.ndarray:
        """float64 ``[N, 4, 4]`` world_from_camera of every frame (converted), without reading images."""
        return np.einsum("ij,njk->nik", self.world_from_source, self._poses)

    @property
    def stamps_ns(self) -> np.ndarray:
        return self._stamps.copy()

    @property
    def names(self) -> list[str]:
        return list(self._names)

    @overload
    def __getitem__(self, i: int) -> Frame: ...

    @overload
    def __getitem__(self, i: slice) -> list[Frame]: ...

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        n = len(self)
        if not isinstance(i, (int, np.integer)):
            raise TypeError(f"frame index must be an int or slice, got {type(i).__name__}")
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"frame {i} out of range for {n} frames")
        rgb, depth, inst, sem = self._images(int(i))
        return Frame(rgb=rgb, depth=depth, K=self.K, world_from_camera=self.world_from_source @ self._poses[i],
                     stamp_ns=int(self._stamps[i]), seq=int(i), instance=inst, semantic=sem, name=self._names[i])

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.root)!r}, frames={len(self)}, {self.width}x{self.height}, world={self.source_world})"


# ------------------------------------------------------------------------------------- image IO
def read_rgb(path: Path) -> np.ndarray:
    """uint8 RGB ``[H, W, 3]`` of an image file (cv2 reads BGR: converted here)."""
    import cv2

    im = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if im is None:
        raise DatasetError(f"cannot read colour image {path}")
    return np.ascontiguousarray(im[:, :, ::-1])


def read_depth_u16(path: Path) -> np.ndarray:
    """uint16 ``[H, W]`` raw depth of a 16-bit PNG or PGM (PGM samples are big-endian by spec)."""
    import cv2

    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if im is None:
        raise DatasetError(f"cannot read depth image {path}")
    if im.dtype != np.uint16 or im.ndim != 2:
        raise DatasetError(f"depth image {path} is {im.dtype} {im.shape}, expected 16-bit single channel")
    return im


def depth_to_metres(raw: np.ndarray, units_per_m: float, invalid_values: tuple[int, ...] = (), max_m: float | None = None) -> np.ndarray:
    """float32 metres of raw integer depth; 0, ``invalid_values`` and values beyond ``max_m`` become 0."""
    d = raw.astype(np.float32) / np.float32(units_per_m)
    bad = raw == 0
    for v in invalid_values:
        bad |= raw == v
    if max_m is not None:
        bad |= d > max_m
    d[bad] = 0.0
    return d


def synthetic_stamps(frame_numbers, rate_hz: float = 30.0) -> np.ndarray:
    """int64 ns stamps of frames numbered at a nominal rate (for sources without a clock)."""
    return np.round(np.asarray(frame_numbers, dtype=np.float64) * (1e9 / rate_hz)).astype(np.int64)
