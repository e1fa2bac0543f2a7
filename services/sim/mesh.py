"""Triangle-mesh building blocks for procedural scenes.

:class:`MeshBuilder` accumulates triangles with, per vertex, a position (metres) and texture
coordinates ``(u, v)`` in metres along the surface, and per triangle a material index, an instance
id and a semantic id. Primitives (box, cylinder / frustum, ellipsoid, leaf) are added in the
builder's own frame; a finished object builder is merged into the scene builder with a rigid
transform (:meth:`MeshBuilder.merge`), which moves positions but keeps texture coordinates, so a
pattern stays attached to its object.

Triangles wind counter-clockwise seen from outside (outward normals by the right-hand rule).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.sim.textures import Material


class MaterialTable:
    """The scene's material list; equal materials share one index."""

    def __init__(self) -> None:
        self.materials: list[Material] = []
        self._index: dict[str, int] = {}

    def add(self, m: Material) -> int:
        key = repr(sorted(m.to_dict().items()))
        i = self._index.get(key)
        if i is None:
            i = len(self.materials)
            self.materials.append(m)
            self._index[key] = i
        return i


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


_BOX_FACES = (  # (normal, t1, t2) with t1 x t2 = normal
    ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    ((-1, 0, 0), (0, -1, 0), (0, 0, 1)),
    ((0, 1, 0), (-1, 0, 0), (0, 0, 1)),
    ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
    ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
    ((0, 0, -1), (1, 0, 0), (0, -1, 0)),
)
FACE_NAMES = ("+x", "-x", "+y", "-y", "+z", "-z")


