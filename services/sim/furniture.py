"""Procedural furniture built from primitives, with catalogue models and instance variants.

Every object is built in its own frame: origin on the floor at the centre of its footprint, +x is
its *front* (where a sitter faces, where a screen looks), +y its left, +z up, metres. A *model* is a
JSON-serialisable parameter dict (shape numbers, discrete styles, materials); :func:`make_model`
samples one, :func:`vary_model` derives an instance that differs only in colour, texture or a shape
detail (the instance ambiguity Instance ImageNav is about), and :func:`build` turns a model into a
:class:`~services.sim.mesh.MeshBuilder`.

Categories: the six goal categories (chair, couch, potted plant, bed, toilet, tv) and the
distractors (table, shelf, cabinet, lamp). Sub-kinds (``model["kind"]``) pick a family, e.g. a
``floor`` / ``table`` lamp. Chairs come in the kinds of real homes (:data:`CHAIR_KINDS`, with their
shares): ``dining`` (four legs, seat, raked back of slats, ladder rails, vertical slats, spindles, a
panel or upholstery; wood, painted or metal), ``office`` (five-star base on casters, gas column,
bowed mesh / padded / high back, optional armrests), ``folding`` (steel tubes, plate / slat / padded
seat), ``shell`` (moulded seat-and-back on metal, wooden or wire legs or a sled), ``armchair``
(club, wingback, lounge), ``rocking`` and ``bar`` (counter height, foot rest); parts are placed
between points with :mod:`services.sim.parts`.
"""

from __future__ import annotations

import colorsys
import copy
import math
from typing import Any, Callable

import numpy as np

from services.sim import parts as P
from services.sim.mesh import MeshBuilder, rot_x, rot_y, rot_z
from services.sim.textures import (
    Material,
    fabric_material,
    hsv,
    metal_material,
    pattern_material,
    plain_material,
    wood_material,
)

Model = dict[str, Any]


class FurnitureError(ValueError):
    """Unknown category / kind, or a model that cannot be built."""


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(lo + (hi - lo) * rng.random())


def _choice(rng: np.random.Generator, options):
    return options[int(rng.integers(0, len(options)))]


def _m(d: dict[str, Any]) -> Material:
    return d if isinstance(d, Material) else Material.from_dict(d)


def _md(m: Material) -> dict[str, Any]:
    return m.to_dict()


def _upholstery(rng: np.random.Generator) -> Material:
    r = rng.random()
    if r < 0.55:
        return fabric_material(rng)
    if r < 0.75:  # leather-like
        h = _choice(rng, [0.05, 0.07, 0.0, 0.6, 0.1])
        c = hsv(h, _u(rng, 0.3, 0.8), _u(rng, 0.15, 0.6))
        return Material("noise", c, hsv(h, 0.5, 0.1 + 0.5 * colorsys.rgb_to_hsv(*c)[2]), scale=0.05,
                        seed=int(rng.integers(1 << 30)), name="leather")
    return pattern_material(rng, ("stripes", "checker", "dots", "print"))


def _frame_material(rng: np.random.Generator) -> Material:
    r = rng.random()
    if r < 0.6:
        return wood_material(rng)
    if r < 0.85:
        return metal_material(rng)
    return plain_material(rng, name="plastic")


# ============================================================================================ chair
# Chair kinds (``model["kind"]``) and their share in a catalogue drawn without a kind. Home programs
# ask for kinds that fit the room (dining sets, an office chair at a desk, an armchair by the couch);
# see :mod:`services.sim.home`. Sizes follow furniture standards: dining / folding / shell seats
# 0.43-0.48 m high with backs 0.78-1.0 m, office seats 0.44-0.52 m, armchairs 0.40-0.46 m.
CHAIR_KINDS: dict[str, float] = {
    "dining": 0.34, "office": 0.14, "folding": 0.1, "shell": 0.12, "armchair": 0.14, "rocking": 0.06, "bar": 0.1,
}
DINING_BACKS = ("slats", "ladder", "vertical", "spindles", "solid", "upholstered", "cross", "frame")
_CHAIR_ALIASES = {"stool_back": "bar"}

_PAINTS = (  # (h, s, v) of common furniture paints
    (0.0, 0.0, 0.92), (0.0, 0.0, 0.1), (0.0, 0.0, 0.5), (0.3, 0.18, 0.6), (0.61, 0.55, 0.32), (0.99, 0.65, 0.6),
    (0.12, 0.3, 0.86), (0.57, 0.25, 0.62), (0.08, 0.5, 0.42), (0.47, 0.45, 0.45), (0.13, 0.7, 0.8),
)


def _paint(rng: np.random.Generator, name: str = "painted") -> Material:
    h, s, v = _PAINTS[int(rng.integers(0, len(_PAINTS)))]
    c = hsv(h + 0.01 * rng.standard_normal(), s, float(np.clip(v + 0.05 * rng.standard_normal(), 0.05, 0.95)))
    return Material("plain", c, hsv(h, s, v * 0.8), scale=_u(rng, 0.2, 0.5), seed=int(rng.integers(1 << 30)), name=name)


def _woven(rng: np.random.Generator) -> Material:
    """Rush / cane seat: fine straw-coloured weave."""
    c = hsv(_u(rng, 0.09, 0.13), _u(rng, 0.35, 0.6), _u(rng, 0.55, 0.8))
    return Material("fabric", c, hsv(0.1, 0.5, 0.35), scale=_u(rng, 0.006, 0.012), seed=int(rng.integers(1 << 30)), name="woven")


def _chair_frame(rng: np.random.Generator) -> Material:
    r = rng.random()
    if r < 0.55:
        return wood_material(rng)
    if r < 0.85:
        return _paint(rng)
    return metal_material(rng)


def _make_chair(rng: np.random.Generator, kind: str | None = None) -> Model:
    kinds = list(CHAIR_KINDS)
    if kind is None:
        p = np.array([CHAIR_KINDS[k] for k in kinds])
        kind = kinds[int(rng.choice(len(kinds), p=p / p.sum()))]
    kind = _CHAIR_ALIASES.get(kind, kind)
    make = {"dining": _make_dining_chair, "bar": _make_dining_chair, "office": _make_office_chair,
            "folding": _make_folding_chair, "shell": _make_shell_chair, "armchair": _make_armchair,
            "rocking": _make_rocking_chair}.get(kind)
    if make is None:
        raise FurnitureError(f"unknown chair kind {kind!r}; known: {', '.join(kinds)}")
    m: Model = {"category": "chair", "kind": kind}
    make(rng, m)
    return m


def _make_dining_chair(rng: np.random.Generator, m: Model) -> None:
    bar = m["kind"] == "bar"
    frame = _chair_frame(rng)
    r = rng.random()
    if r < 0.35:
        seat, style = (frame if frame.kind == "wood" else wood_material(rng)), "wood"
    elif r < 0.8:
        seat, style = _upholstery(rng), "upholstered"
    elif r < 0.9:
        seat, style = _woven(rng), "woven"
    else:
        seat, style = frame, "painted"
    back = _choice(rng, DINING_BACKS if not bar else ("frame", "slats", "spindles", "solid", "upholstered", "vertical"))
    sh = _u(rng, 0.62, 0.78) if bar else _u(rng, 0.43, 0.48)
    m.update(
        seat_w=_u(rng, 0.4, 0.5), seat_d=_u(rng, 0.4, 0.48) if not bar else _u(rng, 0.36, 0.44), seat_h=sh,
        total_h=sh + _u(rng, 0.22, 0.36) if bar else _u(rng, 0.8, 1.0), seat_style=style,
        seat_t=_u(rng, 0.05, 0.08) if style == "upholstered" else _u(rng, 0.02, 0.035),
        apron=_u(rng, 0.05, 0.09) if rng.random() < 0.65 else 0.0, back=back,
        legs=_choice(rng, ["square", "square", "round", "tapered", "splayed", "turned"]), leg_t=_u(rng, 0.028, 0.045),
        rake=_u(rng, 0.04, 0.16), slats=int(rng.integers(2, 5)) if back != "ladder" else int(rng.integers(3, 6)),
        stretchers=_choice(rng, ["none", "h", "box"]) if not bar else "box", cushion=bool(style == "wood" and rng.random() < 0.35),
        arms=bool((not bar) and rng.random() < 0.12), footrest=_u(rng, 0.22, 0.32) if bar else 0.0,
        materials={"seat": _md(seat), "frame": _md(frame),
                   "back": _md(_upholstery(rng) if style != "upholstered" else seat),
                   "cushion": _md(fabric_material(rng))},
    )


def _make_office_chair(rng: np.random.Generator, m: Model) -> None:
    dark = hsv(_u(rng, 0, 1), _u(rng, 0.0, 0.2), _u(rng, 0.06, 0.22))
    r = rng.random()
    if r < 0.5:
        seat = fabric_material(rng, dark if rng.random() < 0.6 else None)
    elif r < 0.8:
        seat = Material("noise", dark, hsv(0.0, 0.0, 0.05), scale=0.04, seed=int(rng.integers(1 << 30)), name="leather")
    else:
        seat = plain_material(rng, hsv(_u(rng, 0, 1), _u(rng, 0.0, 0.5), _u(rng, 0.1, 0.8)), "plastic")
    back = _choice(rng, ["mesh", "mesh", "upholstered", "high"])
    mesh = Material("fabric", dark, hsv(0.0, 0.0, 0.02), scale=_u(rng, 0.004, 0.008), seed=int(rng.integers(1 << 30)), name="mesh")
    frame = metal_material(rng) if rng.random() < 0.4 else plain_material(rng, hsv(0.0, 0.0, _u(rng, 0.05, 0.15)), "plastic")
    m.update(
        seat_w=_u(rng, 0.46, 0.54), seat_d=_u(rng, 0.44, 0.5), seat_h=_u(rng, 0.44, 0.52), seat_t=_u(rng, 0.06, 0.1),
        total_h=_u(rng, 1.05, 1.25) if back == "high" else _u(rng, 0.88, 1.05), back=back, arms=bool(rng.random() < 0.7),
        spokes=5, base_r=_u(rng, 0.27, 0.33), rake=_u(rng, 0.06, 0.16), bow=_u(rng, 0.03, 0.07),
        materials={"seat": _md(seat), "back": _md(mesh if back == "mesh" else seat), "frame": _md(frame)},
    )


def _make_folding_chair(rng: np.random.Generator, m: Model) -> None:
    frame = metal_material(rng) if rng.random() < 0.6 else _paint(rng, "painted metal")
    style = _choice(rng, ["plate", "plate", "slats", "padded"])
    seat = {"plate": plain_material(rng, name="plastic") if rng.random() < 0.5 else frame,
            "slats": wood_material(rng), "padded": _upholstery(rng)}[style]
    m.update(
        seat_w=_u(rng, 0.4, 0.45), seat_d=_u(rng, 0.38, 0.42), seat_h=_u(rng, 0.43, 0.46), total_h=_u(rng, 0.78, 0.85),
        tube_r=_u(rng, 0.01, 0.013), seat_style=style, back_panel_h=_u(rng, 0.16, 0.26), kick=_u(rng, 0.08, 0.12),
        rake=_u(rng, 0.1, 0.18), materials={"seat": _md(seat), "frame": _md(frame)},
    )


