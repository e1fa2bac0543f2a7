"""Fixtures of the localization service tests (helpers in ``lochelpers.py``)."""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from lochelpers import CLASSES, HFOV, H, W, build_room_map, tiny_settings  # noqa: E402


@pytest.fixture(scope="session")
def oracle():
    from shared.encoders.oracle import OracleEncoder

    # the same identity as ``gsm ... --encoder oracle --allow-oracle`` builds (the simulator's classes, stride 4)
    return OracleEncoder(CLASSES)


@pytest.fixture(scope="session")
def backbone():
    from services.localization.config import ScorerConfig
    from services.localization.mapstate import load_backbone

    return load_backbone(blocks=ScorerConfig().patch_blocks)


@pytest.fixture(scope="session")
def room_map(tmp_path_factory, oracle, backbone):
    """A lifted, trained map of the synthetic room: SimpleNamespace(path, md, room, settings, report)."""
    import torch

    from services.localization.mapstate import train_map

    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("locmaps")
    md, room = build_room_map(root / "room", encoder=oracle)
    settings = tiny_settings(iterations=15)
    rep = train_map(md.path, settings, backbone, progress=False)
    return SimpleNamespace(root=root, path=md.path, md=md, room=room, settings=settings, report=rep)


@pytest.fixture(scope="session")
def goal_views(room_map):
    """Goal images of both chairs from viewpoints no keyframe took: {label: [(rgb, T, K)]}."""
    import synthroom as sr

    g = room_map.room.gmap
    return {label: [(sr.render_view(g, T, W, H, HFOV)[0], T) for T in sr.goal_poses(room_map.room, label, 2, seed=label)]
            for label in (1, 2)}
