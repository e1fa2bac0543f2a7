"""Helpers of the localization tests (used by conftest.py and the tests): a small map directory of the
synthetic room (keyframes rendered with the mapping renderer) and a lifted field made from the room's
ground-truth labels in the oracle encoder's feature space (the lifting stage's output, built directly:
lifting has its own tests); tiny training settings.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _classes():
    from services.sim.categories import SEMANTIC_CLASSES

    return SEMANTIC_CLASSES


CLASSES = _classes()
# synthroom labels: 0 background (a wall), 1 / 2 the two "chairs", 3 the table
LABEL_TO_CLASS = np.array([CLASSES.index("wall"), CLASSES.index("chair"), CLASSES.index("chair"), CLASSES.index("table")])
W, H, HFOV = 160, 120, 75.0


def lifted_field_from_labels(md, room, encoder, noise: float = 0.05, seed: int = 0, blur: float = 0.8):
    """One-hot class features of the room's labels, blurred toward "wall" away from each object's top
    centre (as a lifted field blends an object's edges with its surroundings), plus noise."""
    from services.lifting.field import FeatureField, Projection, save_field

    labels = room.labels
    P = room.gmap.means.astype(np.float64)
    rng = np.random.default_rng(seed)
    C = encoder.feature_dim
    F = np.zeros((len(labels), C), np.float32)
    F[np.arange(len(labels)), LABEL_TO_CLASS[labels]] = 1.0
    for lab, (lo, hi) in room.objects.items():
        m = labels == lab
        core = (np.asarray(lo, float) + np.asarray(hi, float)) / 2
        core[2] = hi[2]
        d = np.linalg.norm(P[m] - core, axis=1)
        F[m, CLASSES.index("wall")] += blur * d / max(d.max(), 1e-9)
    F += rng.uniform(0, noise, F.shape).astype(np.float32)
    f = FeatureField(encoder.identity, Projection.identity(C), F.astype(np.float16), np.ones(len(labels), np.float32),
                     np.full(len(labels), -1, np.int64), np.arange(3), 0.05, md.version)
    save_field(md, f)
    md.set_status("lifting", "done", map_version=md.version, encoder=encoder.identity.describe())
    return f


def build_room_map(path, n_keyframes: int = 20, lifted: bool = True, encoder=None):
    import synthroom as sr

    from shared.mapdir import MapDir

    room = sr.make_room(seed=0, step=0.07)
    md = MapDir.create(path, map_id=Path(path).name)
    md.save_gaussians(room.gmap)
    for i, T in enumerate(sr.keyframe_poses(n_keyframes)):
        rgb, depth, K = sr.render_view(room.gmap, T, W, H, HFOV)
        md.add_keyframe(rgb, depth, K, T, stamp_ns=1000 + i, kf_id=i)
    md.set_status("mapping", "done", version=md.version)
    if lifted:
        lifted_field_from_labels(md, room, encoder)
    return MapDir.open(path), room


def tiny_settings(**train):
    from services.localization.config import LocalizationSettings

    s = LocalizationSettings()
    s.train.iterations = train.get("iterations", 40)
    s.train.time_budget_s = train.get("time_budget_s", 20.0)
    s.train.rays_per_step = 2048
    s.train.images_per_step = 2
    s.train.pretrained = None
    s.rays.dense_rays = 4096
    s.rays.recast_rays = 2048
    s.rays.sparse_rays_per_region = 768
    s.gaussnav.views_per_instance = 4
    # a caller's category takes the paper's path here (its regions only, the sparse pass, the dense pass),
    # which these tests take apart; the default open selection with a category is tested in
    # test_selection.py and runs in the end-to-end test
    s.open_category.with_category = False
    return s


