"""Deterministic procedural homes: rooms, doorways, walls, furniture, decoration.

:func:`generate_home` (seed, :class:`HomeConfig`) -> :class:`~services.sim.scene.Scene`, the same
scene for the same seed and config on every machine (only numpy's PCG64 generator is used).

Layout: a rectangular footprint of the requested area is split recursively (binary space
partition, longer side first) into 2-6 rooms of at least ``min_room_m`` per side. Rooms get types
(living room, kitchen, bedroom, office, bathroom: the smallest room), and a random spanning tree
of the room adjacency graph (plus a few extra loops) becomes doorways. Walls are ``wall_thickness``
thick, centred on the room borders, split into two half-thickness slabs so that each side carries
its own room's material; doorways cut both slabs up to ``door_height`` with a lintel above.

Furniture: each room type has a program (a couch facing a TV, a dining set, a bed with
nightstands, a toilet with a vanity, a desk with a chair and a monitor, ...) plus plants, lamps,
shelves and cabinets. Chairs are of the kinds that fit the room (:data:`DINING_CHAIRS` around a
dining table, in the kitchen, the studio or a living-dining room when the home has no kitchen;
:data:`LIVING_CHAIRS` by the couch; an office chair at every desk; :data:`BEDROOM_CHAIRS`,
:data:`SPARE_CHAIRS`), so a home usually holds a set of equal chairs in one room. Models come from a per-home catalogue (:mod:`services.sim.furniture`), so a
home holds several instances of a category that differ only in colour, texture or one shape detail,
often in the same room. Every placement is checked on a 10 cm occupancy grid: the footprint must
lie inside its room, off door approaches, and keep all doorways connected for the robot; the
finished scene is checked again on its real free space.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from services.sim import furniture as F
from shared.categories import semantic_id
from services.sim.mesh import MaterialTable, MeshBuilder, rot_z
from services.sim.scene import Door, Room, Scene, SceneObject
from services.sim.textures import (
    Material,
    hsv,
    pattern_material,
    plain_material,
    wood_material,
)

GENERATOR = "gsm-home/1"
ROOM_PROGRAMS = {
    2: ["studio", "bathroom"],
    3: ["living", "bedroom", "bathroom"],
    4: ["living", "bedroom", "kitchen", "bathroom"],
    5: ["living", "bedroom", "kitchen", "bedroom", "bathroom"],
    6: ["living", "kitchen", "bedroom", "bedroom", "office", "bathroom"],
}
# Chair kinds (services.sim.furniture.CHAIR_KINDS) per room program, with their shares.
DINING_CHAIRS = {"dining": 0.72, "shell": 0.18, "folding": 0.1}
LIVING_CHAIRS = {"armchair": 0.5, "rocking": 0.15, "shell": 0.15, "dining": 0.2}
BEDROOM_CHAIRS = {"armchair": 0.3, "dining": 0.25, "rocking": 0.1, "folding": 0.15, "shell": 0.2}
SPARE_CHAIRS = {"folding": 0.4, "dining": 0.35, "shell": 0.25}
ROOM_NAMES = {"studio": "studio", "living": "living room", "bedroom": "bedroom", "kitchen": "kitchen",
              "bathroom": "bathroom", "office": "office"}


class HomeError(RuntimeError):
    """The generator could not make a valid home for this seed and config."""


@dataclass
class HomeConfig:
    """Parameters of :func:`generate_home` (None = sampled from the seed).

    Attributes:
        rooms: number of rooms, 2-6.
        area_m2: footprint area, 30-150 m^2.
        ceiling_height: sampled in this range (m).
        wall_thickness: full wall thickness (m).
        door_width: clear doorway width range (m).
        door_height: doorway height (m).
        min_room_m: smallest room side (m).
        clutter: multiplier on the number of optional furniture items (0 = programs only).
        decor: windows, pictures, rugs and ceiling lights.
        robot_radius: radius used by the navigability checks (m).
    """

    rooms: int | None = None
    area_m2: float | None = None
    ceiling_height: tuple[float, float] = (2.5, 2.9)
    wall_thickness: float = 0.1
    door_width: tuple[float, float] = (0.85, 1.0)
    door_height: float = 2.05
    min_room_m: float = 2.1
    clutter: float = 1.0
    decor: bool = True
    robot_radius: float = 0.17

    def __post_init__(self) -> None:
        if self.rooms is not None and not (2 <= int(self.rooms) <= 6):
            raise HomeError(f"rooms must be 2-6, got {self.rooms}")
        if self.area_m2 is not None and not (30.0 <= float(self.area_m2) <= 150.0):
            raise HomeError(f"area_m2 must be 30-150, got {self.area_m2}")
        if not (2.2 <= self.ceiling_height[0] <= self.ceiling_height[1] <= 4.0):
            raise HomeError(f"ceiling_height must be an increasing range within 2.2-4 m, got {self.ceiling_height}")
        if not (0.04 <= self.wall_thickness <= 0.4):
            raise HomeError("wall_thickness must be 0.04-0.4 m")
        if not (0.6 <= self.door_width[0] <= self.door_width[1] <= 1.6):
            raise HomeError("door_width must be an increasing range within 0.6-1.6 m")
        if self.clutter < 0:
            raise HomeError("clutter must be >= 0")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# =============================================================================== occupancy grid
class _Occupancy:
    """10 cm grid over the home: walls, furniture footprints, door keep-outs, room ids."""

    def __init__(self, x0: float, y0: float, x1: float, y1: float, cell: float = 0.1):
        self.cell = cell
        self.ox, self.oy = x0 - 0.5, y0 - 0.5
        self.W = int(math.ceil((x1 - x0 + 1.0) / cell))
        self.H = int(math.ceil((y1 - y0 + 1.0) / cell))
        self.occ = np.zeros((self.H, self.W), np.uint8)  # walls and furniture
        self.furn = np.zeros((self.H, self.W), np.uint8)  # furniture only
        self.keep = np.zeros((self.H, self.W), np.uint8)
        self.room = np.full((self.H, self.W), -1, np.int32)

    def _px(self, pts: np.ndarray) -> np.ndarray:
        p = np.asarray(pts, np.float64)
        return np.stack([(p[:, 0] - self.ox) / self.cell - 0.5, (p[:, 1] - self.oy) / self.cell - 0.5], 1)

    def poly_mask(self, poly: np.ndarray) -> np.ndarray:
        import cv2

        m = np.zeros((self.H, self.W), np.uint8)
        q = np.round(self._px(poly) * 16).astype(np.int32)
        cv2.fillConvexPoly(m, q, 1, lineType=cv2.LINE_8, shift=4)
        cv2.polylines(m, [q], True, 1, 1, cv2.LINE_8, shift=4)
        return m.astype(bool)

    def rect_mask(self, x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
        return self.poly_mask(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        return int(math.floor((y - self.oy) / self.cell)), int(math.floor((x - self.ox) / self.cell))


def _rect_poly(lo_x: float, hi_x: float, lo_y: float, hi_y: float, x: float, y: float, yaw: float, grow: float = 0.0) -> np.ndarray:
    c = np.array([[lo_x - grow, lo_y - grow], [hi_x + grow, lo_y - grow], [hi_x + grow, hi_y + grow], [lo_x - grow, hi_y + grow]])
    R = rot_z(yaw)[:2, :2]
    return c @ R.T + np.array([x, y])


# ===================================================================================== the planner
@dataclass
class _Item:
    category: str
    model: dict
    builder: MeshBuilder
    x: float
    y: float
    yaw: float
    z: float
    room: int
    bounds: tuple[float, float, float, float]  # local footprint lo_x, hi_x, lo_y, hi_y
    footprint: bool = True  # blocks the floor (False: on top of another item / on the wall)
    oid: int = 0


@dataclass
class _Side:
    room: int
    name: str  # "x0", "x1", "y0", "y1"
    a: np.ndarray  # start point on the wall centre line
    b: np.ndarray  # end point
    inward: np.ndarray  # unit normal into the room
    exterior: bool
    doors: list = field(default_factory=list)  # (centre along, width)
    openings: list = field(default_factory=list)  # (centre along, width) windows etc. for decoration spacing

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.b - self.a))

    @property
    def dir(self) -> np.ndarray:
        return (self.b - self.a) / self.length


class _HomeBuilder:
    def __init__(self, seed: int, cfg: HomeConfig):
        self.seed = int(seed)
        self.cfg = cfg
        self.rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x5EED]))
        self.table = MaterialTable()
        self.items: list[_Item] = []
        self.catalogue: dict[tuple[str, str], list[dict]] = {}

    # ------------------------------------------------------------------------------- catalogue
    def model(self, category: str, kind: str | None = None, fresh: float = 0.25) -> dict:
        """A model for ``(category, kind)`` from the home's catalogue, with an instance variant."""
        rng = self.rng
        key = (category, kind or "*")
        lst = self.catalogue.setdefault(key, [])
        if not lst or (len(lst) < 3 and rng.random() < fresh):
            lst.append(F.make_model(category, rng, kind))
        base = lst[int(rng.integers(0, len(lst)))]
        mode = ["", "colour", "texture", "shape"][int(rng.choice(4, p=[0.35, 0.3, 0.15, 0.2]))]
        return F.vary_model(base, rng, mode)

    # ---------------------------------------------------------------------------------- layout
    def layout(self) -> None:
        cfg, rng = self.cfg, self.rng
        n = int(cfg.rooms) if cfg.rooms is not None else int(rng.choice([2, 3, 4, 4, 5, 5, 6]))
        lo_a, hi_a = max(30.0, 15.0 * n), min(150.0, 27.0 * n)
        area = float(cfg.area_m2) if cfg.area_m2 is not None else float(lo_a + (hi_a - lo_a) * rng.random())
        for attempt in range(40):
            aspect = 1.0 + 0.7 * rng.random()
            W = math.sqrt(area * aspect)
            D = area / W
            if rng.random() < 0.5:
                W, D = D, W
            leaves = self._split(W, D, n)
            if len(leaves) != n:
                continue
            rooms = self._assign(leaves, n)
            doors = self._doors(rooms)
            if doors is not None:
                break
        else:
            raise HomeError(f"no valid layout for seed {self.seed} ({n} rooms, {area:.0f} m^2)")
        # centre the footprint on the origin
        cx, cy = W / 2, D / 2
        for r in rooms:
            x0, y0, x1, y1 = r.rect
            r.rect = [round(x0 - cx, 4), round(y0 - cy, 4), round(x1 - cx, 4), round(y1 - cy, 4)]
        for d in doors:
            d.center = [round(d.center[0] - cx, 4), round(d.center[1] - cy, 4)]
        self.rooms, self.doors = rooms, doors
        self.footprint = (-cx, -cy, W - cx, D - cy)
        self.area = W * D
        self.height = float(cfg.ceiling_height[0] + (cfg.ceiling_height[1] - cfg.ceiling_height[0]) * rng.random())

    def _split(self, W: float, D: float, n: int) -> list[tuple[float, float, float, float]]:
        rng, mn = self.rng, self.cfg.min_room_m
        leaves = [(0.0, 0.0, W, D)]
        while len(leaves) < n:
            order = sorted(range(len(leaves)), key=lambda i: -(leaves[i][2] - leaves[i][0]) * (leaves[i][3] - leaves[i][1]))
            done = False
            for i in order:
                x0, y0, x1, y1 = leaves[i]
                w, h = x1 - x0, y1 - y0
                axes = ["x", "y"] if w >= h else ["y", "x"]
                for ax in axes:
                    L = w if ax == "x" else h
                    if L < 2 * mn:
                        continue
                    f = 0.33 + 0.34 * rng.random()
                    cut = max(mn, min(L - mn, f * L))
                    cut = round(cut * 20) / 20  # 5 cm steps keep walls on cell boundaries
                    if ax == "x":
                        a, b = (x0, y0, x0 + cut, y1), (x0 + cut, y0, x1, y1)
                    else:
                        a, b = (x0, y0, x1, y0 + cut), (x0, y0 + cut, x1, y1)
                    leaves[i:i + 1] = [a, b]
                    done = True
                    break
                if done:
                    break
            if not done:
                break
        return leaves

    def _assign(self, leaves, n: int) -> list[Room]:
        rng = self.rng
        prog = list(ROOM_PROGRAMS[n])
        by_area = sorted(range(n), key=lambda i: -(leaves[i][2] - leaves[i][0]) * (leaves[i][3] - leaves[i][1]))
        types = [""] * n
        types[by_area[0]] = prog[0]
        types[by_area[-1]] = "bathroom"
        rest = [t for t in prog[1:] if t != "bathroom"]
        rng.shuffle(rest)
        for i, t in zip(by_area[1:-1], rest):
            types[i] = t
        rooms = []
        counts: dict[str, int] = {}
        for i, (lf, t) in enumerate(zip(leaves, types)):
            counts[t] = counts.get(t, 0) + 1
            nm = ROOM_NAMES[t] + (f" {counts[t]}" if prog.count(t) > 1 else "")
            rooms.append(Room(id=i, type=t, rect=[float(v) for v in lf], name=nm))
        return rooms

    def _doors(self, rooms: list[Room]) -> list[Door] | None:
        rng, cfg = self.rng, self.cfg
        eps = 1e-6
        adj = []  # (i, j, axis, line, lo, hi)
        for i in range(len(rooms)):
            for j in range(i + 1, len(rooms)):
                a, b = rooms[i].rect, rooms[j].rect
                for (p, q) in ((a, b), (b, a)):
                    if abs(p[2] - q[0]) < eps:  # p left of q: wall along y at x = p[2]
                        lo, hi = max(p[1], q[1]), min(p[3], q[3])
                        if hi - lo > eps:
                            adj.append((i, j, "y", p[2], lo, hi))
                    if abs(p[3] - q[1]) < eps:  # p below q: wall along x at y = p[3]
                        lo, hi = max(p[0], q[0]), min(p[2], q[2])
                        if hi - lo > eps:
                            adj.append((i, j, "x", p[3], lo, hi))
        margin = 0.3
        usable = [e for e in adj if e[5] - e[4] >= cfg.door_width[0] + 2 * margin]
        n = len(rooms)
        types = [r.type for r in rooms]
        start = types.index("living") if "living" in types else types.index("studio")
        weight = {}
        for e in usable:
            w = rng.random()
            if "bathroom" in (types[e[0]], types[e[1]]):
                w += 5.0
            if start in (e[0], e[1]):
                w -= 0.5
            weight[id(e)] = w
        in_tree = {start}
        tree = []
        while len(in_tree) < n:
            cands = [e for e in usable if (e[0] in in_tree) != (e[1] in in_tree)]
            if not cands:
                return None
            e = min(cands, key=lambda e: weight[id(e)])
            tree.append(e)
            in_tree |= {e[0], e[1]}
        extra = [e for e in usable if e not in tree and "bathroom" not in (types[e[0]], types[e[1]])
                 and not any((t[0], t[1]) == (e[0], e[1]) for t in tree) and rng.random() < 0.3]
        doors = []
        for k, (i, j, axis, line, lo, hi) in enumerate(tree + extra):
            open_plan = {types[i], types[j]} == {"living", "kitchen"} and rng.random() < 0.6
            wmax = min((2.4 if open_plan else cfg.door_width[1]), hi - lo - 2 * margin)
            wmin = min(cfg.door_width[0] if not open_plan else 1.3, wmax)
            width = round(wmin + (wmax - wmin) * rng.random(), 3)
            c = lo + margin + width / 2 + (hi - lo - 2 * margin - width) * rng.random()
            center = [c, line] if axis == "x" else [line, c]
            doors.append(Door(id=k, rooms=[i, j], center=center, width=width, height=cfg.door_height, axis=axis))
        return doors

    # ----------------------------------------------------------------------------------- sides
    def sides(self) -> list[_Side]:
        out = []
        fx0, fy0, fx1, fy1 = self.footprint
        eps = 1e-4
        for r in self.rooms:
            x0, y0, x1, y1 = r.rect
            for name, a, b, inward, ext in (
                ("x0", (x0, y0), (x0, y1), (1, 0), abs(x0 - fx0) < eps),
                ("x1", (x1, y1), (x1, y0), (-1, 0), abs(x1 - fx1) < eps),
                ("y0", (x1, y0), (x0, y0), (0, 1), abs(y0 - fy0) < eps),
                ("y1", (x0, y1), (x1, y1), (0, -1), abs(y1 - fy1) < eps),
            ):
                s = _Side(r.id, name, np.array(a, float), np.array(b, float), np.array(inward, float), ext)
                for d in self.doors:
                    if r.id not in d.rooms:
                        continue
                    on_line = (d.axis == "y" and name in ("x0", "x1") and abs(d.center[0] - a[0]) < eps) or \
                              (d.axis == "x" and name in ("y0", "y1") and abs(d.center[1] - a[1]) < eps)
                    if on_line:
                        along = float((np.array(d.center) - s.a) @ s.dir)
                        if -eps <= along <= s.length + eps:
                            s.doors.append((along, d.width))
                out.append(s)
        self._sides = out
        return out

    # ------------------------------------------------------------------------------- structure
    def structure(self, sb: MeshBuilder) -> None:
        rng, cfg = self.rng, self.cfg
        t2 = cfg.wall_thickness / 2
        H = self.height
        trim = Material("plain", hsv(0.1, 0.05, 0.93), hsv(0.1, 0.05, 0.9), 0.5, seed=int(rng.integers(1 << 30)), name="trim")
        if rng.random() < 0.3:
            trim = wood_material(rng, tone="oak")
        ceil_mat = Material("plain", hsv(0.1, 0.03, 0.95), hsv(0.1, 0.03, 0.95), 0.8, seed=int(rng.integers(1 << 30)), name="ceiling")
        self.wall_mats = {}
        for r in self.rooms:
            x0, y0, x1, y1 = r.rect
            if r.type == "bathroom":
                floor = Material("tiles", hsv(rng.random(), 0.15 * rng.random(), 0.55 + 0.4 * rng.random()), hsv(0.1, 0.05, 0.6),
                                 scale=0.15 + 0.2 * rng.random(), p1=0.006, p2=0.15, seed=int(rng.integers(1 << 30)), name="floor tiles")
                wall = Material("tiles", hsv(rng.random(), 0.2 * rng.random(), 0.7 + 0.28 * rng.random()), hsv(0.1, 0.03, 0.85),
                                scale=0.1 + 0.15 * rng.random(), p1=0.004, p2=0.08, seed=int(rng.integers(1 << 30)), name="wall tiles")
            elif r.type == "kitchen":
                floor = Material("tiles" if rng.random() < 0.6 else "checker", hsv(rng.random(), 0.2 * rng.random(), 0.5 + 0.4 * rng.random()),
                                 hsv(rng.random(), 0.2, 0.3 + 0.3 * rng.random()), scale=0.3 + 0.2 * rng.random(), p1=0.008, p2=0.2,
                                 seed=int(rng.integers(1 << 30)), name="kitchen floor")
                wall = plain_material(rng, hsv(rng.random(), 0.15 * rng.random(), 0.75 + 0.2 * rng.random()), "paint")
            else:
                if rng.random() < 0.7:
                    floor = wood_material(rng, planks=0.12 + 0.1 * rng.random())
                else:
                    floor = Material("carpet", hsv(rng.random(), 0.1 + 0.3 * rng.random(), 0.3 + 0.4 * rng.random()),
                                     hsv(rng.random(), 0.2, 0.3), scale=0.2, seed=int(rng.integers(1 << 30)), name="carpet")
                wall = plain_material(rng, hsv(rng.random(), 0.25 * rng.random(), 0.65 + 0.3 * rng.random()), "paint")
                if rng.random() < 0.25:
                    wall = Material("stripes", wall.color_a, hsv(rng.random(), 0.3, 0.6 + 0.3 * rng.random()), 0.08 + 0.2 * rng.random(),
                                    p1=0.5, p2=math.pi / 2, seed=int(rng.integers(1 << 30)), name="wallpaper")
            self.wall_mats[r.id] = wall
            sb.box((x1 - x0, y1 - y0, 0.05), ((x0 + x1) / 2, (y0 + y1) / 2, -0.025), floor, semantic=semantic_id("floor"))
            sb.box((x1 - x0, y1 - y0, 0.05), ((x0 + x1) / 2, (y0 + y1) / 2, H + 0.025), ceil_mat, semantic=semantic_id("ceiling"))
        accent_done = set()
        for s in self._sides:
            wall = self.wall_mats[s.room]
            room = self.rooms[s.room]
            if room.type in ("living", "studio", "bedroom") and s.room not in accent_done and self.rng.random() < 0.2 and not s.doors:
                wall = Material("brick", hsv(0.03 + 0.05 * rng.random(), 0.5, 0.4 + 0.3 * rng.random()), hsv(0.1, 0.05, 0.75), 0.075,
                                p1=0.012, seed=int(rng.integers(1 << 30)), name="brick")
                accent_done.add(s.room)
            L = s.length
            cuts = sorted((c - w / 2, c + w / 2) for c, w in s.doors)
            pieces, prev = [], 0.0
            for lo, hi in cuts:
                pieces.append((prev, lo))
                prev = hi
            pieces.append((prev, L))
            for lo, hi in pieces:
                if hi - lo < 1e-3:
                    continue
                self._slab(sb, s, lo, hi, 0.0, H, t2, wall, semantic_id("wall"))
                self._slab(sb, s, lo, hi, 0.0, 0.08, 0.015, trim, semantic_id("baseboard"), offset=t2)
            for lo, hi in cuts:
                self._slab(sb, s, lo, hi, cfg.door_height, H, t2, wall, semantic_id("wall"))
                # casing around the opening, 1.5 cm proud of the wall
                self._slab(sb, s, lo - 0.06, lo, 0.0, cfg.door_height + 0.06, 0.015, trim, semantic_id("door frame"), offset=t2)
                self._slab(sb, s, hi, hi + 0.06, 0.0, cfg.door_height + 0.06, 0.015, trim, semantic_id("door frame"), offset=t2)
                self._slab(sb, s, lo, hi, cfg.door_height, cfg.door_height + 0.06, 0.015, trim, semantic_id("door frame"), offset=t2)

    def _slab(self, sb: MeshBuilder, s: _Side, lo: float, hi: float, z0: float, z1: float, thick: float, mat, sem: int,
              offset: float = 0.0) -> None:
        """A box along side ``s`` from ``lo`` to ``hi`` (m along it), ``thick`` into the room starting
        ``offset`` from the wall centre line."""
        if hi - lo <= 1e-4 or z1 - z0 <= 1e-4:
            return
        mid = s.a + s.dir * (lo + hi) / 2 + s.inward * (offset + thick / 2)
        yaw = math.atan2(s.dir[1], s.dir[0])
        sb.box((hi - lo, thick, z1 - z0), (mid[0], mid[1], (z0 + z1) / 2), mat, R=rot_z(yaw), semantic=sem)

    # ---------------------------------------------------------------------------------- decor
    def decor(self, sb: MeshBuilder) -> None:
        rng, cfg = self.rng, self.cfg
        t2 = cfg.wall_thickness / 2
        H = self.height
        frame_mat = Material("plain", hsv(0, 0, 0.9), hsv(0, 0, 0.9), 0.5, seed=int(rng.integers(1 << 30)), name="window frame")
        for s in self._sides:
            s.openings = []
        for s in self._sides:
            room = self.rooms[s.room]
            if s.exterior and s.length > 1.6:
                nwin = int(rng.integers(0, 2 if room.type == "bathroom" else 3))
                for _ in range(nwin):
                    w = min(s.length - 0.8, 0.6 + 1.0 * rng.random()) if room.type != "bathroom" else 0.6
                    c = self._free_spot(s, w, 0.35)
                    if c is None:
                        continue
                    z0 = 0.9 if room.type != "bathroom" else 1.4
                    z1 = min(H - 0.3, 2.1)
                    sky = Material("print", hsv(0.58, 0.35, 0.95), hsv(0.3, 0.45, 0.55), scale=1.2, seed=int(rng.integers(1 << 30)),
                                   shading=0.0, name="window view")
                    self._slab(sb, s, c - w / 2, c + w / 2, z0, z1, 0.01, sky, semantic_id("window"), offset=t2)
                    for lo, hi, za, zb in ((c - w / 2 - 0.05, c - w / 2, z0 - 0.05, z1 + 0.05), (c + w / 2, c + w / 2 + 0.05, z0 - 0.05, z1 + 0.05),
                                           (c - w / 2, c + w / 2, z0 - 0.05, z0), (c - w / 2, c + w / 2, z1, z1 + 0.05), (c - 0.02, c + 0.02, z0, z1)):
                        self._slab(sb, s, lo, hi, za, zb, 0.03, frame_mat, semantic_id("window"), offset=t2)
                    s.openings.append((c, w + 0.1))
            if s.length > 1.2 and rng.random() < 0.45:
                w = 0.3 + 0.6 * rng.random()
                c = self._free_spot(s, w, 0.3)
                if c is not None:
                    hgt = w * (0.6 + 0.8 * rng.random())
                    zc = 1.35 + 0.3 * rng.random()
                    art = pattern_material(rng, ("print", "print", "stripes", "checker"))
                    art = Material(art.kind, art.color_a, art.color_b, scale=max(0.08, w * 0.4) if art.kind == "print" else art.scale,
                                   p1=art.p1, p2=art.p2, seed=art.seed, shading=0.5, name="picture")
                    fm = wood_material(rng) if rng.random() < 0.5 else Material("plain", hsv(0, 0, 0.1), hsv(0, 0, 0.1), 0.5, name="picture frame")
                    self._slab(sb, s, c - w / 2 - 0.03, c + w / 2 + 0.03, zc - hgt / 2 - 0.03, zc + hgt / 2 + 0.03, 0.02, fm, semantic_id("picture"), offset=t2)
                    self._slab(sb, s, c - w / 2, c + w / 2, zc - hgt / 2, zc + hgt / 2, 0.005, art, semantic_id("picture"), offset=t2 + 0.02)
                    s.openings.append((c, w + 0.1))
        for r in self.rooms:
            x0, y0, x1, y1 = r.rect
            lamp = Material("plain", (1.0, 0.98, 0.9), (1.0, 0.98, 0.9), 0.5, shading=0.0, name="ceiling light")
            sb.cylinder(0.12 + 0.1 * rng.random(), 0.05, ((x0 + x1) / 2, (y0 + y1) / 2, H - 0.05), lamp, segments=16,
                        semantic=semantic_id("ceiling light"))
            if r.type in ("living", "studio", "bedroom", "office") and rng.random() < 0.7:
                w = min(x1 - x0 - 1.0, 1.4 + 1.2 * rng.random())
                d = min(y1 - y0 - 1.0, 1.0 + 1.0 * rng.random())
                if w > 0.8 and d > 0.8:
                    cx = (x0 + x1) / 2 + (x1 - x0 - w - 0.6) * (rng.random() - 0.5) * 0.5
                    cy = (y0 + y1) / 2 + (y1 - y0 - d - 0.6) * (rng.random() - 0.5) * 0.5
                    rug = pattern_material(rng, ("stripes", "checker", "print", "dots")) if rng.random() < 0.6 else \
                        Material("carpet", hsv(rng.random(), 0.4, 0.5), hsv(rng.random(), 0.4, 0.3), 0.15, seed=int(rng.integers(1 << 30)))
                    sb.box((w, d, 0.008), (cx, cy, 0.004), rug, R=rot_z(float(rng.choice([0.0, math.pi / 2]))), semantic=semantic_id("rug"))

    def _free_spot(self, s: _Side, w: float, margin: float) -> float | None:
        busy = [(c - ww / 2, c + ww / 2) for c, ww in s.doors + s.openings]
        for _ in range(12):
            c = margin + w / 2 + (s.length - 2 * margin - w) * self.rng.random()
            if s.length - 2 * margin - w < 0:
                return None
            if all(c + w / 2 + 0.15 < lo or c - w / 2 - 0.15 > hi for lo, hi in busy):
                return c
        return None

    # -------------------------------------------------------------------------------- placement
    def init_occupancy(self) -> None:
        fx0, fy0, fx1, fy1 = self.footprint
        occ = _Occupancy(fx0, fy0, fx1, fy1)
        t2 = self.cfg.wall_thickness / 2
        for r in self.rooms:
            x0, y0, x1, y1 = r.rect
            m = occ.rect_mask(x0 + t2, y0 + t2, x1 - t2, y1 - t2)
            occ.room[m] = r.id
        for s in self._sides:
            cuts = sorted((c - w / 2, c + w / 2) for c, w in s.doors)
            pieces, prev = [], 0.0
            for lo, hi in cuts:
                pieces.append((prev, lo))
                prev = hi
            pieces.append((prev, s.length))
            for lo, hi in pieces:
                if hi - lo < 1e-3:
                    continue
                p0 = s.a + s.dir * lo
                p1 = s.a + s.dir * hi
                q = s.inward * (t2 + 0.02)
                occ.occ |= occ.poly_mask(np.array([p0 - s.inward * 0.02, p1 - s.inward * 0.02, p1 + q, p0 + q])).astype(np.uint8)
        self.door_points = []
        for d in self.doors:
            c = np.array(d.center)
            nrm = np.array([0.0, 1.0]) if d.axis == "x" else np.array([1.0, 0.0])
            along = np.array([1.0, 0.0]) if d.axis == "x" else np.array([0.0, 1.0])
            for sgn in (1, -1):
                self.door_points.append(c + sgn * nrm * 0.45)
                p = [c - along * (d.width / 2 + 0.1), c + along * (d.width / 2 + 0.1),
                     c + along * (d.width / 2 + 0.1) + sgn * nrm * 0.85, c - along * (d.width / 2 + 0.1) + sgn * nrm * 0.85]
                occ.keep |= occ.poly_mask(np.array(p)).astype(np.uint8)
        self.occ = occ

    def _connected(self, extra: np.ndarray | None, room_id: int) -> bool:
        from scipy import ndimage

        occ = self.occ
        occ_all = occ.occ.astype(bool)
        if extra is not None:
            occ_all = occ_all | extra
        walk = ~(occ_all | (occ.room < 0))
        # open the doorways themselves (they lie between the room interiors)
        for d in self.doors:
            c = np.array(d.center)
            along = np.array([1.0, 0.0]) if d.axis == "x" else np.array([0.0, 1.0])
            nrm = np.array([0.0, 1.0]) if d.axis == "x" else np.array([1.0, 0.0])
            w = d.width / 2 - 0.05
            rect = np.array([c - along * w - nrm * 0.3, c + along * w - nrm * 0.3, c + along * w + nrm * 0.3, c - along * w + nrm * 0.3])
            walk |= occ.poly_mask(rect) & ~occ_all
        r_cells = (self.cfg.robot_radius + 0.05) / occ.cell
        dist = ndimage.distance_transform_edt(walk)
        free = dist > r_cells
        lab, _ = ndimage.label(free, structure=np.ones((3, 3), bool))
        labels = set()
        for p in self.door_points:
            r, c = occ.cell_of(*p)
            if not (0 <= r < occ.H and 0 <= c < occ.W):
                return False
            win = lab[max(0, r - 1):r + 2, max(0, c - 1):c + 2]
            vals = set(win[win > 0].ravel().tolist())
            if not vals:
                return False
            labels.add(min(vals))
        if len(labels) > 1:
            return False
        if not labels:  # a single room without doors: use its largest component
            return True
        main = labels.pop()
        in_room = occ.room == room_id
        room_free = free & in_room
        if room_free.sum() == 0:
            return False
        return (lab[room_free] == main).mean() >= 0.6

    def try_place(self, category: str, model: dict, room: Room, *, mode: str = "wall", yaw: float | None = None,
                  at: tuple[float, float] | None = None, clearance: float = 0.05, tries: int = 30,
                  side_filter=None, check_nav: bool = True, group: list | None = None, commit: bool = True) -> _Item | None:
        """Place one item (or a group: [(model, dx, dy, dyaw), ...] relative to the first) in ``room``."""
        rng = self.rng
        b = F.build(model)
        lo, hi = b.bounds()
        bounds = (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))
        sides = [s for s in self._sides if s.room == room.id]
        if side_filter is not None:
            sides = [s for s in sides if side_filter(s)]
        t2 = self.cfg.wall_thickness / 2
        built: dict[int, tuple] = {}  # group members' geometry, built once (members share models)
        for _ in range(tries):
            if at is not None:
                x, y = at
                yw = yaw if yaw is not None else 0.0
            elif mode == "wall":
                if not sides:
                    return None
                lens = np.array([s.length for s in sides])
                s = sides[int(rng.choice(len(sides), p=lens / lens.sum()))]
                yw = math.atan2(s.inward[1], s.inward[0])  # front faces into the room
                wid = bounds[3] - bounds[2]
                span = s.length - wid - 2 * (t2 + 0.05)
                if span <= 0:
                    continue
                along = t2 + 0.05 + wid / 2 + span * rng.random()
                # local y of the centre of the footprint -> shift along
                ycen = 0.5 * (bounds[2] + bounds[3])
                back = t2 + 0.02 + 0.015 - bounds[0]  # back of footprint touches the baseboard
                p = s.a + s.dir * along + s.inward * back
                # the local +y axis after rotation by yw: (-sin, cos)
                ly = np.array([-math.sin(yw), math.cos(yw)])
                # keep the footprint centred along the side regardless of its local y offset
                p = p - ly * ycen
                x, y = float(p[0]), float(p[1])
            else:  # free
                x0, y0, x1, y1 = room.rect
                x = x0 + 0.3 + (x1 - x0 - 0.6) * rng.random()
                y = y0 + 0.3 + (y1 - y0 - 0.6) * rng.random()
                yw = yaw if yaw is not None else float(rng.choice([0.0, math.pi / 2, math.pi, -math.pi / 2]) + 0.15 * rng.standard_normal())
            placements = [(category, model, b, bounds, x, y, yw)]
            if group:
                R = rot_z(yw)[:2, :2]
                for (gcat, gmodel, dx, dy, dyaw) in group:
                    if id(gmodel) not in built:
                        gb = F.build(gmodel)
                        built[id(gmodel)] = (gb, gb.bounds())
                    gb, (glo, ghi) = built[id(gmodel)]
                    gp = np.array([x, y]) + R @ np.array([dx, dy])
                    placements.append((gcat, gmodel, gb, (float(glo[0]), float(ghi[0]), float(glo[1]), float(ghi[1])), float(gp[0]), float(gp[1]), yw + dyaw))
            union = np.zeros_like(self.occ.occ, dtype=bool)
            ok = True
            kept = []
            for k, (cat, mdl, bb, bd, px, py, pyaw) in enumerate(placements):
                core = self.occ.poly_mask(_rect_poly(*bd, px, py, pyaw, grow=-0.06))
                grown = self.occ.poly_mask(_rect_poly(*bd, px, py, pyaw, grow=clearance if k == 0 else 0.0))
                inside = (self.occ.room[core] == room.id).all()
                clash = (self.occ.occ.astype(bool) & core).any() or ((self.occ.furn | self.occ.keep).astype(bool) & grown).any()
                if not inside or clash:
                    if k == 0:
                        ok = False
                        break
                    continue  # drop a group member that does not fit
                kept.append((cat, mdl, bb, bd, px, py, pyaw))
                union |= self.occ.poly_mask(_rect_poly(*bd, px, py, pyaw))
            if not ok:
                continue
            if check_nav and not self._connected(union, room.id):
                continue
            if commit:
                self.occ.occ |= union.astype(np.uint8)
                self.occ.furn |= union.astype(np.uint8)
            first = None
            for cat, mdl, bb, bd, px, py, pyaw in kept:
                it = _Item(cat, mdl, bb, px, py, pyaw, 0.0, room.id, bd, footprint=commit)
                self.items.append(it)
                first = first or it
            return first
        return None

    def put_on(self, category: str, model: dict, base: _Item, dx: float = 0.0, dy: float = 0.0, dyaw: float = 0.0) -> _Item:
        """Place an item on top of another (TV on a stand, lamp on a nightstand)."""
        top = float(base.builder.bounds()[1][2])
        b = F.build(model)
        lo, hi = b.bounds()
        R = rot_z(base.yaw)[:2, :2]
        p = np.array([base.x, base.y]) + R @ np.array([dx, dy])
        it = _Item(category, model, b, float(p[0]), float(p[1]), base.yaw + dyaw, top, base.room,
                   (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])), footprint=False)
        self.items.append(it)
        return it

    # ----------------------------------------------------------------------------- room programs
    def furnish(self) -> None:
        order = sorted(self.rooms, key=lambda r: {"studio": 0, "living": 0, "kitchen": 1, "bedroom": 2, "office": 3, "bathroom": 4}[r.type])
        for r in order:
            getattr(self, f"_furnish_{r.type}")(r)
        # chairs are the most common goal category of real homes: a home without one gets a small
        # dining set (or at least a chair) in its largest living space
        living = sorted((r for r in self.rooms if r.type != "bathroom"), key=lambda r: -r.area)
        for r in living:
            if any(it.category == "chair" for it in self.items):
                break
            self._dining(r, max_chairs=2)
            if not any(it.category == "chair" for it in self.items):
                spare = self.model("chair", self._pick(SPARE_CHAIRS))
                if self.try_place("chair", spare, r, mode="wall") is None:
                    self.try_place("chair", spare, r, mode="free")

    def _extras(self, room: Room, n_plants: tuple[int, int], n_other: int, others=("shelf", "lamp", "cabinet")) -> None:
        rng, c = self.rng, self.cfg.clutter
        np_ = int(rng.integers(n_plants[0], n_plants[1] + 1) * min(1.5, c) + 0.5) if c > 0 else 0
        for _ in range(np_):
            self.try_place("potted plant", self.model("potted plant", fresh=0.35), room, mode="wall" if rng.random() < 0.7 else "free", clearance=0.03)
        for _ in range(int(round(n_other * c))):
            cat = others[int(rng.integers(0, len(others)))]
            kind = {"lamp": "floor", "cabinet": None, "shelf": None}.get(cat)
            if cat == "cabinet":
                kind = str(rng.choice(["dresser", "sideboard", "nightstand"]))
            self.try_place(cat, self.model(cat, kind), room, mode="wall")

    def _couch_tv(self, room: Room) -> None:
        rng = self.rng
        couch = self.try_place("couch", self.model("couch"), room, mode="wall", clearance=0.1)
        if couch is None:
            couch = self.try_place("couch", self.model("couch", "loveseat"), room, mode="wall", clearance=0.05)
        if couch is not None:
            fwd = np.array([math.cos(couch.yaw), math.sin(couch.yaw)])
            tbl = self.model("table", "coffee")
            gap = couch.bounds[1] + 0.45 + tbl["depth"] / 2
            p = np.array([couch.x, couch.y]) + fwd * gap
            ct = self.try_place("table", tbl, room, at=(float(p[0]), float(p[1])), yaw=couch.yaw, tries=1, clearance=0.0)
            # TV facing the couch: on the wall its front looks at
            def facing(s: _Side) -> bool:
                return float(s.inward @ fwd) < -0.9
            tvm = self.model("tv", "wall" if rng.random() < 0.35 else "stand")
            stand = self.try_place("cabinet", self.model("cabinet", "tv_stand"), room, mode="wall", side_filter=facing)
            if stand is None:
                stand = self.try_place("cabinet", self.model("cabinet", "tv_stand"), room, mode="wall")
            if stand is not None:
                if tvm["kind"] == "wall":
                    self.mount_above(tvm, stand)
                else:
                    self.put_on("tv", tvm, stand, dx=-0.05)
            elif tvm["kind"] == "wall":
                self.try_place("tv", tvm, room, mode="wall", side_filter=facing, clearance=0.0, commit=False, check_nav=False)
            ends = [1.0, -1.0]
            for _ in range(int(rng.integers(0, 3))):
                chair = self.model("chair", self._pick(LIVING_CHAIRS))
                placed = None
                while ct is not None and ends and placed is None:  # at an end of the coffee table, facing it
                    e = ends.pop(0)
                    side = np.array([-math.sin(ct.yaw), math.cos(ct.yaw)])
                    q = np.array([ct.x, ct.y]) + side * e * (ct.bounds[3] + chair["seat_d"] / 2 + 0.35)
                    placed = self.try_place("chair", chair, room, at=(float(q[0]), float(q[1])), yaw=ct.yaw - e * math.pi / 2,
                                            tries=1, clearance=0.05)
                if placed is None:
                    self.try_place("chair", chair, room, mode="wall", clearance=0.1)
        if rng.random() < 0.6:
            st = self.try_place("table", self.model("table", "side"), room, mode="wall")
            if st is not None and rng.random() < 0.6:
                self.put_on("lamp", self.model("lamp", "table"), st)

    def mount_above(self, tv_model: dict, base: _Item) -> _Item:
        """A wall TV on the wall behind ``base`` (a stand against a wall), clear of its top."""
        b = F.build(tv_model)
        lo, hi = b.bounds()
        top = float(base.builder.bounds()[1][2])
        z = max(0.0, top + 0.12 - float(lo[2]))
        dx = base.bounds[0] - 0.035 - float(lo[0]) + 0.005
        R = rot_z(base.yaw)[:2, :2]
        p = np.array([base.x, base.y]) + R @ np.array([dx, 0.5 * (base.bounds[2] + base.bounds[3])])
        it = _Item("tv", tv_model, b, float(p[0]), float(p[1]), base.yaw, z, base.room,
                   (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])), footprint=False)
        self.items.append(it)
        return it

    def _pick(self, shares: dict[str, float]) -> str:
        """A kind drawn with the given shares."""
        kinds = list(shares)
        p = np.array([shares[k] for k in kinds], dtype=np.float64)
        return kinds[int(self.rng.choice(len(kinds), p=p / p.sum()))]

    def _dining(self, room: Room, max_chairs: int = 6) -> None:
        """A dining set: a table with a group of equal chairs (sometimes two colours of one model);
        a smaller table with fewer chairs when the first does not fit."""
        rng = self.rng
        tm = self.model("table", "dining")
        chair = self.model("chair", self._pick(DINING_CHAIRS))
        alt = F.vary_model(chair, rng, "colour") if rng.random() < 0.3 else chair
        yaw = float(rng.choice([0.0, math.pi / 2]))
        if self._dining_set(room, tm, chair, alt, max_chairs, yaw) is None:
            small = dict(tm, width=float(max(0.8, 0.6 * tm["width"])), depth=float(max(0.7, 0.85 * tm["depth"])))
            if self._dining_set(room, small, chair, alt, min(4, max_chairs), yaw + math.pi / 2) is None:
                # a small table against a wall; the chairs that would stand in the wall are dropped
                self._dining_set(room, small, chair, alt, min(4, max_chairs), None)

    def _dining_set(self, room: Room, tm: dict, chair: dict, alt: dict, max_chairs: int, yaw: float | None) -> _Item | None:
        """Place the table ``tm`` with its chairs (free in the room at ``yaw``, or against a wall
        when ``yaw`` is None)."""
        rng = self.rng
        cd = chair["seat_d"]
        group = []
        if tm["round"]:
            r = 0.5 * max(tm["depth"], min(tm["width"], 1.2))
            n = min(max_chairs, int(rng.integers(2, 5)))
            for k in range(n):
                a = 2 * math.pi * k / n
                d = r + cd / 2 - 0.08
                group.append(("chair", alt if k % 2 else chair, d * math.cos(a), d * math.sin(a), a + math.pi))
        else:
            per = max(1, int(tm["width"] // 0.6))
            ys = np.linspace(-tm["width"] / 2 + tm["width"] / (2 * per), tm["width"] / 2 - tm["width"] / (2 * per), per)
            k = 0
            for side in (1, -1):
                for yy in ys:
                    if len(group) >= max_chairs:
                        break
                    d = tm["depth"] / 2 + cd / 2 - 0.08
                    group.append(("chair", alt if k % 2 else chair, side * d, float(yy), math.pi if side > 0 else 0.0))
                    k += 1
            for side in (1, -1):  # chairs at the ends of the table, facing along it
                if len(group) < max_chairs and (per == 1 or yaw is None):
                    d = tm["width"] / 2 + cd / 2 - 0.08
                    group.append(("chair", chair, 0.0, side * d, -side * math.pi / 2))
        if yaw is None:
            return self.try_place("table", tm, room, mode="wall", clearance=0.05, group=group, tries=30)
        return self.try_place("table", tm, room, mode="free", clearance=0.05, group=group, yaw=yaw, tries=40)

    def _bed(self, room: Room) -> None:
        rng = self.rng
        kinds = ["double", "queen", "single"] if room.area > 10 else ["single", "double"]
        bed = None
        for kind in kinds:
            bed = self.try_place("bed", self.model("bed", kind), room, mode="wall", clearance=0.1, tries=40)
            if bed is not None:
                break
        if bed is None:
            return
        ns = self.model("cabinet", "nightstand")
        lamp_model = self.model("lamp", "table")
        W = bed.bounds[3] - bed.bounds[2]
        for sgn in (1, -1):
            if rng.random() < 0.85:
                d = ns["depth"]
                dx = bed.bounds[0] + d / 2 + 0.02
                dy = sgn * (W / 2 + ns["width"] / 2 + 0.06)
                R = rot_z(bed.yaw)[:2, :2]
                p = np.array([bed.x, bed.y]) + R @ np.array([dx, dy])
                it = self.try_place("cabinet", ns, room, at=(float(p[0]), float(p[1])), yaw=bed.yaw, tries=1, clearance=0.0)
                if it is not None and rng.random() < 0.7:
                    self.put_on("lamp", F.vary_model(lamp_model, rng, ""), it)

    # room types
    def _furnish_living(self, room: Room) -> None:
        self._couch_tv(room)
        if not any(r.type == "kitchen" for r in self.rooms) and self.rng.random() < 0.65:
            self._dining(room, max_chairs=4)  # a living-dining room
        if not any(r.type == "office" for r in self.rooms) and self.rng.random() < 0.25:
            self._desk(room)  # a home-office corner
        self._extras(room, (1, 3), 2, ("shelf", "lamp", "cabinet", "shelf"))

    def _furnish_studio(self, room: Room) -> None:
        self._bed(room)
        self._couch_tv(room)
        if self.rng.random() < 0.85:
            self._dining(room, max_chairs=4)
        self._extras(room, (1, 2), 1, ("shelf", "lamp"))

    def _furnish_kitchen(self, room: Room) -> None:
        rng = self.rng
        for _ in range(int(rng.integers(1, 3))):
            self.try_place("cabinet", self.model("cabinet", "kitchen"), room, mode="wall")
        self._dining(room)
        self._extras(room, (0, 2), 1, ("shelf", "cabinet"))

    def _furnish_bedroom(self, room: Room) -> None:
        rng = self.rng
        self._bed(room)
        if rng.random() < 0.6:
            dr = self.try_place("cabinet", self.model("cabinet", "dresser" if rng.random() < 0.6 else "wardrobe"), room, mode="wall")
            if dr is not None and dr.model["kind"] == "dresser" and rng.random() < 0.5:
                self.put_on("tv", self.model("tv", "stand"), dr)
        if rng.random() < 0.4:
            self._desk(room)
        if rng.random() < 0.5:
            self.try_place("chair", self.model("chair", self._pick(BEDROOM_CHAIRS)), room, mode="wall")
        self._extras(room, (0, 2), 1, ("shelf", "lamp"))

    def _desk(self, room: Room) -> _Item | None:
        """A desk against a wall with a monitor, and an office chair pulled up to it (placed as a
        group, so that the chair's base may reach under the desk as real ones do)."""
        dm = self.model("table", "desk")
        chair = self.model("chair", "office")
        dx = dm["depth"] / 2 + chair["seat_d"] / 2 - 0.05
        desk = self.try_place("table", dm, room, mode="wall", clearance=0.05, group=[("chair", chair, dx, 0.0, math.pi)])
        if desk is not None:
            self.put_on("tv", self.model("tv", "monitor"), desk, dx=desk.bounds[0] + 0.18)
        return desk

    def _furnish_office(self, room: Room) -> None:
        rng = self.rng
        self._desk(room)
        if rng.random() < 0.4:  # a spare chair against a wall
            self.try_place("chair", self.model("chair", self._pick(SPARE_CHAIRS)), room, mode="wall")
        for _ in range(int(rng.integers(1, 3))):
            self.try_place("shelf", self.model("shelf"), room, mode="wall")
        if rng.random() < 0.4:
            self.try_place("couch", self.model("couch", "loveseat"), room, mode="wall")
        self._extras(room, (0, 2), 1, ("lamp", "cabinet"))

    def _furnish_bathroom(self, room: Room) -> None:
        rng = self.rng
        self.try_place("toilet", self.model("toilet"), room, mode="wall", clearance=0.12, tries=60)
        self.try_place("cabinet", self.model("cabinet", "vanity"), room, mode="wall", clearance=0.05)
        if rng.random() < 0.5:
            self.try_place("potted plant", self.model("potted plant"), room, mode="wall")
        if rng.random() < 0.3:
            self.try_place("shelf", self.model("shelf", "low"), room, mode="wall")

    # ------------------------------------------------------------------------------------ build
    def assemble(self, skip: set[int] = frozenset()) -> Scene:
        sb = MeshBuilder(table=self.table)
        srng_state = self.rng.bit_generator.state
        self.structure(sb)
        if self.cfg.decor:
            self.decor(sb)
        self.rng.bit_generator.state = srng_state
        objects = []
        oid = 0
        for k, it in enumerate(self.items):
            if k in skip:
                continue
            oid += 1
            it.oid = oid
            sem = semantic_id(it.category)
            R = rot_z(it.yaw)
            sb.merge(it.builder, R, (it.x, it.y, it.z), instance=oid, semantic=sem)
            V = it.builder.vertices() @ R.T + np.array([it.x, it.y, it.z])
            lo, hi = V.min(0), V.max(0)
            blo, bhi = it.builder.bounds()
            mats = [m.describe() for m in it.builder.table.materials]
            objects.append(SceneObject(
                id=oid, category=it.category, semantic_id=sem, center=((lo + hi) / 2).tolist(), bbox_min=lo.tolist(), bbox_max=hi.tolist(),
                size=(bhi - blo).tolist(), yaw=float(math.atan2(math.sin(it.yaw), math.cos(it.yaw))), room_id=it.room,
                model=f"{it.category}/{it.model.get('kind', '')}", variant=it.model.get("variant", ""), materials=mats,
                description=F.describe(it.model), surface_area=0.0,
            ))
        arr = sb.arrays()
        x0, y0, x1, y1 = self.footprint
        meta = {
            "name": f"home_{self.seed:06d}", "kind": "procedural", "generator": GENERATOR, "seed": self.seed,
            "config": self.cfg.to_dict(), "floor_z": 0.0, "ceiling_z": self.height, "area_m2": round(self.area, 3),
            "footprint": [x0, y0, x1, y1], "n_rooms": len(self.rooms),
        }
        scene = Scene(arr["vertices"], arr["triangles"], arr["vertex_uv"], arr["tri_material"], arr["tri_instance"],
                      arr["tri_semantic"], self.table.materials, objects=objects, rooms=self.rooms, doors=self.doors, meta=meta)
        areas = scene.triangle_areas()
        per = np.bincount(scene.tri_instance, weights=areas, minlength=oid + 1)
        for o in scene.objects:
            o.surface_area = float(per[o.id])
        return scene


def generate_home(seed: int, config: HomeConfig | None = None) -> Scene:
    """A procedural home, deterministic in ``(seed, config)`` (see the module docstring).

    Raises:
        HomeError: no valid layout / navigable home could be made (bad config for the seed).
    """
    cfg = config or HomeConfig()
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise HomeError(f"seed must be a non-negative integer, got {seed!r}")
    hb = _HomeBuilder(int(seed), cfg)
    hb.layout()
    hb.sides()
    hb.init_occupancy()
    hb.furnish()
    skip: set[int] = set()
    for _ in range(6):
        scene = hb.assemble(skip)
        bad = _blocked_doors(scene, hb, cfg.robot_radius)
        if not bad:
            return scene
        # drop the floor item nearest to the first blocked door approach and rebuild
        p = bad[0]
        cands = [(math.hypot(it.x - p[0], it.y - p[1]), k) for k, it in enumerate(hb.items) if k not in skip and it.footprint]
        if not cands:
            break
        skip.add(min(cands)[1])
    raise HomeError(f"seed {seed}: doorways stay blocked for a robot of radius {cfg.robot_radius} m")


def _blocked_doors(scene: Scene, hb: _HomeBuilder, radius: float) -> list[np.ndarray]:
    """Door approach points that are not free, or not connected to the first one."""
    fs = scene.free_space(cell_size=0.05, radius=radius)
    bad, first = [], None
    for p in hb.door_points:
        q = fs.nearest_free(p, max_dist=0.25)
        if q is None:
            bad.append(p)
            continue
        lab = fs.component_of(q)
        if first is None:
            first = lab
        elif lab != first:
            bad.append(p)
    return bad


__all__ = ["HomeConfig", "HomeError", "generate_home", "GENERATOR"]
