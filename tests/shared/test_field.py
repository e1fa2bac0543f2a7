import numpy as np
import pytest

from shared.encoders.base import EncoderIdentity, Query, Readout, normalize_rows
from shared.field import (FeatureField, FieldFormatError, FieldInputError, FieldMismatchError, FieldNotFoundError,
                          Projection, load_field, save_field, score_gaussians)

C = 12
ENC = EncoderIdentity("test", "1", C, {"s": 1})


def _field(rng, proj=None, G=200, min_weight=0.1):
    F = rng.normal(size=(G, C)).astype(np.float32) + 0.5
    proj = proj or Projection.identity(C)
    z = proj.apply(F)
    w = rng.uniform(0, 1, G).astype(np.float32)
    return FeatureField(ENC, proj, z.astype(np.float16), w, np.arange(G, dtype=np.int64) + 1000,
                        min_weight=min_weight), F


def _query(rng, normalize, mode, enc=ENC, R=5):
    W = rng.normal(size=(R, C)).astype(np.float32)
    groups = np.array([0, 0, 1, 2, 3])[:R]
    r = Readout(W, rng.normal(size=R).astype(np.float32), groups, normalize, 3.0 if normalize else 1.0, mode)
    return Query("thing", normalize_rows(W[0]), r, enc)


def test_pca_projection():
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(C, 4)))[0].T  # rank-4 data
    X = rng.normal(size=(500, 4)) @ basis + 3.0
    p = Projection.fit_pca(X, 4)
    assert np.allclose(p.components @ p.components.T, np.eye(4), atol=1e-5)
    assert p.explained(X) > 0.9999
    assert np.allclose(p.reconstruct(p.apply(X)), X, atol=1e-3)
    z = p.apply(X[:10])
    assert np.allclose(p.norms(z), np.linalg.norm(p.reconstruct(z), axis=1), atol=1e-3)
    assert Projection.fit_pca(X, 0).is_identity and Projection.fit_pca(X, C).is_identity
    with pytest.raises(FieldInputError):
        Projection.fit_pca(X[:1], 2)
    with pytest.raises(FieldInputError):
        p.apply(np.zeros((2, C + 1)))


@pytest.mark.parametrize("use_pca", [False, True])
@pytest.mark.parametrize("normalize,mode", [(False, "softmax"), (True, "pairwise"), (True, "softmax")])
def test_scores_equal_direct_computation_on_reconstructed_features(use_pca, normalize, mode):
    rng = np.random.default_rng(1)
    proj = Projection.fit_pca(rng.normal(size=(400, C)) + 0.5, 6) if use_pca else None
    field, _ = _field(rng, proj)
    q = _query(rng, normalize, mode)
    f = field.features()  # C-dim reconstruction of what is stored
    valid = field.valid
    rel = score_gaussians(field, q, "relevancy")
    assert np.allclose(rel[valid], q.readout.relevancy(f)[valid], atol=1e-4)
    assert np.all(rel[~valid] == 0)
    cos = score_gaussians(field, q, "cosine", invalid_score=-2.0)
    assert np.allclose(cos[valid], q.cosine(f)[valid], atol=1e-4)
    assert np.all(cos[~valid] == -2.0)
    idx = np.array([5, 3, 150])
    assert np.allclose(score_gaussians(field, q, "relevancy", index=idx), rel[idx])
    assert np.allclose(field.unit_features(idx), normalize_rows(f[idx]), atol=1e-4)


def test_query_of_another_encoder_is_refused():
    rng = np.random.default_rng(2)
    field, _ = _field(rng)
    other = EncoderIdentity("test", "2", C, {"s": 1})
    with pytest.raises(FieldMismatchError, match="version"):
        score_gaussians(field, _query(rng, False, "softmax", enc=other), "relevancy")
    with pytest.raises(FieldInputError):
        score_gaussians(field, _query(rng, False, "softmax"), "bogus")


def test_storage_roundtrip(tmp_path):
    rng = np.random.default_rng(3)
    proj = Projection.fit_pca(rng.normal(size=(300, C)), 5)
    field, _ = _field(rng, proj)
    field.keyframes = np.array([3, 7])
    p = save_field(tmp_path / "f.npz", field)
    back = load_field(p)
    assert back.encoder == field.encoder
    assert np.array_equal(back.coords, field.coords) and back.coords.dtype == np.float16
    assert np.array_equal(back.ids, field.ids) and list(back.keyframes) == [3, 7]
    assert np.allclose(back.norms, field.norms) and back.min_weight == field.min_weight
    assert back.nbytes == field.nbytes
    assert field.nbytes < len(field) * C * 4  # smaller than float32 C-dim features
    with pytest.raises(FieldNotFoundError):
        load_field(tmp_path / "none.npz")
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    with pytest.raises(FieldFormatError):
        load_field(tmp_path / "bad.npz")
    np.savez(tmp_path / "partial.npz", coords=np.zeros((2, 2)))
    with pytest.raises(FieldFormatError, match="lacks"):
        load_field(tmp_path / "partial.npz")


def test_storage_in_a_mapdir(tmp_path):
    from shared.mapdir import MapDir

    md = MapDir.create(tmp_path / "m")
    with pytest.raises(FieldNotFoundError, match="gsm map lift"):
        load_field(md)
    rng = np.random.default_rng(4)
    field, _ = _field(rng)
    save_field(md, field)
    assert np.array_equal(load_field(md).coords, field.coords)


def test_index_of_ids():
    rng = np.random.default_rng(5)
    field, _ = _field(rng, G=10)
    assert list(field.index_of_ids(np.array([1009, 1000]))) == [9, 0]
    with pytest.raises(FieldInputError, match="not in the field"):
        field.index_of_ids(np.array([5]))
