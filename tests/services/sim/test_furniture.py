"""Chair kinds and other furniture geometry: standing on the floor, realistic sizes, no floating
parts, ids in renders, kind shares in catalogues and homes."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from services.sim import furniture as F
from shared.categories import semantic_id
from services.sim.home import generate_home
from services.sim.mesh import MeshBuilder, rot_z
from services.sim.scene import Scene
from services.sim.textures import Material
from shared.geometry import intrinsics_from_hfov, look_at

# (seat height range, top height range) per kind, metres; tops may exceed the sampled height by the
# thickness of a raked top rail
SIZES = {
    "dining": ((0.43, 0.48), (0.8, 1.0)), "folding": ((0.43, 0.46), (0.78, 0.85)), "shell": ((0.43, 0.46), (0.78, 0.84)),
    "office": ((0.44, 0.52), (0.88, 1.25)), "armchair": ((0.4, 0.46), (0.75, 1.12)), "rocking": ((0.4, 0.46), (0.95, 1.12)),
    "bar": ((0.62, 0.78), (0.84, 1.14)),
}
SEEDS = range(6)


def _scene_of(b: MeshBuilder) -> Scene:
    a = b.arrays()
    return Scene(a["vertices"], a["triangles"], a["vertex_uv"], a["tri_material"], a["tri_instance"], a["tri_semantic"],
                 b.table.materials)


def _parts_connected(b: MeshBuilder, tol: float = 0.01) -> bool:
    """Every part's bounding box touches another's, transitively (nothing floats)."""
    lo, hi = b.part_bounds()
    touch = np.all((lo[:, None] <= hi[None] + tol) & (lo[None] <= hi[:, None] + tol), axis=2)
    seen, todo = {0}, [0]
    while todo:
        i = todo.pop()
        for j in np.flatnonzero(touch[i]):
            if int(j) not in seen:
                seen.add(int(j))
                todo.append(int(j))
    return len(seen) == len(lo)


def test_every_chair_kind_is_known_and_unknown_kinds_fail():
    assert set(SIZES) == set(F.CHAIR_KINDS)
    with pytest.raises(F.FurnitureError):
        F.make_model("chair", np.random.default_rng(0), "throne")
    with pytest.raises(F.FurnitureError):
        F.build({"category": "chair", "kind": "throne", "materials": {}})
    m = F.make_model("chair", np.random.default_rng(0), "dining")
    del m["seat_h"]
    with pytest.raises(F.FurnitureError):
        F.build(m)


@pytest.mark.parametrize("kind", list(F.CHAIR_KINDS))
def test_chairs_stand_on_the_floor_at_realistic_sizes(kind):
    (s_lo, s_hi), (t_lo, t_hi) = SIZES[kind]
    for seed in SEEDS:
        m = F.make_model("chair", np.random.default_rng(seed), kind)
        b = F.build(m)
        lo, hi = b.bounds()
        assert m["kind"] == kind and abs(lo[2]) < 1e-9, (kind, seed, lo)
        # the floor contacts (legs, casters, rockers, plinth) surround the seat's centre: it stands
        V = b.vertices()
        feet = V[V[:, 2] < 0.01][:, :2]
        hull = ConvexHull(feet)
        assert np.max(hull.equations[:, 2]) < -0.05, (kind, seed)  # (0, 0) is >= 5 cm inside the hull
        # the sitting surface is where the model says, in the range of real chairs of the kind
        assert s_lo <= m["seat_h"] <= s_hi
        hit = _scene_of(b).cast_rays(np.array([[0.05, 0.0, 3.0]]), np.array([[0.0, 0.0, -1.0]]))
        assert abs((3.0 - float(hit["t_hit"][0])) - m["seat_h"]) < 0.01, (kind, seed)
        assert t_lo - 0.005 <= hi[2] <= t_hi + 0.02 and abs(hi[2] - m["total_h"]) < 0.03, (kind, seed, hi[2])
        # one piece, and sized like a chair (no part sticks far out)
        assert _parts_connected(b), (kind, seed)
        w, d = hi[1] - lo[1], hi[0] - lo[0]
        assert 0.38 <= w <= 1.0 and 0.38 <= d <= 1.1, (kind, seed, w, d)


@pytest.mark.parametrize("kind", list(F.CHAIR_KINDS))
def test_chair_variants_keep_their_kind_and_build(kind):
    rng = np.random.default_rng(9)
    m = F.make_model("chair", rng, kind)
    for mode in ("colour", "texture", "shape"):
        for _ in range(4):
            v = F.vary_model(m, rng, mode)
            assert v["kind"] == kind and v["variant"] == mode
            if mode == "shape":
                assert v["materials"] == m["materials"]
                assert sum(v[k] != m[k] for k in m if k not in ("variant", "materials")) == 1
            else:
                assert v["materials"] != m["materials"]
            b = F.build(v)
            assert abs(b.bounds()[0][2]) < 1e-9 and _parts_connected(b)
    assert F.describe(m).startswith(kind.replace("_", " "))


def test_generation_is_deterministic_per_seed():
    for kind in F.CHAIR_KINDS:
        a = F.build(F.make_model("chair", np.random.default_rng(4), kind)).arrays()
        b = F.build(F.make_model("chair", np.random.default_rng(4), kind)).arrays()
        assert all(np.array_equal(a[k], b[k]) for k in a)


def test_chair_kind_shares_without_a_kind():
    rng = np.random.default_rng(1)
    counts = Counter(F.make_model("chair", rng)["kind"] for _ in range(400))
    assert set(counts) == set(F.CHAIR_KINDS)
    assert counts["dining"] == max(counts.values())
    assert counts["armchair"] / 400 < 0.25


def test_semantic_and_instance_ids_render_on_every_chair_kind():
    sb = MeshBuilder()
    sb.box((12.0, 6.0, 0.02), (0, 0, -0.01), Material("plain"), semantic=semantic_id("floor"))
    kinds = list(F.CHAIR_KINDS)
    xs = (np.arange(len(kinds)) - (len(kinds) - 1) / 2) * 1.2
    for i, kind in enumerate(kinds):
        b = F.build(F.make_model("chair", np.random.default_rng(i), kind))
        sb.merge(b, rot_z(-math.pi / 2), (xs[i], 0.0, 0.0), instance=i + 1, semantic=semantic_id("chair"))
    scene = _scene_of(sb)
    W, H = 640, 240
    r = scene.render(intrinsics_from_hfov(W, H, 90.0), W, H, look_at([0.0, -4.5, 1.4], [0.0, 0.0, 0.45]))
    for i, kind in enumerate(kinds):
        on = r.instance == i + 1
        assert on.sum() > 150, kind  # visible
        assert np.all(r.semantic[on] == semantic_id("chair")), kind
        assert np.all(np.isfinite(r.depth[on])) and np.all(r.depth[on] > 3.0), kind
    assert set(np.unique(r.semantic)) <= {semantic_id("floor"), semantic_id("chair"), 0}


def test_homes_hold_dining_sets_of_equal_chairs_and_several_kinds():
    kinds = Counter()
    sets = 0
    for seed in (1, 4, 5, 7):
        home = generate_home(seed)
        chairs = [o for o in home.objects if o.category == "chair"]
        kinds.update(o.model for o in chairs)
        per_room = Counter((o.room_id, o.description) for o in chairs)
        sets += any(n >= 2 for n in per_room.values())  # same model twice in one room
        for o in chairs:
            assert o.bbox_min[2] >= -1e-6 and o.bbox_max[2] < 1.3
    assert sets >= 3
    assert len(kinds) >= 3 and kinds["chair/armchair"] < sum(kinds.values()) / 2


def test_bowl_pots_are_open_bowls():
    """The bowl pot is the lower half of an ellipsoid: nothing of it rises above the soil's rim."""
    for seed in range(4):
        m = F.make_model("potted plant", np.random.default_rng(seed))
        m["pot"] = "bowl"
        b = F.build(m)
        a = b.arrays()
        pot = [i for i, mm in enumerate(b.table.materials) if mm.to_dict() == m["materials"]["pot"]]
        z = a["vertices"][a["triangles"][np.isin(a["tri_material"], pot)]][..., 2]
        assert z.max() <= m["pot_h"] + 1e-4 and z.min() >= -1e-6


