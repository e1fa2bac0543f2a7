"""lift_map end to end: a real map directory, the real renderer's contributions, real encoders."""

import numpy as np
import pytest

from services.lifting.config import LiftingSettings
from services.lifting.errors import FieldMismatchError, LiftInputError
from shared.field import load_field, score_gaussians
from services.lifting.pipeline import STATE_ARTIFACT, lift_map, render_size
from shared.geometry import scaled_K
from shared.encoders.oracle import OracleEncoder

CFG = LiftingSettings(render_long_side=32, min_weight=0.02)


def test_oracle_lifting_separates_the_two_halves(tiny_map, oracle):
    md, g, label = tiny_map
    calls = []
    rep = lift_map(md, oracle, CFG, progress=lambda d, t, m: calls.append((d, t)))
    assert rep.keyframes_lifted == 3 and rep.full_lift and rep.gaussians == len(g)
    assert calls[0] == (0, 3) and calls[-1] == (3, 3)
    field = load_field(md)
    assert field.encoder == oracle.identity and field.dim == 4  # oracle dim <= 128: no projection
    v = field.valid
    assert v.sum() > 0.3 * len(g)
    chair = score_gaussians(field, oracle.text_query("chair"), "relevancy")
    couch = score_gaussians(field, oracle.text_query("couch"), "relevancy")
    # away from the boundary y = 0 (bilinear cells blur it) the halves are perfectly separated
    far = v & (np.abs(g.means[:, 1]) > 0.25)
    assert np.all(chair[far & (label == 1)] > 0.9) and np.all(chair[far & (label == 2)] < 0.1)
    assert np.all(couch[far & (label == 2)] > 0.9)
    cos = score_gaussians(field, oracle.text_query("chair"), "cosine")
    assert cos[far & (label == 1)].min() > cos[far & (label == 2)].max()
    st = md.reload().meta["status"]["lifting"]
    assert st["state"] == "done" and st["encoder_identity"]["name"] == "oracle"


def test_incremental_lifting_equals_batch(tmp_path, oracle, map_kit):
    md, g, _ = map_kit.make_map(tmp_path / "a")
    lift_map(md, oracle, CFG, keyframe_ids=[0, 1])
    rep = lift_map(md, oracle, CFG)
    assert rep.keyframes_lifted == 1 and not rep.full_lift and rep.keyframes_total == 3
    inc = load_field(md)
    rep2 = lift_map(md, oracle, CFG, rebuild=True)
    assert rep2.keyframes_lifted == 3 and rep2.full_lift
    batch = load_field(md)
    assert np.allclose(inc.weight, batch.weight, atol=1e-5)
    assert np.allclose(inc.coords.astype(np.float32), batch.coords.astype(np.float32), atol=2e-3)
    # nothing new: nothing lifted
    assert lift_map(md, oracle, CFG).keyframes_lifted == 0


def test_incremental_after_the_map_grew(tmp_path, oracle, map_kit):
    """New Gaussians (new stable ids) start empty; old ones keep their sums; only the new keyframe runs."""
    from shared.geometry import intrinsics_from_hfov, look_at

    md, g, _ = map_kit.make_map(tmp_path / "b", n_keyframes=2)
    lift_map(md, oracle, CFG)
    before = load_field(md)
    g2, _ = map_kit.wall_map(ids=True, n_extra=50)
    g2.ids[len(g):] = 100_000 + np.arange(50)
    md.save_gaussians(g2)
    assert md.status("lifting") == "stale"
    W, H = map_kit.size
    eye, tgt = map_kit.poses[2]
    map_kit.add_keyframe(md, g2, 2, look_at(eye, tgt), intrinsics_from_hfov(W, H, 70.0))
    rep = lift_map(md, oracle, CFG)
    assert rep.keyframes_lifted == 1 and "kept the sums" in rep.reason
    after = load_field(md)
    assert len(after) == len(g2)
    assert np.all(after.weight[: len(g)] >= before.weight - 1e-6)
    assert after.weight[len(g):].max() > 0  # the new Gaussians collected from the new keyframe


def test_a_finished_map_is_lifted_once_in_full(tmp_path, oracle, map_kit):
    """Live passes are incremental; once mapping is done, one pass lifts every keyframe against the final
    Gaussians (the same field as a rebuild, whatever the live passes saw), and only once."""
    from shared.geometry import intrinsics_from_hfov, look_at

    md, g, _ = map_kit.make_map(tmp_path / "f", n_keyframes=2)
    lift_map(md, oracle, CFG)  # a live pass on the growing map
    g2, _ = map_kit.wall_map(ids=True, n_extra=50)
    g2.ids[len(g):] = 100_000 + np.arange(50)
    md.save_gaussians(g2)
    W, H = map_kit.size
    eye, tgt = map_kit.poses[2]
    map_kit.add_keyframe(md, g2, 2, look_at(eye, tgt), intrinsics_from_hfov(W, H, 70.0))
    md.set_status("mapping", "done")
    rep = lift_map(md, oracle, CFG)
    assert rep.full_lift and rep.keyframes_lifted == 3 and "final" in rep.reason
    final = load_field(md)
    assert lift_map(md, oracle, CFG).keyframes_lifted == 0  # lifted in full once
    lift_map(md, oracle, CFG, rebuild=True)
    batch = load_field(md)
    assert np.allclose(final.weight, batch.weight, atol=1e-5)
    assert np.allclose(final.coords.astype(np.float32), batch.coords.astype(np.float32), atol=2e-3)


