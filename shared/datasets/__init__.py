"""RGB-D datasets in the project's conventions: one :class:`Frame` type, one :func:`open_dataset`.

>>> ds = open_dataset("../shared/data/sun3d-studyroom", "sun3d")
>>> len(ds), ds.K, ds.poses.shape          # poses without reading any image
>>> f = ds[0]                              # Frame: rgb uint8 HxWx3, depth float32 m, K, world_from_camera
>>> for f in ds: ...

Formats: ``7scenes``, ``sun3d`` (3DMatch form), ``tum``, ``replica`` (NICE-SLAM form), ``nyu``
(slambook form), ``rosbag2`` (sqlite3 or MCAP: :mod:`shared.ros.bag`) and ``gsm`` (our own
recordings, :mod:`shared.datasets.gsm_format`). Poses come out as
``world_from_camera`` with optical cameras in a REP-103 world when the source's up axis is known;
see :mod:`shared.datasets.readers` for each format's conversion.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shared.datasets.frame import WORLD_FROM_SOURCE, DatasetError, Frame, RgbdDataset
from shared.datasets.gsm_format import GsmDataset, GsmWriter, write_gsm
from shared.datasets.readers import (
    NyuSlambookDataset,
    ReplicaDataset,
    TumDataset,
    open_7scenes,
    open_sun3d,
)

FORMATS = ("7scenes", "sun3d", "tum", "replica", "nyu", "gsm", "rosbag2")
DEFAULT_WORLD = {"7scenes": "y-down", "sun3d": "y-up", "tum": "z-up", "replica": "z-up", "nyu": "y-down", "gsm": "z-up",
                 "rosbag2": "z-up"}


def detect_format(path: str | Path) -> str:
    """Guess a folder's format from its files; raises :class:`DatasetError` when it cannot tell
    (7-Scenes and SUN3D/3DMatch share one layout: name the format)."""
    p = Path(path)
    if p.is_file() and p.suffix in (".mcap", ".db3"):
        return "rosbag2"
    if not p.is_dir():
        raise DatasetError(f"{p} is not a folder")
    if (p / "metadata.yaml").is_file():
        return "rosbag2"
    if (p / "meta.json").is_file() and (p / "poses.jsonl").is_file():
        return "gsm"
    if (p / "traj.txt").is_file() and (p / "results").is_dir():
        return "replica"
    if (p / "rgb.txt").is_file() and (p / "depth.txt").is_file():
        return "tum"
    if (p / "pose.txt").is_file() and (p / "color").is_dir() and (p / "depth").is_dir():
        return "nyu"
    if next(p.rglob("frame-*.pose.txt"), None) is not None:
        raise DatasetError(f"{p} has the 7-Scenes / 3DMatch layout: pass the format (7scenes or sun3d); "
                           "they differ in their world's up axis")
    raise DatasetError(f"cannot tell the format of {p}; expected one of {', '.join(FORMATS)}")


def open_dataset(path: str | Path, fmt: str = "auto", *, world: str = "auto", K: np.ndarray | None = None,
                 topics: str | None = None) -> RgbdDataset:
    """Open an RGB-D sequence as a random-access sequence of :class:`Frame`.

    Args:
        path: the dataset folder (for ``replica``: the scene folder holding ``results/``).
        fmt: one of :data:`FORMATS`, or ``"auto"`` (:func:`detect_format`).
        world: the source world's convention (``"z-up"``, ``"y-up"``, ``"y-down"``); ``"auto"`` uses the
            format's default (:data:`DEFAULT_WORLD`).
        K: override the intrinsics (3x3).
        topics: ``rosbag2`` only: ``"colour=/topic,depth=/topic,camera_info=/topic"`` over the
            RealSense defaults (:func:`shared.ros.bag.parse_topics`).

    Raises:
        DatasetError: unknown format, missing or malformed files.
    """
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"{p} does not exist")
    if fmt == "auto":
        fmt = detect_format(p)
    if fmt not in FORMATS:
        raise DatasetError(f"unknown dataset format {fmt!r}; expected one of {', '.join(FORMATS)}")
    w = DEFAULT_WORLD[fmt] if world == "auto" else world
    if w not in WORLD_FROM_SOURCE:
        raise DatasetError(f"unknown world convention {w!r}; expected auto or one of {sorted(WORLD_FROM_SOURCE)}")
    Km = None if K is None else np.asarray(K, dtype=np.float64).reshape(3, 3)
    if fmt == "rosbag2":
        from shared.ros.bag import RosbagDataset, parse_topics

        if w != "z-up":
            raise DatasetError("rosbag2 worlds are ROS map / odom frames (REP-103); world must be auto or z-up")
        return RosbagDataset(p, parse_topics(topics))
    if topics is not None:
        raise DatasetError(f"topics apply to rosbag2 recordings, not {fmt}")
    if fmt == "7scenes":
        return open_7scenes(p, w, Km)
    if fmt == "sun3d":
        return open_sun3d(p, w, Km)
    if fmt == "tum":
        return TumDataset(p, w, Km)
    if fmt == "replica":
        return ReplicaDataset(p, w, Km)
    if fmt == "nyu":
        return NyuSlambookDataset(p, w, Km)
    if w != "z-up":
        raise DatasetError("gsm recordings are REP-103 already; world must be auto or z-up")
    ds = GsmDataset(p)
    if Km is not None:
        ds.K = Km
    return ds


__all__ = [
    "Frame", "RgbdDataset", "DatasetError", "open_dataset", "detect_format", "FORMATS", "DEFAULT_WORLD",
    "WORLD_FROM_SOURCE", "GsmWriter", "GsmDataset", "write_gsm",
]
