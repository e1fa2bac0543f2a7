"""A renderable, navigable scene: triangles with procedural materials, objects and rooms.

Conventions: world REP-103 (x forward, y left, z up, metres), the floor at z = 0 (a scanned mesh is
shifted so that its floor is at 0 and the shift is recorded in ``meta["world_from_source"]``).
Cameras are pinhole with a 3x3 ``K`` (pixel centres at integer coordinates, OpenCV) and an optical
``world_from_camera`` 4x4 (x right, y down, z forward).

Rendering uses ``open3d.t.geometry.RaycastingScene``: one ray per pixel through
``K^-1 [u, v, 1]``; because those directions have unit z in the camera frame, the hit distance is
the z-depth. Colours come from the hit triangle's material evaluated at the interpolated texture
coordinates (``services.sim.textures``) times a Lambert factor of fixed lights.

On disk a scene is a folder (:meth:`Scene.save` / :meth:`Scene.load`)::

    scene.json     meta, rooms, doors, materials, semantic classes
    objects.json   one entry per object: id, category, centre, bbox, yaw, materials, description
    geometry.npz   vertices, triangles, texture coordinates, per-triangle material/instance/semantic
    mesh.ply       the same triangles with colours baked per vertex (for any mesh viewer)
    topdown.png    a labelled top-down picture
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from shared.categories import GOAL_CATEGORIES, SEMANTIC_CLASSES, SEMANTIC_ID
from shared.fsutil import format_mismatch
from services.sim.textures import LIGHTS, Material, lambert, shade_material

FORMAT_NAME = "gsm-scene"
FORMAT_VERSION = 1


class SceneError(ValueError):
    """A scene that cannot be built, loaded or rendered (the message says why)."""


# -------------------------------------------------------------------------------------- records
@dataclass
class SceneObject:
    """One annotated object.

    Attributes:
        id: instance id (>= 1), the value of its pixels in instance renders.
        category: semantic class name (``shared.categories``).
        semantic_id: class id of its pixels in semantic renders.
        center: world centre of its axis-aligned bounding box, metres.
        bbox_min, bbox_max: world axis-aligned bounding box, metres.
        size: extents (length along its front axis, width, height) in its own frame, metres.
        yaw: heading of its front (+x of its own frame) about world z, radians.
        room_id: the room it stands in (-1 if none).
        model: the catalogue model it was made from; instances of one model differ in ``variant``.
        variant: what was changed from the model ("", "colour", "texture", "shape").
        materials: the materials of its parts (``Material.describe()`` strings, in part order).
        description: a short human description.
        surface_area: total triangle area, m^2.
    """

    id: int
    category: str
    semantic_id: int
    center: list[float]
    bbox_min: list[float]
    bbox_max: list[float]
    size: list[float]
    yaw: float = 0.0
    room_id: int = -1
    model: str = ""
    variant: str = ""
    materials: list[str] = field(default_factory=list)
    description: str = ""
    surface_area: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k in ("center", "bbox_min", "bbox_max", "size"):
            d[k] = [round(float(x), 5) for x in d[k]]
        d["yaw"] = round(float(self.yaw), 6)
        d["surface_area"] = round(float(self.surface_area), 5)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SceneObject":
        try:
            return cls(**d)
        except TypeError as exc:
            raise SceneError(f"bad object entry {d!r}: {exc}") from exc

    @property
    def is_goal_category(self) -> bool:
        return self.category in GOAL_CATEGORIES


@dataclass
class Room:
    """An axis-aligned room ``rect = (x0, y0, x1, y1)`` in world metres (wall centre lines)."""

    id: int
    type: str
    rect: list[float]
    name: str = ""

    @property
    def area(self) -> float:
        x0, y0, x1, y1 = self.rect
        return (x1 - x0) * (y1 - y0)

    def contains(self, x: float, y: float) -> bool:
        x0, y0, x1, y1 = self.rect
        return x0 <= x <= x1 and y0 <= y <= y1


@dataclass
class Door:
    """A doorway between rooms ``rooms = (a, b)``: centre ``(x, y)`` on the wall line, clear width
    and height in metres, ``axis`` = the wall's direction ("x": the wall runs along x)."""

    id: int
    rooms: list[int]
    center: list[float]
    width: float
    height: float
    axis: str


@dataclass
class RenderResult:
    """One rendered view.

    Attributes:
        rgb: uint8 ``[H, W, 3]`` RGB (None if not requested).
        depth: float32 ``[H, W]`` z-depth in metres along the optical axis; 0 = no hit / out of range.
        instance: int32 ``[H, W]`` object id (0 = structure or no hit; None if not requested).
        semantic: int32 ``[H, W]`` semantic class id (0 = void; None if not requested).
    """

    rgb: np.ndarray | None
    depth: np.ndarray
    instance: np.ndarray | None = None
    semantic: np.ndarray | None = None

    @property
    def hit(self) -> np.ndarray:
        return self.depth > 0


