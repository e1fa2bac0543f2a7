"""Fixtures of the simulator tests: one small generated home (and its episodes) per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.sim.home import HomeConfig, generate_home

@pytest.fixture(scope="session")
def small_home():
    """A 3-room home of ~45 m^2 (seconds to make)."""
    return generate_home(11, HomeConfig(rooms=3, area_m2=45.0))


@pytest.fixture(scope="session")
def small_episodes(small_home):
    from services.sim.episodes import sample_episodes

    return sample_episodes(small_home, 6, seed=1)


@pytest.fixture(scope="session")
def replica_dir(shelf) -> Path:
    return shelf("replica-office0/office0_mesh.ply").parent