def _make_shell_chair(rng: np.random.Generator, m: Model) -> None:
    r = rng.random()
    shell = _paint(rng, "moulded plastic") if r < 0.75 else wood_material(rng)
    base = _choice(rng, ["metal4", "wood", "eiffel", "sled"])
    legs = wood_material(rng) if base == "wood" else metal_material(rng)
    m.update(
        seat_w=_u(rng, 0.44, 0.5), seat_d=_u(rng, 0.42, 0.48), seat_h=_u(rng, 0.43, 0.46), total_h=_u(rng, 0.78, 0.84),
        shell_t=_u(rng, 0.012, 0.02), base=base, rake=_u(rng, 0.12, 0.22), bow=_u(rng, 0.04, 0.08),
        pad=bool(rng.random() < 0.3), arms=bool(rng.random() < 0.15),
        materials={"shell": _md(shell), "legs": _md(legs), "pad": _md(fabric_material(rng)), "wire": _md(metal_material(rng))},
    )


def _make_armchair(rng: np.random.Generator, m: Model) -> None:
    style = _choice(rng, ["club", "wingback", "lounge", "lounge"])
    total = {"club": _u(rng, 0.75, 0.9), "wingback": _u(rng, 0.98, 1.12), "lounge": _u(rng, 0.75, 0.92)}[style]
    m.update(
        style=style, seat_w=_u(rng, 0.62, 0.85) if style != "lounge" else _u(rng, 0.6, 0.72), seat_d=_u(rng, 0.65, 0.82),
        seat_h=_u(rng, 0.4, 0.46), total_h=total, arm_h=_u(rng, 0.16, 0.26), arm_w=_u(rng, 0.09, 0.18) if style != "lounge" else _u(rng, 0.05, 0.07),
        legs=_choice(rng, ["short", "plinth", "tapered"]) if style == "club" else ("tall" if style == "lounge" else _choice(rng, ["short", "tapered"])),
        leg_h=_u(rng, 0.17, 0.24), cushion_t=_u(rng, 0.1, 0.16), back_cushion=bool(style == "lounge" or rng.random() < 0.6), rake=_u(rng, 0.1, 0.22),
        materials={"body": _md(_upholstery(rng)), "legs": _md(wood_material(rng) if rng.random() < 0.85 else metal_material(rng))},
    )


def _make_rocking_chair(rng: np.random.Generator, m: Model) -> None:
    frame = wood_material(rng) if rng.random() < 0.8 else _paint(rng)
    r = rng.random()
    seat = frame if r < 0.5 else (_woven(rng) if r < 0.75 else _upholstery(rng))
    m.update(
        seat_w=_u(rng, 0.46, 0.54), seat_d=_u(rng, 0.44, 0.5), seat_h=_u(rng, 0.4, 0.46), total_h=_u(rng, 0.95, 1.12),
        seat_t=_u(rng, 0.025, 0.04), leg_t=_u(rng, 0.03, 0.04), rake=_u(rng, 0.18, 0.3),
        back=_choice(rng, ["spindles", "spindles", "slats", "vertical", "ladder"]), slats=int(rng.integers(3, 6)),
        arms=bool(rng.random() < 0.85), cushion=bool(rng.random() < 0.4), rocker_r=_u(rng, 0.9, 1.4), rocker_len=_u(rng, 0.8, 0.98),
        materials={"seat": _md(seat), "frame": _md(frame), "cushion": _md(fabric_material(rng))},
    )


# ---- chair builders (materials are added to the builder's table once and used by index)
def _mat_ids(b: MeshBuilder, m: Model) -> dict[str, int]:
    return {k: b.table.add(_m(v)) for k, v in m["materials"].items()}


def _leg(b: MeshBuilder, bottom, top, t: float, mat: int, style: str) -> None:
    """One chair leg from ``bottom`` to ``top`` in a leg style."""
    if style in ("round", "splayed"):
        P.rod(b, bottom, top, t * 0.5, mat, segments=10)
    elif style == "tapered":
        P.rod(b, bottom, top, t * 0.3, mat, segments=10, radius_end=t * 0.55)
    elif style == "turned":
        P.rod(b, bottom, top, t * 0.42, mat, segments=10)
        bt, tp = np.asarray(bottom, float), np.asarray(top, float)
        for f, k in ((0.35, 1.35), (0.72, 1.25)):
            c = bt + f * (tp - bt)
            b.ellipsoid((t * 0.5 * k, t * 0.5 * k, t * 0.9), c, mat, n_lon=10, n_lat=4)
    else:
        P.bar(b, bottom, top, t, t, mat)


def _back_x(x0: float, z0: float, rake: float):
    """x of a raked back plane through ``(x0, z0)`` at height z (the back leans towards -x)."""
    return lambda z: x0 - math.tan(rake) * (z - z0)


def _back_elements(b: MeshBuilder, style: str, xb, z_seat: float, z_top: float, inner: float, rake: float,
                   frame: int, back: int, n_slats: int, t: float) -> None:
    """Rails, slats, spindles or a panel between two back posts (inner span ``inner`` along y) in the
    raked plane ``xb(z)``, from just above the seat ``z_seat`` to the top ``z_top``."""
    Ry = rot_y(-rake)
    bh = z_top - z_seat
    rail_h = min(0.08, max(0.045, 0.09 * bh / 0.5))
    wide = inner + t  # rails run into the posts

    def board(z0: float, z1: float, thick: float, mat: int, width: float = wide, y: float = 0.0) -> None:
        zc = 0.5 * (z0 + z1)
        b.box((thick, width, (z1 - z0) / math.cos(rake)), (xb(zc), y, zc), mat, R=Ry)

    if style == "upholstered":
        board(z_seat + 0.07 * bh, z_top, 0.06, back, width=inner + 2 * t + 0.01)
        return
    if style == "solid":
        board(z_seat + 0.25 * bh, z_top, 0.02, frame)
        return
    board(z_top - rail_h, z_top, 0.025, frame)  # top rail
    lo = z_seat + 0.12 * bh
    hi = z_top - rail_h
    if style in ("slats", "ladder"):
        h = rail_h * (0.9 if style == "slats" else 0.55)
        for k in range(n_slats - 1 if style == "slats" else n_slats):
            z = hi - (k + 1) * (hi - lo) / (n_slats if style == "slats" else n_slats + 0.3)
            board(z - h / 2, z + h / 2, 0.02, frame)
    elif style == "vertical":
        board(lo - 0.02, lo + 0.02, 0.025, frame)
        n = max(3, n_slats + 1)
        sw = min(0.06, 0.55 * inner / n)
        for y in np.linspace(-inner / 2 + inner / (2 * n), inner / 2 - inner / (2 * n), n):
            board(lo, hi + 0.005, 0.015, frame, width=sw, y=float(y))
    elif style == "spindles":
        n = max(4, n_slats + 2)
        for y in np.linspace(-inner / 2 + inner / (2 * n), inner / 2 - inner / (2 * n), n):
            P.rod(b, (xb(z_seat), float(y), z_seat), (xb(hi + 0.01), float(y), hi + 0.01), 0.009, frame, segments=6)
    elif style == "cross":
        for s in (1, -1):
            P.bar(b, (xb(lo), s * inner / 2, lo), (xb(hi), -s * inner / 2, hi), 0.03, 0.02, frame, up=(-1.0, 0.0, 0.0))
    else:  # frame: top rail + a mid rail
        z = lo + 0.3 * (hi - lo)
        board(z - 0.02, z + 0.02, 0.025, frame)


def _build_dining_chair(m: Model) -> MeshBuilder:
    """Four legs, a seat (board, upholstered pad or woven), a raked back of posts + elements;
    optional apron, stretchers, arms, cushion and (bar chairs) a foot rest."""
    b = MeshBuilder()
    mid = _mat_ids(b, m)
    frame, seat = mid["frame"], mid["seat"]
    w, d, sh, top = m["seat_w"], m["seat_d"], m["seat_h"], m["total_h"]
    t, st, rake = m["leg_t"], m["seat_t"], m["rake"]
    pad = 0.04 if m.get("cushion") else 0.0
    z_board = sh - pad - st  # underside of the seat
    style = m["legs"]
    xf, xr = d / 2 - t / 2 - 0.005, -d / 2 + t / 2 + 0.005
    yl = w / 2 - t / 2 - 0.005
    splay = 0.035 if style == "splayed" or m["kind"] == "bar" else 0.0
    kick = 0.03 if m["kind"] != "bar" else splay
    legs = []  # (bottom, top) of the four legs
    for y in (yl, -yl):
        sy = math.copysign(1.0, y)
        legs.append(((xf + splay, y + sy * splay, 0.0), (xf, y, z_board)))
        legs.append(((xr - kick, y + sy * splay, 0.0), (xr, y, z_board)))
    for bot, tp in legs:
        _leg(b, bot, tp, t, frame, style)

    def on_leg(k: int, z: float) -> np.ndarray:
        bot, tp = np.asarray(legs[k][0]), np.asarray(legs[k][1])
        return bot + (tp - bot) * (z / tp[2])

    b.box((d, w, st), (0, 0, z_board + st / 2), seat)
    if pad:
        b.box((d * 0.92, w * 0.9, pad), (0.01, 0, sh - pad / 2), mid["cushion"])
    if m.get("apron", 0.0) > 0:
        a = m["apron"]
        za = z_board - a / 2
        for x in (xf, xr):
            b.box((0.02, 2 * yl, a), (x, 0, za), frame)
        for y in (yl, -yl):
            b.box((xf - xr, 0.02, a), ((xf + xr) / 2, y, za), frame)
    zs = m["footrest"] if m.get("footrest") else 0.15
    if m.get("stretchers", "none") != "none":
        s_t = t * 0.55
        # legs 0/1 = left front/rear, 2/3 = right front/rear
        P.bar(b, on_leg(0, zs), on_leg(1, zs), s_t, s_t, frame, overshoot=t / 3)
        P.bar(b, on_leg(2, zs), on_leg(3, zs), s_t, s_t, frame, overshoot=t / 3)
        if m["stretchers"] == "box":
            P.bar(b, on_leg(0, zs + 0.03), on_leg(2, zs + 0.03), s_t, s_t, frame, overshoot=t / 3)
            P.bar(b, on_leg(1, zs + 0.03), on_leg(3, zs + 0.03), s_t, s_t, frame, overshoot=t / 3)
        else:  # H: a cross rail between the side stretchers
            P.bar(b, 0.5 * (on_leg(0, zs) + on_leg(1, zs)), 0.5 * (on_leg(2, zs) + on_leg(3, zs)), s_t, s_t, frame)
    # back posts continue the rear legs from the seat to the top, raked backwards
    xb = _back_x(xr, z_board, rake)
    for y in (yl, -yl):
        P.bar(b, (xr, y, z_board), (xb(top), y, top), t, t * 0.9, frame)
    _back_elements(b, m["back"], xb, sh, top, 2 * yl - t, rake, frame, mid["back"], int(m.get("slats", 3)), t)
    if m.get("arms"):
        za = sh + 0.22
        for y in (yl, -yl):
            P.rod(b, (xf, y, z_board + st), (xf - 0.03, y, za), t * 0.4, frame, segments=8)
            P.bar(b, (xf + 0.02, y, za + 0.012), (xb(za), y, za + 0.012), 0.05, 0.025, frame)
    return b


