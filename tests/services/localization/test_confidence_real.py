"""The calibrated confidence on a small real map (frames of the 7-Scenes kitchen): a goal image from another
recording (a study room: not in this map) gets a low confidence and a reason to keep exploring; a mapped
view of the kitchen gets more."""

from __future__ import annotations

import cv2
import numpy as np
import pytest


def _png(rgb: np.ndarray) -> bytes:
    return cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))[1].tobytes()


@pytest.fixture(scope="module")
def kitchen(tmp_path_factory, shelf):
    import torch

    from services.lifting.pipeline import lift_map
    from services.eval.localization_bench import resolve_recording
    from services.localization.config import LocalizationSettings
    from services.localization.mapstate import train_map
    from services.mapping.build import build_map
    from services.mapping.config import MappingConfig
    from shared.datasets import open_dataset
    from shared.encoders import load_encoder

    rec = shelf("7scenes-redkitchen-50")
    torch.set_num_threads(2)
    fmt, root = resolve_recording(rec)
    ds = open_dataset(root, fmt)
    out = tmp_path_factory.mktemp("kitchen") / "map"
    mc = MappingConfig()
    mc.optim.iters_per_keyframe = 2
    mc.optim.final_iters_per_keyframe = 0
    mc.optim.max_opt_width = 160
    build_map(ds, out, mc, max_frames=24, progress=False, map_id="kitchen")
    lift_map(out, load_encoder())
    s = LocalizationSettings()
    s.train.iterations = 60
    s.train.time_budget_s = 3600.0  # the 60 steps end it: the same scorer on a loaded machine
    train_map(out, s, progress=False)
    return out, ds, s


def test_a_goal_from_another_recording_gets_a_low_confidence(kitchen, shelf):
    from services.eval.localization_bench import hfov_of, resolve_recording
    from services.localization.confidence import LOW_CONFIDENCE
    from services.localization.service import LocalizationService
    from shared.datasets import open_dataset

    out, ds, s = kitchen
    svc, mid = LocalizationService.for_map_dir(out, s, auto_train=False)
    fmt, root = resolve_recording(shelf("sun3d-studyroom"))
    other = open_dataset(root, fmt)
    ofr = other[len(other) // 2]
    away = svc.localize(mid, _png(ofr.rgb), None, None, hfov_of(ofr.K, ofr.width))
    c = away.details["confidence"]
    assert away.confidence < LOW_CONFIDENCE, c
    assert "keep exploring" in c["reason"] and c["model"] and set(c["features"]) >= {"render_ncc", "inliers"}
    fr = ds[10]  # a mapped view of the kitchen
    home = svc.localize(mid, _png(fr.rgb), None, None, hfov_of(fr.K, fr.width))
    err = np.linalg.norm(home.world_from_camera[:3, 3] - np.asarray(fr.world_from_camera)[:3, 3])
    assert home.confidence > away.confidence, (home.details["confidence"], c, err)
