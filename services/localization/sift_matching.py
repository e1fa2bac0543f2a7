"""SIFT features and their mutual matches (OpenCV): what the keyframe pose stage matches a goal image with,
and what the colour-camera check matches neighbouring keyframes with."""

from __future__ import annotations

import cv2
import numpy as np


def sift(rgb: np.ndarray, max_features: int, long_side: int) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints (pixels of ``rgb``, ``[n, 2]``) and RootSIFT descriptors (``[n, 128]`` float32, 0-255) of ``rgb``
    resized to ``long_side`` pixels on its longer side (never up)."""
    H, W = rgb.shape[:2]
    s = min(1.0, float(long_side) / max(H, W))
    img = rgb if s >= 1.0 else cv2.resize(rgb, (max(8, round(W * s)), max(8, round(H * s))), interpolation=cv2.INTER_AREA)
    gray = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    kps, desc = cv2.SIFT_create(nfeatures=int(max_features)).detectAndCompute(gray, None)
    uv = (np.array([k.pt for k in kps], np.float64).reshape(-1, 2) + 0.5) / s - 0.5
    if desc is None:
        return uv, np.zeros((0, 128), np.float32)
    # one order whatever OpenCV's threads did: the matches and the RANSAC's samples follow it
    order = np.lexsort((uv[:, 0], uv[:, 1], -np.array([k.response for k in kps], np.float64)))
    uv, desc = uv[order], desc[order]
    # RootSIFT (Arandjelovic & Zisserman 2012): L2 on sqrt(L1-normalised SIFT) is the Hellinger kernel,
    # scaled so it stores as uint8
    d = desc.astype(np.float32)
    return uv, np.sqrt(d / np.maximum(d.sum(1, keepdims=True), 1e-6)) * 512.0


def mutual_matches(da: np.ndarray, db: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(ia, ib)`` of descriptor matches a -> b (``[n, d]`` each, L2) that pass Lowe's
    ratio test and are mutual: b's nearest descriptor among all of a is the same point. The backward
    search runs for the forward survivors only (a quarter of the work of a full one)."""
    e = np.zeros(0, np.int64)
    if len(da) < 2 or len(db) < 2:
        return e, e
    bf = cv2.BFMatcher(cv2.NORM_L2)
    da, db = np.ascontiguousarray(da, np.float32), np.ascontiguousarray(db, np.float32)
    fwd = [p[0] for p in bf.knnMatch(da, db, k=2) if len(p) == 2 and p[0].distance < ratio * p[1].distance]
    if not fwd:
        return e, e
    ia = np.array([m.queryIdx for m in fwd], np.int64)
    ib = np.array([m.trainIdx for m in fwd], np.int64)
    ub, inv = np.unique(ib, return_inverse=True)
    back = np.array([m.trainIdx for m in bf.match(db[ub], da)], np.int64)
    keep = back[inv] == ia
    return ia[keep], ib[keep]


__all__ = ["sift", "mutual_matches"]