@dataclass
class MeshBuilder:
    """Accumulates triangles; see the module docstring."""

    table: MaterialTable = field(default_factory=MaterialTable)
    instance: int = 0
    semantic: int = 0
    _v: list[np.ndarray] = field(default_factory=list)
    _uv: list[np.ndarray] = field(default_factory=list)
    _t: list[np.ndarray] = field(default_factory=list)
    _mat: list[np.ndarray] = field(default_factory=list)
    _inst: list[np.ndarray] = field(default_factory=list)
    _sem: list[np.ndarray] = field(default_factory=list)
    _nv: int = 0

    # ---------------------------------------------------------------------------------- core
    def add(self, verts: np.ndarray, uvs: np.ndarray, tris: np.ndarray, material: Material | int,
            instance: int | None = None, semantic: int | None = None) -> None:
        """Add raw geometry: ``verts [V, 3]`` m, ``uvs [V, 2]`` m, ``tris [T, 3]`` (local indices)."""
        verts = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
        uvs = np.asarray(uvs, dtype=np.float64).reshape(-1, 2)
        tris = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
        if len(verts) != len(uvs):
            raise ValueError("verts and uvs differ in length")
        if len(tris) == 0:
            return
        if tris.min() < 0 or tris.max() >= len(verts):
            raise ValueError("triangle index out of range")
        mid = material if isinstance(material, int) else self.table.add(material)
        self._v.append(verts)
        self._uv.append(uvs)
        self._t.append(tris + self._nv)
        n = len(tris)
        self._mat.append(np.full(n, mid, dtype=np.int32))
        self._inst.append(np.full(n, self.instance if instance is None else instance, dtype=np.int32))
        self._sem.append(np.full(n, self.semantic if semantic is None else semantic, dtype=np.int32))
        self._nv += len(verts)

    @property
    def n_triangles(self) -> int:
        return int(sum(len(t) for t in self._t))

    def arrays(self) -> dict[str, np.ndarray]:
        """Concatenated arrays: vertices float32 [V,3], vertex_uv float32 [V,2], triangles int32 [T,3],
        tri_material / tri_instance / tri_semantic int32 [T]."""
        if not self._t:
            return {
                "vertices": np.zeros((0, 3), np.float32), "vertex_uv": np.zeros((0, 2), np.float32),
                "triangles": np.zeros((0, 3), np.int32), "tri_material": np.zeros(0, np.int32),
                "tri_instance": np.zeros(0, np.int32), "tri_semantic": np.zeros(0, np.int32),
            }
        return {
            "vertices": np.concatenate(self._v).astype(np.float32),
            "vertex_uv": np.concatenate(self._uv).astype(np.float32),
            "triangles": np.concatenate(self._t).astype(np.int32),
            "tri_material": np.concatenate(self._mat),
            "tri_instance": np.concatenate(self._inst),
            "tri_semantic": np.concatenate(self._sem),
        }

    def vertices(self) -> np.ndarray:
        return np.concatenate(self._v) if self._v else np.zeros((0, 3))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        v = self.vertices()
        if len(v) == 0:
            raise ValueError("empty builder has no bounds")
        return v.min(axis=0), v.max(axis=0)

    def part_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds ``(lo [P, 3], hi [P, 3])`` of every part added so far (one per
        primitive call), e.g. to check that an object's parts touch each other."""
        if not self._v:
            return np.zeros((0, 3)), np.zeros((0, 3))
        return np.stack([v.min(axis=0) for v in self._v]), np.stack([v.max(axis=0) for v in self._v])

    def translate(self, t) -> None:
        """Move all geometry added so far by ``t`` (texture coordinates stay)."""
        t = np.asarray(t, dtype=np.float64)
        self._v = [v + t for v in self._v]

    def merge(self, other: "MeshBuilder", R: np.ndarray | None = None, t=(0.0, 0.0, 0.0),
              instance: int | None = None, semantic: int | None = None) -> None:
        """Append ``other``'s geometry moved by ``p -> R p + t``; materials are re-indexed into this
        builder's table; instance / semantic ids are overridden when given."""
        R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64)
        for v, uv, tr, m, ins, se in zip(other._v, other._uv, other._t, other._mat, other._inst, other._sem):
            mid = self.table.add(other.table.materials[int(m[0])]) if other.table is not self.table else int(m[0])
            base = int(tr.min()) if len(tr) else 0
            local = tr - base
            self._v.append(v @ R.T + t)
            self._uv.append(uv.copy())
            self._t.append(local + self._nv)
            self._mat.append(np.full(len(tr), mid, dtype=np.int32))
            self._inst.append(np.full(len(tr), ins[0] if instance is None else instance, dtype=np.int32))
            self._sem.append(np.full(len(tr), se[0] if semantic is None else semantic, dtype=np.int32))
            self._nv += len(v)

    # ----------------------------------------------------------------------------- primitives
    def box(self, size, center=(0.0, 0.0, 0.0), material: Material | int = 0, R: np.ndarray | None = None,
            faces: tuple[str, ...] = FACE_NAMES, **ids) -> None:
        """An oriented box of ``size`` (sx, sy, sz) m centred at ``center``, rotated by ``R``."""
        sx, sy, sz = (float(x) for x in size)
        if min(sx, sy, sz) <= 0:
            raise ValueError(f"box size must be positive, got {size}")
        h = np.array([sx, sy, sz]) / 2.0
        c = np.asarray(center, dtype=np.float64)
        R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
        vs, uvs, ts = [], [], []
        for name, (n, t1, t2) in zip(FACE_NAMES, _BOX_FACES):
            if name not in faces:
                continue
            n, t1, t2 = np.array(n, float), np.array(t1, float), np.array(t2, float)
            corners = []
            for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                corners.append(n * h + a * t1 * h + b * t2 * h)
            q = np.array(corners)
            off = np.array([c @ (R @ t1), c @ (R @ t2)])
            uv = np.stack([q @ t1, q @ t2], axis=1) + off
            k = len(vs) * 4
            vs.append(q @ R.T + c)
            uvs.append(uv)
            ts.append(np.array([[k, k + 1, k + 2], [k, k + 2, k + 3]]))
        self.add(np.concatenate(vs), np.concatenate(uvs), np.concatenate(ts), material, **ids)

    def cylinder(self, radius: float, height: float, base=(0.0, 0.0, 0.0), material: Material | int = 0,
                 segments: int = 16, radius_top: float | None = None, caps=(True, True),
                 R: np.ndarray | None = None, **ids) -> None:
        """A z-axis cylinder (or frustum with ``radius_top``) standing on ``base``, rotated by ``R``
        about its base point."""
        r0 = float(radius)
        r1 = r0 if radius_top is None else float(radius_top)
        if r0 < 0 or r1 < 0 or (r0 == 0 and r1 == 0) or height <= 0 or segments < 3:
            raise ValueError("cylinder needs positive radius, height and >= 3 segments")
        R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
        b = np.asarray(base, dtype=np.float64)
        th = np.linspace(0.0, 2 * math.pi, segments + 1)
        cs, sn = np.cos(th), np.sin(th)
        rm = 0.5 * (r0 + r1)
        bot = np.stack([r0 * cs, r0 * sn, np.zeros_like(th)], axis=1)
        top = np.stack([r1 * cs, r1 * sn, np.full_like(th, height)], axis=1)
        slant = math.hypot(height, r0 - r1)
        verts = np.concatenate([bot, top])
        uv = np.concatenate([np.stack([rm * th, np.zeros_like(th)], 1), np.stack([rm * th, np.full_like(th, slant)], 1)])
        n1 = segments + 1
        tris = []
        for i in range(segments):
            tris.append([i, i + 1, n1 + i + 1])
            tris.append([i, n1 + i + 1, n1 + i])
        verts_l, uv_l, tris_l = [verts], [uv], [np.array(tris)]
        nv = len(verts)
        if caps[1] and r1 > 0:
            ring = top[:-1]
            cv = np.concatenate([[[0.0, 0.0, height]], ring])
            cu = cv[:, :2].copy()
            idx = np.arange(segments)
            ct = np.stack([np.zeros(segments, int), 1 + idx, 1 + (idx + 1) % segments], axis=1) + nv
            verts_l.append(cv), uv_l.append(cu), tris_l.append(ct)
            nv += len(cv)
        if caps[0] and r0 > 0:
            ring = bot[:-1]
            cv = np.concatenate([[[0.0, 0.0, 0.0]], ring])
            cu = cv[:, :2].copy()
            idx = np.arange(segments)
            ct = np.stack([np.zeros(segments, int), 1 + (idx + 1) % segments, 1 + idx], axis=1) + nv
            verts_l.append(cv), uv_l.append(cu), tris_l.append(ct)
        V = np.concatenate(verts_l) @ R.T + b
        self.add(V, np.concatenate(uv_l), np.concatenate(tris_l), material, **ids)

    def ellipsoid(self, radii, center=(0.0, 0.0, 0.0), material: Material | int = 0, n_lon: int = 14,
                  n_lat: int = 8, R: np.ndarray | None = None, z_min_frac: float = -1.0, **ids) -> None:
        """An ellipsoid with semi-axes ``radii``; ``z_min_frac`` > -1 cuts off the bottom (a dome)."""
        rx, ry, rz = (float(x) for x in radii)
        if min(rx, ry, rz) <= 0:
            raise ValueError("ellipsoid radii must be positive")
        R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
        phi0 = math.asin(max(-1.0, min(1.0, z_min_frac)))
        phi = np.linspace(phi0, math.pi / 2, n_lat + 1)
        th = np.linspace(0.0, 2 * math.pi, n_lon + 1)
        P, T = np.meshgrid(phi, th, indexing="ij")
        x = rx * np.cos(P) * np.cos(T)
        y = ry * np.cos(P) * np.sin(T)
        z = rz * np.sin(P)
        verts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
        rm = (rx + ry + rz) / 3.0
        uv = np.stack([rm * T, rm * P], axis=-1).reshape(-1, 2)
        tris = []
        w = n_lon + 1
        for i in range(n_lat):
            for j in range(n_lon):
                a, b, c, d = i * w + j, i * w + j + 1, (i + 1) * w + j + 1, (i + 1) * w + j
                # the pole rows are degenerate (their vertices coincide): skip the zero-area halves
                if i > 0 or phi0 > -math.pi / 2 + 1e-9:
                    tris.append([a, b, c])
                if i < n_lat - 1:
                    tris.append([a, c, d])
        V = verts @ R.T + np.asarray(center, dtype=np.float64)
        self.add(V, uv, np.array(tris), material, **ids)

    def leaf(self, length: float, width: float, base=(0.0, 0.0, 0.0), material: Material | int = 0,
             R: np.ndarray | None = None, segments: int = 4, droop: float = 0.0, **ids) -> None:
        """A flat pointed leaf along local +x (a fan of triangles), drooping by ``droop`` metres."""
        xs = np.linspace(0.0, length, segments + 2)
        prof = np.sin(np.linspace(0.0, math.pi, segments + 2)) * (width / 2.0)
        zs = -droop * (xs / length) ** 2
        left = np.stack([xs, prof, zs], axis=1)
        right = np.stack([xs, -prof, zs], axis=1)
        mid = np.stack([xs, np.zeros_like(xs), zs + 0.004 * np.sin(np.linspace(0, math.pi, segments + 2))], axis=1)
        verts = np.concatenate([left, mid, right])
        n = len(xs)
        tris = []
        for i in range(n - 1):
            tris.append([i, n + i + 1, i + 1])
            tris.append([i, n + i, n + i + 1])
            tris.append([n + i, 2 * n + i, 2 * n + i + 1])
            tris.append([n + i, 2 * n + i + 1, n + i + 1])
        uv = verts[:, :2].copy()
        R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
        V = verts @ R.T + np.asarray(base, dtype=np.float64)
        tri = np.array(tris)
        # drop degenerate triangles at the tips (zero width)
        e1 = V[tri[:, 1]] - V[tri[:, 0]]
        e2 = V[tri[:, 2]] - V[tri[:, 0]]
        keep = np.linalg.norm(np.cross(e1, e2), axis=1) > 1e-12
        self.add(V, uv, tri[keep], material, **ids)

    def quad(self, corner, edge_u, edge_v, material: Material | int = 0, two_sided: bool = False, **ids) -> None:
        """A flat rectangle ``corner + a*edge_u + b*edge_v`` (a, b in [0, 1]); normal edge_u x edge_v."""
        c = np.asarray(corner, float)
        eu = np.asarray(edge_u, float)
        ev = np.asarray(edge_v, float)
        V = np.stack([c, c + eu, c + eu + ev, c + ev])
        lu, lv = np.linalg.norm(eu), np.linalg.norm(ev)
        uv = np.array([[0, 0], [lu, 0], [lu, lv], [0, lv]], float)
        uv += np.array([c @ (eu / max(lu, 1e-12)), c @ (ev / max(lv, 1e-12))])
        tris = [[0, 1, 2], [0, 2, 3]]
        if two_sided:
            tris += [[0, 2, 1], [0, 3, 2]]
        self.add(V, uv, np.array(tris), material, **ids)
