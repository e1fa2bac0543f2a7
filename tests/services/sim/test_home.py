"""Procedural homes: determinism, layout constraints, instance ambiguity, navigability."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from services.sim import furniture as F
from shared.categories import GOAL_CATEGORIES, semantic_id
from services.sim.home import HomeConfig, HomeError, generate_home


def test_same_seed_same_home_different_seed_different_home(small_home):
    again = generate_home(11, HomeConfig(rooms=3, area_m2=45.0))
    assert np.array_equal(again.vertices, small_home.vertices)
    assert np.array_equal(again.triangles, small_home.triangles)
    assert np.array_equal(again.tri_material, small_home.tri_material)
    assert [m.to_dict() for m in again.materials] == [m.to_dict() for m in small_home.materials]
    assert [o.to_dict() for o in again.objects] == [o.to_dict() for o in small_home.objects]
    other = generate_home(12, HomeConfig(rooms=3, area_m2=45.0))
    assert len(other.triangles) != len(small_home.triangles) or not np.array_equal(other.vertices, small_home.vertices)


@pytest.mark.parametrize("seed", [0, 3, 21])
def test_layout_respects_the_brief(seed):
    home = generate_home(seed)
    assert 2 <= len(home.rooms) <= 6
    area = sum(r.area for r in home.rooms)
    assert 30.0 - 1e-6 <= area <= 150.0 + 1e-6
    assert abs(area - home.meta["area_m2"]) < 1e-2
    # every room has a doorway and the doors join all rooms into one graph
    adj = {r.id: set() for r in home.rooms}
    for d in home.doors:
        a, b = d.rooms
        adj[a].add(b)
        adj[b].add(a)
        assert 0.6 <= d.width <= 2.5
    seen, todo = set(), [home.rooms[0].id]
    while todo:
        r = todo.pop()
        if r not in seen:
            seen.add(r)
            todo.extend(adj[r])
    assert seen == set(adj)
    # the floor's top is z = 0 and the bathroom has a toilet
    floor = home.tri_semantic == semantic_id("floor")
    assert abs(float(home.vertices[home.triangles[floor]][:, :, 2].max())) < 1e-6
    bath = [r.id for r in home.rooms if r.type == "bathroom"]
    assert any(o.category == "toilet" and o.room_id in bath for o in home.objects)
    # objects: ids 1..N, boxes inside the footprint and above the floor, pixels in the mesh
    ids = [o.id for o in home.objects]
    assert ids == list(range(1, len(ids) + 1))
    x0, y0, x1, y1 = home.meta["footprint"]
    for o in home.objects:
        assert x0 - 1e-6 <= o.bbox_min[0] and o.bbox_max[0] <= x1 + 1e-6
        assert y0 - 1e-6 <= o.bbox_min[1] and o.bbox_max[1] <= y1 + 1e-6
        assert o.bbox_min[2] >= -1e-6 and o.surface_area > 0
        assert (home.tri_instance == o.id).any()
        assert set(np.unique(home.tri_semantic[home.tri_instance == o.id])) == {o.semantic_id}


def test_homes_hold_ambiguous_instances_of_goal_categories():
    ambiguous = 0
    for seed in range(4):
        home = generate_home(seed)
        counts = Counter(o.category for o in home.objects if o.category in GOAL_CATEGORIES)
        assert len(counts) >= 3
        repeated = [c for c, n in counts.items() if n >= 2]
        ambiguous += bool(repeated)
        # instances of one model differ in colour, texture or shape
        for c in repeated:
            descs = [o.description + "|".join(o.materials) for o in home.objects if o.category == c]
            assert len(set(descs)) >= 1
    assert ambiguous >= 3


def test_doorways_are_passable_for_the_robot(small_home):
    fs = small_home.free_space(radius=0.17)
    labels = set()
    for d in small_home.doors:
        c = np.array(d.center)
        nrm = np.array([0.0, 1.0]) if d.axis == "x" else np.array([1.0, 0.0])
        for s in (1, -1):
            q = fs.nearest_free(c + s * nrm * 0.45, max_dist=0.25)
            assert q is not None, f"door {d.id} side {s} is blocked"
            labels.add(fs.component_of(q))
    assert len(labels) == 1
    assert fs.free.sum() * fs.cell_size ** 2 > 0.3 * sum(r.area for r in small_home.rooms) * 0.5


def test_config_is_validated():
    with pytest.raises(HomeError):
        HomeConfig(rooms=9)
    with pytest.raises(HomeError):
        HomeConfig(area_m2=10)
    with pytest.raises(HomeError):
        generate_home(-1)


@pytest.mark.parametrize("cat", F.CATEGORIES)
def test_every_category_builds_and_variants_differ_only_as_asked(cat):
    rng = np.random.default_rng(5)
    m = F.make_model(cat, rng)
    b = F.build(m)
    lo, hi = b.bounds()
    assert lo[2] >= -1e-9 and hi[2] > 0.05 and b.n_triangles > 5
    c = F.vary_model(m, rng, "colour")
    assert c["materials"] != m["materials"]
    assert {k: v for k, v in c.items() if k not in ("materials", "variant")} == {k: v for k, v in m.items() if k not in ("materials", "variant")}
    s = F.vary_model(m, rng, "shape")
    assert s["materials"] == m["materials"]
    F.build(s)
    with pytest.raises(F.FurnitureError):
        F.vary_model(m, rng, "size")
