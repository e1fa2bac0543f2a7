"""``announcing_goals``: a map.localize queryable wrapped with it answers its caller as before and
publishes each estimate with its goal image on ``map.localized``; a refused query publishes nothing."""

from __future__ import annotations

import time

import numpy as np
import pytest

from shared import keys
from shared.events import announcing_goals
from shared.messages import ErrorCode, GoalLocalized, GoalQuery, Pose, TargetEstimate
from shared.runtime import RemoteError, Service, ServiceError
from shared.settings import CommonSettings
from tests.conftest import wait_until


def answer(req: GoalQuery, ctx) -> TargetEstimate:
    """A localizer's contract, reduced to what the wrapper sees: an estimate, or a typed refusal."""
    if req.category == "spaceship":
        raise ServiceError(ErrorCode.unknown_category, "no spaceships here")
    return TargetEstimate(request_id=req.request_id, map_id=req.map_id, method="gauscoremap", category="chair",
                          goal_camera=Pose(position=[1.0, 2.0, 1.3]), target_position=[2.0, 2.5, 0.4], confidence=0.7)


def test_each_answered_goal_is_published_with_its_image(port):
    ep = f"tcp/127.0.0.1:{port}"
    img = np.random.default_rng(0).integers(0, 255, (32, 48, 3), dtype=np.uint8)
    with Service("localization", CommonSettings(zenoh_listen=[ep])) as loc, \
            Service("client", CommonSettings(zenoh_connect=[ep])) as cli:
        loc.queryable(keys.key("map.localize", map_id="*"), GoalQuery, announcing_goals(loc, answer), name="localize")
        seen: list[GoalLocalized] = []
        cli.subscribe(keys.key("map.localized", map_id="*"), GoalLocalized, seen.append, name="localized")
        assert wait_until(lambda: cli.alive("localization"))
        time.sleep(0.3)
        t0 = time.time_ns()
        est = cli.query(keys.key("map.localize", map_id="room"),
                        GoalQuery(request_id="g1", map_id="room", image=img, robot_pose=Pose(position=[0.5, 0, 0])),
                        TargetEstimate, timeout=10)
        with pytest.raises(RemoteError):
            cli.query(keys.key("map.localize", map_id="room"),
                      GoalQuery(request_id="g2", map_id="room", image=img, category="spaceship"), TargetEstimate, timeout=10)
        assert wait_until(lambda: seen), "no GoalLocalized"
        time.sleep(0.3)
    assert len(seen) == 1  # the refused query published nothing
    ev = seen[0]
    assert (ev.map_id, ev.request_id) == ("room", "g1") and ev.stamp_ns >= t0
    assert np.array_equal(ev.image, img) and ev.robot_pose.position == [0.5, 0, 0] and ev.estimate == est