def _curved_panel(b: MeshBuilder, base, width: float, height: float, thick: float, bow: float, rake: float,
                  mat: int, n: int = 5) -> None:
    """A back panel bowed forward at its sides by ``bow`` m (an arc of ``n`` boards), its bottom
    centre at ``base``, leaning back by ``rake``."""
    hw = width / 2
    Rc = (hw * hw + bow * bow) / (2 * max(bow, 1e-3))
    phi = math.asin(min(1.0, hw / Rc))
    seg = 2 * Rc * math.sin(phi / n) * 1.06
    Ry = rot_y(-rake)
    base = np.asarray(base, dtype=np.float64)
    for a in np.linspace(-phi + phi / n, phi - phi / n, n):
        p = np.array([Rc * (1 - math.cos(a)), Rc * math.sin(a), height / 2])
        b.box((thick, seg, height), base + Ry @ p, mat, R=Ry @ rot_z(-a))


def _build_office_chair(m: Model) -> MeshBuilder:
    """Five-star base on casters, gas column, seat with a waterfall front, a spine carrying a bowed
    (mesh, padded or high) back, optional T armrests."""
    b = MeshBuilder()
    mid = _mat_ids(b, m)
    frame, seat = mid["frame"], mid["seat"]
    w, d, sh, top, st = m["seat_w"], m["seat_d"], m["seat_h"], m["total_h"], m["seat_t"]
    rb, n = m["base_r"], int(m.get("spokes", 5))
    for i in range(n):
        a = 2 * math.pi * i / n + math.pi / n
        u = np.array([math.cos(a), math.sin(a), 0.0])
        v = np.array([-u[1], u[0], 0.0])
        tip = rb * u
        P.bar(b, 0.04 * u + [0, 0, 0.1], tip + [0, 0, 0.075], 0.045, 0.03, frame)
        P.rod(b, tip + [0, 0, 0.045], tip + [0, 0, 0.075], 0.008, frame, segments=6)
        P.rod(b, tip - 0.014 * v + [0, 0, 0.025], tip + 0.014 * v + [0, 0, 0.025], 0.025, frame, segments=10)
    b.cylinder(0.05, 0.05, (0, 0, 0.075), frame, segments=12)
    z_mech = sh - st - 0.05
    b.cylinder(0.035, 0.16, (0, 0, 0.12), frame, segments=10, radius_top=0.03)
    b.cylinder(0.022, z_mech - 0.12, (0, 0, 0.12), frame, segments=10)
    b.box((0.22, 0.22, 0.05), (0.0, 0, z_mech + 0.025), frame)
    b.box((d - st / 2, w, st), (-st / 4, 0, sh - st / 2), seat)
    P.rod(b, (d / 2 - st / 2, -w / 2, sh - st / 2), (d / 2 - st / 2, w / 2, sh - st / 2), st / 2, seat, segments=10)
    rake, bow = m["rake"], m.get("bow", 0.05)
    style = m["back"]
    zb0 = sh + 0.1  # bottom of the back panel
    hb = top - zb0 - (0.16 if style == "high" else 0.0)
    thick = 0.03 if style == "mesh" else 0.07
    xp = _back_x(-d / 2 - 0.07, zb0, rake)  # the panel's plane
    xs = xp(z_mech) - thick / 2 - 0.02  # the spine runs behind it
    P.bar(b, (0.0, 0, z_mech + 0.02), (xs, 0, z_mech + 0.02), 0.07, 0.03, frame, overshoot=0.02)
    P.bar(b, (xs, 0, z_mech + 0.005), (xp(zb0 + 0.2) - thick / 2 - 0.012, 0, zb0 + 0.2), 0.07, 0.03, frame, overshoot=0.015)
    _curved_panel(b, (xp(zb0), 0, zb0), w * 0.95, hb, thick, bow, rake, mid["back"])
    if style == "mesh":  # the frame around the mesh
        for z in (zb0, zb0 + hb - 0.035):
            _curved_panel(b, (xp(z) - 0.012, 0, z), w * 0.97, 0.035, 0.03, bow, rake, frame)
    if style == "high":  # headrest on two stems
        z1, z2 = zb0 + hb - 0.05, top - 0.1
        for s in (1, -1):
            P.rod(b, (xp(z1) - 0.02, s * 0.07, z1), (xp(z2) - 0.02, s * 0.07, z2), 0.008, frame, segments=6)
        b.box((0.07, w * 0.55, 0.12), (xp(top - 0.06) - 0.01, 0, top - 0.06), seat, R=rot_y(-rake))
    if m.get("arms"):
        za = sh + 0.21
        zbr = sh - st - 0.01  # brackets under the seat, from the mechanism out to the arm posts
        for s in (1, -1):
            y0, y1 = s * 0.1, s * (w / 2 + 0.035)
            P.bar(b, (-0.04, y0, zbr), (-0.04, y1, zbr), 0.05, 0.02, frame, overshoot=0.01)
            P.bar(b, (-0.04, y1, zbr - 0.01), (-0.01, y1, za), 0.05, 0.025, frame, up=(0.0, 1.0, 0.0))
            b.box((0.25, 0.075, 0.03), (0.0, y1, za + 0.015), frame)
    return b


def _build_folding_chair(m: Model) -> MeshBuilder:
    """Steel-tube frame: front legs, rear legs, side rails under the seat, uprights raked back to a
    back panel, cross braces; seat plate, wooden slats or a pad."""
    b = MeshBuilder()
    mid = _mat_ids(b, m)
    frame, seat = mid["frame"], mid["seat"]
    w, d, sh, top, r = m["seat_w"], m["seat_d"], m["seat_h"], m["total_h"], m["tube_r"]
    rake, kick = m["rake"], m["kick"]
    style = m["seat_style"]
    pt = 0.018 if style == "slats" else 0.02  # seat plate / slat thickness
    pad = 0.035 if style == "padded" else 0.0
    zr = sh - r - pt - pad  # side rails under the seat
    xf, xr = d / 2 - 0.03, -d / 2 + 0.03
    xb = _back_x(xr, zr, rake)
    for y in (w / 2 + r, -(w / 2 + r)):
        P.rod(b, (xf + 0.04, y, r), (xf, y, zr), r, frame)
        P.rod(b, (xr - kick, y, r), (xr, y, zr), r, frame)
        P.rod(b, (xf + 0.01, y, zr), (xr - 0.01, y, zr), r, frame)
        P.rod(b, (xr, y, zr), (xb(top), y, top), r, frame)
        b.ellipsoid((r * 1.3, r * 1.3, r * 0.8), (xf + 0.04, y, r * 0.8), frame, n_lon=8, n_lat=3)  # feet
        b.ellipsoid((r * 1.3, r * 1.3, r * 0.8), (xr - kick, y, r * 0.8), frame, n_lon=8, n_lat=3)
    for x, z in ((xf + 0.04 - 0.04 * 0.17 / zr, 0.17), (xr - kick + kick * 0.12 / zr, 0.12)):
        P.rod(b, (x, w / 2 + r, z), (x, -(w / 2 + r), z), r * 0.8, frame)
    if style == "slats":
        n = 5
        for k in range(n):
            x = -d / 2 + d * (k + 0.5) / n
            b.box((d / n - 0.012, w + 0.02, pt), (x, 0, zr + r + pt / 2), seat)
    else:
        b.box((d, w + 0.02, pt), (0, 0, zr + r + pt / 2), seat if style == "plate" else frame)
    if pad:
        b.box((d - 0.02, w - 0.01, pad), (0, 0, sh - pad / 2), seat)
    bp = m["back_panel_h"]
    z0 = top - 0.03 - bp
    _curved_panel(b, (xb(z0) - 0.005, 0, z0), w + 0.02, bp, 0.018, 0.02, rake, seat if style != "padded" else frame, n=4)
    return b


def _build_shell_chair(m: Model) -> MeshBuilder:
    """A moulded seat-and-back shell (a swept side profile + a bowed back) on four splayed legs
    (metal, wooden with wire braces, "Eiffel" wires) or a sled base."""
    b = MeshBuilder()
    mid = _mat_ids(b, m)
    shell, legs = mid["shell"], mid["legs"]
    w, d, sh, top, tt = m["seat_w"], m["seat_d"], m["seat_h"], m["total_h"], m["shell_t"]
    rake = m["rake"]
    pad = 0.02 if m.get("pad") else 0.0
    zs = sh - pad - tt / 2 + 0.012  # mid-surface of the seat pan's rim (its dished centre is 12 mm lower)
    xr = -d / 2 + 0.06
    xb = _back_x(xr - 0.02, zs + 0.09, rake)
    prof = [(d / 2, zs - 0.035), (d / 2 - 0.04, zs), (0.0, zs - 0.012), (xr + 0.04, zs - 0.012),
            (xr - 0.005, zs + 0.03), (xb(zs + 0.09), zs + 0.09), (xb(zs + 0.14), zs + 0.14)]
    P.sweep(b, prof, w * 0.92, tt, shell)
    z0 = zs + 0.12
    _curved_panel(b, (xb(z0), 0, z0), w, top - z0, tt, m["bow"], rake, shell, n=6)
    for s in (1, -1):  # raised side rims of the pan
        b.box((d * 0.8, tt, 0.035), (0.0, s * (w * 0.46), zs + 0.01), shell)
    if pad:
        b.box((d * 0.7, w * 0.75, pad), (0.0, 0, sh - pad / 2), mid["pad"])
    zu = zs - 0.012 - tt / 2 - 0.012  # underside of the mounting plate
    b.box((d * 0.55, w * 0.5, 0.012), (-0.01, 0, zu + 0.006), mid["legs"] if m["base"] != "wood" else mid["wire"])
    base = m["base"]
    corners = [(x, y) for x in (d / 2 - 0.08, -d / 2 + 0.1) for y in (w / 2 - 0.08, -(w / 2 - 0.08))]
    if base == "sled":
        for y in (w / 2 - 0.06, -(w / 2 - 0.06)):
            P.rod(b, (d / 2 - 0.02, y, 0.011), (-d / 2 + 0.02, y, 0.011), 0.011, legs)
            P.rod(b, (d / 2 - 0.02, y, 0.011), (d / 2 - 0.08, y, zu), 0.011, legs)
            P.rod(b, (-d / 2 + 0.02, y, 0.011), (-d / 2 + 0.1, y, zu), 0.011, legs)
    else:
        feet = []
        for x, y in corners:
            foot = (x + math.copysign(0.06, x), y + math.copysign(0.05, y), 0.0)
            feet.append(foot)
            if base == "wood":
                P.rod(b, foot, (x, y, zu), 0.012, legs, segments=10, radius_end=0.016)
            else:
                P.rod(b, foot, (x, y, zu), 0.01, legs, segments=8)
        wire = legs if base != "wood" else mid["wire"]
        if base in ("wood", "eiffel"):
            F_ = [np.asarray(f) for f in feet]
            T_ = [np.array([x, y, zu]) for x, y in corners]
            for i, j in ((0, 1), (2, 3), (0, 2), (1, 3)):  # X braces between neighbouring legs
                P.rod(b, F_[i] + 0.45 * (T_[i] - F_[i]), F_[j] + 0.85 * (T_[j] - F_[j]), 0.004, wire, segments=5)
                P.rod(b, F_[j] + 0.45 * (T_[j] - F_[j]), F_[i] + 0.85 * (T_[i] - F_[i]), 0.004, wire, segments=5)
    if m.get("arms"):
        za = sh + 0.2
        for s in (1, -1):
            y = s * w * 0.46
            P.bar(b, (d / 2 - 0.1, y, zs), (d / 2 - 0.12, y, za), 0.02, tt, shell)
            P.bar(b, (d / 2 - 0.13, y, za), (xb(za), y, za), 0.045, tt, shell)
    return b


