"""One goal image localized twice gives the same pose, bit for bit: on a fresh map (its per-map caches
filled by the first call, read by the second), from another thread (OpenCV's random generator is per
thread) and with an unknown field of view (the focal search)."""

from __future__ import annotations

import threading

import numpy as np


def test_the_same_goal_twice_gives_the_same_pose(room_map, oracle, backbone, goal_views):
    from services.localization.focal_search import localize_with_fov
    from services.localization.methods import make_localizer
    from services.localization.mapstate import MapContext

    s = room_map.settings.model_copy(deep=True)
    s.keyframe_pose.enabled = True
    s.keyframe_pose.min_matching_pairs = 0.0  # the stage itself, not its gate (the room's keyframes barely match)
    ctx = MapContext(room_map.path, s)  # fresh: nothing cached yet
    loc = make_localizer("gauscoremap", ctx, oracle, backbone, s)
    rgb, _ = goal_views[2][0]

    def once(hfov):
        return localize_with_fov(loc, rgb, "chair", None, hfov, None, s.focal, gmap=ctx.gmap)

    for hfov in (75.0, None):
        a, b = once(hfov), once(hfov)
        others = [b]
        if hfov is not None:
            t = threading.Thread(target=lambda: others.append(once(hfov)))
            t.start()
            t.join()
        assert len(others) == (2 if hfov is not None else 1)
        for e in others:
            assert np.array_equal(a.world_from_camera, e.world_from_camera), (hfov, a.world_from_camera, e.world_from_camera)
            assert np.array_equal(a.target_position, e.target_position)
            assert a.details["focal"]["hfov_deg"] == e.details["focal"]["hfov_deg"]
            assert a.details["keyframe_pose"]["result"] == e.details["keyframe_pose"]["result"]
