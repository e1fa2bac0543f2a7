"""Fixtures of the encoder tests: the real EfficientNet-Lite0 weights, tiny random HF models saved to disk."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

WORDS = [
    "<pad>", "<unk>", "<s>", "a", "photo", "of", "chair", "couch", "potted", "plant", "bed", "toilet", "tv",
    "object", "things", "stuff", "texture", ".", "table", "x", "lamp", "</s>",
]


@pytest.fixture(scope="session")
def effnet():
    import torch

    torch.set_num_threads(2)
    from shared.encoders.efficientnet import EfficientNetLiteEncoder

    return EfficientNetLiteEncoder()


def _read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        pytest.fail(f"unreadable real frame {path}", pytrace=False)
    return np.ascontiguousarray(bgr[:, :, ::-1])


@pytest.fixture(scope="session")
def real_frame(shelf):
    """``real_frame("sun3d-studyroom/seq-01/frame-000000.color.png")`` -> RGB uint8 from ../shared/data."""
    return lambda rel: _read_rgb(shelf(rel))


def _save_tokenizer(d: Path) -> None:
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    vocab = {w: i for i, w in enumerate(WORDS)}
    t = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    t.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()])
    t.post_processor = processors.TemplateProcessing(
        single="<s> $A </s>", special_tokens=[("<s>", vocab["<s>"]), ("</s>", vocab["</s>"])]
    )
    f = PreTrainedTokenizerFast(tokenizer_object=t, pad_token="<pad>", bos_token="<s>", eos_token="</s>",
                                unk_token="<unk>")
    f.save_pretrained(d)


def _text_cfg(**kw):
    base = dict(vocab_size=len(WORDS), hidden_size=32, intermediate_size=37, num_hidden_layers=2,
                num_attention_heads=4, max_position_embeddings=16, pad_token_id=0,
                bos_token_id=WORDS.index("<s>"), eos_token_id=WORDS.index("</s>"))
    base.update(kw)
    return base


_VISION = dict(hidden_size=32, intermediate_size=37, num_hidden_layers=2, num_attention_heads=4, image_size=32,
               patch_size=8)


@pytest.fixture(scope="session")
def tiny_models(tmp_path_factory) -> dict[str, Path]:
    """Randomly initialised CLIP, SigLIP and DINOv2 (a few kB each) saved with save_pretrained
    (transformers: a test dependency, so its absence fails here)."""
    import torch
    from transformers import CLIPConfig, CLIPModel, Dinov2Config, Dinov2Model, SiglipConfig, SiglipModel

    root = tmp_path_factory.mktemp("hf-models")
    torch.manual_seed(0)
    out = {}
    clip = CLIPModel(CLIPConfig(text_config=_text_cfg(), vision_config=dict(_VISION), projection_dim=24))
    clip.save_pretrained(root / "clip")
    _save_tokenizer(root / "clip")
    out["clip"] = root / "clip"
    sig = SiglipModel(SiglipConfig(text_config=_text_cfg(projection_size=32), vision_config=dict(_VISION)))
    sig.save_pretrained(root / "siglip")
    _save_tokenizer(root / "siglip")
    out["siglip"] = root / "siglip"
    dino = Dinov2Model(Dinov2Config(**_VISION))
    dino.save_pretrained(root / "dinov2")
    out["dinov2"] = root / "dinov2"
    return out
