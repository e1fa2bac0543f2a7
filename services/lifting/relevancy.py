"""Relevancy images: per-pixel relevancy of categories on RGB frames, saved as PNG overlays.

``gsm lift relevancy --image a.png --image b.png --category couch --category chair --out DIR``
writes ``DIR/<image stem>_<category>.png`` (the frame, the relevancy as a heat map blended over
it, and a cross at the peak) and ``DIR/relevancy.json`` (peak pixel, peak value, the frame's
predicted category) for each pair.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from shared.encoders.base import ImageEncoder, check_rgb

__all__ = ["RelevancyPeak", "relevancy_overlay", "relevancy_peak", "save_relevancy_images", "read_rgb"]


@dataclass
class RelevancyPeak:
    image: str
    category: str
    peak_uv: tuple[int, int]
    peak: float
    mean: float
    predicted_category: str
    png: str


def read_rgb(path: str | Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(f"cannot read an image from {path}")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def relevancy_peak(rel: np.ndarray, smooth_px: float = 0.0) -> tuple[int, int]:
    """(u, v) of the maximum of a relevancy image (optionally Gaussian-smoothed first)."""
    r = np.asarray(rel, dtype=np.float32)
    if smooth_px > 0:
        r = cv2.GaussianBlur(r, (0, 0), smooth_px)
    v, u = np.unravel_index(int(np.argmax(r)), r.shape)
    return int(u), int(v)


def relevancy_overlay(rgb: np.ndarray, rel: np.ndarray, alpha: float = 0.55,
                      peak: tuple[int, int] | None = None, label: str | None = None) -> np.ndarray:
    """RGB uint8: ``rgb`` with ``rel`` ([0, 1], any size: resized) blended as a heat map."""
    rgb = check_rgb(rgb)
    H, W = rgb.shape[:2]
    r = np.clip(np.asarray(rel, dtype=np.float32), 0.0, 1.0)
    if r.shape != (H, W):
        r = cv2.resize(r, (W, H), interpolation=cv2.INTER_LINEAR)
    heat = cv2.applyColorMap((r * 255).astype(np.uint8), cv2.COLORMAP_JET)[:, :, ::-1]
    a = (alpha * r[..., None]).astype(np.float32)
    out = (rgb.astype(np.float32) * (1 - a) + heat.astype(np.float32) * a).astype(np.uint8)
    out = np.ascontiguousarray(out)
    if peak is not None:
        cv2.drawMarker(out, (int(peak[0]), int(peak[1])), (255, 255, 255), cv2.MARKER_CROSS, 24, 3)
        cv2.drawMarker(out, (int(peak[0]), int(peak[1])), (0, 0, 0), cv2.MARKER_CROSS, 24, 1)
    if label:
        cv2.putText(out, label, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 3, cv2.LINE_AA)
        cv2.putText(out, label, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def save_relevancy_images(encoder: ImageEncoder, images: Sequence[str | Path], categories: Sequence[str],
                          out_dir: str | Path, out_scale: float = 0.25) -> list[RelevancyPeak]:
    """Relevancy of every category on every image; PNGs + ``relevancy.json`` into ``out_dir``.

    The relevancy is computed at ``out_scale`` of the image size (interpolated logits) and resized."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    peaks: list[RelevancyPeak] = []
    for path in images:
        rgb = read_rgb(path)
        H, W = rgb.shape[:2]
        dense = encoder.dense_features(rgb)
        try:
            pred = encoder.classify(rgb).category
        except Exception:  # noqa: BLE001 - encoders without a classifier still draw maps
            pred = ""
        for cat in categories:
            oh, ow = max(1, int(round(H * out_scale))), max(1, int(round(W * out_scale)))
            rel = encoder.relevancy_image(rgb, cat, dense=dense, out_hw=(oh, ow))
            full = cv2.resize(rel, (W, H), interpolation=cv2.INTER_LINEAR)
            pk = relevancy_peak(full)
            stem = Path(path).name.split(".")[0]
            png = out / f"{stem}_{cat.replace(' ', '-')}.png"
            img = relevancy_overlay(rgb, full, peak=pk, label=f"{cat}: max {full.max():.2f}")
            cv2.imwrite(str(png), img[:, :, ::-1])
            peaks.append(RelevancyPeak(str(path), cat, pk, float(full.max()), float(full.mean()), pred, str(png)))
    (out / "relevancy.json").write_text(json.dumps([asdict(p) for p in peaks], indent=2))
    return peaks
