"""A scanned mesh (Replica office0, ../shared/data) as a home: goal objects from its geometry and
image-goal episodes on them. These tests need ../shared/data and fail without it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.sim import EpisodeConfig, Scene, SceneError, sample_episodes
from services.sim.scanned import SCAN_CATEGORY, ScanSegmentation, scan_home, segment_objects

MESH = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "replica-office0" / "office0_mesh.ply"


@pytest.fixture(scope="module")
def office0() -> Scene:
    assert MESH.is_file(), f"{MESH} is missing: these tests need ../shared/data beside the repo"
    return scan_home(MESH)


def test_goal_objects_are_floor_standing_components_with_their_own_instance_ids(office0, tmp_path):
    objs = office0.objects
    cfg = ScanSegmentation()
    assert len(objs) >= 3  # the office's table, chairs and sofa-sized pieces
    assert [o.id for o in objs] == list(range(1, len(objs) + 1))
    for o in objs:
        tris = np.nonzero(office0.tri_instance == o.id)[0]
        P = office0.vertices[office0.triangles[tris]].reshape(-1, 3)
        assert len(tris) > 0 and o.category == SCAN_CATEGORY and o.semantic_id == 0
        np.testing.assert_allclose(P.min(0), o.bbox_min, atol=1e-5)
        np.testing.assert_allclose(P.max(0), o.bbox_max, atol=1e-5)
        assert o.bbox_min[2] <= cfg.max_bottom_m  # stands on the floor (z = 0 after alignment)
        assert cfg.min_extent_m <= max(o.size) <= cfg.max_extent_m and o.surface_area >= cfg.min_area_m2
    assert (office0.tri_instance == 0).mean() > 0.5  # walls, floor and ceiling stay unlabelled
    # deterministic: the same file gives the same objects
    again = segment_objects(office0)
    assert [len(t) for t in again] == [int((office0.tri_instance == o.id).sum()) for o in objs]
    back = Scene.load(office0.save(tmp_path / "office0", topdown=False))
    assert [o.to_dict() for o in back.objects] == [o.to_dict() for o in objs]
    np.testing.assert_array_equal(back.tri_instance, office0.tri_instance)


def test_image_goal_episodes_on_the_scan_show_their_object(office0):
    cfg = EpisodeConfig(categories=(SCAN_CATEGORY,), start_distance_range=(1.5, 30.0))
    eps = sample_episodes(office0, 3, seed=1000, config=cfg)
    ids = {str(o.id) for o in office0.objects}
    assert len(eps.episodes) == 3
    for ep in eps.episodes:
        assert ep.goal_object_id in ids and ep.object_category == SCAN_CATEGORY
        assert ep.geodesic_distance >= 1.5
        ig = eps.image_goal_of(ep)
        inst = ig.render(office0, ids=True).instance
        assert (inst == int(ep.goal_object_id)).mean() >= cfg.min_frame_coverage * 0.9  # the goal object is in view
        assert bool(office0.free_space(cell_size=cfg.cell_size).is_free(ep.start_xy))


def test_a_mesh_without_objects_off_the_walls_is_an_error(tmp_path):
    from services.sim.scene import write_ply

    # a closed box room: floor, walls and ceiling only
    V = np.array([[x, y, z] for x in (0, 4) for y in (0, 4) for z in (0, 2.5)], float)
    T = np.array([[0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3], [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],
                  [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6]])
    write_ply(tmp_path / "box.ply", V, T, np.full((len(V), 3), 0.5, np.float32))
    with pytest.raises(SceneError, match="no object"):
        scan_home(tmp_path / "box.ply")
