"""A scanned mesh as a home with goal objects: instances derived from the mesh's geometry alone.

A scan (e.g. a Replica room) carries colour but no instance labels. Goal objects are defined here by
geometry, in steps that anyone can rerun on the same file and get the same objects:

1. structure is removed: triangles whose centroid is within ``floor_margin_m`` of the floor or
   ``ceiling_margin_m`` of the ceiling, and triangles within ``wall_margin_m`` (horizontally) of the
   convex hull of the mesh's footprint (the walls, and whatever stands flush against them);
2. the rest is split into connected components (triangles sharing a vertex);
3. a component is a goal object when it stands on the floor (its lowest point within
   ``max_bottom_m`` of the floor), has at least ``min_area_m2`` of surface and its bounding box
   is between ``min_extent_m`` and ``max_extent_m`` on its longest side.

Each object's triangles get its instance id (so instance renders, object masks and the success
criterion work as on generated homes). Their category is :data:`SCAN_CATEGORY`, not a guessed
class name: nothing in the geometry says what an object is, and semantic ids stay 0 ("void",
unlabelled scan geometry). Episodes then use ``EpisodeConfig(categories=(SCAN_CATEGORY,))``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from services.sim.scene import Scene, SceneError, SceneObject

SCAN_CATEGORY = "scan object"  # the category of objects segmented from a scan by geometry


@dataclass(frozen=True)
class ScanSegmentation:
    """Thresholds of :func:`segment_objects` (metres, square metres)."""

    floor_margin_m: float = 0.04
    ceiling_margin_m: float = 0.2
    wall_margin_m: float = 0.25
    max_bottom_m: float = 0.35
    min_area_m2: float = 0.3
    min_extent_m: float = 0.3
    max_extent_m: float = 2.5


def _hull_distance(xy: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Distance (m) of points ``xy [N, 2]`` inside the convex hull of ``footprint [M, 2]`` to its border."""
    from scipy.spatial import ConvexHull

    eq = ConvexHull(footprint).equations  # a x + b y + c <= 0 inside, (a, b) unit
    return -(xy @ eq[:, :2].T + eq[:, 2]).max(axis=1)


def segment_objects(scene: Scene, cfg: ScanSegmentation | None = None) -> list[np.ndarray]:
    """Triangle indices of each goal object of a scanned ``scene`` (see the module docstring), ordered
    by their bounding-box centre (x, then y) so that ids are stable."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    cfg = cfg or ScanSegmentation()
    V, T = scene.vertices, scene.triangles
    c = V[T].mean(axis=1)
    area = scene.triangle_areas()
    floor, ceiling = scene.floor_z, scene.ceiling_z
    keep = ((c[:, 2] > floor + cfg.floor_margin_m) & (c[:, 2] < ceiling - cfg.ceiling_margin_m)
            & (_hull_distance(c[:, :2], V[:, :2]) > cfg.wall_margin_m))
    idx = np.nonzero(keep)[0]
    if len(idx) == 0:
        return []
    # bipartite triangle-vertex graph: triangles sharing a vertex end in one component
    rows = np.repeat(idx, 3)
    cols = T[idx].reshape(-1) + len(T)
    n = len(T) + len(V)
    g = sp.coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    lab = lab[idx]
    objects = []
    for comp in np.unique(lab):
        tris = idx[lab == comp]
        P = V[T[tris]].reshape(-1, 3)
        lo, hi = P.min(axis=0), P.max(axis=0)
        longest = float((hi - lo).max())
        if (area[tris].sum() >= cfg.min_area_m2 and lo[2] - floor <= cfg.max_bottom_m
                and cfg.min_extent_m <= longest <= cfg.max_extent_m):
            objects.append(tris)
    objects.sort(key=lambda t: tuple(np.round(V[T[t]].reshape(-1, 3).mean(axis=0)[:2], 3)))
    return objects


def scan_home(path: str | Path, up: str = "z", cfg: ScanSegmentation | None = None, name: str | None = None) -> Scene:
    """The scanned mesh at ``path`` as a scene whose goal objects are :func:`segment_objects`'s
    components (ids 1..n, category :data:`SCAN_CATEGORY`); raises :class:`SceneError` when the
    segmentation finds none."""
    scene = Scene.from_mesh(path, up=up, name=name)
    V, T = scene.vertices, scene.triangles
    area = scene.triangle_areas()
    parts = segment_objects(scene, cfg)
    if not parts:
        raise SceneError(f"{path}: the geometric segmentation found no object standing on the floor")
    inst = np.zeros(len(T), np.int32)
    objs = []
    for i, tris in enumerate(parts, start=1):
        inst[tris] = i
        P = V[T[tris]].reshape(-1, 3)
        lo, hi = P.min(axis=0), P.max(axis=0)
        objs.append(SceneObject(id=i, category=SCAN_CATEGORY, semantic_id=0, center=((lo + hi) / 2).tolist(),
                                bbox_min=lo.tolist(), bbox_max=hi.tolist(), size=(hi - lo).tolist(),
                                model="scan segment", description=f"connected scan component {i} "
                                f"({len(tris)} triangles)", surface_area=float(area[tris].sum())))
    meta = {**scene.meta, "objects_from": "geometric segmentation (services.sim.scanned)",
            "segmentation": asdict(cfg or ScanSegmentation())}
    return Scene(V, T, scene.vertex_uv, scene.tri_material, inst, scene.tri_semantic, scene.materials,
                 objects=objs, vertex_color=scene.vertex_color, textures=scene.textures, meta=meta)
