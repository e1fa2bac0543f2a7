"""Frontier exploration of a generated home by the simulated robot (services.eval.simexplore)."""

from __future__ import annotations

import pytest

from services.eval.simexplore import explore_sim_home
from services.sim.home import HomeConfig


@pytest.mark.slow
def test_exploration_of_a_small_generated_home_reaches_coverage_target(tmp_path):
    res = explore_sim_home(seed=0, budget=1500, home_config=HomeConfig(rooms=2, area_m2=35.0),
                           png=tmp_path / "explore.png")
    assert res["coverage"] >= 0.9, res
    assert res["steps"] <= 1500 and res["done_reason"] in ("explored", "budget")
    assert (tmp_path / "explore.png").stat().st_size > 1000