def test_parts_run_between_their_end_points():
    from services.sim import parts as P

    p0, p1 = np.array([0.1, -0.2, 0.0]), np.array([-0.3, 0.4, 0.9])
    axis = (p1 - p0) / np.linalg.norm(p1 - p0)
    for make in (lambda b: P.rod(b, p0, p1, 0.02, Material("plain")), lambda b: P.bar(b, p0, p1, 0.04, 0.03, Material("plain"))):
        b = MeshBuilder()
        make(b)
        t = (b.vertices() - p0) @ axis  # position along the part
        assert abs(t.min()) < 1e-9 and abs(t.max() - np.linalg.norm(p1 - p0)) < 1e-9
        radial = np.linalg.norm((b.vertices() - p0) - t[:, None] * axis, axis=1)
        assert radial.max() < 0.03  # thin across
    b = MeshBuilder()
    P.sweep(b, [(0.0, 0.0), (0.3, 0.0), (0.4, 0.2)], 0.5, 0.02, Material("plain"))
    lo, hi = b.bounds()
    assert np.allclose([lo[1], hi[1]], [-0.25, 0.25]) and hi[2] > 0.2 and lo[0] < 0.0 < 0.4 < hi[0]
    with pytest.raises(ValueError):
        P.rod(MeshBuilder(), p0, p0, 0.01, Material("plain"))
    with pytest.raises(ValueError):
        P.sweep(MeshBuilder(), [(0.0, 0.0)], 0.5, 0.02, Material("plain"))
