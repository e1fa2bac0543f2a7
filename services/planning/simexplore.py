"""Exploration of a simulated home (services.sim): placeholder until the simulator's API lands."""

from __future__ import annotations


class SimUnavailable(RuntimeError):
    """The simulator package (services.sim) lacks what exploration needs."""


def explore_sim_home(seed=0, scene_dir=None, budget=1500, progress=False, png=None):
    raise SimUnavailable("services.sim has no generated homes / robot yet")