# ---------------------------------------------------------------------------------------- scene
class Scene:
    """Triangles + materials + annotations, with rendering, free space and persistence.

    Arrays (all in world metres):
        vertices float32 ``[V, 3]``, triangles int32 ``[T, 3]`` (indices into vertices),
        vertex_uv float32 ``[V, 2]`` texture coordinates (metres; [0, 1] for image materials),
        vertex_color float32 ``[V, 3]`` in [0, 1] (used by ``vertex`` materials; may be None),
        tri_material / tri_instance / tri_semantic int32 ``[T]``.
    """

    def __init__(
        self,
        vertices: np.ndarray,
        triangles: np.ndarray,
        vertex_uv: np.ndarray,
        tri_material: np.ndarray,
        tri_instance: np.ndarray,
        tri_semantic: np.ndarray,
        materials: Sequence[Material],
        objects: Iterable[SceneObject] = (),
        rooms: Iterable[Room] = (),
        doors: Iterable[Door] = (),
        vertex_color: np.ndarray | None = None,
        textures: Sequence[np.ndarray] = (),
        meta: dict[str, Any] | None = None,
    ) -> None:
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
        self.triangles = np.ascontiguousarray(triangles, dtype=np.int32).reshape(-1, 3)
        self.vertex_uv = np.ascontiguousarray(vertex_uv, dtype=np.float32).reshape(-1, 2)
        self.tri_material = np.ascontiguousarray(tri_material, dtype=np.int32).reshape(-1)
        self.tri_instance = np.ascontiguousarray(tri_instance, dtype=np.int32).reshape(-1)
        self.tri_semantic = np.ascontiguousarray(tri_semantic, dtype=np.int32).reshape(-1)
        self.materials = list(materials)
        self.objects = list(objects)
        self.rooms = list(rooms)
        self.doors = list(doors)
        self.vertex_color = None if vertex_color is None else np.ascontiguousarray(vertex_color, np.float32).reshape(-1, 3)
        self.textures = [np.ascontiguousarray(t, dtype=np.uint8) for t in textures]
        self.meta = dict(meta or {})
        self._validate()
        self._rc = None
        self._obj_rc: dict[int, Any] = {}
        self._dir_cache: dict[tuple, np.ndarray] = {}
        self._free_cache: dict[tuple, Any] = {}
        self._tri_uv: np.ndarray | None = None

    # ------------------------------------------------------------------------------ validation
    def _validate(self) -> None:
        V, T = len(self.vertices), len(self.triangles)
        if T == 0:
            raise SceneError("a scene needs at least one triangle")
        if not np.all(np.isfinite(self.vertices)):
            raise SceneError("vertices must be finite")
        if self.triangles.min() < 0 or self.triangles.max() >= V:
            raise SceneError("triangle vertex index out of range")
        if len(self.vertex_uv) != V:
            raise SceneError(f"vertex_uv has {len(self.vertex_uv)} rows, expected {V}")
        for name in ("tri_material", "tri_instance", "tri_semantic"):
            if len(getattr(self, name)) != T:
                raise SceneError(f"{name} has {len(getattr(self, name))} entries, expected {T}")
        if len(self.materials) == 0 or self.tri_material.min() < 0 or self.tri_material.max() >= len(self.materials):
            raise SceneError("tri_material refers to a missing material")
        if self.tri_semantic.min() < 0:
            raise SceneError("semantic ids must be >= 0")
        for m in self.materials:
            if m.kind == "vertex" and (self.vertex_color is None or len(self.vertex_color) != V):
                raise SceneError("a 'vertex' material needs vertex_color for every vertex")
            if m.kind == "image" and not (0 <= m.texture < len(self.textures)):
                raise SceneError(f"image material refers to missing texture {m.texture}")
        ids = [o.id for o in self.objects]
        if len(set(ids)) != len(ids) or any(i <= 0 for i in ids):
            raise SceneError("object ids must be unique and >= 1")

    # ------------------------------------------------------------------------------ properties
    @property
    def name(self) -> str:
        return str(self.meta.get("name", "scene"))

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned bounds ``(min[3], max[3])`` of all triangles."""
        used = self.vertices[self.triangles.reshape(-1)]
        return used.min(axis=0).astype(np.float64), used.max(axis=0).astype(np.float64)

    @property
    def floor_z(self) -> float:
        return float(self.meta.get("floor_z", 0.0))

    @property
    def ceiling_z(self) -> float:
        return float(self.meta.get("ceiling_z", self.bounds[1][2]))

    def object(self, object_id: int) -> SceneObject:
        for o in self.objects:
            if o.id == object_id:
                return o
        raise KeyError(f"scene {self.name} has no object {object_id}")

    def objects_of(self, category: str) -> list[SceneObject]:
        return [o for o in self.objects if o.category == category]

    def room_at(self, x: float, y: float) -> Room | None:
        for r in self.rooms:
            if r.contains(x, y):
                return r
        return None

    def triangle_areas(self) -> np.ndarray:
        v = self.vertices.astype(np.float64)
        t = self.triangles
        return 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)

    # ------------------------------------------------------------------------------ raycasting
    def _raycaster(self):
        if self._rc is None:
            import open3d as o3d

            rc = o3d.t.geometry.RaycastingScene()
            rc.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.triangles.astype(np.uint32)))
            self._rc = rc
        return self._rc

    def cast_rays(self, origins: np.ndarray, directions: np.ndarray) -> dict[str, np.ndarray]:
        """Cast rays ``[N, 3]`` origins / directions (world). Returns ``t_hit`` [N] (in units of the
        direction's length; inf = miss), ``triangle`` [N] int64 (-1 = miss), ``bary`` [N, 2], ``normal`` [N, 3]."""
        import open3d as o3d

        o = np.asarray(origins, dtype=np.float32).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float32).reshape(-1, 3)
        if len(o) != len(d):
            raise SceneError("origins and directions differ in length")
        rays = np.ascontiguousarray(np.concatenate([o, d], axis=1))
        out = self._raycaster().cast_rays(o3d.core.Tensor.from_numpy(rays))
        prim = out["primitive_ids"].numpy().astype(np.int64)
        t_hit = out["t_hit"].numpy()
        miss = ~np.isfinite(t_hit)
        prim[miss] = -1
        return {"t_hit": t_hit, "triangle": prim, "bary": out["primitive_uvs"].numpy(), "normal": out["primitive_normals"].numpy()}

    def _pixel_dirs(self, K: np.ndarray, width: int, height: int) -> np.ndarray:
        key = (width, height, K.tobytes())
        d = self._dir_cache.get(key)
        if d is None:
            u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
            pix = np.stack([u.ravel(), v.ravel(), np.ones(width * height)], axis=0)
            d = (np.linalg.inv(K) @ pix).T
            d /= d[:, 2:3]  # unit z in the camera frame: t_hit is the z-depth
            d = np.ascontiguousarray(d, dtype=np.float32)
            if len(self._dir_cache) > 8:
                self._dir_cache.clear()
            self._dir_cache[key] = d
        return d

    def render(
        self,
        K: np.ndarray,
        width: int,
        height: int,
        world_from_camera: np.ndarray,
        *,
        rgb: bool = True,
        ids: bool = True,
        min_depth: float = 0.0,
        max_depth: float = math.inf,
    ) -> RenderResult:
        """Render one pinhole view.

        Args:
            K: float ``[3, 3]`` intrinsics (pixels).
            width, height: image size in pixels.
            world_from_camera: float ``[4, 4]`` optical camera pose in the world.
            rgb: compute colours (False: depth and ids only, faster).
            ids: compute instance / semantic id images.
            min_depth, max_depth: depth outside ``[min_depth, max_depth]`` is reported as 0 (invalid),
                like a range-limited sensor; colour and ids are unaffected.

        Returns:
            :class:`RenderResult` (uint8 RGB, float32 z-depth metres, int32 ids).
        """
        K = np.asarray(K, dtype=np.float64)
        T = np.asarray(world_from_camera, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise SceneError(f"K must be a finite 3x3 intrinsics matrix with positive focal lengths, got {K}")
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise SceneError("world_from_camera must be a finite 4x4 matrix")
        width, height = int(width), int(height)
        if width <= 0 or height <= 0 or width * height > 64_000_000:
            raise SceneError(f"bad image size {width}x{height}")
        import open3d as o3d

        from services.sim import kernels as _k

        rays = _k.make_rays(self._pixel_dirs(K, width, height), np.ascontiguousarray(T[:3, :3], np.float32),
                            np.ascontiguousarray(T[:3, 3], np.float32))
        cast = self._raycaster().cast_rays(o3d.core.Tensor.from_numpy(rays))
        t_hit = cast["t_hit"].numpy()
        prim = cast["primitive_ids"].numpy()
        depth, inst, sem, hit = _k.gather_hits(t_hit, prim, self.tri_instance, self.tri_semantic,
                                               np.float32(min_depth), np.float32(min(max_depth, 3e38)), bool(ids))
        out = RenderResult(rgb=None, depth=depth.reshape(height, width))
        if ids:
            out.instance = inst.reshape(height, width)
            out.semantic = sem.reshape(height, width)
        if rgb:
            bary, nrm = cast["primitive_uvs"].numpy(), cast["primitive_normals"].numpy()
            if hit.all():  # closed scenes: no gathering needed
                col = self.shade(prim, bary, nrm, rays[:, 3:])
            else:
                col = np.zeros((len(t_hit), 3), np.float32)
                idx = np.flatnonzero(hit)
                if len(idx):
                    col[idx] = self.shade(prim[idx], bary[idx], nrm[idx], rays[idx, 3:])
            out.rgb = (np.clip(col, 0.0, 1.0) * np.float32(255.0) + np.float32(0.5)).astype(np.uint8).reshape(height, width, 3)
        return out

    def render_ids_batch(self, K: np.ndarray, width: int, height: int, poses: np.ndarray) -> np.ndarray:
        """int32 ``[N, H, W]`` instance ids of N views (``poses [N, 4, 4]`` world_from_camera) in one
        raycasting call (cheap visibility tests)."""
        import open3d as o3d

        P = np.asarray(poses, np.float64).reshape(-1, 4, 4)
        d = self._pixel_dirs(np.asarray(K, np.float64), int(width), int(height))
        rays = np.empty((len(P), len(d), 6), np.float32)
        for k, T in enumerate(P):
            rays[k, :, :3] = T[:3, 3]
            rays[k, :, 3:] = _rotate(d, T[:3, :3])
        out = self._raycaster().cast_rays(o3d.core.Tensor.from_numpy(rays.reshape(-1, 6)))
        prim = out["primitive_ids"].numpy().astype(np.int64)
        ok = np.isfinite(out["t_hit"].numpy())
        inst = np.zeros(len(prim), np.int32)
        inst[ok] = self.tri_instance[prim[ok]]
        return inst.reshape(len(P), int(height), int(width))

    def shade(self, tri: np.ndarray, bary: np.ndarray, normals: np.ndarray, view_dirs: np.ndarray) -> np.ndarray:
        """Colours ``[N, 3]`` float32 in [0, 1] of hits on triangles ``tri [N]`` with barycentric
        ``bary [N, 2]`` (hit = (1-a-b) v0 + a v1 + b v2), face ``normals [N, 3]``, ray ``view_dirs``."""
        from services.sim import kernels as _k

        if self._tri_uv is None:
            self._tri_uv = np.ascontiguousarray(self.vertex_uv[self.triangles])  # [T, 3, 2]
        tri = np.ascontiguousarray(tri)
        bary = np.ascontiguousarray(bary, dtype=np.float32)
        uv, mats = _k.interp_uv(tri, bary, self._tri_uv, self.tri_material)
        out = np.empty((len(tri), 3), np.float32)
        shading = np.ones(len(tri), np.float32)
        lit = np.zeros(len(tri), bool)
        order, starts = _k.group_by(mats, len(self.materials))
        for mi in np.flatnonzero(np.diff(starts)):
            sel = order[starts[mi]:starts[mi + 1]]
            m = self.materials[int(mi)]
            if m.kind == "vertex":
                vc = self.vertex_color
                corners = self.triangles[tri[sel]]
                a = bary[sel, 0:1]
                b = bary[sel, 1:2]
                c = (1.0 - a - b) * vc[corners[:, 0]] + a * vc[corners[:, 1]] + b * vc[corners[:, 2]]
            elif m.kind == "image":
                c = _sample_texture(self.textures[m.texture], uv[sel])
            else:
                c = shade_material(m, uv[sel, 0], uv[sel, 1])
            out[sel] = c
            if m.shading > 0:
                lit[sel] = True
                shading[sel] = m.shading
        if lit.all():  # (face normals from the raycaster are unit length)
            f = lambert(normals, view_dirs)
            out *= (1.0 - shading + shading * f)[:, None]
        elif lit.any():
            f = lambert(normals[lit], view_dirs[lit])
            out[lit] *= (1.0 - shading[lit] + shading[lit] * f)[:, None]
        return out

    # ------------------------------------------------------------------------- per-object views
    def object_raycaster(self, object_id: int):
        """A RaycastingScene holding only the triangles of one object (for unoccluded renders)."""
        rc = self._obj_rc.get(object_id)
        if rc is None:
            import open3d as o3d

            sel = np.flatnonzero(self.tri_instance == object_id)
            if len(sel) == 0:
                raise SceneError(f"object {object_id} has no triangles")
            tris = self.triangles[sel]
            used, inv = np.unique(tris.reshape(-1), return_inverse=True)
            rc = o3d.t.geometry.RaycastingScene()
            rc.add_triangles(o3d.core.Tensor(self.vertices[used]), o3d.core.Tensor(inv.reshape(-1, 3).astype(np.uint32)))
            self._obj_rc[object_id] = rc
        return rc

    def render_object_mask(self, object_id: int, K: np.ndarray, width: int, height: int,
                           world_from_camera: np.ndarray) -> np.ndarray:
        """bool ``[H, W]``: pixels the object would cover with nothing else in the scene."""
        import open3d as o3d

        T = np.asarray(world_from_camera, dtype=np.float64)
        dirs = _rotate(self._pixel_dirs(np.asarray(K, np.float64), int(width), int(height)), T[:3, :3])
        rays = np.empty((len(dirs), 6), np.float32)
        rays[:, :3] = T[:3, 3]
        rays[:, 3:] = dirs
        out = self.object_raycaster(object_id).cast_rays(o3d.core.Tensor.from_numpy(rays))
        return np.isfinite(out["t_hit"].numpy()).reshape(int(height), int(width))

    def sample_object_points(self, object_id: int, n: int, rng: np.random.Generator) -> np.ndarray:
        """``[n, 3]`` points sampled uniformly by area on an object's surface."""
        sel = np.flatnonzero(self.tri_instance == object_id)
        if len(sel) == 0:
            raise SceneError(f"object {object_id} has no triangles")
        areas = self.triangle_areas()[sel]
        p = areas / areas.sum()
        pick = sel[rng.choice(len(sel), size=n, p=p)]
        r1 = np.sqrt(rng.random(n))[:, None]
        r2 = rng.random(n)[:, None]
        v = self.vertices.astype(np.float64)
        t = self.triangles[pick]
        return (1 - r1) * v[t[:, 0]] + r1 * (1 - r2) * v[t[:, 1]] + r1 * r2 * v[t[:, 2]]

    # ----------------------------------------------------------------------------- free space
    def free_space(self, cell_size: float = 0.05, radius: float = 0.17, height: float = 1.41,
                   step: float = 0.10):
        """Where a cylinder robot of ``radius`` and ``height`` may stand (cached).

        Returns a :class:`services.sim.navigation.FreeSpace`: cells of ``cell_size`` metres are
        *navigable* where there is floor within ``step`` below the robot's base, *occupied* where any
        geometry lies between ``step`` and ``height`` above the floor, and *free* where the whole
        disk of ``radius`` around the cell centre is navigable and unoccupied.
        """
        from services.sim.navigation import compute_free_space

        key = (round(cell_size, 6), round(radius, 6), round(height, 6), round(step, 6))
        fs = self._free_cache.get(key)
        if fs is None:
            fs = compute_free_space(self, cell_size=cell_size, radius=radius, height=height, step=step)
            self._free_cache[key] = fs
        return fs

    # --------------------------------------------------------------------------------- baking
    def vertex_colors_baked(self) -> np.ndarray:
        """float32 ``[V, 3]``: each vertex's material colour at its texture coordinate (for PLY)."""
        V = len(self.vertices)
        vm = np.zeros(V, np.int32)
        vm[self.triangles.reshape(-1)] = np.repeat(self.tri_material, 3)
        out = np.zeros((V, 3), np.float32)
        for mi in np.unique(vm):
            sel = np.flatnonzero(vm == mi)
            m = self.materials[int(mi)]
            if m.kind == "vertex":
                out[sel] = self.vertex_color[sel]
            elif m.kind == "image":
                out[sel] = _sample_texture(self.textures[m.texture], self.vertex_uv[sel])
            else:
                out[sel] = shade_material(m, self.vertex_uv[sel, 0], self.vertex_uv[sel, 1])
        return out

    def topdown_image(self, px_per_m: float = 40.0, labels: bool = True) -> np.ndarray:
        """uint8 ``[H, W, 3]`` RGB top-down view (image x = world x, image up = world +y), walls dark,
        objects outlined and labelled with ``category #id``."""
        import cv2

        from services.sim.navigation import rasterize_obstacles
        from shared.grid import Grid2D

        lo, hi = self.bounds
        cell = 1.0 / px_per_m
        grid = Grid2D.from_bounds(lo[0], lo[1], hi[0], hi[1], cell, pad=0.2)
        X, Y = grid.cell_centres()
        top = min(self.ceiling_z - 0.05, self.floor_z + 2.4)
        o = np.stack([X.ravel(), Y.ravel(), np.full(X.size, top)], axis=1)
        d = np.tile([0.0, 0.0, -1.0], (X.size, 1))
        hit = self.cast_rays(o, d)
        ok = hit["triangle"] >= 0
        col = np.full((X.size, 3), 0.12, np.float32)
        idx = np.flatnonzero(ok)
        if len(idx):
            col[idx] = self.shade(hit["triangle"][idx], hit["bary"][idx], hit["normal"][idx], d[idx].astype(np.float32))
        img = (np.clip(col, 0, 1) * 255).astype(np.uint8).reshape(grid.rows, grid.cols, 3)
        wall_ids = [SEMANTIC_ID["wall"], SEMANTIC_ID["door frame"]]
        wsel = np.isin(self.tri_semantic, wall_ids)
        if wsel.any():
            walls = rasterize_obstacles(self.vertices, self.triangles[wsel], grid, self.floor_z + 0.5, self.floor_z + 1.9)
            img[walls] = (55, 55, 60)
        img = np.ascontiguousarray(img[::-1])  # row 0 = max y

        def to_px(x: float, y: float) -> tuple[int, int]:
            c, r = grid.world_to_cell(np.array([x, y]))[::-1]
            return int(c), int(grid.rows - 1 - r)

        if labels:
            for room in self.rooms:
                x0, y0, x1, y1 = room.rect
                cx, cy = to_px((x0 + x1) / 2, (y0 + y1) / 2)
                cv2.putText(img, room.name or room.type, (cx - 30, cy), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 160), 1, cv2.LINE_AA)
            for ob in self.objects:
                x0, y0 = ob.bbox_min[:2]
                x1, y1 = ob.bbox_max[:2]
                p0, p1 = to_px(x0, y1), to_px(x1, y0)
                colour = (200, 30, 30) if ob.is_goal_category else (30, 120, 30)
                cv2.rectangle(img, p0, p1, colour, 1)
                cv2.putText(img, f"{ob.category} #{ob.id}", (p0[0], max(10, p0[1] - 2)), cv2.FONT_HERSHEY_SIMPLEX, 0.32, colour, 1, cv2.LINE_AA)
            for door in self.doors:
                cv2.circle(img, to_px(*door.center[:2]), 3, (230, 160, 0), -1)
        return img

    # ----------------------------------------------------------------------------- persistence
    def save(self, directory: str | Path, ply: bool = True, topdown: bool = True) -> Path:
        """Write the scene folder (see the module docstring); returns its path."""
        import cv2

        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, np.ndarray] = {
            "vertices": self.vertices, "triangles": self.triangles, "vertex_uv": self.vertex_uv,
            "tri_material": self.tri_material, "tri_instance": self.tri_instance, "tri_semantic": self.tri_semantic,
        }
        if self.vertex_color is not None:
            arrays["vertex_color"] = self.vertex_color
        for i, tex in enumerate(self.textures):
            arrays[f"texture_{i}"] = tex
        import io

        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        _write(out / "geometry.npz", buf.getvalue())
        head = {
            "format": FORMAT_NAME, "version": FORMAT_VERSION, "meta": self.meta,
            "materials": [m.to_dict() for m in self.materials],
            "rooms": [asdict(r) for r in self.rooms], "doors": [asdict(d) for d in self.doors],
            "semantic_classes": list(SEMANTIC_CLASSES), "n_textures": len(self.textures),
            "conventions": "REP-103 world (x forward, y left, z up), metres, floor at z = 0",
        }
        _write(out / "scene.json", (json.dumps(head, indent=2, default=str) + "\n").encode())
        _write(out / "objects.json", (json.dumps({"scene": self.name, "objects": [o.to_dict() for o in self.objects]}, indent=2) + "\n").encode())
        if ply:
            write_ply(out / "mesh.ply", self.vertices, self.triangles, self.vertex_colors_baked())
        if topdown:
            img = self.topdown_image()
            ok, png = cv2.imencode(".png", img[:, :, ::-1])
            if not ok:
                raise SceneError("could not encode the top-down PNG")
            _write(out / "topdown.png", png.tobytes())
        return out

    @classmethod
    def load(cls, directory: str | Path) -> "Scene":
        """Read a folder written by :meth:`save`."""
        d = Path(directory)
        if not (d / "scene.json").is_file() or not (d / "geometry.npz").is_file():
            raise SceneError(f"{d} is not a scene folder (needs scene.json and geometry.npz)")
        try:
            head = json.loads((d / "scene.json").read_text())
        except json.JSONDecodeError as exc:
            raise SceneError(f"{d / 'scene.json'} is not valid JSON: {exc}") from exc
        if why := format_mismatch(head, FORMAT_NAME, FORMAT_VERSION, d / "scene.json"):
            raise SceneError(why)
        with np.load(d / "geometry.npz") as z:
            arr = {k: z[k] for k in z.files}
        objs = []
        if (d / "objects.json").is_file():
            objs = [SceneObject.from_dict(o) for o in json.loads((d / "objects.json").read_text())["objects"]]
        textures = [arr[f"texture_{i}"] for i in range(int(head.get("n_textures", 0)))]
        try:
            return cls(
                arr["vertices"], arr["triangles"], arr["vertex_uv"], arr["tri_material"], arr["tri_instance"],
                arr["tri_semantic"], [Material.from_dict(m) for m in head["materials"]], objects=objs,
                rooms=[Room(**r) for r in head.get("rooms", [])], doors=[Door(**x) for x in head.get("doors", [])],
                vertex_color=arr.get("vertex_color"), textures=textures, meta=head.get("meta", {}),
            )
        except KeyError as exc:
            raise SceneError(f"{d} lacks {exc}") from exc

    @classmethod
    def from_mesh(cls, path: str | Path, up: str = "z", align_floor: bool = True, name: str | None = None) -> "Scene":
        """A scene from a scanned mesh (PLY / OBJ / GLB ...) with vertex colours or textures.

        Args:
            path: mesh file readable by ``open3d.io.read_triangle_mesh``.
            up: the file's up axis: ``"z"`` (REP-103-like, e.g. Replica) or ``"y"`` (y-up, e.g.
                Habitat / glTF); y-up files are rotated with the Habitat convention
                (``shared.geometry.REP103_FROM_HABITAT``).
            align_floor: shift z so that the detected floor (the largest up-facing area) is at 0.

        The scene has no objects; ``meta["world_from_source"]`` is the 4x4 applied to the file's
        coordinates, so poses given in the file's frame (e.g. Replica's ``traj.txt``) map with it.
        """
        import open3d as o3d

        from shared.geometry import REP103_FROM_HABITAT

        p = Path(path)
        if not p.is_file():
            raise SceneError(f"mesh file {p} does not exist")
        mesh = o3d.io.read_triangle_mesh(str(p), enable_post_processing=False)
        V = np.asarray(mesh.vertices, dtype=np.float64)
        T = np.asarray(mesh.triangles, dtype=np.int64)
        if len(T) == 0:
            raise SceneError(f"{p} holds no triangles (not a mesh, or an unsupported format)")
        if up == "z":
            R = np.eye(3)
        elif up == "y":
            R = REP103_FROM_HABITAT.copy()
        else:
            raise SceneError(f"up must be 'z' or 'y', got {up!r}")
        V = V @ R.T
        world_from_source = np.eye(4)
        world_from_source[:3, :3] = R
        floor = detect_floor(V, T) if align_floor else 0.0
        V[:, 2] -= floor
        world_from_source[2, 3] -= floor
        ceiling = detect_ceiling(V, T)
        textures: list[np.ndarray] = []
        materials: list[Material]
        vertex_color = None
        if mesh.has_triangle_uvs() and len(mesh.textures) > 0:
            tuv = np.asarray(mesh.triangle_uvs, dtype=np.float32).reshape(-1, 3, 2)
            textures = [_texture_rgb(np.asarray(t)) for t in mesh.textures]
            mids = np.asarray(mesh.triangle_material_ids, dtype=np.int32)
            if len(mids) != len(T):
                mids = np.zeros(len(T), np.int32)
            # one vertex per triangle corner so that every corner carries its own UV
            V = V[T.reshape(-1)]
            uv = tuv.reshape(-1, 2)
            T = np.arange(len(V)).reshape(-1, 3)
            materials = [Material("image", texture=i, shading=0.0, name=f"texture {i}") for i in range(len(textures))]
            tri_mat = np.clip(mids, 0, len(textures) - 1)
            if mesh.has_vertex_colors():
                vertex_color = np.asarray(mesh.vertex_colors, dtype=np.float32)[np.asarray(mesh.triangles).reshape(-1)]
        elif mesh.has_vertex_colors():
            vertex_color = np.asarray(mesh.vertex_colors, dtype=np.float32)
            uv = V[:, :2].astype(np.float32)
            materials = [Material("vertex", shading=0.0, name="scan vertex colour")]
            tri_mat = np.zeros(len(T), np.int32)
        else:
            uv = V[:, :2].astype(np.float32)
            materials = [Material("noise", (0.7, 0.7, 0.68), (0.45, 0.45, 0.5), scale=0.3, name="untextured scan")]
            tri_mat = np.zeros(len(T), np.int32)
        meta = {
            "name": name or p.stem, "kind": "mesh", "source": str(p), "up": up, "floor_z": 0.0,
            "ceiling_z": ceiling, "world_from_source": world_from_source.tolist(),
        }
        return cls(V, T, uv, tri_mat, np.zeros(len(T), np.int32), np.zeros(len(T), np.int32), materials,
                   vertex_color=vertex_color, textures=textures, meta=meta)


