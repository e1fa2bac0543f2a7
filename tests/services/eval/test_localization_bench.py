"""The synthetic localization bench's goal set (``bench_episodes``)."""

from __future__ import annotations

import pytest

from services.eval.localization_bench import bench_episodes


@pytest.fixture(scope="module")
def scene():
    from services.sim.home import HomeConfig, generate_home

    return generate_home(2, HomeConfig(rooms=2, area_m2=30.0))


def _image(ep):
    return ep.goal_key, int(ep.goal_image_id)


def test_distinct_goals_are_the_first_episode_of_each_goal_image(scene):
    eps, plain = bench_episodes(scene, 12, seed=0, distinct=False)
    assert len(plain) == 12 and plain == list(eps.episodes)
    assert len({_image(e) for e in plain}) < 12  # the plain set repeats goal images
    _, picked = bench_episodes(scene, 12, seed=0)
    assert len(picked) == 12 and len({_image(e) for e in picked}) == 12
    # the draw is prefix-stable: the plain set's first episode of each goal image comes first, in order
    first = []
    for e in plain:
        if _image(e) not in {_image(f) for f in first}:
            first.append(e)
    assert [_image(e) for e in picked[: len(first)]] == [_image(e) for e in first]
    assert [e.start_position for e in picked[: len(first)]] == [e.start_position for e in first]


def test_a_home_with_fewer_goal_images_gives_them_all_once(scene):
    eps, picked = bench_episodes(scene, 100, seed=0, draw_factor=1)
    images = {(k, i) for k, g in eps.goals.items() for i in range(len(g.image_goals))}
    assert len(picked) == len(images) < 100
    assert {_image(e) for e in picked} == images
