"""CLIP, SigLIP and DINOv2 through ``transformers``, from a local ``save_pretrained`` directory.

Nothing is downloaded: models load with ``local_files_only=True`` (set ``HF_HUB_OFFLINE=1`` too).
The directory holds ``config.json`` + weights (``model.safetensors`` / ``pytorch_model.bin``), and for
CLIP / SigLIP a tokenizer (``tokenizer.json`` or the vocab files). ``preprocessor_config.json``
gives the normalisation (``image_mean`` / ``image_std``); without it the model family's standard
values are used.

* Dense features: the image is resized (long side ``long_side``, sides rounded to the patch size;
  position embeddings interpolated) and every patch token becomes a cell at the patch centre.
  CLIP: patch tokens through ``post_layernorm`` and ``visual_projection`` into the joint image-text
  space (as the pooled token). SigLIP: patch tokens through the pooling head's value/output
  projection and MLP (the head with attention to one token), into the joint space. DINOv2: the
  final-layernormed patch tokens (no text space).
* Text queries (CLIP / SigLIP): the prompt (``"a photo of a {}."``) through the text tower; the
  relevancy is LERF's: pairwise softmax of cosine similarities (temperature 10) against the
  canonical negatives, minimum over negatives.
* Zero-shot classification: the goal image (short side resized to the model's image size, centre
  crop) against the prompts of the vocabulary.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Literal, Sequence

import cv2
import numpy as np
import torch

from shared.encoders.base import (Classification, DenseFeatures, ImageEncoder, PatchFeatures, Query, Readout,
                                  check_rgb, normalize_rows)
from shared.encoders.config import CANONICAL_NEGATIVES
from shared.encoders.errors import EncoderCapabilityError, EncoderUnavailableError
from shared.encoders.imagenet_vocab import IIN_CATEGORIES, canonical_category

__all__ = ["HFClipEncoder", "HFDinov2Encoder", "check_model_dir", "model_dir_digest"]

_CODE_VERSION = "1"
_DEFAULT_NORM = {
    "clip": ((0.48145466, 0.4578275, 0.40821073), (0.26862954, 0.26130258, 0.27577711)),
    "siglip": ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5)),
    "dinov2": ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225)),
}
_SETTING = {"clip": "GSM_ENCODER_CLIP_PATH", "siglip": "GSM_ENCODER_SIGLIP_PATH", "dinov2": "GSM_ENCODER_DINOV2_PATH"}


def check_model_dir(path: Path | str | None, kind: str) -> Path:
    """A local model directory of ``kind`` or :class:`EncoderUnavailableError` naming the setting."""
    setting = _SETTING[kind]
    if path is None:
        raise EncoderUnavailableError(
            f"the {kind} encoder needs local weights: no registry package ships them; point {setting} at a "
            "transformers save_pretrained directory", setting)
    p = Path(path).expanduser()
    if not p.is_dir():
        raise EncoderUnavailableError(f"{kind} model directory {p} does not exist", setting)
    cfg = p / "config.json"
    if not cfg.is_file():
        raise EncoderUnavailableError(f"{p} has no config.json (not a save_pretrained directory)", setting)
    if not any((p / n).is_file() for n in ("model.safetensors", "pytorch_model.bin", "model.safetensors.index.json",
                                            "pytorch_model.bin.index.json")):
        raise EncoderUnavailableError(f"{p} has no model weights (model.safetensors / pytorch_model.bin)", setting)
    try:
        model_type = json.loads(cfg.read_text()).get("model_type", "")
    except json.JSONDecodeError as exc:
        raise EncoderUnavailableError(f"{cfg} is not valid JSON: {exc}", setting) from exc
    want = {"clip": ("clip",), "siglip": ("siglip", "siglip2"), "dinov2": ("dinov2", "dinov2_with_registers")}[kind]
    if model_type not in want:
        raise EncoderUnavailableError(f"{p} holds a {model_type!r} model, not {kind}", setting)
    return p


def model_dir_digest(path: Path) -> str:
    """sha256 of config.json and, per weights file, its size and first MiB (fast, content-based)."""
    h = hashlib.sha256()
    h.update((path / "config.json").read_bytes())
    for n in sorted(path.iterdir()):
        if n.suffix in (".safetensors", ".bin") and n.is_file():
            h.update(n.name.encode())
            h.update(str(n.stat().st_size).encode())
            with open(n, "rb") as f:
                h.update(f.read(1 << 20))
    return h.hexdigest()


def _norm_from_dir(path: Path, kind: str) -> tuple[np.ndarray, np.ndarray]:
    mean, std = _DEFAULT_NORM[kind]
    pp = path / "preprocessor_config.json"
    if pp.is_file():
        try:
            j = json.loads(pp.read_text())
            mean = j.get("image_mean", mean)
            std = j.get("image_std", std)
        except json.JSONDecodeError as exc:
            raise EncoderUnavailableError(f"{pp} is not valid JSON: {exc}", _SETTING[kind]) from exc
    return np.asarray(mean, np.float32), np.asarray(std, np.float32)


class _HFBase(ImageEncoder):
    kind: str = ""

    def __init__(self, path, *, long_side: int, patch_long_side: int, device: str):
        self.path = check_model_dir(path, self.kind)
        self.long_side = int(long_side)
        self.patch_long_side = int(patch_long_side)
        self.device = torch.device(device)
        self.mean, self.std = _norm_from_dir(self.path, self.kind)
        self._digest = model_dir_digest(self.path)
        self.version = f"{self.kind}-{self._digest[:12]}-code{_CODE_VERSION}"

    def _load_model(self):
        try:
            from transformers import AutoModel
        except ImportError as exc:
            raise EncoderUnavailableError(
                "the transformers package is not installed (pip install 'gauscoremap[hf]')", "GSM_ENCODER_NAME"
            ) from exc
        try:
            model = AutoModel.from_pretrained(str(self.path), local_files_only=True)
        except Exception as exc:  # noqa: BLE001 - any loader failure: say which directory
            raise EncoderUnavailableError(f"cannot load a {self.kind} model from {self.path}: {exc}",
                                          _SETTING[self.kind]) from exc
        model.eval().to(self.device)
        for p in model.parameters():
            p.requires_grad_(False)
        return model

    @property
    def settings(self) -> dict[str, Any]:
        return {"long_side": self.long_side, "model_type": self.kind}

    # -- image preparation
    def to_tensor(self, img: np.ndarray) -> torch.Tensor:
        """The network's input ``[1, 3, H, W]`` float of an RGB uint8 image ``[H, W, 3]`` (normalised)."""
        x = torch.from_numpy(np.ascontiguousarray(img)).to(self.device).float().div_(255.0)
        x = (x - torch.from_numpy(self.mean).to(self.device)) / torch.from_numpy(self.std).to(self.device)
        return x.permute(2, 0, 1)[None]

    def _resize_to_patches(self, rgb: np.ndarray, long_side: int, patch: int) -> np.ndarray:
        H, W = rgb.shape[:2]
        s = long_side / max(H, W)
        h = max(patch, int(round(H * s / patch)) * patch)
        w = max(patch, int(round(W * s / patch)) * patch)
        if (h, w) == (H, W):
            return rgb
        return cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)

    def _grid(self, tokens: np.ndarray, img_hw: tuple[int, int], orig_hw: tuple[int, int], patch: int) -> DenseFeatures:
        h_in, w_in = img_hw
        gh, gw = h_in // patch, w_in // patch
        if tokens.shape[0] != gh * gw:
            raise RuntimeError(f"{tokens.shape[0]} patch tokens for a {gh}x{gw} grid")
        H, W = orig_hw
        xs = (patch * np.arange(gw) + (patch - 1) / 2.0 + 0.5) * (W / w_in) - 0.5
        ys = (patch * np.arange(gh) + (patch - 1) / 2.0 + 0.5) * (H / h_in) - 0.5
        return DenseFeatures(tokens.reshape(gh, gw, -1).astype(np.float32), xs, ys, (H, W))

    def centre_crop(self, rgb: np.ndarray, size: int) -> np.ndarray:
        """The centre ``size`` x ``size`` crop of ``rgb`` scaled so that its short side is ``size``."""
        H, W = rgb.shape[:2]
        s = size / min(H, W)
        img = cv2.resize(rgb, (max(size, int(round(W * s))), max(size, int(round(H * s)))),
                         interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_CUBIC)
        h, w = img.shape[:2]
        y0, x0 = (h - size) // 2, (w - size) // 2
        return img[y0 : y0 + size, x0 : x0 + size]

    def patch_features(self, rgb: np.ndarray) -> PatchFeatures:
        d = self._dense(check_rgb(rgb), self.patch_long_side)
        return PatchFeatures(d.flat().copy(), d.grid_hw, d.xs, d.ys, d.image_hw)

    def dense_features(self, rgb: np.ndarray, *, semantic: np.ndarray | None = None) -> DenseFeatures:
        return self._dense(check_rgb(rgb), self.long_side)

    def _dense(self, rgb: np.ndarray, long_side: int) -> DenseFeatures:  # pragma: no cover - abstract
        raise NotImplementedError