def _build_armchair(m: Model) -> MeshBuilder:
    """Upholstered armchair: ``club`` (boxy arms to the floor), ``wingback`` (tall back with wings) or
    ``lounge`` (slim wooden arms on tall legs, loose seat and back cushions)."""
    b = MeshBuilder()
    mid = _mat_ids(b, m)
    body, legm = mid["body"], mid["legs"]
    w, d, sh, top = m["seat_w"], m["seat_d"], m["seat_h"], m["total_h"]
    aw, ct, rake = m["arm_w"], m["cushion_t"], m["rake"]
    style = m.get("style", "club")
    lh = {"plinth": 0.0, "short": 0.08, "tapered": 0.12, "tall": m.get("leg_h", 0.2)}[m["legs"]]
    if lh > 0:
        inset = 0.05 if style != "lounge" else 0.03
        for x in (d / 2 - inset, -d / 2 + inset):
            for y in (w / 2 - inset, -w / 2 + inset):
                sp = 0.03 if m["legs"] in ("tapered", "tall") else 0.0
                foot = (x + math.copysign(sp, x), y + math.copysign(sp * 0.6, y), 0.0)
                if m["legs"] == "short":
                    P.bar(b, foot, (x, y, lh + 0.01), 0.05, 0.05, legm)
                else:
                    P.rod(b, foot, (x, y, lh + 0.01), 0.013, legm, segments=10, radius_end=0.022)
    za = sh + m["arm_h"]
    if style == "lounge":
        frame_t = 0.06
        b.box((d, w - 2 * aw, frame_t), (0, 0, lh + frame_t / 2), legm)  # seat frame
        z_c = lh + frame_t
        b.box((d - 0.04, w - 2 * aw - 0.02, sh - z_c), (0.01, 0, (z_c + sh) / 2), body)  # seat cushion
        for s in (1, -1):
            y = s * (w / 2 - aw / 2)
            b.box((d, aw, za - lh), (0, y, (lh + za) / 2), body)  # padded side
            b.box((d + 0.04, aw + 0.03, 0.03), (0.02, y, za + 0.015), legm)  # wooden arm rest
        zb = lh + frame_t
        xbk = -d / 2 + 0.05
        b.box((0.1, w - 2 * aw, (top - zb) / math.cos(rake)), (xbk - math.tan(rake) * (top - zb) / 2, 0, (zb + top) / 2), body, R=rot_y(-rake))
        b.box((0.1, w - 2 * aw - 0.03, (top - sh - 0.05) / math.cos(rake)),
              (xbk + 0.09 - math.tan(rake) * (top - sh) / 2, 0, (sh + top) / 2), body, R=rot_y(-rake))
        return b
    base_h = sh - ct - lh
    b.box((d, w, base_h), (0, 0, lh + base_h / 2), body)
    b.box((d - 0.16, w - 2 * aw - 0.01, ct), (0.07, 0, lh + base_h + ct / 2), body)  # seat cushion
    bt = 0.18
    xbk = -d / 2 + bt / 2
    hb = top - lh
    b.box((bt, w, hb / math.cos(rake / 2)), (xbk - math.tan(rake / 2) * hb / 2, 0, lh + hb / 2), body, R=rot_y(-rake / 2))
    for s in (1, -1):
        y = s * (w / 2 - aw / 2)
        b.box((d - 0.02, aw, za - 0.04 - lh), (0.01, y, lh + (za - 0.04 - lh) / 2), body)
        P.rod(b, (d / 2, y, za - 0.04), (-d / 2 + bt / 2, y, za - 0.04), aw / 2, body, segments=12)  # rolled arm top
    if m.get("back_cushion"):
        zb = sh
        b.box((0.12, w - 2 * aw - 0.02, (top - 0.05 - zb) / math.cos(rake)),
              (-d / 2 + bt + 0.04 - math.tan(rake) * (top - zb) / 2, 0, (zb + top - 0.05) / 2), body, R=rot_y(-rake))
    if style == "wingback":
        for s in (1, -1):
            zw0 = za
            b.box((0.3, 0.06, top - zw0 - 0.02), (-d / 2 + 0.2, s * (w / 2 - 0.04), (zw0 + top - 0.02) / 2), body, R=rot_z(s * 0.25))
    return b


def _build_rocking_chair(m: Model) -> MeshBuilder:
    """Two curved rockers, four legs, a seat, a strongly raked spindle / slat back and arms."""
    b = MeshBuilder()
    mid = _mat_ids(b, m)
    frame, seat = mid["frame"], mid["seat"]
    w, d, sh, top, t, st = m["seat_w"], m["seat_d"], m["seat_h"], m["total_h"], m["leg_t"], m["seat_t"]
    Rr, L, rake = m["rocker_r"], m["rocker_len"], m["rake"]
    rt = 0.045  # rocker height
    pad = 0.04 if m.get("cushion") else 0.0
    z_board = sh - pad - st
    xf, xr = d / 2 - t / 2, -d / 2 + t / 2
    yl = w / 2 - t / 2
    a_lo, a_hi = -math.asin(min(0.95, (L * 0.55) / Rr)), math.asin(min(0.95, (L * 0.45) / Rr))

    def rocker_top(x: float) -> float:
        return Rr - math.sqrt(Rr * Rr - x * x) + rt

    for y in (yl, -yl):
        pts = [(Rr * math.sin(a), Rr - Rr * math.cos(a) + rt / 2) for a in np.linspace(a_lo, a_hi, 9)]
        P.sweep(b, pts, t * 0.9, rt, frame, y0=y)
        P.rod(b, (xf, y, rocker_top(xf) - 0.01), (xf, y, z_board), t / 2, frame, segments=10)
        P.rod(b, (xr, y, rocker_top(xr) - 0.01), (xr, y, z_board), t / 2, frame, segments=10)
        P.rod(b, (xf, y, 0.5 * (rocker_top(xf) + z_board)), (xr, y, 0.5 * (rocker_top(xr) + z_board)), t * 0.3, frame, segments=6)
    b.box((d, w, st), (0, 0, z_board + st / 2), seat)
    if pad:
        b.box((d * 0.9, w * 0.86, pad), (0.01, 0, sh - pad / 2), mid["cushion"])
    xb = _back_x(xr, z_board, rake)
    for y in (yl, -yl):
        P.rod(b, (xr, y, z_board), (xb(top), y, top), t / 2, frame, segments=10)
    _back_elements(b, m["back"], xb, sh, top, 2 * yl - t, rake, frame, frame, int(m.get("slats", 4)), t)
    if m.get("arms"):
        za = sh + 0.23
        for y in (yl + 0.02, -yl - 0.02):
            P.rod(b, (xf, math.copysign(yl, y), z_board + st), (xf + 0.02, y, za), t * 0.45, frame, segments=8)
            P.bar(b, (xf + 0.06, y, za + 0.012), (xb(za), y, za + 0.012), 0.06, 0.025, frame)
    return b


def _build_chair(m: Model) -> MeshBuilder:
    kind = _CHAIR_ALIASES.get(m.get("kind"), m.get("kind"))
    build = {"dining": _build_dining_chair, "bar": _build_dining_chair, "office": _build_office_chair,
             "folding": _build_folding_chair, "shell": _build_shell_chair, "armchair": _build_armchair,
             "rocking": _build_rocking_chair}.get(kind)
    if build is None:
        raise FurnitureError(f"chair model has unknown kind {kind!r}; known: {', '.join(CHAIR_KINDS)}")
    try:
        b = build(m)
    except KeyError as exc:
        raise FurnitureError(f"{kind} chair model lacks the parameter {exc}") from None
    zmin = float(b.bounds()[0][2])
    if zmin > 0:  # polygonal casters / rockers: stand exactly on the floor
        b.translate((0.0, 0.0, -zmin))
    return b


def _legs(b: MeshBuilder, xs, ys, h: float, t: float, mat, style: str, top_z: float = 0.0) -> None:
    for x in xs:
        for y in ys:
            if style == "round":
                b.cylinder(t / 2, h, (x, y, top_z), mat, segments=10)
            elif style == "tapered":
                b.cylinder(t * 0.3, h, (x, y, top_z), mat, segments=10, radius_top=t * 0.55)
            elif style == "splayed":
                ang = 0.12
                R = rot_y(-ang * np.sign(x)) @ rot_x(ang * np.sign(y))
                b.cylinder(t * 0.45, h / math.cos(ang), (x + 0.6 * h * ang * np.sign(x) * 0.5, y - 0.6 * h * ang * np.sign(y) * 0.5, top_z), mat, segments=8, R=R)
            else:
                b.box((t, t, h), (x, y, top_z + h / 2), mat)


# ============================================================================================ couch
def _make_couch(rng: np.random.Generator, kind: str | None = None) -> Model:
    kind = kind or _choice(rng, ["sofa", "sofa", "loveseat", "sectional"])
    width = {"sofa": _u(rng, 1.8, 2.4), "loveseat": _u(rng, 1.3, 1.7), "sectional": _u(rng, 2.2, 2.7)}[kind]
    return {
        "category": "couch", "kind": kind, "width": width, "depth": _u(rng, 0.82, 1.0), "seat_h": _u(rng, 0.4, 0.47),
        "base_h": _u(rng, 0.16, 0.28), "back_h": _u(rng, 0.32, 0.5), "arm_w": _u(rng, 0.1, 0.25), "arm_h": _u(rng, 0.12, 0.25),
        "cushions": int(rng.integers(2, 4)) if kind != "loveseat" else 2, "legs": _choice(rng, ["short", "none", "tall"]),
        "pillows": int(rng.integers(0, 4)), "chaise_side": _choice(rng, [1, -1]), "chaise_len": _u(rng, 0.6, 0.9),
        "materials": {"body": _md(_upholstery(rng)), "legs": _md(_frame_material(rng)),
                      "pillow_a": _md(pattern_material(rng)), "pillow_b": _md(fabric_material(rng))},
    }


