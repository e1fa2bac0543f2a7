import numpy as np
import pytest

from shared.encoders import EncoderSettings, encoder_name_for, load_encoder
from shared.encoders.errors import EncoderInputError, EncoderUnavailableError, UnknownCategoryError
from shared.encoders.oracle import OracleEncoder

CLASSES = ("void", "chair", "couch", "potted plant", "wall")


def _semantic():
    sem = np.full((40, 64), 4, np.int32)  # wall
    sem[20:40, 0:32] = 1  # chair bottom-left
    sem[0:16, 40:64] = 2  # couch top-right
    sem[0:2, 0:2] = 0
    return sem


def test_oracle_histograms_and_relevancy():
    enc = OracleEncoder(CLASSES, stride=4)
    sem = _semantic()
    d = enc.dense_features(None, semantic=sem)
    assert d.features.shape == (10, 16, 5)
    assert np.allclose(d.features.sum(axis=2), 1.0)
    assert np.allclose(d.xs[:3], [1.5, 5.5, 9.5])
    rel = enc.relevancy_image(np.zeros((40, 64, 3), np.uint8), "chair", semantic=sem)
    assert rel[30, 10] > 0.99 and rel[5, 60] < 0.01 and rel[10, 20] < 0.01
    q = enc.text_query("sofa")  # alias -> couch
    assert q.category == "couch" and q.embedding[2] == 1.0
    with pytest.raises(UnknownCategoryError):
        enc.text_query("bed")
    with pytest.raises(EncoderInputError, match="semantic"):
        enc.dense_features(np.zeros((40, 64, 3), np.uint8))
    with pytest.raises(EncoderInputError):
        enc.dense_features(np.zeros((40, 64, 3), np.uint8), semantic=np.zeros((40, 60), np.int32))


def test_oracle_classify():
    enc = OracleEncoder(CLASSES, vocabulary=["chair", "couch"])
    c = enc.classify(None, semantic=_semantic())
    assert c.category == "chair" and set(c.scores) == {"chair", "couch"}
    assert abs(sum(c.scores.values()) - 1) < 1e-9


def test_roles_and_defaults(monkeypatch):
    for k in list(__import__("os").environ):
        if k.startswith("GSM_ENCODER_"):
            monkeypatch.delenv(k)
    s = EncoderSettings()
    assert s.name == "efficientnet-lite0"
    assert encoder_name_for(s, "dense") == encoder_name_for(s, "patch") == encoder_name_for(s, "classifier") \
        == "efficientnet-lite0"
    s2 = EncoderSettings(name="clip", dinov2_path="/x", classifier="siglip")
    assert encoder_name_for(s2, "patch") == "dinov2" and encoder_name_for(s2, "classifier") == "siglip"
    with pytest.raises(ValueError):
        encoder_name_for(s, "bogus")


def test_clear_errors_name_the_setting(monkeypatch):
    monkeypatch.delenv("GSM_ENCODER_CLIP_PATH", raising=False)
    with pytest.raises(EncoderUnavailableError, match="GSM_ENCODER_CLIP_PATH"):
        load_encoder(EncoderSettings(name="clip"), cache=False)
    with pytest.raises(EncoderUnavailableError, match="GSM_ENCODER_SIGLIP_PATH"):
        load_encoder(EncoderSettings(name="siglip"), cache=False)
    with pytest.raises(EncoderUnavailableError, match="GSM_ENCODER_DINOV2_PATH"):
        load_encoder(EncoderSettings(name="efficientnet-lite0", patch_encoder="dinov2"), "patch", cache=False)
    with pytest.raises(EncoderUnavailableError, match="GSM_ENCODER_ORACLE_ALLOWED"):
        load_encoder(EncoderSettings(name="oracle"), cache=False)
    with pytest.raises(EncoderUnavailableError, match="GSM_ENCODER_EFFICIENTNET_WEIGHTS"):
        load_encoder(EncoderSettings(efficientnet_weights="/nonexistent.pth"), cache=False)


def test_env_settings(monkeypatch):
    monkeypatch.setenv("GSM_ENCODER_VOCABULARY", "chair, Sofa,tv_monitor")
    monkeypatch.setenv("GSM_ENCODER_NEGATIVES", "object,stuff")
    s = EncoderSettings()
    assert s.vocabulary == ("chair", "couch", "tv") and s.negatives == ("object", "stuff")
    with pytest.raises(Exception):
        EncoderSettings(prompt_template="no placeholder")
    # the strides are numbers from the environment's text, and only 16 or 32
    monkeypatch.setenv("GSM_ENCODER_EFFICIENTNET_OUTPUT_STRIDE", "32")
    monkeypatch.setenv("GSM_ENCODER_EFFICIENTNET_CLASSIFY_OUTPUT_STRIDE", "16")
    s = EncoderSettings()
    assert s.efficientnet_output_stride == 32 and s.efficientnet_classify_output_stride == 16
    monkeypatch.setenv("GSM_ENCODER_EFFICIENTNET_CLASSIFY_OUTPUT_STRIDE", "8")
    with pytest.raises(Exception):
        EncoderSettings()


def test_oracle_from_settings_uses_the_simulator_classes():
    from shared.categories import SEMANTIC_CLASSES

    enc = load_encoder(EncoderSettings(name="oracle", oracle_allowed=True), cache=False)
    assert enc.class_names == SEMANTIC_CLASSES
    assert set(enc.vocabulary) == {"chair", "couch", "potted plant", "bed", "toilet", "tv"}


def test_default_encoder_is_cached():
    a = load_encoder(EncoderSettings())
    b = load_encoder(EncoderSettings())
    assert a is b and a.name == "efficientnet-lite0"