class HFClipEncoder(_HFBase):
    """CLIP or SigLIP from a local directory (``kind="clip"`` / ``"siglip"``)."""

    def __init__(
        self,
        path,
        kind: Literal["clip", "siglip"] = "clip",
        *,
        long_side: int = 448,
        patch_long_side: int = 224,
        prompt_template: str = "a photo of a {}.",
        negatives: Sequence[str] = CANONICAL_NEGATIVES,
        temperature: float = 10.0,
        vocabulary: Sequence[str] = IIN_CATEGORIES,
        device: str = "cpu",
    ):
        if kind not in ("clip", "siglip"):
            raise ValueError("kind must be 'clip' or 'siglip'")
        self.kind = kind
        self.name = kind
        super().__init__(path, long_side=long_side, patch_long_side=patch_long_side, device=device)
        self.model = self._load_model()
        try:
            from transformers import AutoTokenizer

            self.tokenizer = AutoTokenizer.from_pretrained(str(self.path), local_files_only=True)
        except Exception as exc:  # noqa: BLE001
            raise EncoderUnavailableError(f"cannot load the tokenizer of {self.path}: {exc}", _SETTING[kind]) from exc
        self.prompt_template = prompt_template
        self.negatives = tuple(negatives)
        if not self.negatives:
            raise ValueError("at least one relevancy negative is needed")
        self.temperature = float(temperature)
        self.vocabulary = tuple(canonical_category(c) for c in vocabulary)
        vc = self.model.config.vision_config
        self.patch = int(vc.patch_size)
        self.image_size = int(vc.image_size)
        with torch.inference_mode():
            self.feature_dim = int(self.text_embed(["x"]).shape[1])
        self._text_cache: dict[str, np.ndarray] = {}

    # -- towers
    @torch.inference_mode()
    def text_embed(self, texts: Sequence[str]) -> np.ndarray:
        """Joint-space embeddings ``[len(texts), E]`` float32 of ``texts`` (not normalised)."""
        if self.kind == "siglip":
            max_len = int(self.model.config.text_config.max_position_embeddings)
            tok = self.tokenizer(list(texts), padding="max_length", max_length=max_len, truncation=True,
                                 return_tensors="pt")
            out = self.model.text_model(input_ids=tok["input_ids"].to(self.device))
            emb = out.pooler_output
        else:
            tok = self.tokenizer(list(texts), padding=True, truncation=True, return_tensors="pt")
            out = self.model.text_model(input_ids=tok["input_ids"].to(self.device),
                                        attention_mask=tok["attention_mask"].to(self.device))
            emb = self.model.text_projection(out.pooler_output)
        return emb.float().cpu().numpy()

    def _text(self, text: str) -> np.ndarray:
        if text not in self._text_cache:
            self._text_cache[text] = normalize_rows(self.text_embed([text])[0])
        return self._text_cache[text]

    def _post_ln(self):
        vm = self.model.vision_model
        ln = getattr(vm, "post_layernorm", None)
        if ln is None and hasattr(vm, "vision_model"):
            ln = vm.vision_model.post_layernorm
        return ln

    @torch.inference_mode()
    def tokens_to_joint(self, hidden: torch.Tensor) -> torch.Tensor:
        """Per-token projection of vision tokens ``[n, D]`` into the joint space ``[n, E]``."""
        if self.kind == "clip":
            return self.model.visual_projection(self._post_ln()(hidden))
        head = self.model.vision_model.head
        E = hidden.shape[-1]
        att = head.attention
        v = torch.nn.functional.linear(hidden, att.in_proj_weight[2 * E :], att.in_proj_bias[2 * E :])
        h = att.out_proj(v)
        return h + head.mlp(head.layernorm(h))

    @torch.inference_mode()
    def _dense(self, rgb: np.ndarray, long_side: int) -> DenseFeatures:
        img = self._resize_to_patches(rgb, long_side, self.patch)
        out = self.model.vision_model(pixel_values=self.to_tensor(img), interpolate_pos_encoding=True)
        hs = out.last_hidden_state[0]
        n_patch = (img.shape[0] // self.patch) * (img.shape[1] // self.patch)
        tokens = hs[hs.shape[0] - n_patch :]
        joint = self.tokens_to_joint(tokens).float().cpu().numpy()
        return self._grid(joint, img.shape[:2], rgb.shape[:2], self.patch)

    @torch.inference_mode()
    def image_embedding(self, rgb: np.ndarray) -> np.ndarray:
        """The pooled image embedding (unit length) of the centre crop at the model's image size."""
        img = self.centre_crop(check_rgb(rgb), self.image_size)
        out = self.model.vision_model(pixel_values=self.to_tensor(img))
        pooled = out.pooler_output
        if self.kind == "clip":
            pooled = self.model.visual_projection(pooled)
        return normalize_rows(pooled[0].float().cpu().numpy())

    # -- queries
    @property
    def settings(self) -> dict[str, Any]:
        return {"long_side": self.long_side, "model_type": self.kind, "dense_tokens": "joint-space"}

    def prompt(self, category: str) -> str:
        return self.prompt_template.format(category)

    def text_query(self, category: str) -> Query:
        if not isinstance(category, str) or not category.strip():
            raise ValueError("the query must be a non-empty text")
        key = canonical_category(category)
        q = self._text(self.prompt(key))
        negs = np.stack([self._text(n) for n in self.negatives])
        W = np.concatenate([q[None], negs], axis=0).astype(np.float32)
        readout = Readout(
            weight=W,
            bias=np.zeros(W.shape[0], np.float32),
            groups=np.arange(W.shape[0], dtype=np.int64),
            normalize=True,
            temperature=self.temperature,
            mode="pairwise",
            group_names=(key,) + self.negatives,
        )
        return Query(category=key, embedding=q, readout=readout, encoder=self.identity)

    def classify(self, rgb: np.ndarray, *, semantic: np.ndarray | None = None,
                 vocabulary: Sequence[str] | None = None) -> Classification:
        vocab = self.vocabulary if vocabulary is None else tuple(canonical_category(c) for c in vocabulary)
        img = self.image_embedding(rgb)
        T = np.stack([self._text(self.prompt(c)) for c in vocab])
        cos = T @ img
        scale = float(self.model.logit_scale.exp().item())
        if self.kind == "siglip":
            p = 1.0 / (1.0 + np.exp(-(scale * cos + float(self.model.logit_bias.item()))))
            p = p / max(p.sum(), 1e-12)
        else:
            z = scale * cos
            p = np.exp(z - z.max())
            p /= p.sum()
        best = vocab[int(np.argmax(p))]
        return Classification(best, {c: float(v) for c, v in zip(vocab, p)}, "model",
                              {"cosine": {c: float(v) for c, v in zip(vocab, cos)}})


class HFDinov2Encoder(_HFBase):
    """DINOv2 (patch tokens only: no text tower, no classifier)."""

    kind = "dinov2"
    name = "dinov2"

    def __init__(self, path, *, long_side: int = 448, patch_long_side: int = 224, device: str = "cpu"):
        super().__init__(path, long_side=long_side, patch_long_side=patch_long_side, device=device)
        self.model = self._load_model()
        self.patch = int(self.model.config.patch_size)
        self.feature_dim = int(self.model.config.hidden_size)

    @torch.inference_mode()
    def _dense(self, rgb: np.ndarray, long_side: int) -> DenseFeatures:
        img = self._resize_to_patches(rgb, long_side, self.patch)
        out = self.model(pixel_values=self.to_tensor(img))
        hs = out.last_hidden_state[0]
        n_patch = (img.shape[0] // self.patch) * (img.shape[1] // self.patch)
        tokens = hs[hs.shape[0] - n_patch :].float().cpu().numpy()
        return self._grid(tokens, img.shape[:2], rgb.shape[:2], self.patch)

    def text_query(self, category: str) -> Query:
        raise EncoderCapabilityError(
            "DINOv2 has no text tower: lift with a text-capable encoder (GSM_ENCODER_NAME=clip, siglip or "
            "efficientnet-lite0) and use DINOv2 for patch tokens (GSM_ENCODER_PATCH_ENCODER=dinov2)"
        )

    def classify(self, rgb: np.ndarray, *, semantic: np.ndarray | None = None,
                 vocabulary: Sequence[str] | None = None) -> Classification:
        raise EncoderCapabilityError(
            "DINOv2 cannot name a goal image's category: set GSM_ENCODER_CLASSIFIER=clip, siglip or "
            "efficientnet-lite0"
        )
