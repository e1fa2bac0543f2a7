"""CLIP / SigLIP / DINOv2 through the real loading path, on tiny random models saved by the test."""

import json
import shutil

import numpy as np
import pytest
import torch

from shared.encoders import EncoderSettings, load_encoder
from shared.encoders.errors import EncoderCapabilityError, EncoderUnavailableError
from shared.encoders.hf import HFClipEncoder, HFDinov2Encoder, check_model_dir


@pytest.fixture
def rgb():
    return (np.random.default_rng(0).random((60, 80, 3)) * 255).astype(np.uint8)


@pytest.mark.parametrize("kind", ["clip", "siglip"])
def test_text_image_encoder_from_dir(tiny_models, rgb, kind):
    enc = HFClipEncoder(tiny_models[kind], kind, long_side=64, patch_long_side=32)
    d = enc.dense_features(rgb)
    # 64 px long side, patch 8: 8 x 6 patches of the joint-space dimension
    assert d.features.shape == (6, 8, enc.feature_dim)
    # patch centres in original pixels: patch j of the 64x48 input covers 8j..8j+7
    assert np.allclose(d.xs, (8 * np.arange(8) + 3.5 + 0.5) * (80 / 64) - 0.5)
    assert np.allclose(d.ys, (8 * np.arange(6) + 3.5 + 0.5) * (60 / 48) - 0.5)
    q = enc.text_query("Chair")
    assert q.category == "chair" and abs(np.linalg.norm(q.embedding) - 1) < 1e-5
    assert q.readout.group_names == ("chair", "object", "things", "stuff", "texture")
    assert q.readout.mode == "pairwise" and q.readout.normalize
    rel = enc.relevancy_image(rgb, "chair")
    assert rel.shape == (60, 80) and np.all((rel >= 0) & (rel <= 1))
    c = enc.classify(rgb)
    assert c.category in enc.vocabulary and abs(sum(c.scores.values()) - 1) < 1e-5
    p = enc.patch_features(rgb)
    assert p.grid_hw == (3, 4) and p.tokens.shape == (12, enc.feature_dim)
    assert enc.identity.name == kind and enc.identity.feature_dim == enc.feature_dim


def test_clip_patch_projection_is_the_pooled_path(tiny_models, rgb):
    """The per-token projection into the joint space is exactly what CLIP does to its CLS token."""
    enc = HFClipEncoder(tiny_models["clip"], "clip")
    x = enc.to_tensor(enc.centre_crop(rgb, enc.image_size))
    with torch.inference_mode():
        out = enc.model.vision_model(pixel_values=x)
        via_tokens = enc.tokens_to_joint(out.last_hidden_state[0, :1])
        pooled = enc.model.visual_projection(out.pooler_output)
    assert torch.allclose(via_tokens, pooled, atol=1e-5)


def test_siglip_token_head_is_the_pooling_head_on_one_token(tiny_models):
    """SigLIP's attention-pooling head attending to one token = the value path used per token."""
    enc = HFClipEncoder(tiny_models["siglip"], "siglip")
    tok = torch.randn(3, enc.model.config.vision_config.hidden_size)
    with torch.inference_mode():
        mine = enc.tokens_to_joint(tok)
        ref = torch.stack([enc.model.vision_model.head(t[None, None])[0] for t in tok])
    assert torch.allclose(mine, ref, atol=1e-5)


def test_text_embedding_matches_model_forward(tiny_models):
    enc = HFClipEncoder(tiny_models["clip"], "clip")
    tok = enc.tokenizer(["a photo of a chair ."], padding=True, return_tensors="pt")
    with torch.inference_mode():
        ref = enc.model.get_text_features(**tok)
    ref = getattr(ref, "pooler_output", ref)[0].numpy()
    assert np.allclose(enc.text_embed(["a photo of a chair ."])[0], ref, atol=1e-5)


def test_dinov2_patch_tokens_and_no_text(tiny_models, rgb):
    enc = HFDinov2Encoder(tiny_models["dinov2"], long_side=64, patch_long_side=32)
    d = enc.dense_features(rgb)
    assert d.features.shape == (6, 8, 32)
    assert enc.patch_features(rgb).tokens.shape == (12, 32)
    with pytest.raises(EncoderCapabilityError, match="GSM_ENCODER_NAME"):
        enc.text_query("chair")
    with pytest.raises(EncoderCapabilityError, match="GSM_ENCODER_CLASSIFIER"):
        enc.classify(rgb)


def test_load_encoder_from_settings(tiny_models, rgb, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    s = EncoderSettings(name="clip", clip_path=tiny_models["clip"], dinov2_path=tiny_models["dinov2"],
                        hf_long_side=64)
    dense = load_encoder(s, "dense", cache=False)
    patch = load_encoder(s, "patch", cache=False)
    assert dense.name == "clip" and patch.name == "dinov2"
    assert dense.dense_features(rgb).grid_hw == (6, 8)


def test_model_dir_errors(tiny_models, tmp_path):
    with pytest.raises(EncoderUnavailableError, match="GSM_ENCODER_CLIP_PATH"):
        check_model_dir(None, "clip")
    with pytest.raises(EncoderUnavailableError, match="does not exist"):
        check_model_dir(tmp_path / "nope", "clip")
    with pytest.raises(EncoderUnavailableError, match="config.json"):
        check_model_dir(tmp_path, "clip")
    with pytest.raises(EncoderUnavailableError, match="not clip"):
        check_model_dir(tiny_models["dinov2"], "clip")
    broken = tmp_path / "broken"
    shutil.copytree(tiny_models["clip"], broken)
    (broken / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(EncoderUnavailableError, match="cannot load"):
        HFClipEncoder(broken, "clip")
    cfg = json.loads((broken / "config.json").read_text())
    assert cfg["model_type"] == "clip"


def test_identity_changes_with_the_weights(tiny_models, tmp_path):
    a = HFDinov2Encoder(tiny_models["dinov2"])
    other = tmp_path / "dino2"
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(1)
    cfg = Dinov2Config.from_pretrained(tiny_models["dinov2"])
    Dinov2Model(cfg).save_pretrained(other)
    b = HFDinov2Encoder(other)
    assert a.identity.version != b.identity.version
