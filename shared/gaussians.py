"""The Gaussian map type and the standard 3DGS binary PLY.

A :class:`GaussianMap` is a set of N anisotropic 3-D Gaussians in the **world frame** (REP-103:
x forward, y left, z up, metres), stored as plain numpy arrays in the parametrisation that the
optimiser, the 3DGS PLY and gsplat use:

==================  ==============  =======================================================
field               shape / dtype   meaning
==================  ==============  =======================================================
``means``           (N, 3) float32  centres, world metres
``quats_wxyz``      (N, 4) float32  rotation quaternions, **w x y z** (3DGS PLY / gsplat
                                    order); not necessarily unit length, every consumer
                                    normalises. ROS order (x y z w): :attr:`quats_xyzw`.
``log_scales``      (N, 3) float32  natural log of the standard deviations along the local
                                    axes (metres); activated: :meth:`scales`
``opacity_logits``  (N,)   float32  logit of the opacity; activated: :meth:`opacities`
``sh_dc``           (N, 3) float32  degree-0 spherical-harmonic coefficient per RGB channel
                                    (not RGB: ``rgb = 0.5 + SH_C0 * sh_dc``, :meth:`colors`)
``sh_rest``         (N, K, 3)       optional higher SH bands, K = (degree+1)^2 - 1, ordered
                    float32 / None  coefficient-major like gsplat; the PLY stores them
                                    channel-major (f_rest_0..K-1 = red, ...)
``ids``             (N,) int64      optional stable ids (survive subset / concat / PLY via
                    / None          the sidecar, not in the standard PLY)
``extra``           dict            optional per-Gaussian fields, each with leading dim N,
                                    e.g. ``features`` (N, D) float32, ``source`` (N,) int32
                                    submap index, ``score`` (N,) float32
==================  ==============  =======================================================

Every method returns new arrays (the map is treated as a value); ``validate()`` raises
:class:`GaussianMapError` with a reason for wrong shapes or non-finite values.

PLY I/O (:func:`save_ply`, :func:`load_ply`, :func:`ply_bytes`, :func:`parse_ply`) writes and
reads exactly the standard 3DGS layout that common splat viewers open: binary little endian,
one ``vertex`` element with float32 ``x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 f_rest_* opacity
scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3`` (normals zero, opacity a logit, scales logs,
rot = w x y z). Values round-trip bit-exactly. ``ids`` and ``extra`` do not belong to that
format; :func:`save_attrs` / :func:`load_attrs` keep them in a ``.npz`` sidecar (the map
directory, ``shared.mapdir``, writes both).
"""

from __future__ import annotations

import io
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from shared.geometry import quat_wxyz_to_xyzw, quat_xyzw_to_rotmat

__all__ = [
    "SH_C0",
    "GaussianMap",
    "GaussianMapError",
    "PlyFormatError",
    "rgb_to_sh_dc",
    "sh_dc_to_rgb",
    "logit",
    "sigmoid",
    "quat_wxyz_to_rotmat",
    "save_ply",
    "load_ply",
    "ply_bytes",
    "parse_ply",
    "save_attrs",
    "load_attrs",
]

#: The degree-0 real spherical-harmonic constant 1 / (2 sqrt(pi)).
SH_C0 = 0.28209479177387814


class GaussianMapError(ValueError):
    """A GaussianMap with inconsistent shapes, wrong dtypes or non-finite values."""


class PlyFormatError(ValueError):
    """A PLY file that is not a readable 3DGS Gaussian PLY (the message says why)."""


# ----------------------------------------------------------------------------------------------
# activations


def sigmoid(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return (1.0 / (1.0 + np.exp(-x))).astype(np.float32)


def logit(p: np.ndarray | float, eps: float = 1e-6) -> np.ndarray:
    p = np.clip(np.asarray(p, dtype=np.float64), eps, 1.0 - eps)
    return np.log(p / (1.0 - p)).astype(np.float32)


def rgb_to_sh_dc(rgb: np.ndarray) -> np.ndarray:
    """RGB in [0, 1] (..., 3) -> SH DC coefficients (..., 3) float32."""
    return ((np.asarray(rgb, dtype=np.float64) - 0.5) / SH_C0).astype(np.float32)


def sh_dc_to_rgb(sh_dc: np.ndarray, clip: bool = True) -> np.ndarray:
    """SH DC coefficients (..., 3) -> RGB (..., 3) float32, clipped to [0, 1] unless ``clip=False``."""
    rgb = 0.5 + SH_C0 * np.asarray(sh_dc, dtype=np.float64)
    if clip:
        rgb = np.clip(rgb, 0.0, 1.0)
    return rgb.astype(np.float32)


def quat_wxyz_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) in w x y z order (normalised here) -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    if np.any(np.linalg.norm(q, axis=-1) < 1e-12):
        raise GaussianMapError("zero-length quaternion")
    return quat_xyzw_to_rotmat(quat_wxyz_to_xyzw(q))


