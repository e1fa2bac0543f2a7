"""A scanned mesh (Replica office0, ../shared/data) as a home: goal objects from its geometry and
image-goal episodes on them. These tests need ../shared/data and fail without it."""

from __future__ import annotations

import numpy as np
import pytest

from services.sim import EpisodeConfig, Scene, SceneError, sample_episodes
from services.sim.scanned import SCAN_CATEGORY, ScanSegmentation, scan_home, segment_objects



@pytest.fixture(scope="module")
def office0(shelf) -> Scene:
    return scan_home(shelf("replica-office0/office0_mesh.ply"))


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


def test_a_mesh_without_objects_off_the_walls_is_an_error(box_room_ply):
    with pytest.raises(SceneError, match="no object"):
        scan_home(box_room_ply)
