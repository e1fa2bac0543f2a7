"""The benchmark's measuring functions (their numbers are printed by ``gsm lift bench``, not asserted)."""

import numpy as np

from services.eval.lifting_bench import auroc, home_auroc, lifting_timing


def test_auroc():
    assert auroc(np.array([0.1, 0.2, 0.8, 0.9]), np.array([0, 0, 1, 1], bool)) == 1.0
    assert auroc(np.array([0.9, 0.8, 0.2, 0.1]), np.array([0, 0, 1, 1], bool)) == 0.0
    assert auroc(np.ones(4), np.array([0, 1, 0, 1], bool)) == 0.5
    assert np.isnan(auroc(np.ones(3), np.zeros(3, bool)))


def test_oracle_field_separates_the_categories_of_a_generated_home(tmp_path):
    """Ground truth in, ground truth out: the chain views -> Gaussians -> lifting -> scores loses nothing."""
    from services.lifting.config import LiftingSettings
    from shared.encoders import EncoderSettings, load_encoder

    enc = load_encoder(EncoderSettings(name="oracle", oracle_allowed=True), cache=False)
    h = home_auroc(enc, seed=0, n_keyframes=4, workdir=tmp_path, settings=LiftingSettings(render_long_side=80),
                   log=lambda *_: None)
    assert h["per_category"], h
    for cat, p in h["per_category"].items():
        assert p["auroc"] > 0.95, (cat, p)


def test_lifting_timing_runs():
    r = lifting_timing(n_gaussians=2000, n_keyframes=2, dim=8, render_long_side=40)
    assert r["gaussians"] == 2000 and r["field_bytes"] > 0 and r["contributions_per_keyframe"] > 0
