"""Pose refinement by render-and-match: a perturbed pose comes back to the true one."""


import numpy as np
import pytest

from services.localization.config import RefineConfig
from services.localization.refine import (
    centre_surface_point, frustum_subset, refine_pose, visible_gaussians,
)
from shared.geometry import look_at, make_se3, rotation_angle_deg


def _rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


@pytest.mark.parametrize("features", ["flow", "sift"])
def test_refinement_corrects_a_perturbed_pose(sr, features):
    room = sr.make_room(seed=0, step=0.05)
    T = look_at([3.0, 1.2, 1.3], [1.45, 1.25, 0.5])  # looking at the striped box
    goal, _, K = sr.render_view(room.gmap, T, 320, 240, 70.0)
    T0 = make_se3(_rot_z(3.0) @ T[:3, :3], T[:3, 3] + np.array([0.12, -0.08, 0.05]))
    Tr, info = refine_pose(room.gmap, goal, K, T0, RefineConfig(render_long_side=320, iterations=3, features=features))
    e0 = np.linalg.norm(T0[:3, 3] - T[:3, 3])
    e1 = np.linalg.norm(Tr[:3, 3] - T[:3, 3])
    assert info["accepted"] >= 1, info
    assert e1 < 0.3 * e0 and e1 < 0.05, (e0, e1, info)
    assert rotation_angle_deg(Tr[:3, :3], T[:3, :3]) < 1.0


@pytest.mark.parametrize("features", ["flow", "sift", "sift+flow"])
def test_refinement_keeps_the_pose_when_nothing_matches(sr, features):
    room = sr.make_room(seed=0, step=0.1)
    T = look_at([3.0, 2.0, 1.3], [1.0, 2.0, 1.0])
    blank = np.full((120, 160, 3), 127, np.uint8)  # a featureless "goal image"
    K = np.array([[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]])
    Tr, info = refine_pose(room.gmap, blank, K, T, RefineConfig(render_long_side=160, features=features))
    assert np.array_equal(Tr, T) and info["accepted"] == 0


def test_frustum_subset_keeps_what_the_camera_can_see(sr):
    room = sr.make_room(seed=0, step=0.1)
    K = np.array([[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]])
    T = look_at([3.0, 2.0, 1.3], [0.0, 2.0, 1.0])  # toward the x = 0 wall
    ids = frustum_subset(room.gmap, T, K, 160, 120)
    assert 0 < len(ids) < len(room.gmap)
    assert np.all(room.gmap.means[ids, 0] < 3.0 + 1e-6)  # nothing behind the camera


@pytest.mark.parametrize("features", ["flow", "sift"])
def test_refinement_leaves_a_right_pose_where_it_is(sr, features):
    room = sr.make_room(seed=0, step=0.05)
    T = look_at([3.0, 1.2, 1.3], [1.45, 1.25, 0.5])
    goal, _, K = sr.render_view(room.gmap, T, 320, 240, 70.0)
    Tr, info = refine_pose(room.gmap, goal, K, T, RefineConfig(render_long_side=320, iterations=3, features=features))
    assert np.linalg.norm(Tr[:3, 3] - T[:3, 3]) < 0.01 and rotation_angle_deg(Tr[:3, :3], T[:3, :3]) < 0.3, info
    steps = info["iterations"]
    # every step got as far as comparing reprojection errors (the render matches the goal image), and
    # none that was kept made the error worse
    assert steps and all("reproj_px_before" in s for s in steps), steps
    assert all(s["reproj_px_after"] <= s["reproj_px_before"] for s in steps if s["result"] == "accepted"), steps


def test_flow_matches_follow_a_shift_and_skip_flat_areas():
    import cv2

    from services.localization.refine import flow_matches

    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur((rng.random((160, 200)) * 255).astype(np.uint8), (0, 0), 2.0)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)
    img[:, :60] = 128  # a flat band: no texture, no correspondences
    shifted = cv2.warpAffine(img, np.float32([[1, 0, 5], [0, 1, 3]]), (200, 160), borderMode=cv2.BORDER_REFLECT)
    pg, pr = flow_matches(img, shifted, step=6, blur_sigma_px=0.0)
    assert len(pg) > 100 and np.all(pg[:, 0] >= 55)
    assert np.allclose(np.median(pr - pg, axis=0), [5.0, 3.0], atol=0.3)


