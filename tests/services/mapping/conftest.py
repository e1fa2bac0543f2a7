import numpy as np
import pytest

from services.mapping.config import MappingConfig
from services.mapping.synthetic import room_frames


@pytest.fixture(scope="session")
def small_frames():
    """12 frames 64x48 of the analytic box room."""
    return room_frames(12, 64, 48, pitch=-0.2, turns=0.25)


@pytest.fixture
def fast_cfg():
    cfg = MappingConfig()
    cfg.optim.iters_new_submap = 6
    cfg.optim.iters_per_keyframe = 4
    cfg.optim.final_iters_per_keyframe = 1
    cfg.submaps.max_frames = 6
    return cfg