def _build_couch(m: Model) -> MeshBuilder:
    b = MeshBuilder()
    mats = {k: _m(v) for k, v in m["materials"].items()}
    body = mats["body"]
    W, D, sh = m["width"], m["depth"], m["seat_h"]
    lh = {"short": 0.06, "none": 0.0, "tall": 0.14}[m["legs"]]
    base_h = m["base_h"]
    aw, ah = m["arm_w"], m["arm_h"]
    if lh > 0:
        _legs(b, (D / 2 - 0.05, -D / 2 + 0.05), (W / 2 - 0.05, -W / 2 + 0.05), lh, 0.04, mats["legs"], "tapered")
    b.box((D, W, base_h), (0, 0, lh + base_h / 2), body)
    bt = 0.2  # back thickness
    b.box((bt, W, sh + m["back_h"] - lh), (-D / 2 + bt / 2, 0, lh + (sh + m["back_h"] - lh) / 2), body)
    for s in (1, -1):
        b.box((D, aw, sh + ah - lh), (0, s * (W / 2 - aw / 2), lh + (sh + ah - lh) / 2), body)
    n = int(m["cushions"])
    inner = W - 2 * aw
    cw = inner / n
    ct = sh - lh - base_h
    for i in range(n):
        y = -inner / 2 + cw * (i + 0.5)
        b.box((D - bt - 0.02, cw - 0.015, ct), (bt / 2 + 0.005, y, lh + base_h + ct / 2), body)
        b.box((0.14, cw - 0.02, m["back_h"] * 0.85), (-D / 2 + bt + 0.07, y, sh + m["back_h"] * 0.42), body, R=rot_y(-0.1))
    for k in range(int(m["pillows"])):
        y = (inner / 2 - 0.2) * (1 if k % 2 == 0 else -1) * (1 - 0.35 * (k // 2))
        mat = mats["pillow_a"] if k % 2 == 0 else mats["pillow_b"]
        b.box((0.12, 0.38, 0.36), (-D / 2 + bt + 0.16, y, sh + 0.17), mat, R=rot_y(-0.25) @ rot_x(0.15 * (1 if k % 2 else -1)))
    if m["kind"] == "sectional":
        s = m["chaise_side"]
        L = m["chaise_len"]
        cwid = min(0.9, inner / 2)
        yc = s * (inner / 2 - cwid / 2)
        b.box((L, cwid, base_h + ct), (D / 2 + L / 2, yc, lh + (base_h + ct) / 2), body)
        b.box((L + D, aw, sh + ah - lh), (L / 2, s * (W / 2 - aw / 2), lh + (sh + ah - lh) / 2), body)
    return b


# ===================================================================================== potted plant
def _leaf_material(rng: np.random.Generator) -> Material:
    h = _u(rng, 0.22, 0.4)
    a = hsv(h, _u(rng, 0.45, 0.85), _u(rng, 0.3, 0.65))
    bcol = hsv(h + _u(rng, -0.05, 0.05), _u(rng, 0.5, 0.9), _u(rng, 0.15, 0.4))
    if rng.random() < 0.2:  # variegated
        bcol = hsv(h, 0.2, 0.85)
    return Material("noise", a, bcol, scale=_u(rng, 0.02, 0.06), seed=int(rng.integers(1 << 30)), name="foliage")


def _pot_material(rng: np.random.Generator) -> Material:
    r = rng.random()
    if r < 0.3:
        return Material("noise", hsv(0.05, 0.6, _u(rng, 0.45, 0.7)), hsv(0.04, 0.7, 0.35), scale=0.05,
                        seed=int(rng.integers(1 << 30)), name="terracotta")
    if r < 0.6:
        return plain_material(rng, name="ceramic")
    return pattern_material(rng, ("stripes", "dots", "checker", "print"))


def _make_plant(rng: np.random.Generator, kind: str | None = None) -> Model:
    kind = kind or _choice(rng, ["bush", "leafy", "tree", "cactus", "fern"])
    height = {"bush": _u(rng, 0.5, 0.9), "leafy": _u(rng, 0.6, 1.2), "tree": _u(rng, 1.3, 1.9),
              "cactus": _u(rng, 0.4, 1.1), "fern": _u(rng, 0.5, 0.9)}[kind]
    return {
        "category": "potted plant", "kind": kind, "height": height,
        "pot": _choice(rng, ["cylinder", "tapered", "box", "bowl"]), "pot_r": _u(rng, 0.12, 0.25) * (1.3 if kind == "tree" else 1.0),
        "pot_h": _u(rng, 0.18, 0.42), "n": int(rng.integers(5, 9)) if kind in ("bush", "cactus") else int(rng.integers(14, 34)),
        "spread": _u(rng, 0.2, 0.45), "leaf_len": _u(rng, 0.15, 0.35), "leaf_w": _u(rng, 0.04, 0.12), "seed": int(rng.integers(1 << 30)),
        "materials": {"pot": _md(_pot_material(rng)), "leaf": _md(_leaf_material(rng)), "soil": _md(Material("noise", (0.25, 0.17, 0.1), (0.12, 0.08, 0.05), 0.02, seed=int(rng.integers(1 << 30)))),
                      "stem": _md(Material("noise", (0.35, 0.25, 0.15), (0.2, 0.15, 0.08), 0.05, seed=int(rng.integers(1 << 30))))},
    }


def _build_plant(m: Model) -> MeshBuilder:
    b = MeshBuilder()
    mats = {k: _m(v) for k, v in m["materials"].items()}
    rng = np.random.default_rng(m["seed"])
    r, ph = m["pot_r"], m["pot_h"]
    pot = mats["pot"]
    if m["pot"] == "cylinder":
        b.cylinder(r, ph, (0, 0, 0), pot, segments=18)
    elif m["pot"] == "tapered":
        b.cylinder(r * 0.7, ph, (0, 0, 0), pot, segments=18, radius_top=r)
        b.cylinder(r * 1.05, 0.03, (0, 0, ph - 0.03), pot, segments=18)
    elif m["pot"] == "box":
        b.box((2 * r, 2 * r, ph), (0, 0, ph / 2), pot)
    else:  # a bowl: the lower half of an ellipsoid (open at the top, where the soil is) on a foot ring
        foot = min(0.04, ph * 0.15)
        b.ellipsoid((r, r, ph - foot), (0, 0, ph), pot, z_min_frac=0.0, n_lon=18, n_lat=6, R=rot_x(math.pi))
        b.cylinder(r * 0.5, foot + 0.01, (0, 0, 0), pot, segments=14)
        b.cylinder(r * 1.02, 0.02, (0, 0, ph - 0.02), pot, segments=18, caps=(True, False))  # rim
    soil_r = r * (0.92 if m["pot"] != "box" else 0.95)
    if m["pot"] == "box":
        b.box((2 * soil_r, 2 * soil_r, 0.01), (0, 0, ph - 0.01), mats["soil"])
    else:
        b.cylinder(soil_r, 0.01, (0, 0, ph - 0.02), mats["soil"], segments=18)
    leaf, stem = mats["leaf"], mats["stem"]
    H = m["height"] - ph
    kind = m["kind"]
    sp = m["spread"]
    if kind == "bush":
        for i in range(m["n"]):
            a = rng.random() * 2 * math.pi
            rr = sp * 0.5 * rng.random()
            c = (rr * math.cos(a), rr * math.sin(a), ph + H * _u(rng, 0.35, 0.75))
            rad = (sp * _u(rng, 0.35, 0.6), sp * _u(rng, 0.35, 0.6), H * _u(rng, 0.25, 0.4))
            b.ellipsoid(rad, c, leaf, n_lon=10, n_lat=6)
    elif kind == "cactus":
        b.ellipsoid((r * 0.45, r * 0.45, H * 0.55), (0, 0, ph + H * 0.45), leaf, n_lon=12, n_lat=8)
        for i in range(m["n"] // 2):
            a = rng.random() * 2 * math.pi
            z = ph + H * _u(rng, 0.3, 0.6)
            off = r * 0.45
            b.ellipsoid((r * 0.2, r * 0.2, H * 0.18), (off * math.cos(a) * 1.4, off * math.sin(a) * 1.4, z + H * 0.12), leaf, n_lon=8, n_lat=6)
    elif kind == "tree":  # a trunk running up into a crown of leaf clusters (ficus, olive, ...)
        trunk_h = H * 0.58
        crown_r = max(0.22, sp * 0.9)  # crown radius (m)
        crown_h = H - trunk_h
        cz = ph + trunk_h + 0.5 * crown_h
        b.cylinder(0.03, trunk_h + 0.45 * crown_h, (0, 0, ph), stem, segments=8, radius_top=0.016)
        for i in range(m["n"] // 2 + 6):
            a = rng.random() * 2 * math.pi
            rr = crown_r * 0.6 * math.sqrt(rng.random())
            c = np.array([rr * math.cos(a), rr * math.sin(a), cz + crown_h * _u(rng, -0.3, 0.25)])
            rad = (crown_r * _u(rng, 0.35, 0.5), crown_r * _u(rng, 0.3, 0.45), crown_h * _u(rng, 0.2, 0.3))
            b.ellipsoid(rad, c, leaf, n_lon=8, n_lat=5, R=rot_z(a))
    else:  # leafy / fern: leaves on stems radiating from the centre
        n = m["n"]
        L = m["leaf_len"] * (1.6 if kind == "fern" else 1.0)
        Wl = m["leaf_w"] * (0.5 if kind == "fern" else 1.0)
        for i in range(n):
            a = 2 * math.pi * i / n + 0.3 * rng.standard_normal()
            elev = _u(rng, 0.35, 1.25) if kind == "leafy" else _u(rng, 0.2, 0.8)
            stem_len = H * _u(rng, 0.4, 0.95) if kind == "leafy" else H * 0.15
            d = np.array([math.cos(a) * math.cos(elev), math.sin(a) * math.cos(elev), math.sin(elev)])
            base = np.array([0.0, 0.0, ph])
            tip = base + d * stem_len * (0.6 if kind == "leafy" else 1.0)
            tip[2] = min(tip[2], ph + H - 0.05)
            if kind == "leafy":
                seg = tip - base
                Ls = float(np.linalg.norm(seg))
                if Ls > 0.02:
                    ax = seg / Ls
                    # cylinder along z rotated to the stem direction
                    zax = np.array([0, 0, 1.0])
                    v = np.cross(zax, ax)
                    s, c = np.linalg.norm(v), float(zax @ ax)
                    if s > 1e-9:
                        vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
                        Rz = np.eye(3) + vx + vx @ vx * ((1 - c) / s**2)
                    else:
                        Rz = np.eye(3)
                    b.cylinder(0.005, Ls, base, stem, segments=5, R=Rz, caps=(False, False))
            R = rot_z(a) @ rot_y(-_u(rng, -0.2, 0.5) if kind == "leafy" else -elev) @ rot_x(_u(rng, -0.6, 0.6))
            b.leaf(L * _u(rng, 0.7, 1.2), Wl * _u(rng, 0.8, 1.2), tip, leaf, R=R, droop=L * (0.35 if kind == "fern" else 0.12))
    return b


# ============================================================================================== bed
def _make_bed(rng: np.random.Generator, kind: str | None = None) -> Model:
    kind = kind or _choice(rng, ["single", "double", "double", "queen"])
    width = {"single": _u(rng, 0.9, 1.05), "double": _u(rng, 1.35, 1.5), "queen": _u(rng, 1.55, 1.85)}[kind]
    return {
        "category": "bed", "kind": kind, "width": width, "length": _u(rng, 1.95, 2.15), "frame_h": _u(rng, 0.18, 0.35),
        "mattress_t": _u(rng, 0.18, 0.28), "head_h": _u(rng, 0.35, 0.8), "head": _choice(rng, ["panel", "upholstered", "slats", "posts"]),
        "footboard": bool(rng.random() < 0.3), "pillows": int(rng.integers(1, 3)) if kind == "single" else int(rng.integers(2, 5)),
        "blanket_cover": _u(rng, 0.55, 0.85), "legs": _choice(rng, ["none", "short", "tall"]),
        "materials": {"frame": _md(_frame_material(rng) if rng.random() < 0.7 else _upholstery(rng)),
                      "mattress": _md(plain_material(rng, hsv(0.1, 0.05, _u(rng, 0.85, 0.97)), "mattress")),
                      "blanket": _md(pattern_material(rng) if rng.random() < 0.6 else fabric_material(rng)),
                      "pillow": _md(plain_material(rng, hsv(rng.random(), _u(rng, 0, 0.3), _u(rng, 0.75, 0.97)), "pillow") if rng.random() < 0.6 else pattern_material(rng)),
                      "head": _md(_upholstery(rng) if rng.random() < 0.5 else wood_material(rng))},
    }


def _build_bed(m: Model) -> MeshBuilder:
    b = MeshBuilder()
    mats = {k: _m(v) for k, v in m["materials"].items()}
    W, L = m["width"], m["length"]
    fh, mt = m["frame_h"], m["mattress_t"]
    lh = {"none": 0.0, "short": 0.08, "tall": 0.18}[m["legs"]]
    frame = mats["frame"]
    if lh > 0:
        _legs(b, (L / 2 - 0.05, -L / 2 + 0.05), (W / 2 - 0.05, -W / 2 + 0.05), lh, 0.06, frame, "square")
    b.box((L, W, fh), (0, 0, lh + fh / 2), frame)
    top = lh + fh
    b.box((L - 0.04, W - 0.04, mt), (0, 0, top + mt / 2), mats["mattress"])
    cov = m["blanket_cover"] * L
    b.box((cov, W + 0.04, 0.03), (L / 2 - cov / 2 + 0.01, 0, top + mt + 0.01), mats["blanket"])
    b.box((0.03, W + 0.04, mt * 0.8), (L / 2 + 0.005, 0, top + mt * 0.6), mats["blanket"])
    for s in (1, -1):
        b.box((cov, 0.03, mt * 0.8), (L / 2 - cov / 2 + 0.01, s * (W / 2 + 0.005), top + mt * 0.6), mats["blanket"])
    n = int(m["pillows"])
    pw = min(0.65, (W - 0.1) / max(1, min(n, 2)))
    for k in range(n):
        row = k // 2
        if min(n, 2) == 1:
            y = 0.0
        else:
            y = (pw / 2 + 0.02) * (1 if k % 2 == 0 else -1)
        b.ellipsoid((0.2, pw / 2, 0.07), (-L / 2 + 0.28 + 0.12 * row, y, top + mt + 0.06 + 0.04 * row), mats["pillow"], n_lon=12, n_lat=6)
    hh = m["head_h"]
    head = mats["head"]
    hz0 = lh
    hz1 = top + mt + hh
    style = m["head"]
    if style in ("panel", "upholstered"):
        b.box((0.06 if style == "panel" else 0.12, W + 0.06, hz1 - hz0), (-L / 2 - 0.03, 0, (hz0 + hz1) / 2), head)
    elif style == "slats":
        for s in (1, -1):
            b.box((0.06, 0.06, hz1), (-L / 2 - 0.03, s * (W / 2 + 0.0), hz1 / 2), frame)
        b.box((0.05, W, 0.06), (-L / 2 - 0.03, 0, hz1 - 0.03), frame)
        for yy in np.linspace(-W / 2 + 0.12, W / 2 - 0.12, 6):
            b.box((0.03, 0.05, hh), (-L / 2 - 0.03, yy, top + mt + hh / 2 - 0.03), head)
    else:  # posts
        for s in (1, -1):
            b.cylinder(0.035, hz1 + 0.1, (-L / 2 - 0.03, s * W / 2, 0), frame, segments=10)
        b.box((0.05, W, hh * 0.6), (-L / 2 - 0.03, 0, top + mt + hh * 0.4), head)
    if m["footboard"]:
        b.box((0.05, W + 0.06, top + mt + 0.15), (L / 2 + 0.025, 0, (top + mt + 0.15) / 2), frame)
    return b


# =========================================================================================== toilet
def _make_toilet(rng: np.random.Generator, kind: str | None = None) -> Model:
    kind = kind or _choice(rng, ["close_coupled", "close_coupled", "wall_hung", "back_to_wall"])
    white = hsv(_u(rng, 0.05, 0.6), _u(rng, 0.0, 0.06), _u(rng, 0.88, 0.98))
    if rng.random() < 0.12:
        white = _choice(rng, [hsv(0.1, 0.2, 0.85), hsv(0.0, 0.0, 0.12), hsv(0.55, 0.15, 0.8)])
    seat_col = _choice(rng, [white, white, hsv(0.0, 0.0, 0.1), hsv(0.08, 0.5, 0.55)])
    return {
        "category": "toilet", "kind": kind, "bowl_len": _u(rng, 0.5, 0.62), "bowl_w": _u(rng, 0.34, 0.4), "seat_h": _u(rng, 0.38, 0.44),
        "tank_w": _u(rng, 0.36, 0.46), "tank_h": _u(rng, 0.3, 0.42), "tank_d": _u(rng, 0.14, 0.2), "lid_up": bool(rng.random() < 0.3),
        "shape": _choice(rng, ["round", "elongated", "square"]),
        "materials": {"ceramic": _md(Material("plain", white, white, scale=0.5, seed=int(rng.integers(1 << 30)), name="ceramic")),
                      "seat": _md(Material("plain", seat_col, seat_col, scale=0.4, seed=int(rng.integers(1 << 30)), name="toilet seat")),
                      "water": _md(Material("noise", (0.55, 0.65, 0.7), (0.3, 0.4, 0.5), 0.03, seed=int(rng.integers(1 << 30)), name="water")),
                      "metal": _md(metal_material(rng, dark=False))},
    }


def _build_toilet(m: Model) -> MeshBuilder:
    b = MeshBuilder()
    mats = {k: _m(v) for k, v in m["materials"].items()}
    cer, seat = mats["ceramic"], mats["seat"]
    L, Wb, sh = m["bowl_len"], m["bowl_w"], m["seat_h"]
    td = m["tank_d"]
    x_back = -L / 2
    bowl_c = x_back + td + (L - td) / 2
    bl = (L - td) / 2 * (1.1 if m["shape"] == "elongated" else 0.95)
    bw = Wb / 2
    if m["kind"] != "wall_hung":
        b.cylinder(0.11, sh * 0.6, (bowl_c - 0.03, 0, 0), cer, segments=14, radius_top=0.13)
    rim = sh - 0.03
    if m["shape"] == "square":
        b.box((bl * 2, bw * 2, sh * 0.45), (bowl_c, 0, rim - sh * 0.225), cer, faces=("+x", "-x", "+y", "-y", "-z"))
    else:
        # the bowl: the lower half of an ellipsoid (a dome flipped upside down), open at the rim
        b.ellipsoid((bl, bw, sh * 0.5), (bowl_c, 0, rim), cer, z_min_frac=0.0, n_lon=18, n_lat=6, R=rot_x(math.pi))
    # water surface inside the bowl and the seat ring on the rim
    b.ellipsoid((bl * 0.55, bw * 0.5, 0.001), (bowl_c + 0.02, 0, rim - 0.1), mats["water"], n_lon=14, n_lat=2, z_min_frac=0.0)
    ring_t = 0.025
    seg = 16
    for i in range(seg):
        a0, a1 = 2 * math.pi * i / seg, 2 * math.pi * (i + 1) / seg
        am = 0.5 * (a0 + a1)
        cx, cy = bowl_c + bl * 0.85 * math.cos(am), bw * 0.85 * math.sin(am)
        seglen = math.hypot(bl * (math.cos(a1) - math.cos(a0)), bw * (math.sin(a1) - math.sin(a0))) * 0.9 + 0.02
        tang = math.atan2(bw * math.cos(am), -bl * math.sin(am))
        b.box((seglen, 0.06, ring_t), (cx, cy, sh - 0.03 + ring_t / 2), seat, R=rot_z(tang))
    if m["lid_up"]:
        b.box((0.025, bw * 1.9, bl * 1.7), (x_back + td + 0.02, 0, sh + bl * 0.85 - 0.01), seat, R=rot_y(-0.12))
    else:
        b.ellipsoid((bl * 0.95, bw * 0.95, 0.02), (bowl_c, 0, sh + 0.005), seat, n_lon=16, n_lat=3, z_min_frac=0.0)
    tw, th = m["tank_w"], m["tank_h"]
    if m["kind"] == "wall_hung":
        b.box((0.12, tw, 0.25), (x_back + 0.06, 0, sh + 0.55), mats["metal"])  # flush plate
        b.box((td, Wb * 0.8, sh * 0.5), (x_back + td / 2, 0, sh * 0.7), cer)
    else:
        tz = sh + (0.02 if m["kind"] == "close_coupled" else -0.1)
        b.box((td, tw, th), (x_back + td / 2, 0, tz + th / 2), cer)
        b.box((td + 0.02, tw + 0.02, 0.03), (x_back + td / 2, 0, tz + th + 0.015), cer)
        b.cylinder(0.018, 0.012, (x_back + td / 2, 0, tz + th + 0.03), mats["metal"], segments=10)
    return b


# =============================================================================================== tv
def _make_tv(rng: np.random.Generator, kind: str | None = None) -> Model:
    kind = kind or _choice(rng, ["stand", "stand", "wall", "monitor"])
    width = _u(rng, 0.5, 0.7) if kind == "monitor" else _u(rng, 0.8, 1.6)
    bez = _choice(rng, [hsv(0, 0, 0.05), hsv(0, 0, 0.08), hsv(0.6, 0.05, 0.6), hsv(0, 0, 0.85)])
    on = rng.random() < 0.5
    if on:
        screen = pattern_material(rng, ("print",))
        screen = Material("print", screen.color_a, screen.color_b, scale=width * _u(rng, 0.25, 0.5), seed=screen.seed, shading=0.3, name="screen on")
    else:
        screen = Material("noise", hsv(0.6, 0.2, 0.06), hsv(0.6, 0.1, 0.14), scale=width * 0.6, seed=int(rng.integers(1 << 30)), shading=0.6, name="screen off")
    return {
        "category": "tv", "kind": kind, "width": width, "aspect": _choice(rng, [16 / 9, 16 / 9, 16 / 10, 21 / 9 if kind == "monitor" else 16 / 9]),
        "depth": _u(rng, 0.03, 0.08), "bezel": _u(rng, 0.008, 0.03), "stand": _choice(rng, ["pedestal", "feet"]),
        "mount_h": _u(rng, 1.05, 1.35),
        "materials": {"bezel": _md(Material("plain", bez, bez, 0.5, seed=int(rng.integers(1 << 30)), name="tv bezel")), "screen": _md(screen)},
    }


def _build_tv(m: Model) -> MeshBuilder:
    b = MeshBuilder()
    mats = {k: _m(v) for k, v in m["materials"].items()}
    W = m["width"]
    H = W / m["aspect"]
    d = m["depth"]
    bz = m["bezel"]
    bezel, screen = mats["bezel"], mats["screen"]
    if m["kind"] == "wall":
        z0 = m["mount_h"] - H / 2
        b.box((d, W, H), (0, 0, z0 + H / 2), bezel)
        b.quad((d / 2 + 0.001, -(W / 2 - bz), z0 + bz), (0, W - 2 * bz, 0), (0, 0, H - 2 * bz), screen)
        return b
    stand_h = 0.06 if m["kind"] != "monitor" else _u(np.random.default_rng(int(W * 1e6)), 0.1, 0.16)
    z0 = stand_h + 0.02
    b.box((d, W, H), (0, 0, z0 + H / 2), bezel)
    b.quad((d / 2 + 0.001, -(W / 2 - bz), z0 + bz), (0, W - 2 * bz, 0), (0, 0, H - 2 * bz), screen)
    if m["stand"] == "pedestal" or m["kind"] == "monitor":
        b.box((0.2, min(0.35, W * 0.35), 0.015), (0, 0, 0.0075), bezel)
        b.box((0.03, 0.06, z0 + H * 0.3), (-d / 2 - 0.02, 0, (z0 + H * 0.3) / 2), bezel)
    else:
        for s in (1, -1):
            b.box((0.18, 0.03, 0.015), (0, s * W * 0.38, 0.0075), bezel)
            b.box((0.02, 0.03, z0 + 0.04), (0, s * W * 0.38, (z0 + 0.04) / 2), bezel)
    return b


# ============================================================================================ table
def _make_table(rng: np.random.Generator, kind: str | None = None) -> Model:
    kind = kind or _choice(rng, ["dining", "coffee", "side", "desk"])
    dims = {"dining": (_u(rng, 0.8, 1.0), _u(rng, 1.2, 1.9), _u(rng, 0.72, 0.77)),
            "coffee": (_u(rng, 0.5, 0.7), _u(rng, 0.9, 1.3), _u(rng, 0.35, 0.45)),
            "side": (_u(rng, 0.4, 0.55), _u(rng, 0.4, 0.55), _u(rng, 0.5, 0.65)),
            "desk": (_u(rng, 0.55, 0.75), _u(rng, 1.0, 1.6), _u(rng, 0.72, 0.76))}[kind]
    top = wood_material(rng) if rng.random() < 0.7 else _choice(rng, [
        Material("marble", hsv(0.1, 0.03, 0.9), hsv(0.6, 0.05, 0.45), 0.25, seed=int(rng.integers(1 << 30)), name="marble"),
        plain_material(rng, name="laminate")])
    return {
        "category": "table", "kind": kind, "depth": dims[0], "width": dims[1], "height": dims[2],
        "round": bool(rng.random() < (0.35 if kind in ("dining", "side", "coffee") else 0.0)), "top_t": _u(rng, 0.025, 0.05),
        "legs": _choice(rng, ["square", "round", "tapered", "pedestal", "trestle"]), "drawers": bool(kind == "desk" and rng.random() < 0.6),
        "materials": {"top": _md(top), "legs": _md(_frame_material(rng)), "extra": _md(wood_material(rng))},
    }


def _build_table(m: Model) -> MeshBuilder:
    b = MeshBuilder()
    mats = {k: _m(v) for k, v in m["materials"].items()}
    D, W, H, tt = m["depth"], m["width"], m["height"], m["top_t"]
    top, legs = mats["top"], mats["legs"]
    if m["round"]:
        r = 0.5 * min(D, W) if m["kind"] != "dining" else 0.5 * max(D, min(W, 1.2))
        b.cylinder(r, tt, (0, 0, H - tt), top, segments=24)
        if m["legs"] in ("pedestal", "trestle"):
            b.cylinder(0.05, H - tt, (0, 0, 0), legs, segments=12)
            b.cylinder(r * 0.45, 0.03, (0, 0, 0), legs, segments=16)
        else:
            for k in range(4):
                a = math.pi / 4 + k * math.pi / 2
                rr = r * 0.65
                b.cylinder(0.022, H - tt, (rr * math.cos(a), rr * math.sin(a), 0), legs, segments=8)
        return b
    b.box((D, W, tt), (0, 0, H - tt / 2), top)
    lh = H - tt
    if m["legs"] == "pedestal":
        for s in (1, -1):
            b.box((0.08, 0.08, lh), (0, s * W * 0.3, lh / 2), legs)
            b.box((D * 0.8, 0.08, 0.05), (0, s * W * 0.3, 0.025), legs)
    elif m["legs"] == "trestle":
        for s in (1, -1):
            b.box((D * 0.75, 0.05, lh), (0, s * (W / 2 - 0.12), lh / 2), legs)
        b.box((0.05, W - 0.3, 0.06), (0, 0, lh * 0.3), legs)
    else:
        t = 0.05
        _legs(b, (D / 2 - 0.05, -D / 2 + 0.05), (W / 2 - 0.05, -W / 2 + 0.05), lh, t, legs, m["legs"])
        b.box((D - 0.1, W - 0.1, 0.07), (0, 0, lh - 0.035), mats["legs"] if legs.kind != "metal" else top)
    if m.get("drawers"):
        ex = mats["extra"]
        b.box((D * 0.9, 0.42, lh * 0.8), (0, W / 2 - 0.23, lh - lh * 0.4), ex)
        for k in range(3):
            z = lh - (k + 0.5) * lh * 0.8 / 3
            b.box((0.01, 0.38, lh * 0.8 / 3 - 0.02), (D * 0.45 + 0.005, W / 2 - 0.23, z), ex)
            b.box((0.02, 0.1, 0.015), (D * 0.45 + 0.015, W / 2 - 0.23, z), legs)
    return b


# ============================================================================================ shelf
def _make_shelf(rng: np.random.Generator, kind: str | None = None) -> Model:
    kind = kind or _choice(rng, ["bookcase", "bookcase", "open", "low"])
    h = {"bookcase": _u(rng, 1.5, 2.1), "open": _u(rng, 1.2, 1.9), "low": _u(rng, 0.7, 1.0)}[kind]
    return {
        "category": "shelf", "kind": kind, "width": _u(rng, 0.6, 1.3), "depth": _u(rng, 0.28, 0.4), "height": h,
        "levels": int(rng.integers(3, 7)) if kind != "low" else int(rng.integers(2, 4)), "fill": _u(rng, 0.4, 0.95),
        "seed": int(rng.integers(1 << 30)), "materials": {"frame": _md(wood_material(rng) if rng.random() < 0.75 else plain_material(rng, name="painted"))},
    }


def _build_shelf(m: Model) -> MeshBuilder:
    b = MeshBuilder()
    frame = _m(m["materials"]["frame"])
    rng = np.random.default_rng(m["seed"])
    W, D, H, n = m["width"], m["depth"], m["height"], int(m["levels"])
    t = 0.02
    open_back = m["kind"] == "open"
    for s in (1, -1):
        b.box((D, t, H), (0, s * (W / 2 - t / 2), H / 2), frame)
    if not open_back:
        b.box((0.01, W, H), (-D / 2 + 0.005, 0, H / 2), frame)
    gap = (H - t) / n
    for k in range(n + 1):
        b.box((D, W - 2 * t, t), (0, 0, t / 2 + k * gap), frame)
    pal = [hsv(rng.random(), _u(rng, 0.3, 0.9), _u(rng, 0.2, 0.85)) for _ in range(6)]
    for k in range(n):
        z0 = t + k * gap
        y = -W / 2 + t + 0.01
        while y < W / 2 - t - 0.05:
            if rng.random() > m["fill"]:
                y += _u(rng, 0.05, 0.2)
                continue
            if rng.random() < 0.12:  # a vase / box ornament
                r = _u(rng, 0.03, 0.06)
                hh = min(gap - 0.03, _u(rng, 0.1, 0.25))
                b.cylinder(r, hh, (0, y + r, z0), plain_material(rng, pal[int(rng.integers(6))], "ornament"), segments=10)
                y += 2 * r + 0.02
                continue
            bw = _u(rng, 0.02, 0.05)
            bh = min(gap - 0.02, _u(rng, 0.16, 0.3))
            bd = min(D - 0.03, _u(rng, 0.14, 0.24))
            col = pal[int(rng.integers(6))]
            col = hsv(colorsys.rgb_to_hsv(*col)[0] + 0.05 * rng.standard_normal(), colorsys.rgb_to_hsv(*col)[1], _u(rng, 0.2, 0.9))
            mat = Material("stripes", col, hsv(0.12, 0.3, 0.9), scale=bh, p1=0.85, p2=math.pi / 2, seed=int(rng.integers(1 << 30)), name="book")
            lean = 0.0 if rng.random() < 0.85 else _u(rng, -0.25, 0.25)
            b.box((bd, bw, bh), (D / 2 - bd / 2 - 0.01, y + bw / 2, z0 + bh / 2), mat, R=rot_x(lean))
            y += bw + 0.002
    return b


# ========================================================================================== cabinet
def _make_cabinet(rng: np.random.Generator, kind: str | None = None) -> Model:
    kind = kind or _choice(rng, ["dresser", "nightstand", "sideboard", "tv_stand", "kitchen", "vanity", "wardrobe"])
    dims = {"dresser": (_u(rng, 0.45, 0.55), _u(rng, 0.8, 1.4), _u(rng, 0.75, 1.1)),
            "nightstand": (_u(rng, 0.35, 0.45), _u(rng, 0.4, 0.55), _u(rng, 0.45, 0.62)),
            "sideboard": (_u(rng, 0.4, 0.5), _u(rng, 1.2, 1.9), _u(rng, 0.7, 0.9)),
            "tv_stand": (_u(rng, 0.38, 0.48), _u(rng, 1.2, 1.9), _u(rng, 0.4, 0.6)),
            "kitchen": (_u(rng, 0.58, 0.62), _u(rng, 1.2, 2.6), 0.9),
            "vanity": (_u(rng, 0.45, 0.55), _u(rng, 0.6, 1.0), _u(rng, 0.8, 0.88)),
            "wardrobe": (_u(rng, 0.55, 0.62), _u(rng, 0.9, 1.6), _u(rng, 1.9, 2.2))}[kind]
    body = wood_material(rng) if rng.random() < 0.6 else plain_material(rng, name="lacquer")
    top = (Material("marble", hsv(0.1, 0.03, _u(rng, 0.6, 0.95)), hsv(0.6, 0.05, 0.3), 0.25, seed=int(rng.integers(1 << 30)), name="stone top")
           if kind in ("kitchen", "vanity") else body)
    return {
        "category": "cabinet", "kind": kind, "depth": dims[0], "width": dims[1], "height": dims[2],
        "rows": int(rng.integers(1, 4)) if kind not in ("wardrobe", "kitchen", "vanity") else 1,
        "cols": max(1, int(round(dims[1] / _u(rng, 0.4, 0.6)))), "plinth": bool(rng.random() < 0.6),
        "handle": _choice(rng, ["bar", "knob", "none"]),
        "materials": {"body": _md(body), "top": _md(top), "front": _md(body if rng.random() < 0.5 else plain_material(rng, name="front")),
                      "handle": _md(metal_material(rng))},
    }


def _build_cabinet(m: Model) -> MeshBuilder:
    b = MeshBuilder()
    mats = {k: _m(v) for k, v in m["materials"].items()}
    D, W, H = m["depth"], m["width"], m["height"]
    base = 0.08 if m["plinth"] else 0.12
    if m["plinth"]:
        b.box((D - 0.06, W - 0.04, base), (-0.03, 0, base / 2), mats["body"])
    else:
        _legs(b, (D / 2 - 0.04, -D / 2 + 0.04), (W / 2 - 0.04, -W / 2 + 0.04), base, 0.035, mats["handle"], "round")
    tt = 0.03
    b.box((D, W, H - base - tt), (0, 0, base + (H - base - tt) / 2), mats["body"])
    b.box((D + 0.02, W + 0.02, tt), (0.01, 0, H - tt / 2), mats["top"])
    rows, cols = int(m["rows"]), int(m["cols"])
    fh = (H - base - tt - 0.02) / rows
    fw = (W - 0.02) / cols
    for r in range(rows):
        for c in range(cols):
            y = -W / 2 + 0.01 + fw * (c + 0.5)
            z = base + 0.01 + fh * (r + 0.5)
            b.box((0.015, fw - 0.01, fh - 0.01), (D / 2 + 0.0075, y, z), mats["front"])
            if m["handle"] == "bar":
                b.box((0.02, min(0.18, fw * 0.5), 0.015), (D / 2 + 0.025, y, z + fh * 0.3 if rows == 1 else z), mats["handle"])
            elif m["handle"] == "knob":
                b.cylinder(0.015, 0.025, (D / 2 + 0.015, y, z), mats["handle"], segments=8, R=rot_y(math.pi / 2))
    if m["kind"] == "vanity":
        b.ellipsoid((D * 0.3, W * 0.3, 0.07), (0.02, 0, H + 0.001), Material("plain", (0.95, 0.95, 0.95), (0.9, 0.9, 0.9), 0.5), z_min_frac=-0.0 + 0.0, n_lon=14, n_lat=3)
        b.cylinder(0.012, 0.2, (-D / 2 + 0.08, 0, H), mats["handle"], segments=8)
    return b


# ============================================================================================= lamp
def _make_lamp(rng: np.random.Generator, kind: str | None = None) -> Model:
    kind = kind or _choice(rng, ["floor", "floor", "table"])
    shade_col = hsv(rng.random(), _u(rng, 0.0, 0.5), _u(rng, 0.6, 0.97))
    return {
        "category": "lamp", "kind": kind, "height": _u(rng, 1.4, 1.8) if kind == "floor" else _u(rng, 0.35, 0.6),
        "shade_r0": _u(rng, 0.15, 0.25) if kind == "floor" else _u(rng, 0.1, 0.16), "shade_r1": _u(rng, 0.08, 0.18),
        "shade_h": _u(rng, 0.18, 0.32), "base": _choice(rng, ["disc", "tripod", "box"]),
        "materials": {"shade": _md(Material("fabric", shade_col, hsv(0.1, 0.1, 0.8), 0.01, seed=int(rng.integers(1 << 30)), shading=0.4, name="lamp shade")),
                      "metal": _md(metal_material(rng))},
    }


def _build_lamp(m: Model) -> MeshBuilder:
    b = MeshBuilder()
    mats = {k: _m(v) for k, v in m["materials"].items()}
    H = m["height"]
    metal = mats["metal"]
    sh = m["shade_h"]
    pole_h = H - sh * 0.6
    if m["base"] == "tripod" and m["kind"] == "floor":
        for k in range(3):
            a = 2 * math.pi * k / 3
            R = rot_z(a) @ rot_y(0.25)
            b.cylinder(0.012, pole_h * 0.5, (0.12 * math.cos(a), 0.12 * math.sin(a), 0), metal, segments=6, R=rot_z(a) @ rot_y(-0.25))
        b.cylinder(0.012, pole_h * 0.6, (0, 0, pole_h * 0.4), metal, segments=8)
    elif m["base"] == "box":
        bs = 0.22 if m["kind"] == "floor" else 0.12
        b.box((bs, bs, 0.04), (0, 0, 0.02), metal)
        b.cylinder(0.012 if m["kind"] == "floor" else 0.03, pole_h - 0.04, (0, 0, 0.04), metal, segments=8)
    else:
        br = 0.16 if m["kind"] == "floor" else 0.08
        b.cylinder(br, 0.03, (0, 0, 0), metal, segments=16)
        b.cylinder(0.012 if m["kind"] == "floor" else 0.035, pole_h - 0.03, (0, 0, 0.03), metal, segments=8)
    b.cylinder(m["shade_r0"], sh, (0, 0, H - sh), mats["shade"], segments=18, radius_top=m["shade_r1"], caps=(False, False))
    return b


# ========================================================================================= registry
_SPECS: dict[str, tuple[Callable, Callable]] = {
    "chair": (_make_chair, _build_chair),
    "couch": (_make_couch, _build_couch),
    "potted plant": (_make_plant, _build_plant),
    "bed": (_make_bed, _build_bed),
    "toilet": (_make_toilet, _build_toilet),
    "tv": (_make_tv, _build_tv),
    "table": (_make_table, _build_table),
    "shelf": (_make_shelf, _build_shelf),
    "cabinet": (_make_cabinet, _build_cabinet),
    "lamp": (_make_lamp, _build_lamp),
}
CATEGORIES = tuple(_SPECS)

# Which materials change for a colour/texture variant, and which shape keys for a shape variant.
_MAIN_MATERIALS = {
    "chair": ("seat", "body", "shell", "frame"), "couch": ("body",), "potted plant": ("pot", "leaf"), "bed": ("blanket", "head", "frame"),
    "toilet": ("seat",), "tv": ("screen", "bezel"), "table": ("top",), "shelf": ("frame",), "cabinet": ("front", "body"), "lamp": ("shade",),
}
_SHAPE_KEYS = {
    "couch": {"legs": ["short", "none", "tall"], "cushions": [2, 3], "pillows": [0, 1, 2, 3], "arm_w": (0.7, 1.4), "back_h": (0.85, 1.15)},
    "potted plant": {"pot": ["cylinder", "tapered", "box", "bowl"], "height": (0.8, 1.25), "n": (0.7, 1.3), "seed": None},
    "bed": {"head": ["panel", "upholstered", "slats", "posts"], "footboard": [True, False], "pillows": [1, 2, 3, 4], "head_h": (0.8, 1.25)},
    "toilet": {"shape": ["round", "elongated", "square"], "lid_up": [True, False], "tank_h": (0.85, 1.15)},
    "tv": {"stand": ["pedestal", "feet"], "bezel": (0.5, 2.0), "width": (0.85, 1.15)},
    "table": {"legs": ["square", "round", "tapered", "pedestal", "trestle"], "width": (0.85, 1.15)},
    "shelf": {"levels": [3, 4, 5, 6], "fill": (0.6, 1.3), "seed": None},
    "cabinet": {"handle": ["bar", "knob", "none"], "plinth": [True, False], "rows": [1, 2, 3]},
    "lamp": {"base": ["disc", "tripod", "box"], "shade_h": (0.8, 1.25)},
}
# Chairs: shape details per kind (a dining chair's "back" styles are not an office chair's).
_CHAIR_LEGS = ["square", "round", "tapered", "splayed", "turned"]
_KIND_SHAPE_KEYS = {
    ("chair", "dining"): {"back": list(DINING_BACKS), "legs": _CHAIR_LEGS, "cushion": [True, False], "arms": [True, False],
                          "stretchers": ["none", "h", "box"], "total_h": (0.95, 1.05)},
    ("chair", "bar"): {"back": ["frame", "slats", "spindles", "solid", "upholstered", "vertical"], "legs": _CHAIR_LEGS, "total_h": (0.95, 1.05)},
    ("chair", "office"): {"back": ["mesh", "upholstered"], "arms": [True, False], "bow": (0.6, 1.4)},
    ("chair", "folding"): {"back_panel_h": (0.8, 1.2), "rake": (0.8, 1.2)},
    ("chair", "shell"): {"base": ["metal4", "wood", "eiffel", "sled"], "pad": [True, False], "arms": [True, False]},
    ("chair", "armchair"): {"arm_w": (0.8, 1.25), "back_cushion": [True, False], "cushion_t": (0.8, 1.2), "total_h": (0.95, 1.05)},
    ("chair", "rocking"): {"back": ["spindles", "slats", "vertical", "ladder"], "arms": [True, False], "cushion": [True, False]},
}


def _shape_keys(m: Model) -> dict:
    return _KIND_SHAPE_KEYS.get((m["category"], m.get("kind")), _SHAPE_KEYS.get(m["category"], {}))


def make_model(category: str, rng: np.random.Generator, kind: str | None = None) -> Model:
    """Sample a catalogue model of ``category`` (optionally of a sub-kind)."""
    if category not in _SPECS:
        raise FurnitureError(f"unknown furniture category {category!r}; known: {', '.join(CATEGORIES)}")
    m = _SPECS[category][0](rng, kind)
    m["variant"] = ""
    return m


def vary_model(model: Model, rng: np.random.Generator, mode: str) -> Model:
    """A copy of ``model`` that differs only by ``mode``: ``"colour"`` (main material hue/value),
    ``"texture"`` (main material pattern), ``"shape"`` (one style or size detail) or ``""`` (same)."""
    m = copy.deepcopy(model)
    m["variant"] = mode
    cat = m["category"]
    if mode == "":
        return m
    if mode in ("colour", "texture"):
        keys = [k for k in _MAIN_MATERIALS[cat] if k in m["materials"]]
        key = keys[0]
        old = _m(m["materials"][key])
        if mode == "colour":
            h, s, v = colorsys.rgb_to_hsv(*old.color_a)
            dh = _u(rng, 0.15, 0.5) * _choice(rng, [1, -1])
            new_a = hsv(h + dh, min(1.0, max(0.15, s + _u(rng, -0.2, 0.3))), min(0.95, max(0.15, v + _u(rng, -0.3, 0.3))))
            hb, sb, vb = colorsys.rgb_to_hsv(*old.color_b)
            new_b = hsv(hb + dh, sb, vb)
            d = old.to_dict()
            d["color_a"], d["color_b"] = list(new_a), list(new_b)
            m["materials"][key] = Material.from_dict(d).to_dict()
        else:
            if old.kind in ("wood",):
                new = wood_material(rng, planks=old.p1)
            elif cat == "chair" and old.kind in ("plain", "metal"):  # painted / moulded -> a wood finish
                new = wood_material(rng)
            elif cat == "potted plant":
                new = _pot_material(rng)
            elif cat == "tv":
                new = Material("print", hsv(rng.random(), 0.6, 0.7), hsv(rng.random(), 0.6, 0.4), scale=m["width"] * 0.4,
                               seed=int(rng.integers(1 << 30)), shading=0.3, name="screen on")
            else:
                kinds = tuple(k for k in ("stripes", "checker", "dots", "print", "fabric") if k != old.kind)
                k = _choice(rng, list(kinds))
                new = fabric_material(rng, old.color_a) if k == "fabric" else pattern_material(rng, (k,))
                if k != "fabric":
                    new = Material(new.kind, old.color_a, new.color_b, new.scale, new.p1, new.p2, new.seed, name=new.name)
            m["materials"][key] = new.to_dict()
        return m
    if mode == "shape":
        opts = [(k, v) for k, v in _shape_keys(m).items() if k in m]
        k, v = opts[int(rng.integers(0, len(opts)))]
        if v is None:  # a re-seeded arrangement (leaves, books)
            m[k] = int(rng.integers(1 << 30))
        elif isinstance(v, tuple):
            val = m[k] * _u(rng, *v)
            m[k] = int(round(val)) if isinstance(model[k], int) and not isinstance(model[k], bool) else float(val)
        else:
            choices = [c for c in v if c != m[k]] or v
            m[k] = choices[int(rng.integers(0, len(choices)))]
        return m
    raise FurnitureError(f"unknown variant mode {mode!r} (expected colour, texture, shape or '')")


def build(model: Model) -> MeshBuilder:
    """The model's geometry in its own frame (see the module docstring)."""
    cat = model.get("category")
    if cat not in _SPECS:
        raise FurnitureError(f"model has unknown category {cat!r}")
    b = _SPECS[cat][1](model)
    zmin = float(b.bounds()[0][2])
    if zmin < 0:  # a tilted part (splayed leg) dips below the floor: stand the object on it
        b.translate((0.0, 0.0, -zmin))
    return b


def describe(model: Model) -> str:
    """Short human description, e.g. ``"dining chair, slats back, oak wood frame"``."""
    cat, kind = model["category"], model.get("kind", "")
    bits = [f"{kind.replace('_', ' ')} {cat}".strip()]
    for k in ("style", "back", "legs", "head", "pot", "shape", "stand", "base"):
        if k in model and isinstance(model[k], str):
            bits.append(f"{model[k]} {k}")
    mats = model.get("materials", {})
    for k in _MAIN_MATERIALS.get(cat, ())[:2]:
        if k in mats:
            mm = _m(mats[k])
            bits.append(f"{mm.name or mm.kind} {k} {mm.describe().split(' ')[1]}")
    return ", ".join(bits)