# -------------------------------------------------------------------------------------- helpers
def _write(path: Path, data: bytes) -> None:
    """Crash-safe write (``shared.fsutil``)."""
    from shared.fsutil import atomic_write_bytes

    atomic_write_bytes(path, data)


def _rotate(d: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``d @ R.T`` for float32 ``d [N, 3]`` without a BLAS call (BLAS threads thrash on small
    matrices under load)."""
    R = np.asarray(R, np.float32)
    return d[:, 0:1] * R[:, 0] + d[:, 1:2] * R[:, 1] + d[:, 2:3] * R[:, 2]


def _texture_rgb(t: np.ndarray) -> np.ndarray:
    """uint8 ``[h, w, 3]`` of an Open3D texture (grey, RGBA, 16-bit, or empty for an untextured material)."""
    if t.ndim < 2 or t.size == 0:
        return np.full((1, 1, 3), 180, np.uint8)
    if t.dtype != np.uint8:
        t = (t.astype(np.float64) / max(1.0, float(np.iinfo(t.dtype).max if t.dtype.kind in "ui" else 1.0)) * 255).astype(np.uint8)
    if t.ndim == 2:
        t = np.repeat(t[..., None], 3, axis=2)
    return np.ascontiguousarray(t[..., :3])


def _sample_texture(tex: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest-texel lookup of an image texture (uint8 [h, w, 3]) at glTF-style UVs (v down)."""
    h, w = tex.shape[:2]
    x = np.clip(np.floor((uv[:, 0] % 1.0) * w).astype(np.int64), 0, w - 1)
    y = np.clip(np.floor((uv[:, 1] % 1.0) * h).astype(np.int64), 0, h - 1)
    return tex[y, x, :3].astype(np.float32) / 255.0


def _up_areas(V: np.ndarray, T: np.ndarray, sign: float) -> tuple[np.ndarray, np.ndarray]:
    e1 = V[T[:, 1]] - V[T[:, 0]]
    e2 = V[T[:, 2]] - V[T[:, 0]]
    cr = np.cross(e1, e2)
    area2 = np.linalg.norm(cr, axis=1)
    nz = np.where(area2 > 0, cr[:, 2] / np.maximum(area2, 1e-18), 0.0)
    sel = np.abs(nz) > 0.9 if sign == 0 else (nz * sign > 0.9)
    zc = V[T[sel]].mean(axis=1)[:, 2]
    return zc, 0.5 * area2[sel]


def detect_floor(V: np.ndarray, T: np.ndarray, bin_m: float = 0.02) -> float:
    """Height of the largest horizontal area among the lower half of a mesh (its floor)."""
    # either winding: horizontal triangles of both orientations
    zc, a = _up_areas(V, T, 0.0)
    if len(zc) == 0:
        raise SceneError("the mesh has no horizontal surface to stand on")
    lo, hi = float(V[:, 2].min()), float(V[:, 2].max())
    half = zc <= lo + 0.5 * (hi - lo) + bin_m
    zc, a = zc[half], a[half]
    edges = np.arange(lo - bin_m, lo + 0.5 * (hi - lo) + 2 * bin_m, bin_m)
    h, e = np.histogram(zc, bins=edges, weights=a)
    k = int(np.argmax(h))
    near = np.abs(zc - 0.5 * (e[k] + e[k + 1])) <= 1.5 * bin_m
    return float(np.average(zc[near], weights=a[near]))


def detect_ceiling(V: np.ndarray, T: np.ndarray, bin_m: float = 0.02) -> float:
    """Height of the largest horizontal area in the upper half of a mesh (its ceiling), or its top."""
    zc, a = _up_areas(V, T, 0.0)
    lo, hi = float(V[:, 2].min()), float(V[:, 2].max())
    sel = zc >= lo + 0.5 * (hi - lo)
    if not sel.any():
        return hi
    zc, a = zc[sel], a[sel]
    edges = np.arange(lo + 0.5 * (hi - lo) - bin_m, hi + 2 * bin_m, bin_m)
    h, e = np.histogram(zc, bins=edges, weights=a)
    k = int(np.argmax(h))
    return float(0.5 * (e[k] + e[k + 1]))


def write_ply(path: str | Path, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray) -> None:
    """Binary little-endian PLY with float xyz, uchar rgb per vertex and int vertex_indices per face."""
    V = np.asarray(vertices, np.float32)
    T = np.asarray(triangles, np.int32)
    C = (np.clip(np.asarray(colors, np.float32), 0, 1) * 255 + 0.5).astype(np.uint8)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment GauScoreMap simulator scene\n"
        f"element vertex {len(V)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"element face {len(T)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()
    vdt = np.dtype([("p", "<f4", 3), ("c", "u1", 3)])
    va = np.empty(len(V), vdt)
    va["p"] = V
    va["c"] = C
    fdt = np.dtype([("n", "u1"), ("i", "<i4", 3)])
    fa = np.empty(len(T), fdt)
    fa["n"] = 3
    fa["i"] = T
    _write(Path(path), header + va.tobytes() + fa.tobytes())


def scene_from_arrays(vertices: np.ndarray, triangles: np.ndarray, material: Material | None = None,
                      instance: np.ndarray | int = 0, semantic: np.ndarray | int = 0, name: str = "mesh") -> Scene:
    """A scene from bare triangles with one material (tests, simple geometry)."""
    V = np.asarray(vertices, np.float32)
    T = np.asarray(triangles, np.int32)
    n = len(T)
    inst = np.broadcast_to(np.asarray(instance, np.int32), (n,)).copy()
    sem = np.broadcast_to(np.asarray(semantic, np.int32), (n,)).copy()
    return Scene(V, T, V[:, :2].copy(), np.zeros(n, np.int32), inst, sem, [material or Material("plain")],
                 meta={"name": name, "kind": "arrays", "floor_z": float(V[:, 2].min())})


__all__ = ["Scene", "SceneObject", "Room", "Door", "RenderResult", "SceneError", "scene_from_arrays",
           "write_ply", "detect_floor", "detect_ceiling", "LIGHTS"]
