"""Occupancy of a map directory (``shared.mapdir``), cached and updated incrementally.

:func:`load_occupancy` builds an :class:`~services.planning.occupancy.OccupancyMap` from a map's
Gaussians (``gaussians.ply``: obstacles and floor height) and keyframes (depth + pose: observed free
space), and keeps it as the artifact ``artifacts/planning/occupancy.npz`` with its description inside
(``cache_meta``: the map version, the keyframe ids integrated, the occupancy settings; one file, so
that a crash cannot pair one write's grid with another's description).
The next call reuses it: keyframes added since are integrated on top, and when the Gaussians changed
(a new map version) only the Gaussian layer is rebuilt. Different settings rebuild everything.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from services.planning.config import OccupancyConfig
from services.planning.occupancy import OccupancyError, OccupancyMap

__all__ = ["load_occupancy", "OCCUPANCY_ARTIFACT", "read_depth"]

OCCUPANCY_ARTIFACT = "planning/occupancy.npz"
CACHE_FORMAT = 3  # 2: the keyframes' path (driven corridor) is part of the state; 3: the description inside


def read_depth(info: Any) -> np.ndarray:
    """Depth in metres (float32, 0 = invalid) of a keyframe (``shared.mapdir.KeyframeInfo``),
    without decoding its colour image."""
    import cv2

    d16 = cv2.imread(str(info.depth_path), cv2.IMREAD_UNCHANGED)
    if d16 is None or d16.dtype != np.uint16:
        raise OccupancyError(f"keyframe {info.id}: cannot read a 16-bit depth PNG at {info.depth_path}")
    return (d16.astype(np.float32) / np.float32(info.depth_scale)).astype(np.float32)


def _set_gaussians(om: OccupancyMap, md: Any, cams: np.ndarray) -> int:
    """Put the Gaussians into ``om``; returns the map version used: the handle's, or the newest older
    stored one when its files do not verify (obstacles of an older version beat no obstacles)."""
    version, g = md.load_verified(fallback=True)
    if len(g) == 0:
        return version
    om.set_gaussians(g.means.astype(np.float64), g.scales().astype(np.float64), g.opacities().astype(np.float64),
                     quats_xyzw=g.quats_xyzw.astype(np.float64), camera_positions=cams)
    return version


def load_occupancy(
    mapdir: str | os.PathLike | Any,
    config: OccupancyConfig | None = None,
    use_cache: bool = True,
    write_cache: bool = True,
    progress: bool = False,
) -> OccupancyMap:
    """Occupancy of a map directory (see the module docstring).

    Args:
        mapdir: a path or an open ``shared.mapdir.MapDir``.
        config: occupancy settings.
        use_cache / write_cache: read / write the cached artifact.
        progress: show a tqdm bar on stderr while integrating keyframes.
    Raises:
        shared.mapdir.MapDirError: not a map directory.
        OccupancyError: the map has neither Gaussians nor keyframes.
    """
    from shared.mapdir import MapDir

    cfg = config or OccupancyConfig()
    md = mapdir if isinstance(mapdir, MapDir) else MapDir.open(Path(mapdir))
    md.reload()
    infos = md.keyframe_infos()
    ids = [int(i.id) for i in infos]
    cams = np.array([i.world_from_camera[:3, 3] for i in infos]).reshape(-1, 3)
    cfg_json = json.loads(cfg.model_dump_json())
    om: OccupancyMap | None = None
    done_ids: set[int] = set()
    cached_version = None
    if use_cache and md.has_artifact(OCCUPANCY_ARTIFACT):
        try:
            state = md.read_artifact_npz(OCCUPANCY_ARTIFACT)
            meta = json.loads(str(state.pop("cache_meta"))) if "cache_meta" in state else {}
            if meta.get("config") == cfg_json:
                om = OccupancyMap.from_state_dict(state, cfg)
                done_ids = {int(i) for i in meta.get("keyframe_ids", [])}
                cached_version = int(meta.get("map_version", -1))
                if not done_ids.issubset(ids) or meta.get("format") != CACHE_FORMAT:  # removed / old: rebuild
                    om, done_ids, cached_version = None, set(), None
        except (OSError, ValueError, KeyError):
            om, done_ids, cached_version = None, set(), None
    if om is None:
        om = OccupancyMap(cfg)
    changed = False
    gaussians_version = md.version if cached_version is None else cached_version
    if md.has_gaussians() and cached_version != md.version:
        gaussians_version = _set_gaussians(om, md, cams)
        changed = True
    todo = [i for i in infos if int(i.id) not in done_ids]
    it = todo
    if progress and todo:
        from tqdm import tqdm

        it = tqdm(todo, desc="occupancy: keyframes", unit="kf", file=None)
    for info in it:
        om.integrate_depth(read_depth(info), info.K, info.world_from_camera)
        changed = True
    if todo:  # the keyframes' camera centres are where the robot drove (the driven corridor)
        todo_sorted = sorted(todo, key=lambda i: int(i.id))
        om.add_robot_path([i.world_from_camera[:2, 3] for i in todo_sorted], continues=True)
    if om.grid is None:
        raise OccupancyError(f"map {md.path} has neither Gaussians nor keyframes to build an occupancy map from")
    if write_cache and (changed or not md.has_artifact(OCCUPANCY_ARTIFACT)):
        meta = {"map_version": gaussians_version, "keyframe_ids": sorted(ids), "config": cfg_json, "format": CACHE_FORMAT,
                "written_ns": time.time_ns()}
        md.write_artifact_npz(OCCUPANCY_ARTIFACT, **om.state_dict(), cache_meta=np.array(json.dumps(meta)))
    return om
