"""Procedural surface materials, evaluated per pixel at ray hit points.

A :class:`Material` is a small JSON-serialisable description (a pattern ``kind``, two colours, a
pattern scale in metres and a few parameters). The renderer interpolates each hit's texture
coordinates ``(u, v)`` (metres along the surface, stored per vertex by the mesh builder) and calls
:func:`shade_material` for all pixels of one material at once, so texture cost is a few vectorised
numpy passes per frame. Patterns are deterministic functions of ``(u, v)`` and the material's
``seed``: the same surface point has the same colour from every viewpoint (view-independent, as a
3D Gaussian map assumes), and surfaces carry the edges, blobs and corners that image features and
keypoints need.

Colours are linear-ish RGB floats in ``[0, 1]`` in memory; the renderer applies Lambert shading and
converts to ``uint8`` RGB.

Kinds (``Material.kind``):

``plain``     one colour with faint mottling (painted walls, plastic)
``noise``     two-colour fractal noise (stucco, stone, soil, foliage)
``wood``      planks (``p1`` = plank width m, 0 = none) with grain along ``v``
``fabric``    woven threads (period ``scale``) with colour mottling
``tiles``     square tiles of side ``scale``, grout width ``p1``, per-tile jitter ``p2``
``stripes``   stripes of period ``scale``, duty ``p1``, angle ``p2`` (radians)
``checker``   checkerboard of side ``scale``
``dots``      dots of radius ``p1 * scale`` on a ``scale`` lattice
``print``     a colourful abstract picture (posters, screens, blankets), unique per ``seed``
``marble``    veined stone
``brick``     running-bond bricks of height ``scale`` and mortar ``p1``
``carpet``    fine high-frequency pile
``metal``     brushed metal along ``u``
``vertex``    per-vertex colour of a scanned mesh (no pattern)
``image``     an image texture sampled at per-vertex UVs in [0, 1] (``texture`` = index)
"""

from __future__ import annotations

import colorsys
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from services.sim import kernels as _k

KINDS = (
    "plain", "noise", "wood", "fabric", "tiles", "stripes", "checker", "dots", "print",
    "marble", "brick", "carpet", "metal", "vertex", "image",
)


class MaterialError(ValueError):
    """A material description that cannot be used (unknown kind, bad colour, ...)."""


@dataclass
class Material:
    """A procedural surface description (see the module docstring for the kinds).

    Attributes:
        kind: pattern name, one of :data:`KINDS`.
        color_a: main RGB colour, floats in [0, 1].
        color_b: secondary RGB colour (grout, grain, stripes, ...).
        scale: pattern period in metres (> 0).
        p1, p2: kind-specific parameters (see module docstring).
        seed: integer that decorrelates the noise of otherwise equal materials.
        shading: 1.0 applies Lambert shading, 0.0 leaves the colour unlit (scans with baked light).
        texture: index into the scene's texture images (kind ``image`` only).
        name: free-form label for people (``"oak floor"``).
    """

    kind: str = "plain"
    color_a: tuple[float, float, float] = (0.7, 0.7, 0.7)
    color_b: tuple[float, float, float] = (0.3, 0.3, 0.3)
    scale: float = 0.2
    p1: float = 0.0
    p2: float = 0.0
    seed: int = 0
    shading: float = 1.0
    texture: int = -1
    name: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise MaterialError(f"unknown material kind {self.kind!r}; expected one of {KINDS}")
        for nm in ("color_a", "color_b"):
            c = tuple(float(x) for x in getattr(self, nm))
            if len(c) != 3 or not all(np.isfinite(c)):
                raise MaterialError(f"{nm} must be three finite numbers, got {getattr(self, nm)!r}")
            setattr(self, nm, tuple(float(np.clip(x, 0.0, 1.0)) for x in c))
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise MaterialError(f"material scale must be a positive number of metres, got {self.scale!r}")
        self.seed = int(self.seed) & 0x7FFFFFFF

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["color_a"] = list(self.color_a)
        d["color_b"] = list(self.color_b)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Material":
        try:
            return cls(**d)
        except TypeError as exc:
            raise MaterialError(f"not a material description: {d!r} ({exc})") from exc

    def describe(self) -> str:
        """Short human description, e.g. ``"wood #8a5a33/#5a3a20"``."""
        def hx(c: tuple[float, float, float]) -> str:
            return "#" + "".join(f"{int(round(x * 255)):02x}" for x in c)

        return f"{self.kind} {hx(self.color_a)}/{hx(self.color_b)}"


