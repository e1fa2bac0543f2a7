"""Image patches for the scorer: the frozen backbone's patch tokens of an image plus their bearings.

The backbone is whatever encoder of ``shared.encoders`` is configured (DINOv2 when configured, the
offline EfficientNet-Lite otherwise): this module only calls its ``patch_features(rgb)`` on the image
resized to a fixed long side and maps the patch centres back to the original pixels. The scorer's
2-D positional encoding uses each patch's *bearing* ``((u - cx) / fx, (v - cy) / fy)``, which makes
images of different fields of view comparable.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from services.localization.errors import InvalidInputError, UnreadableImageError


class PatchEncoderLike(Protocol):
    """The part of ``shared.encoders.ImageEncoder`` used here."""

    def patch_features(self, rgb: np.ndarray): ...


@dataclass
class ImagePatches:
    """Patch tokens of one image: ``tokens[P, C]`` float32, ``pixels[P, 2]`` (u, v) patch centres in
    the original image, ``bearings[P, 2]``, the ``grid_hw`` of the tokens and the image size."""

    tokens: np.ndarray
    pixels: np.ndarray
    bearings: np.ndarray
    grid_hw: tuple[int, int]
    xs: np.ndarray  # [w] cell-centre u of each column (original pixels)
    ys: np.ndarray  # [h] cell-centre v of each row
    image_hw: tuple[int, int]
    K: np.ndarray
    colours: np.ndarray | None = None  # [P, 3] mean RGB in [0, 1] of the image around each patch centre

    @property
    def num_patches(self) -> int:
        return int(self.tokens.shape[0])

    def descriptor(self) -> np.ndarray:
        """A global descriptor of the image: the L2-normalised mean of the L2-normalised tokens."""
        t = self.tokens / np.maximum(np.linalg.norm(self.tokens, axis=1, keepdims=True), 1e-8)
        g = t.mean(0)
        return (g / max(np.linalg.norm(g), 1e-8)).astype(np.float32)


def check_goal_rgb(rgb) -> np.ndarray:
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise UnreadableImageError(f"goal image must be uint8 HxWx3 RGB, got "
                                   f"{getattr(rgb, 'dtype', type(rgb).__name__)} {getattr(rgb, 'shape', '')}")
    if rgb.shape[0] < 16 or rgb.shape[1] < 16:
        raise UnreadableImageError(f"goal image is too small ({rgb.shape[1]}x{rgb.shape[0]})")
    return rgb


def read_image(path) -> np.ndarray:
    """An RGB uint8 image from a file (PNG/JPEG/...), or :class:`UnreadableImageError`."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise UnreadableImageError(f"cannot read an image from {path}")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def decode_image(data: bytes) -> np.ndarray:
    """An RGB uint8 image from encoded bytes (PNG/JPEG), or :class:`UnreadableImageError`."""
    buf = np.frombuffer(data, dtype=np.uint8)
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if bgr is None:
        raise UnreadableImageError("the goal image bytes are not a decodable image")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def default_K(width: int, height: int, hfov_deg: float = 90.0) -> np.ndarray:
    f = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def image_patches(encoder: PatchEncoderLike, rgb: np.ndarray, K: np.ndarray, long_side: int = 320) -> ImagePatches:
    """Patch tokens of ``rgb`` (resized so that its long side is ``long_side``) with bearings from ``K``
    (the intrinsics of the *original* image)."""
    rgb = check_goal_rgb(rgb)
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InvalidInputError("K must be a finite 3x3 intrinsic matrix with positive focal lengths")
    H, W = rgb.shape[:2]
    s = float(long_side) / max(H, W)
    if abs(s - 1.0) > 1e-6:
        w2, h2 = max(16, int(round(W * s))), max(16, int(round(H * s)))
        img = cv2.resize(rgb, (w2, h2), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    else:
        img, w2, h2 = rgb, W, H
    pf = encoder.patch_features(img)
    sx, sy = W / w2, H / h2
    # pixel centres at integer coordinates: u_orig = (u_resized + 0.5) * scale - 0.5
    xs = (np.asarray(pf.xs, dtype=np.float64) + 0.5) * sx - 0.5
    ys = (np.asarray(pf.ys, dtype=np.float64) + 0.5) * sy - 0.5
    gh, gw = pf.grid_hw
    uu, vv = np.meshgrid(xs, ys)
    pixels = np.stack([uu.ravel(), vv.ravel()], axis=1)
    bearings = np.stack([(pixels[:, 0] - K[0, 2]) / K[0, 0], (pixels[:, 1] - K[1, 2]) / K[1, 1]], axis=1)
    tokens = np.asarray(pf.tokens, dtype=np.float32)
    if tokens.shape[0] != gh * gw:
        raise InvalidInputError(f"backbone returned {tokens.shape[0]} tokens for a {gh}x{gw} grid")
    # mean colour of each patch's cell (the image area-resampled to the token grid)
    small = cv2.resize(img, (int(gw), int(gh)), interpolation=cv2.INTER_AREA).reshape(-1, 3)
    colours = (small.astype(np.float32) / 255.0)
    return ImagePatches(tokens, pixels.astype(np.float32), bearings.astype(np.float32), (int(gh), int(gw)),
                        xs, ys, (H, W), K, colours)


class EfficientNetMidLevel:
    """Patch tokens from *mid-level* blocks of the lifting side's frozen EfficientNet-Lite.

    The encoder interface's ``patch_features`` of EfficientNet-Lite are its 1280-d head features,
    trained for ImageNet classes: a probe (synthetic room, 48 keyframes; prior-only matching of goal
    patches to lifted Gaussian features) found them a poor *local* descriptor (median correspondence
    error 0.60 m on the mapped frames, 22 % within 0.25 m) and the 112-channel output of block 10 (stride
    16) far better (0.17 m, 64 %), with block 7 (80 channels) adding a little on novel views. So for this
    backbone the tokens are the L2-normalised outputs of ``blocks`` (pooled to the stride-16 grid of
    the head), concatenated; the same frozen weights, read earlier. Other encoders (DINOv2, CLIP) keep
    their own ``patch_features``.
    """

    def __init__(self, encoder, blocks: tuple[int, ...] = (10,), long_side: int | None = None):
        import torch  # noqa: F401

        self.encoder = encoder
        self.model = encoder.model
        self.blocks = tuple(int(b) for b in blocks)
        nb = len(self.model._blocks)
        if not self.blocks or any(b < 0 or b >= nb for b in self.blocks):
            raise InvalidInputError(f"blocks must lie in 0..{nb - 1}, got {self.blocks}")
        self.long_side = None if long_side is None else int(long_side)

    @property
    def identity(self) -> dict:
        ident = getattr(self.encoder, "identity", None)
        base = ident.to_dict() if ident is not None else {"name": type(self.encoder).__name__}
        return {"encoder": base, "reader": "efficientnet-mid-level", "blocks": list(self.blocks),
                "long_side": self.long_side}

    def patch_features(self, rgb: np.ndarray):
        """Tokens of ``rgb`` (resized to ``long_side`` when set, else as given)."""
        import torch
        import torch.nn.functional as F

        from shared.encoders.base import PatchFeatures
        from shared.encoders.efficientnet import cell_centres

        H, W = rgb.shape[:2]
        s = 1.0 if self.long_side is None else self.long_side / max(H, W)
        img = rgb
        if abs(s - 1.0) > 1e-6:
            img = cv2.resize(rgb, (max(8, int(round(W * s))), max(8, int(round(H * s)))),
                             interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
        m = self.model
        dev = next(m.parameters()).device
        x = (torch.from_numpy(np.ascontiguousarray(img)).to(dev).permute(2, 0, 1)[None].float() - 127.0) / 128.0
        x = x.contiguous(memory_format=torch.channels_last)  # the encoder's weights are channels-last
        outs = {}
        last = max(self.blocks)
        with torch.inference_mode():
            x = m._swish(m._bn0(m._conv_stem(x)))
            for i, blk in enumerate(m._blocks):
                x = blk(x)
                if i in self.blocks:
                    outs[i] = x
                if i >= last:
                    break
            # the head grid: stride 16 of the (dilated) network
            xs = cell_centres(m, img.shape[1])
            ys = cell_centres(m, img.shape[0])
            gh, gw = len(ys), len(xs)
            parts = []
            for b in self.blocks:
                t = outs[b]
                if t.shape[2:] != (gh, gw):
                    t = F.adaptive_avg_pool2d(t, (gh, gw))
                t = t[0].permute(1, 2, 0).reshape(gh * gw, -1)
                parts.append(t / t.norm(dim=1, keepdim=True).clamp_min(1e-6))
            tok = torch.cat(parts, dim=1).cpu().numpy().astype(np.float32)
        xs = (xs + 0.5) * (W / img.shape[1]) - 0.5
        ys = (ys + 0.5) * (H / img.shape[0]) - 0.5
        return PatchFeatures(tokens=tok, grid_hw=(gh, gw), xs=xs, ys=ys, image_hw=(H, W))


def make_patch_backbone(encoder, blocks: tuple[int, ...]):
    """The patch reader for ``encoder``: mid-level blocks for EfficientNet-Lite, the encoder's own
    ``patch_features`` otherwise. Returns (backbone, identity dict)."""
    if getattr(encoder, "name", "") == "efficientnet-lite0" and hasattr(encoder, "model"):
        bb = EfficientNetMidLevel(encoder, tuple(blocks))
        return bb, bb.identity
    ident = getattr(encoder, "identity", None)
    return encoder, {"encoder": ident.to_dict() if ident is not None else {"name": type(encoder).__name__},
                     "reader": "patch_features"}