# ----------------------------------------------------------------------------------------------
# the map type


def _f32(a, name: str, shape_tail: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype != np.float32:
        a = a.astype(np.float32)
    if a.ndim != 1 + len(shape_tail) or tuple(a.shape[1:]) != shape_tail:
        raise GaussianMapError(f"{name} must have shape (N, {', '.join(map(str, shape_tail))}), got {a.shape}"
                               if shape_tail else f"{name} must have shape (N,), got {a.shape}")
    return np.ascontiguousarray(a)


@dataclass(eq=False)
class GaussianMap:
    """N world-frame 3-D Gaussians (see the module docstring for every field's convention)."""

    means: np.ndarray
    quats_wxyz: np.ndarray
    log_scales: np.ndarray
    opacity_logits: np.ndarray
    sh_dc: np.ndarray
    sh_rest: np.ndarray | None = None
    ids: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.means = _f32(self.means, "means", (3,))
        self.quats_wxyz = _f32(self.quats_wxyz, "quats_wxyz", (4,))
        self.log_scales = _f32(self.log_scales, "log_scales", (3,))
        self.opacity_logits = _f32(self.opacity_logits, "opacity_logits", ())
        self.sh_dc = _f32(self.sh_dc, "sh_dc", (3,))
        if self.sh_rest is not None:
            r = np.asarray(self.sh_rest)
            if r.ndim != 3 or r.shape[2] != 3:
                raise GaussianMapError(f"sh_rest must have shape (N, K, 3), got {r.shape}")
            self.sh_rest = _f32(r, "sh_rest", tuple(r.shape[1:]))
            if self.sh_rest.shape[1] == 0:
                self.sh_rest = None
        if self.ids is not None:
            ids = np.asarray(self.ids)
            if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer):
                raise GaussianMapError(f"ids must be a 1-D integer array, got {ids.dtype} {ids.shape}")
            self.ids = np.ascontiguousarray(ids.astype(np.int64))
        self.extra = {str(k): np.ascontiguousarray(np.asarray(v)) for k, v in dict(self.extra).items()}
        n = self.means.shape[0]
        for name in ("quats_wxyz", "log_scales", "opacity_logits", "sh_dc", "sh_rest", "ids"):
            a = getattr(self, name)
            if a is not None and a.shape[0] != n:
                raise GaussianMapError(f"{name} has {a.shape[0]} rows, means has {n}")
        for k, v in self.extra.items():
            if v.ndim < 1 or v.shape[0] != n:
                raise GaussianMapError(f"extra[{k!r}] must have leading dimension {n}, got {v.shape}")

    # ---- construction -------------------------------------------------------------------------
    @classmethod
    def empty(cls, sh_degree: int = 0) -> "GaussianMap":
        k = (sh_degree + 1) ** 2 - 1
        return cls(
            means=np.zeros((0, 3), np.float32),
            quats_wxyz=np.zeros((0, 4), np.float32),
            log_scales=np.zeros((0, 3), np.float32),
            opacity_logits=np.zeros((0,), np.float32),
            sh_dc=np.zeros((0, 3), np.float32),
            sh_rest=np.zeros((0, k, 3), np.float32) if k > 0 else None,
        )

    @classmethod
    def from_activated(
        cls,
        means: np.ndarray,
        colors: np.ndarray,
        scales: np.ndarray | float,
        opacities: np.ndarray | float = 0.5,
        quats_wxyz: np.ndarray | None = None,
        ids: np.ndarray | None = None,
        extra: Mapping[str, np.ndarray] | None = None,
    ) -> "GaussianMap":
        """Build from activated values: RGB colours in [0, 1] (N,3), scales in metres (N,3), (N,)
        or a scalar, opacities in (0, 1) (N,) or scalar; identity rotations by default."""
        means = np.asarray(means, dtype=np.float32).reshape(-1, 3)
        n = means.shape[0]
        s = np.asarray(scales, dtype=np.float64)
        if s.ndim == 0:
            s = np.full((n, 3), float(s))
        elif s.ndim == 1:
            s = np.repeat(s[:, None], 3, axis=1)
        if np.any(~(s > 0)):
            raise GaussianMapError("scales must be positive")
        o = np.broadcast_to(np.asarray(opacities, dtype=np.float64), (n,))
        if quats_wxyz is None:
            quats_wxyz = np.tile(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (n, 1))
        return cls(
            means=means,
            quats_wxyz=quats_wxyz,
            log_scales=np.log(s).astype(np.float32),
            opacity_logits=logit(o),
            sh_dc=rgb_to_sh_dc(np.asarray(colors, dtype=np.float64).reshape(n, 3)),
            ids=ids,
            extra=dict(extra or {}),
        )

    @classmethod
    def concat(cls, maps: Sequence["GaussianMap"]) -> "GaussianMap":
        """Concatenate maps. SH bands are padded with zeros to the highest degree; ``ids`` are kept
        only if every map has them; an ``extra`` field is kept only if every map has it with the
        same trailing shape."""
        maps = [m for m in maps]
        if not maps:
            return cls.empty()
        if len(maps) == 1:
            return maps[0].copy()
        k = max(m.sh_rest.shape[1] if m.sh_rest is not None else 0 for m in maps)
        rest = None
        if k > 0:
            parts = []
            for m in maps:
                r = np.zeros((len(m), k, 3), np.float32)
                if m.sh_rest is not None:
                    r[:, : m.sh_rest.shape[1]] = m.sh_rest
                parts.append(r)
            rest = np.concatenate(parts)
        ids = np.concatenate([m.ids for m in maps]) if all(m.ids is not None for m in maps) else None
        keys = set(maps[0].extra)
        for m in maps[1:]:
            keys &= set(m.extra)
        extra = {}
        for key in sorted(keys):
            tails = {m.extra[key].shape[1:] for m in maps}
            if len(tails) == 1:
                extra[key] = np.concatenate([m.extra[key] for m in maps])
        return cls(
            means=np.concatenate([m.means for m in maps]),
            quats_wxyz=np.concatenate([m.quats_wxyz for m in maps]),
            log_scales=np.concatenate([m.log_scales for m in maps]),
            opacity_logits=np.concatenate([m.opacity_logits for m in maps]),
            sh_dc=np.concatenate([m.sh_dc for m in maps]),
            sh_rest=rest,
            ids=ids,
            extra=extra,
        )

    # ---- basic properties ---------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def num_gaussians(self) -> int:
        return len(self)

    @property
    def sh_degree(self) -> int:
        k = 0 if self.sh_rest is None else self.sh_rest.shape[1]
        d = int(round(np.sqrt(k + 1))) - 1
        return d

    @property
    def quats_xyzw(self) -> np.ndarray:
        """Quaternions in ROS / SciPy order x y z w (N, 4), normalised."""
        q = self.quats_wxyz.astype(np.float64)
        q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
        return q[:, [1, 2, 3, 0]].astype(np.float32)

    def colors(self) -> np.ndarray:
        """RGB of the degree-0 band in [0, 1], (N, 3) float32."""
        return sh_dc_to_rgb(self.sh_dc)

    def opacities(self) -> np.ndarray:
        """Activated opacity in (0, 1), (N,) float32."""
        return sigmoid(self.opacity_logits)

    def scales(self) -> np.ndarray:
        """Standard deviations along the local axes in metres, (N, 3) float32."""
        return np.exp(self.log_scales.astype(np.float64)).astype(np.float32)

    def rotations(self) -> np.ndarray:
        """World-from-local rotation matrices (N, 3, 3) float64."""
        return quat_wxyz_to_rotmat(self.quats_wxyz)

    def covariances(self) -> np.ndarray:
        """World covariances R diag(s^2) R^T, (N, 3, 3) float64."""
        R = self.rotations()
        s = np.exp(self.log_scales.astype(np.float64))
        M = R * s[:, None, :]
        return M @ np.swapaxes(M, 1, 2)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds of the centres (lo[3], hi[3]) float64; zeros for an empty map."""
        if len(self) == 0:
            return np.zeros(3), np.zeros(3)
        return self.means.min(0).astype(np.float64), self.means.max(0).astype(np.float64)

    def nbytes(self) -> int:
        n = sum(a.nbytes for a in (self.means, self.quats_wxyz, self.log_scales, self.opacity_logits, self.sh_dc))
        n += 0 if self.sh_rest is None else self.sh_rest.nbytes
        n += 0 if self.ids is None else self.ids.nbytes
        return n + sum(v.nbytes for v in self.extra.values())

    # ---- selections ---------------------------------------------------------------------------
    def subset(self, index: np.ndarray | slice | Sequence[int]) -> "GaussianMap":
        """Rows selected by a boolean mask (N,), an integer index array or a slice."""
        if isinstance(index, slice):
            idx = index
        else:
            idx = np.asarray(index)
            if idx.dtype == bool:
                if idx.shape != (len(self),):
                    raise GaussianMapError(f"mask must have shape ({len(self)},), got {idx.shape}")
            elif idx.size == 0:
                idx = idx.astype(np.int64)
            elif not np.issubdtype(idx.dtype, np.integer):
                raise GaussianMapError(f"index must be a boolean mask or integers, got {idx.dtype}")
        return GaussianMap(
            means=self.means[idx],
            quats_wxyz=self.quats_wxyz[idx],
            log_scales=self.log_scales[idx],
            opacity_logits=self.opacity_logits[idx],
            sh_dc=self.sh_dc[idx],
            sh_rest=None if self.sh_rest is None else self.sh_rest[idx],
            ids=None if self.ids is None else self.ids[idx],
            extra={k: v[idx] for k, v in self.extra.items()},
        )

    def in_box(self, lo: Sequence[float], hi: Sequence[float]) -> np.ndarray:
        """Boolean mask (N,) of centres inside the closed axis-aligned box [lo, hi] (world metres)."""
        lo = np.asarray(lo, dtype=np.float64).reshape(3)
        hi = np.asarray(hi, dtype=np.float64).reshape(3)
        if np.any(hi < lo):
            raise GaussianMapError(f"box has hi < lo: lo={lo.tolist()} hi={hi.tolist()}")
        m = self.means.astype(np.float64)
        return np.all((m >= lo) & (m <= hi), axis=1)

    def crop_box(self, lo: Sequence[float], hi: Sequence[float]) -> "GaussianMap":
        """The Gaussians whose centres lie in the closed box [lo, hi]."""
        return self.subset(self.in_box(lo, hi))

    def copy(self) -> "GaussianMap":
        return self.subset(slice(None))

    def with_extra(self, **fields: np.ndarray) -> "GaussianMap":
        """A copy with extra per-Gaussian fields added / replaced."""
        out = self.copy()
        extra = dict(out.extra)
        extra.update({k: np.asarray(v) for k, v in fields.items()})
        return GaussianMap(out.means, out.quats_wxyz, out.log_scales, out.opacity_logits, out.sh_dc,
                           out.sh_rest, out.ids, extra)

    def normalized(self) -> "GaussianMap":
        """A copy whose quaternions are unit length (w >= 0)."""
        out = self.copy()
        q = out.quats_wxyz.astype(np.float64)
        n = np.linalg.norm(q, axis=1, keepdims=True)
        if np.any(n < 1e-12):
            raise GaussianMapError("zero-length quaternion")
        q = q / n
        q[q[:, 0] < 0] *= -1
        out.quats_wxyz = q.astype(np.float32)
        return out

    # ---- checks -------------------------------------------------------------------------------
    def validate(self) -> "GaussianMap":
        """Raise :class:`GaussianMapError` for non-finite values or zero quaternions; return self."""
        for name in ("means", "quats_wxyz", "log_scales", "opacity_logits", "sh_dc", "sh_rest"):
            a = getattr(self, name)
            if a is not None and a.size and not np.all(np.isfinite(a)):
                bad = int(np.count_nonzero(~np.isfinite(a).reshape(a.shape[0], -1).all(axis=1)))
                raise GaussianMapError(f"{name} has non-finite values in {bad} Gaussians")
        if len(self) and np.any(np.linalg.norm(self.quats_wxyz, axis=1) < 1e-12):
            raise GaussianMapError("quats_wxyz has zero-length rows")
        return self

    def allclose(self, other: "GaussianMap", exact: bool = True, atol: float = 0.0) -> bool:
        """True if both maps hold the same Gaussians (bitwise when ``exact``)."""
        if len(self) != len(other):
            return False
        cmp = (lambda a, b: np.array_equal(a, b)) if exact else (lambda a, b: np.allclose(a, b, atol=atol))
        for name in ("means", "quats_wxyz", "log_scales", "opacity_logits", "sh_dc"):
            if not cmp(getattr(self, name), getattr(other, name)):
                return False
        ra = self.sh_rest if self.sh_rest is not None else np.zeros((len(self), 0, 3), np.float32)
        rb = other.sh_rest if other.sh_rest is not None else np.zeros((len(other), 0, 3), np.float32)
        return ra.shape == rb.shape and cmp(ra, rb)

    def __repr__(self) -> str:
        ex = ", ".join(f"{k}{list(v.shape[1:])}" for k, v in self.extra.items())
        return (f"GaussianMap(N={len(self)}, sh_degree={self.sh_degree}, ids={'yes' if self.ids is not None else 'no'}"
                f"{', extra: ' + ex if ex else ''})")


# ----------------------------------------------------------------------------------------------
# standard 3DGS binary PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _ply_property_names(n_rest: int) -> list[str]:
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(n_rest)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    return names


def ply_bytes(gmap: GaussianMap) -> bytes:
    """The map as a standard 3DGS binary little-endian PLY (bytes)."""
    n = len(gmap)
    k = 0 if gmap.sh_rest is None else gmap.sh_rest.shape[1]
    names = _ply_property_names(3 * k)
    header = ["ply", "format binary_little_endian 1.0", "comment gauscoremap 3DGS map (world REP-103, metres)",
              f"element vertex {n}"]
    header += [f"property float {p}" for p in names]
    header += ["end_header"]
    data = np.empty((n, len(names)), dtype="<f4")
    data[:, 0:3] = gmap.means
    data[:, 3:6] = 0.0
    data[:, 6:9] = gmap.sh_dc
    c = 9
    if k:
        # channel-major: all coefficients of red, then green, then blue
        data[:, c : c + 3 * k] = np.transpose(gmap.sh_rest, (0, 2, 1)).reshape(n, 3 * k)
        c += 3 * k
    data[:, c] = gmap.opacity_logits
    data[:, c + 1 : c + 4] = gmap.log_scales
    data[:, c + 4 : c + 8] = gmap.quats_wxyz
    return ("\n".join(header) + "\n").encode("ascii") + data.tobytes()


def save_ply(path: str | os.PathLike, gmap: GaussianMap) -> Path:
    """Write ``gmap`` atomically (temp file + fsync + rename) as a standard 3DGS PLY."""
    from shared.fsutil import atomic_write_bytes

    path = Path(path)
    atomic_write_bytes(path, ply_bytes(gmap))
    return path


_HEADER_END = re.compile(rb"end_header\r?\n")


def parse_ply(buf: bytes) -> GaussianMap:
    """Parse a 3DGS Gaussian PLY (binary little/big endian or ascii; property order free; extra
    vertex properties ignored; missing normals fine; missing SH rest bands fine)."""
    if not buf.startswith(b"ply"):
        raise PlyFormatError("not a PLY file (no 'ply' magic)")
    m = _HEADER_END.search(buf, 0, 1 << 20)
    if m is None:
        raise PlyFormatError("no end_header in the first MiB")
    header = buf[: m.start()].decode("ascii", errors="replace").splitlines()
    body = buf[m.end():]
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for line in header[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            fmt = tok[1] if len(tok) > 1 else None
        elif tok[0] == "element":
            if len(tok) != 3:
                raise PlyFormatError(f"bad element line {line!r}")
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property":
            if not elements:
                raise PlyFormatError("property before any element")
            if tok[1] == "list":
                raise PlyFormatError(f"list property in element {elements[-1][0]!r} is not supported")
            if len(tok) != 3 or tok[1] not in _PLY_TYPES:
                raise PlyFormatError(f"bad property line {line!r}")
            elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
    if fmt not in ("binary_little_endian", "binary_big_endian", "ascii"):
        raise PlyFormatError(f"unsupported PLY format {fmt!r}")
    offset = 0
    vertex = None
    for name, count, props in elements:
        if fmt == "ascii":
            if name != "vertex":
                raise PlyFormatError("ascii PLY with elements before 'vertex' is not supported")
            cols = [p for p, _ in props]
            arr = np.loadtxt(io.BytesIO(body), dtype=np.float64, max_rows=count, ndmin=2)
            if arr.shape != (count, len(cols)):
                raise PlyFormatError(f"ascii vertex data has shape {arr.shape}, expected {(count, len(cols))}")
            vertex = {c: arr[:, i].astype(np.float32) for i, c in enumerate(cols)}
            break
        endian = "<" if fmt == "binary_little_endian" else ">"
        dt = np.dtype([(p, endian + t) for p, t in props])
        nbytes = dt.itemsize * count
        if offset + nbytes > len(body):
            raise PlyFormatError(f"file truncated: element {name!r} needs {nbytes} bytes, {len(body) - offset} left")
        if name == "vertex":
            rec = np.frombuffer(body, dtype=dt, count=count, offset=offset)
            vertex = {p: rec[p] for p, _ in props}
            break
        offset += nbytes
    if vertex is None:
        raise PlyFormatError("no 'vertex' element")
    need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
            "rot_0", "rot_1", "rot_2", "rot_3"]
    missing = [p for p in need if p not in vertex]
    if missing:
        raise PlyFormatError(f"not a Gaussian PLY: missing properties {missing}")

    def col(*names):
        return np.stack([np.asarray(vertex[p], dtype=np.float32) for p in names], axis=1)

    rest_names = sorted((p for p in vertex if p.startswith("f_rest_")), key=lambda s: int(s[7:]))
    if [int(p[7:]) for p in rest_names] != list(range(len(rest_names))):
        raise PlyFormatError("f_rest_* properties are not numbered 0..M-1")
    n = len(vertex["x"])
    rest = None
    if rest_names:
        if len(rest_names) % 3:
            raise PlyFormatError(f"{len(rest_names)} f_rest_* properties is not a multiple of 3")
        k = len(rest_names) // 3
        if int(round(np.sqrt(k + 1))) ** 2 != k + 1:
            raise PlyFormatError(f"{k} SH coefficients per channel is not (degree+1)^2 - 1")
        rest = np.transpose(col(*rest_names).reshape(n, 3, k), (0, 2, 1))
    return GaussianMap(
        means=col("x", "y", "z"),
        quats_wxyz=col("rot_0", "rot_1", "rot_2", "rot_3"),
        log_scales=col("scale_0", "scale_1", "scale_2"),
        opacity_logits=np.asarray(vertex["opacity"], dtype=np.float32).copy(),
        sh_dc=col("f_dc_0", "f_dc_1", "f_dc_2"),
        sh_rest=rest,
    )


def load_ply(path: str | os.PathLike) -> GaussianMap:
    """Read a 3DGS Gaussian PLY file (see :func:`parse_ply`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no PLY file at {path}")
    return parse_ply(path.read_bytes())


# ----------------------------------------------------------------------------------------------
# sidecar for ids / extra fields


def attrs_bytes(gmap: GaussianMap) -> bytes:
    bio = io.BytesIO()
    arrays = {"n": np.array(len(gmap), np.int64)}
    if gmap.ids is not None:
        arrays["ids"] = gmap.ids
    for k, v in gmap.extra.items():
        arrays["extra." + k] = v
    np.savez(bio, **arrays)
    return bio.getvalue()


def save_attrs(path: str | os.PathLike, gmap: GaussianMap) -> Path:
    """Write ``ids`` and ``extra`` of ``gmap`` atomically to an ``.npz`` sidecar."""
    from shared.fsutil import atomic_write_bytes

    path = Path(path)
    atomic_write_bytes(path, attrs_bytes(gmap))
    return path


def load_attrs(path: str | os.PathLike, gmap: GaussianMap) -> GaussianMap:
    """``gmap`` with ``ids`` / ``extra`` read from a sidecar written by :func:`save_attrs`."""
    with np.load(Path(path), allow_pickle=False) as z:
        n = int(z["n"])
        if n != len(gmap):
            raise GaussianMapError(f"sidecar {path} is for {n} Gaussians, the map has {len(gmap)}")
        ids = z["ids"] if "ids" in z.files else None
        extra = {k[6:]: z[k] for k in z.files if k.startswith("extra.")}
    return GaussianMap(gmap.means, gmap.quats_wxyz, gmap.log_scales, gmap.opacity_logits, gmap.sh_dc,
                       gmap.sh_rest, ids, extra)


def iter_chunks(gmap: GaussianMap, size: int) -> Iterable[GaussianMap]:
    """Consecutive subsets of at most ``size`` Gaussians (for streaming large maps)."""
    for s in range(0, len(gmap), max(1, int(size))):
        yield gmap.subset(slice(s, s + size))