def test_the_final_lift_takes_the_features_of_the_live_passes_from_the_cache(tmp_path, oracle, map_kit, monkeypatch):
    from services.lifting.pipeline import FeatureCache

    md, g, _ = map_kit.make_map(tmp_path / "g", n_keyframes=3)
    calls = []
    real = oracle.dense_features

    def counted(rgb, **kw):  # the real encoder, counted
        calls.append(1)
        return real(rgb, **kw)

    monkeypatch.setattr(oracle, "dense_features", counted)
    cache = FeatureCache(10**8)
    lift_map(md, oracle, CFG, feature_cache=cache, keyframe_ids=[0, 1])
    lift_map(md, oracle, CFG, feature_cache=cache)
    assert len(calls) == 3 and cache.nbytes > 0
    md.set_status("mapping", "done")
    rep = lift_map(md, oracle, CFG, feature_cache=cache)
    assert rep.full_lift and rep.keyframes_lifted == 3 and len(calls) == 3  # nothing encoded again
    assert cache.nbytes == 0  # a final map's features are forgotten
    cached = load_field(md)
    lift_map(md, oracle, CFG, rebuild=True)
    fresh = load_field(md)
    assert np.allclose(cached.weight, fresh.weight, atol=1e-5)
    assert np.allclose(cached.coords.astype(np.float32), fresh.coords.astype(np.float32), atol=5e-3)


def test_map_without_ids_relifts_when_gaussians_change(tmp_path, oracle, map_kit):
    md, g, _ = map_kit.make_map(tmp_path / "c", ids=False)
    lift_map(md, oracle, CFG)
    assert lift_map(md, oracle, CFG).reason == "incremental: same Gaussians"
    md.save_gaussians(g)  # new map version, no ids: rows may have changed
    rep = lift_map(md, oracle, CFG)
    assert rep.full_lift and rep.keyframes_lifted == 3 and "no stable ids" in rep.reason


def test_efficientnet_pipeline_with_pca(tmp_path, map_kit):
    import torch

    torch.set_num_threads(2)
    from shared.encoders.efficientnet import EfficientNetLiteEncoder

    enc = EfficientNetLiteEncoder(long_side=128)
    md, g, _ = map_kit.make_map(tmp_path / "e", n_keyframes=2)
    cfg = LiftingSettings(render_long_side=32, projection_dim=16, min_weight=0.02)
    rep = lift_map(md, enc, cfg)
    f = load_field(md)
    assert f.dim == 16 and f.projection.in_dim == 1280 and rep.explained_variance is not None
    assert 0.5 < rep.explained_variance <= 1.0
    s = score_gaussians(f, enc.text_query("couch"))
    assert np.all(np.isfinite(s)) and np.all((s >= 0) & (s <= 1))
    assert md.has_artifact(STATE_ARTIFACT)
    assert f.nbytes < len(g) * 1280 * 2 / 10  # far smaller than fp16 1280-d features


def test_encoder_mismatch_needs_rebuild(tiny_map, oracle):
    md, g, _ = tiny_map
    lift_map(md, oracle, CFG)
    other = OracleEncoder(oracle.class_names, stride=4)
    with pytest.raises(FieldMismatchError, match="rebuild"):
        lift_map(md, other, CFG)
    field = load_field(md)
    with pytest.raises(FieldMismatchError):
        score_gaussians(field, other.text_query("chair"))
    rep = lift_map(md, other, CFG, rebuild=True)
    assert rep.full_lift and load_field(md).encoder == other.identity


def test_errors(tmp_path, oracle, map_kit):
    from shared.mapdir import MapDir

    md = MapDir.create(tmp_path / "empty")
    with pytest.raises(LiftInputError, match="no Gaussians"):
        lift_map(md, oracle, CFG)
    md = MapDir.create(tmp_path / "nokf")
    from shared.gaussians import GaussianMap

    md.save_gaussians(GaussianMap.from_activated(np.zeros((3, 3)), np.zeros((3, 3)), 0.1))
    with pytest.raises(LiftInputError, match="no keyframes"):
        lift_map(md, oracle, CFG)
    assert md.reload().status("lifting") == "failed"
    md.gaussians_path().write_bytes(md.gaussians_path().read_bytes()[:-4])  # damaged after its commit
    with pytest.raises(LiftInputError, match="manifest"):
        lift_map(md, oracle, CFG)


def test_render_geometry_helpers():
    assert render_size(640, 480, 160) == (160, 120)
    assert render_size(64, 48, 160) == (64, 48)  # never upscaled
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    K4 = scaled_K(K, 640, 480, 160, 120)
    assert np.allclose(K4, [[125.0, 0, 79.5], [0, 125.0, 59.5], [0, 0, 1]])