# ------------------------------------------------------------------------------------------- noise
_M1 = np.uint32(0x8DA6B343)
_M2 = np.uint32(0xD8163841)
_M4 = np.uint32(0x5BD1E995)


def _seed_word(seed: int) -> np.uint32:
    return np.uint32(((seed * 0x27D4EB2F + 0x165667B1) * 0xCB1AB31F) & 0xFFFFFFFF)


def _avalanche(h: np.ndarray) -> np.ndarray:
    h ^= h >> np.uint32(13)
    h *= _M4
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def hash2_numpy(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic pseudo-random float32 in [0, 1) per integer lattice point (and seed); the numpy
    reference of the compiled :func:`hash2`."""
    with np.errstate(over="ignore"):
        hx = np.asarray(ix).astype(np.int64).astype(np.uint32) * _M1
        hy = np.asarray(iy).astype(np.int64).astype(np.uint32) * _M2
        return _avalanche(hx ^ hy ^ _seed_word(seed))


def value_noise_numpy(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] on a unit lattice (float32); the numpy reference of the compiled
    :func:`value_noise` (bit-identical)."""
    x = np.asarray(x, dtype=np.float32)
    y = np.asarray(y, dtype=np.float32)
    xf = np.floor(x)
    yf = np.floor(y)
    fx = x - xf
    fy = y - yf
    sx = fx * fx * (np.float32(3.0) - np.float32(2.0) * fx)
    sy = fy * fy * (np.float32(3.0) - np.float32(2.0) * fy)
    with np.errstate(over="ignore"):
        xi = xf.astype(np.int32).view(np.uint32)
        yi = yf.astype(np.int32).view(np.uint32)
        hx0 = xi * _M1
        hx1 = (xi + np.uint32(1)) * _M1
        sw = _seed_word(seed)
        hy0 = (yi * _M2) ^ sw
        hy1 = ((yi + np.uint32(1)) * _M2) ^ sw
        a = _avalanche(hx0 ^ hy0)
        b = _avalanche(hx1 ^ hy0)
        c = _avalanche(hx0 ^ hy1)
        d = _avalanche(hx1 ^ hy1)
    top = a + (b - a) * sx
    bot = c + (d - c) * sx
    return top + (bot - top) * sy


def hash2(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic pseudo-random float32 in [0, 1) per integer lattice point (and seed)."""
    ix = np.asarray(ix)
    shape = ix.shape
    a = np.ascontiguousarray(ix, dtype=np.int64).reshape(-1)
    b = np.ascontiguousarray(np.broadcast_to(np.asarray(iy), shape), dtype=np.int64).reshape(-1)
    return _k.hash2(a, b, _seed_word(seed)).reshape(shape)


def value_noise(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] on a unit lattice (float32 in, float32 out; compiled)."""
    x = np.asarray(x, dtype=np.float32)
    shape = x.shape
    xx = np.ascontiguousarray(x).reshape(-1)
    yy = np.ascontiguousarray(np.broadcast_to(np.asarray(y, dtype=np.float32), shape)).reshape(-1)
    return _k.value_noise(xx, yy, _seed_word(seed)).reshape(shape)


def fbm(x: np.ndarray, y: np.ndarray, seed: int, octaves: int = 3) -> np.ndarray:
    """Fractal sum of :func:`value_noise` octaves, normalised to [0, 1]."""
    out = np.zeros(np.shape(x), dtype=np.float32)
    amp, freq, tot = 1.0, 1.0, 0.0
    for o in range(octaves):
        out += np.float32(amp) * value_noise(x * np.float32(freq) + np.float32(17.3 * o),
                                             y * np.float32(freq) - np.float32(9.1 * o), seed + 101 * o)
        tot += amp
        amp *= 0.5
        freq *= 2.03
    return out / np.float32(tot)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a[None, :] + (b - a)[None, :] * t[:, None]


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


# -------------------------------------------------------------------------------------- patterns
def shade_material(m: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Colours ``[N, 3]`` float32 in [0, 1] of material ``m`` at texture coordinates ``u, v`` ``[N]``
    (metres; for kind ``image`` the coordinates are UVs in [0, 1] and the caller samples the image)."""
    u = np.asarray(u, dtype=np.float32)
    v = np.asarray(v, dtype=np.float32)
    a = np.asarray(m.color_a, dtype=np.float32)
    b = np.asarray(m.color_b, dtype=np.float32)
    s = np.float32(m.scale)
    seed = m.seed
    k = m.kind
    if k == "plain":
        n = fbm(u / s, v / s, seed, 2)
        return np.clip(a[None, :] * (0.94 + 0.12 * n)[:, None], 0, 1)
    if k == "noise":
        n = fbm(u / s, v / s, seed, 4)
        return _mix(a, b, _smoothstep(0.25, 0.75, n))
    if k == "wood":
        pw = np.float32(m.p1)
        uu, vv = u, v
        plank_shade = np.ones_like(u)
        seam = np.zeros_like(u)
        if pw > 0:
            pid = np.floor(u / pw)
            fu = u / pw - pid
            jit = hash2(pid.astype(np.int64), np.zeros_like(pid, dtype=np.int64), seed)
            plank_shade = 0.85 + 0.3 * jit
            # staggered plank ends along v
            plen = np.float32(8.0) * pw
            vshift = v + jit * plen
            eid = np.floor(vshift / plen)
            fv = vshift / plen - eid
            seam = np.maximum(_smoothstep(0.03, 0.0, fu) + _smoothstep(0.97, 1.0, fu),
                              _smoothstep(0.006, 0.0, fv) + _smoothstep(0.994, 1.0, fv))
            uu = u + jit * 13.0
            vv = v + jit * 5.0
        warp = fbm(uu / s * 0.7, vv / s * 0.08, seed + 7, 3)
        rings = 0.5 + 0.5 * np.sin((uu / s * 9.0 + warp * 7.0) * np.float32(np.pi))
        fine = fbm(uu / s * 6.0, vv / s * 0.4, seed + 3, 2)
        t = np.clip(0.65 * rings + 0.35 * fine, 0, 1)
        c = _mix(a, b, t) * plank_shade[:, None]
        c *= (1.0 - 0.55 * np.clip(seam, 0, 1))[:, None]
        return np.clip(c, 0, 1)
    if k == "fabric":
        p = s
        wu = np.abs(np.sin(u / p * np.float32(np.pi)))
        wv = np.abs(np.sin(v / p * np.float32(np.pi)))
        weave = 0.86 + 0.14 * np.maximum(wu, wv)
        mott = fbm(u / (p * 12.0), v / (p * 12.0), seed, 3)
        c = _mix(a, b, _smoothstep(0.3, 0.8, mott) * 0.6) * weave[:, None]
        return np.clip(c, 0, 1)
    if k == "tiles":
        gw = np.float32(max(m.p1, 0.0))
        iu = np.floor(u / s)
        iv = np.floor(v / s)
        fu = u - iu * s
        fv = v - iv * s
        grout = (np.minimum(fu, s - fu) < gw * 0.5) | (np.minimum(fv, s - fv) < gw * 0.5)
        jit = hash2(iu.astype(np.int64), iv.astype(np.int64), seed)
        tile = a[None, :] * (1.0 + np.float32(m.p2) * (jit - 0.5))[:, None]
        speck = fbm(u / (s * 0.15), v / (s * 0.15), seed + 5, 2)
        tile = tile * (0.93 + 0.14 * speck)[:, None]
        c = np.where(grout[:, None], b[None, :], tile)
        return np.clip(c, 0, 1)
    if k == "stripes":
        ang = np.float32(m.p2)
        r = u * np.cos(ang) + v * np.sin(ang)
        duty = np.float32(m.p1 if m.p1 > 0 else 0.5)
        f = r / s - np.floor(r / s)
        on = f < duty
        n = fbm(u / (s * 0.5), v / (s * 0.5), seed, 2)
        c = np.where(on[:, None], a[None, :], b[None, :]) * (0.94 + 0.12 * n)[:, None]
        return np.clip(c, 0, 1)
    if k == "checker":
        par = (np.floor(u / s) + np.floor(v / s)).astype(np.int64) & 1
        n = fbm(u / (s * 0.3), v / (s * 0.3), seed, 2)
        c = np.where(par[:, None] == 0, a[None, :], b[None, :]) * (0.93 + 0.14 * n)[:, None]
        return np.clip(c, 0, 1)
    if k == "dots":
        iu = np.floor(u / s)
        iv = np.floor(v / s)
        fu = u / s - iu - 0.5
        fv = v / s - iv - 0.5
        rad = np.float32(m.p1 if m.p1 > 0 else 0.25)
        inside = fu * fu + fv * fv < rad * rad
        c = np.where(inside[:, None], b[None, :], a[None, :])
        return c.astype(np.float32)
    if k == "print":
        return _print_pattern(m, u, v)
    if k == "marble":
        n = fbm(u / s, v / s, seed, 4)
        vein = np.abs(np.sin((u / s * 1.7 + v / s * 0.6 + n * 6.0) * np.float32(np.pi)))
        t = 1.0 - _smoothstep(0.0, 0.18, vein)
        return _mix(a, b, np.clip(t * 0.9 + 0.1 * n, 0, 1))
    if k == "brick":
        h = s
        w = 2.0 * s
        row = np.floor(v / h)
        uu = u + (row.astype(np.int64) & 1) * (w * 0.5)
        col = np.floor(uu / w)
        fu = uu - col * w
        fv = v - row * h
        mw = np.float32(m.p1 if m.p1 > 0 else 0.012)
        mortar = (np.minimum(fu, w - fu) < mw * 0.5) | (np.minimum(fv, h - fv) < mw * 0.5)
        jit = hash2(col.astype(np.int64), row.astype(np.int64), seed)
        n = fbm(u / (s * 0.2), v / (s * 0.2), seed + 3, 2)
        brick = a[None, :] * (0.8 + 0.35 * jit + 0.1 * n)[:, None]
        c = np.where(mortar[:, None], b[None, :], brick)
        return np.clip(c, 0, 1)
    if k == "carpet":
        n1 = fbm(u / (s * 0.2), v / (s * 0.2), seed, 2)
        n2 = fbm(u / s, v / s, seed + 1, 3)
        return _mix(a, b, np.clip(0.6 * n2 + 0.4 * n1, 0, 1))
    if k == "metal":
        n = fbm(u / (s * 0.02), v / (s * 2.0), seed, 2)
        g = fbm(u / (s * 3.0), v / (s * 3.0), seed + 2, 2)
        return np.clip(_mix(a, b, 0.3 * g) * (0.88 + 0.24 * n)[:, None], 0, 1)
    if k in ("vertex", "image"):
        raise MaterialError(f"kind {k!r} is evaluated by the renderer, not from (u, v)")
    raise MaterialError(f"unknown material kind {k!r}")


def _palette(seed: int, n: int, base_hue: float | None = None) -> np.ndarray:
    rng = np.random.default_rng(seed)
    h0 = rng.random() if base_hue is None else base_hue
    cols = []
    for i in range(n):
        h = (h0 + i / n + 0.08 * rng.standard_normal()) % 1.0
        s = 0.35 + 0.6 * rng.random()
        val = 0.3 + 0.65 * rng.random()
        cols.append(colorsys.hsv_to_rgb(h, s, val))
    return np.asarray(cols, dtype=np.float32)


def _print_pattern(m: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """An abstract picture: a few colour regions from warped noise, with discs and bars on top."""
    s = np.float32(m.scale)
    seed = m.seed
    pal = _palette(seed, 4)
    pal[0] = np.asarray(m.color_a, dtype=np.float32)
    pal[1] = np.asarray(m.color_b, dtype=np.float32)
    x = u / s
    y = v / s
    wx = fbm(x * 0.7 + 3.1, y * 0.7, seed + 11, 3)
    wy = fbm(x * 0.7, y * 0.7 - 5.3, seed + 13, 3)
    n1 = fbm(x + 2.0 * wx, y + 2.0 * wy, seed + 17, 3)
    n2 = fbm(x * 1.9 - 1.5 * wy, y * 1.9 + 1.5 * wx, seed + 19, 2)
    t1 = _smoothstep(0.35, 0.65, n1)
    c = _mix(pal[0], pal[1], t1)
    c = c + (pal[2] - c) * _smoothstep(0.55, 0.7, n2)[:, None]
    # discs on a jittered lattice, coloured with the last palette entry
    cu = np.floor(x * 0.8)
    cv = np.floor(y * 0.8)
    jx = hash2(cu.astype(np.int64), cv.astype(np.int64), seed + 23)
    jy = hash2(cv.astype(np.int64), cu.astype(np.int64), seed + 29)
    px = (cu + 0.25 + 0.5 * jx) / 0.8
    py = (cv + 0.25 + 0.5 * jy) / 0.8
    rr = (0.12 + 0.25 * hash2(cu.astype(np.int64), cv.astype(np.int64), seed + 31)) / 0.8
    disc = (x - px) ** 2 + (y - py) ** 2 < rr * rr
    show = hash2(cu.astype(np.int64) + 7, cv.astype(np.int64) - 3, seed + 37) > 0.45
    c = np.where((disc & show)[:, None], pal[3][None, :], c)
    return np.clip(c, 0, 1).astype(np.float32)


# ------------------------------------------------------------------------------------------ shading
LIGHTS = (
    (np.array([0.35, 0.55, 0.76]) / np.linalg.norm([0.35, 0.55, 0.76]), 0.50),
    (np.array([-0.6, -0.35, 0.72]) / np.linalg.norm([-0.6, -0.35, 0.72]), 0.22),
    (np.array([0.2, -0.8, 0.1]) / np.linalg.norm([0.2, -0.8, 0.1]), 0.12),
)
AMBIENT = 0.40


def lambert(normals: np.ndarray, view_dirs: np.ndarray) -> np.ndarray:
    """Lambert shading factor ``[N]`` of fixed directional lights for unit ``normals`` ``[N, 3]``.

    Normals are first turned to face the viewer (``view_dirs`` point from the camera to the hit), so
    both sides of a thin surface are lit consistently. The result does not depend on the viewpoint
    otherwise (a diffuse world, as a 3D Gaussian map assumes).
    """
    n = np.ascontiguousarray(normals, dtype=np.float32).reshape(-1, 3)
    vd = np.ascontiguousarray(view_dirs, dtype=np.float32).reshape(-1, 3)
    return _k.lambert(n, vd, _LIGHT_DIRS, _LIGHT_W, np.float32(AMBIENT))


_LIGHT_DIRS = np.ascontiguousarray([d for d, _ in LIGHTS], dtype=np.float32)
_LIGHT_W = np.asarray([w for _, w in LIGHTS], dtype=np.float32)


# ------------------------------------------------------------------------------ material sampling
def hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    r, g, b = colorsys.hsv_to_rgb(h % 1.0, float(np.clip(s, 0, 1)), float(np.clip(v, 0, 1)))
    return (r, g, b)


def _seed(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**31 - 1))


def wood_material(rng: np.random.Generator, planks: float = 0.0, tone: str | None = None) -> Material:
    tones = {
        "oak": (0.09, 0.45, 0.72), "walnut": (0.07, 0.55, 0.38), "pine": (0.11, 0.38, 0.82),
        "cherry": (0.04, 0.6, 0.55), "ash": (0.1, 0.2, 0.8), "ebony": (0.06, 0.4, 0.22),
        "white": (0.1, 0.05, 0.9),
    }
    name = tone or str(rng.choice(list(tones)))
    h, s, v = tones[name]
    h += 0.01 * rng.standard_normal()
    v = float(np.clip(v * (0.9 + 0.2 * rng.random()), 0.1, 0.95))
    a = hsv(h, s, v)
    b = hsv(h - 0.01, min(1.0, s + 0.15), v * 0.62)
    return Material("wood", a, b, scale=float(0.06 + 0.08 * rng.random()), p1=planks, seed=_seed(rng),
                    name=f"{name} wood")


def fabric_material(rng: np.random.Generator, color: tuple[float, float, float] | None = None) -> Material:
    if color is None:
        color = hsv(rng.random(), 0.25 + 0.6 * rng.random(), 0.3 + 0.6 * rng.random())
    hh, ss, vv = colorsys.rgb_to_hsv(*color)
    b = hsv(hh + 0.03 * rng.standard_normal(), ss * 0.8, vv * 0.7)
    return Material("fabric", color, b, scale=float(0.008 + 0.012 * rng.random()), seed=_seed(rng), name="fabric")


def pattern_material(rng: np.random.Generator, kinds: tuple[str, ...] = ("stripes", "checker", "dots", "print")) -> Material:
    kind = str(rng.choice(kinds))
    a = hsv(rng.random(), 0.2 + 0.7 * rng.random(), 0.35 + 0.6 * rng.random())
    b = hsv(rng.random(), 0.2 + 0.7 * rng.random(), 0.2 + 0.7 * rng.random())
    scale = {"stripes": 0.03 + 0.12 * rng.random(), "checker": 0.04 + 0.1 * rng.random(),
             "dots": 0.04 + 0.08 * rng.random(), "print": 0.12 + 0.3 * rng.random()}[kind]
    p1 = {"stripes": 0.3 + 0.4 * rng.random(), "dots": 0.15 + 0.2 * rng.random()}.get(kind, 0.0)
    p2 = float(rng.choice([0.0, np.pi / 2, np.pi / 4])) if kind == "stripes" else 0.0
    return Material(kind, a, b, scale=float(scale), p1=float(p1), p2=p2, seed=_seed(rng), name=f"{kind} pattern")


def plain_material(rng: np.random.Generator, color: tuple[float, float, float] | None = None,
                   name: str = "paint") -> Material:
    if color is None:
        color = hsv(rng.random(), 0.1 + 0.5 * rng.random(), 0.4 + 0.55 * rng.random())
    return Material("plain", color, color, scale=float(0.3 + 0.5 * rng.random()), seed=_seed(rng), name=name)


def metal_material(rng: np.random.Generator, dark: bool | None = None) -> Material:
    dark = bool(rng.random() < 0.4) if dark is None else dark
    v = 0.15 + 0.15 * rng.random() if dark else 0.55 + 0.3 * rng.random()
    a = hsv(0.6 * rng.random(), 0.05 * rng.random(), v)
    b = hsv(0.1, 0.05, v * 0.7)
    return Material("metal", a, b, scale=float(0.1 + 0.2 * rng.random()), seed=_seed(rng), name="metal")