def test_render_similarity_ranks_the_true_view_first_and_refuses_an_empty_one(sr):
    from services.localization.refine import render_similarity

    room = sr.make_room(seed=0, step=0.05)
    T = look_at([3.0, 1.2, 1.3], [1.45, 1.25, 0.5])
    goal, _, K = sr.render_view(room.gmap, T, 320, 240, 70.0)
    elsewhere = look_at([3.0, 1.2, 1.3], [5.0, 3.5, 1.3])  # the other half of the room
    assert render_similarity(room.gmap, goal, K, T) > 0.8 > render_similarity(room.gmap, goal, K, elsewhere)
    outside = look_at([20.0, 20.0, 1.3], [30.0, 30.0, 1.3])  # looking away from the whole map
    assert render_similarity(room.gmap, goal, K, outside) == -1.0


def test_centre_surface_point_is_what_the_image_centre_shows(sr):
    """Looking at box A's front face (y = 1.5) past nothing: the point is on that face, at the image
    centre's ray; looking into the open sky above the walls: None."""
    room = sr.make_room(seed=0, step=0.05)
    K = np.array([[200.0, 0, 159.5], [0, 200.0, 119.5], [0, 0, 1]])
    T = look_at([1.45, 3.5, 0.5], [1.45, 1.25, 0.5])
    p = centre_surface_point(room.gmap, T, K, 320, 240)
    assert p is not None and np.allclose(p, [1.45, 1.5, 0.5], atol=0.05), p
    # a camera turned a little: the point stays on the centre ray, a little off the face's centre
    T2 = look_at([1.45, 3.5, 0.5], [1.6, 1.25, 0.5])
    p2 = centre_surface_point(room.gmap, T2, K, 320, 240)
    ray = (p2 - T2[:3, 3]) / np.linalg.norm(p2 - T2[:3, 3])
    assert abs(p2[1] - 1.5) < 0.05 and float(ray @ T2[:3, 2]) > 0.999
    assert centre_surface_point(room.gmap, look_at([3.0, 2.0, 1.3], [3.2, 2.0, 9.0]), K, 320, 240) is None


def test_visible_gaussians_are_in_view_near_enough_and_not_hidden(sr):
    """Facing box A's front face (y = 1.5) from 2 m: that face is seen, its back face (y = 1.0) is
    hidden behind it, nothing outside the image or beyond ``max_depth`` comes back."""
    room = sr.make_room(seed=0, step=0.05)
    P = room.gmap.means
    K = np.array([[200.0, 0, 159.5], [0, 200.0, 119.5], [0, 0, 1]])
    T = look_at([1.45, 3.5, 0.5], [1.45, 1.25, 0.5])
    ids = visible_gaussians(room.gmap, T, K, 320, 240)
    seen = np.zeros(len(P), bool)
    seen[ids] = True
    box = room.labels == 1
    front, back = box & (np.abs(P[:, 1] - 1.5) < 1e-3), box & (np.abs(P[:, 1] - 1.0) < 1e-3)
    assert front.sum() > 50 and back.sum() > 50
    assert seen[front].mean() > 0.9 and seen[back].mean() < 0.05
    assert np.all(np.isin(ids, frustum_subset(room.gmap, T, K, 320, 240, margin=0.0)))
    near = visible_gaussians(room.gmap, T, K, 320, 240, max_depth=2.5)
    depth = (P[near] - T[:3, 3]) @ T[:3, 2]
    assert 0 < len(near) < len(ids) and np.all(depth < 2.5)
    assert len(visible_gaussians(room.gmap, look_at([3.0, 2.0, 1.3], [3.2, 2.0, 9.0]), K, 320, 240)) == 0
