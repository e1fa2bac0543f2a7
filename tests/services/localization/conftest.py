"""Fixtures of the localization service tests. The helper modules beside this file come as fixtures:
``sr`` (``synthroom.py``: the synthetic room, its map directory, tiny settings) and ``simhome``
(``simhome.py``: a surveyed generated home)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType, SimpleNamespace

import pytest

HERE = Path(__file__).resolve().parent


def _helper(name: str) -> ModuleType:
    """The helper module ``<name>.py`` of this folder, loaded once by its file (tests never import it)."""
    full = f"tests_localization_{name}"
    if full not in sys.modules:
        spec = importlib.util.spec_from_file_location(full, HERE / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[full] = mod  # dataclasses look their module up while the class is made
        spec.loader.exec_module(mod)
    return sys.modules[full]


@pytest.fixture(scope="session")
def sr() -> ModuleType:
    return _helper("synthroom")


@pytest.fixture(scope="session")
def simhome() -> ModuleType:
    return _helper("simhome")


@pytest.fixture(scope="session")
def oracle(sr):
    from shared.encoders.oracle import OracleEncoder

    # the same identity as ``gsm ... --encoder oracle --allow-oracle`` builds (the simulator's classes, stride 4)
    return OracleEncoder(sr.CLASSES)


@pytest.fixture(scope="session")
def backbone():
    from services.localization.config import ScorerConfig
    from services.localization.mapstate import load_backbone

    return load_backbone(blocks=ScorerConfig().patch_blocks)


@pytest.fixture(scope="session")
def room_map(tmp_path_factory, sr, oracle, backbone):
    """A lifted, trained map of the synthetic room: SimpleNamespace(path, md, room, settings, report)."""
    import torch

    from services.localization.mapstate import train_map

    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("locmaps")
    md, room = sr.build_room_map(root / "room", encoder=oracle)
    settings = sr.tiny_settings(iterations=15)
    rep = train_map(md.path, settings, backbone, progress=False)
    return SimpleNamespace(root=root, path=md.path, md=md, room=room, settings=settings, report=rep)


@pytest.fixture(scope="session")
def goal_views(sr, room_map):
    """Goal images of both chairs from viewpoints no keyframe took: {label: [(rgb, T, K)]}."""
    g = room_map.room.gmap
    return {label: [(sr.render_view(g, T, sr.W, sr.H, sr.HFOV)[0], T) for T in sr.goal_poses(room_map.room, label, 2, seed=label)]
            for label in (1, 2)}
