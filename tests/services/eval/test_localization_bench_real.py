"""``run_real_bench`` on a tiny slice of a real recording of ../shared/data: the held-out frames stay out
of the map, each is localized as a goal image by every method, and the result has the agreed shape."""

from __future__ import annotations

import math

import numpy as np

from services.eval.localization_bench import heldout_indices, hfov_of, resolve_recording, run_real_bench


def test_heldout_rule_and_hfov():
    assert heldout_indices(20, 10) == [5, 15]
    assert heldout_indices(5, 2) == [1, 3]
    assert heldout_indices(5, 0) == []
    K = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])
    assert abs(hfov_of(K, 640) - 57.36) < 0.05


def test_real_bench_on_a_tiny_slice(shelf, tmp_path):
    from services.localization.config import LocalizationSettings
    from services.mapping.config import MappingConfig
    from shared.datasets import open_dataset
    from shared.mapdir import MapDir

    rec = shelf("nyu-dining-5")
    fmt, root = resolve_recording(rec)
    assert fmt == "nyu"
    mc = MappingConfig()
    mc.optim.iters_per_keyframe = 1
    mc.optim.iters_new_submap = 2
    mc.optim.final_iters_per_keyframe = 0
    mc.optim.max_opt_width = 160
    s = LocalizationSettings()
    s.train.iterations = 2
    s.train.rays_per_step = 1024
    s.train.images_per_step = 2
    s.train.pretrained = None
    s.rays.dense_rays = 2048
    s.rays.sparse_rays_per_region = 256
    s.gaussnav.views_per_instance = 2
    methods = ["gauscoremap", "retrieval"]
    res = run_real_bench(rec, tmp_path / "w", methods, holdout_every=2, train_budget_s=5.0, progress=False,
                         settings=s, mapping_config=mc)
    assert res["dataset"] == "nyu-dining-5" and res["frames"] == 5 and res["held_out"] == [1, 3]
    assert set(res["methods"]) == set(methods)
    for m in methods:
        r = res["methods"][m]
        assert r["n"] + r["errors"] == 2, (m, res["rows"][m])
        for k in ("position_error_m_median", "rotation_error_deg_median", "localize_ms_median"):
            assert k in r
    r = res["methods"]["retrieval"]
    assert r["n"] == 2 and r["localize_ms_median"] > 0
    # the goal frames were not mapped: no keyframe has their stamp, and retrieval (the pose of the
    # nearest keyframe) cannot return a goal's own pose
    ds = open_dataset(root, fmt)
    md = MapDir.open(tmp_path / "w" / "map")
    stamps = {k.stamp_ns for k in md.keyframe_infos()}
    assert stamps and not stamps & {ds[i].stamp_ns for i in (1, 3)}
    assert r["position_error_m_median"] > 1e-4 and math.isfinite(r["rotation_error_deg_median"])
    g = res["rows"]["gauscoremap"]
    assert all(("error" in row) or row["category_source"] != "caller" for row in g)  # no category was given
    # a second run reuses the map (same holdout) and gives the same retrieval answers
    again = run_real_bench(rec, tmp_path / "w", ["retrieval"], holdout_every=2, train_budget_s=5.0, progress=False,
                           settings=s, mapping_config=mc)
    assert again["times_s"]["map_build_s"] < res["times_s"]["map_build_s"]
    assert again["methods"]["retrieval"]["position_error_m_median"] == r["position_error_m_median"]
