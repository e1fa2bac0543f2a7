"""How well the map's colour images agree with its keyframe poses and intrinsics: a self-calibration check.

The keyframe pose stage treats a keyframe's colour image as taken by its recorded camera (pose
``world_from_camera``, intrinsics ``K``). Where a sensor's colour camera is not the camera the poses
describe (7-Scenes: poses tracked on the depth camera, colour from a second camera with its own focal
length and a small rotation), the keyframes' own colour matches disagree with their poses, and no
choice of 3D points (depth shifted, triangulated, one keyframe or several) makes several keyframes
agree with one goal camera. This module measures that from the map alone:

* :func:`keyframe_pair_matches`: SIFT matches between neighbouring keyframes (known poses, a baseline);
* :func:`epipolar_residuals`: each match's distance (pixels) to its epipolar line under a colour camera
  model (intrinsics, a rotation to the posed camera);
* :func:`matching_pair_share`: how many neighbouring keyframes match each other at all (the keyframe
  stage's gate: on a map whose images give SIFT little to match, it verifies nothing);
* :func:`calibrate_colour_camera`: the model (focal length, principal point, rotation) that minimizes
  them (robust least squares), beside the residual of the recorded model. A consistent sensor (or a
  simulator) estimates the recorded model and a residual near zero.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np


@dataclass
class PairMatches:
    """Matched colour pixels of keyframes ``a`` and ``b``: ``uv_a [m, 2]``, ``uv_b [m, 2]`` (pixels), and
    their recorded ``world_from_camera`` 4x4 poses (optical)."""

    a: int
    b: int
    uv_a: np.ndarray
    uv_b: np.ndarray
    T_a: np.ndarray
    T_b: np.ndarray


@dataclass
class ColourCalibration:
    """A colour camera model against the recorded one (:func:`calibrate_colour_camera`): intrinsics
    ``focal_px`` / ``cx`` / ``cy`` (pixels), ``rotvec`` (the colour camera's rotation in the posed camera's
    frame, axis-angle rad), the median epipolar residual (pixels) of the recorded model and of this one,
    over ``pairs`` keyframe pairs and ``matches`` matches."""

    focal_px: float
    cx: float
    cy: float
    rotvec: np.ndarray
    recorded_px: float
    calibrated_px: float
    pairs: int
    matches: int
    recorded: dict = field(default_factory=dict)

    @property
    def rotation_deg(self) -> float:
        return float(np.degrees(np.linalg.norm(self.rotvec)))

    def as_dict(self) -> dict:
        return {"focal_px": round(self.focal_px, 2), "cx": round(self.cx, 2), "cy": round(self.cy, 2),
                "rotation_deg": round(self.rotation_deg, 3), "rotvec": [round(float(v), 5) for v in self.rotvec],
                "epipolar_px_recorded": round(self.recorded_px, 3), "epipolar_px_calibrated": round(self.calibrated_px, 3),
                "pairs": self.pairs, "matches": self.matches, "recorded": self.recorded}


def keyframe_pair_matches(feats: Sequence, poses: dict[int, np.ndarray], neighbours: int = 2, ratio: float = 0.8,
                          min_baseline_m: float = 0.02, min_matches: int = 30) -> list[PairMatches]:
    """Matches of each keyframe with its ``neighbours`` nearest keyframes (camera centres at least
    ``min_baseline_m`` apart: an epipolar line needs a baseline), each pair once. ``feats``: per keyframe
    an object with ``keyframe_id``, ``uv [n, 2]``, ``desc [n, 128]`` (``keyframe_pose.KeyframeFeatures``);
    ``poses``: keyframe id -> ``world_from_camera``. Pairs with fewer than ``min_matches`` are left out."""
    from services.localization.sift_matching import mutual_matches

    by_id = {int(f.keyframe_id): f for f in feats if int(f.keyframe_id) in poses}
    ids = sorted(by_id)
    C = np.array([poses[i][:3, 3] for i in ids], np.float64).reshape(-1, 3)
    done, out = set(), []
    for j, a in enumerate(ids):
        d = np.linalg.norm(C - C[j], axis=1)
        for k in [k for k in np.argsort(d, kind="stable") if d[k] >= min_baseline_m][:neighbours]:
            b = ids[int(k)]
            if (min(a, b), max(a, b)) in done:
                continue
            done.add((min(a, b), max(a, b)))
            ia, ib = mutual_matches(by_id[a].desc, by_id[b].desc, ratio)
            if len(ia) >= min_matches:
                out.append(PairMatches(a, b, by_id[a].uv[ia], by_id[b].uv[ib], np.asarray(poses[a], np.float64),
                                       np.asarray(poses[b], np.float64)))
    return out


def _rotation(rotvec: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(rotvec, np.float64).reshape(3, 1))[0]


def epipolar_residuals(pairs: Sequence[PairMatches], focal_px: float, cx: float, cy: float,
                       rotvec: np.ndarray | None = None) -> np.ndarray:
    """Signed distance (pixels, ``[sum m]``) of each ``uv_b`` to the epipolar line of its ``uv_a`` when
    the colour images come from a camera with intrinsics (``focal_px``, ``cx``, ``cy``) rotated by
    ``rotvec`` (axis-angle, rad) from the posed camera: colour ``world_from_camera`` = pose @ R."""
    K = np.array([[focal_px, 0.0, cx], [0.0, focal_px, cy], [0.0, 0.0, 1.0]])
    Ki = np.linalg.inv(K)
    R = np.eye(3) if rotvec is None else _rotation(rotvec)
    out = []
    for p in pairs:
        Ra, Rb = p.T_a[:3, :3] @ R, p.T_b[:3, :3] @ R
        R_ba = Rb.T @ Ra  # colour b from colour a
        t = Rb.T @ (p.T_a[:3, 3] - p.T_b[:3, 3])
        t = t / max(np.linalg.norm(t), 1e-12)
        E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R_ba
        F = Ki.T @ E @ Ki
        lines = np.c_[p.uv_a, np.ones(len(p.uv_a))] @ F.T
        out.append((lines * np.c_[p.uv_b, np.ones(len(p.uv_b))]).sum(1) / np.maximum(np.linalg.norm(lines[:, :2], axis=1), 1e-12))
    return np.concatenate(out) if out else np.zeros(0)


def matching_pair_share(pairs: Sequence[PairMatches], K: np.ndarray, px: float, min_matches: int) -> float:
    """The share of keyframe ``pairs`` with at least ``min_matches`` matches within ``px`` pixels of
    their epipolar lines under the recorded intrinsics ``K`` (nan without pairs): whether the map's
    keyframes can be posed against each other by their SIFT matches at all."""
    if not pairs:
        return float("nan")
    K = np.asarray(K, np.float64)
    f = 0.5 * (K[0, 0] + K[1, 1])
    return float(np.mean([int((np.abs(epipolar_residuals([p], f, K[0, 2], K[1, 2])) < px).sum()) >= min_matches
                          for p in pairs]))


def calibrate_colour_camera(pairs: Sequence[PairMatches], K: np.ndarray, scale_px: float = 1.0
                            ) -> ColourCalibration | None:
    """The colour camera model (one focal length, principal point, rotation to the posed camera) that
    minimizes the matches' epipolar residuals (soft-L1 loss at ``scale_px``), from the recorded ``K``
    and no rotation; None without pairs. The colour camera's offset from the posed camera (a
    baseline of centimetres) is not solved: epipolar lines of nearby keyframes barely see it."""
    from scipy.optimize import least_squares

    n = int(sum(len(p.uv_a) for p in pairs))
    if n < 8:
        return None
    K = np.asarray(K, np.float64)
    f0 = 0.5 * (K[0, 0] + K[1, 1])
    p0 = np.array([f0, K[0, 2], K[1, 2], 0.0, 0.0, 0.0])
    res = least_squares(lambda p: epipolar_residuals(pairs, p[0], p[1], p[2], p[3:]), p0, loss="soft_l1",
                        f_scale=scale_px, x_scale=[0.01 * f0, 2.0, 2.0, 1e-3, 1e-3, 1e-3])
    rec = float(np.median(np.abs(epipolar_residuals(pairs, *p0[:3]))))
    cal = float(np.median(np.abs(res.fun)))
    return ColourCalibration(float(res.x[0]), float(res.x[1]), float(res.x[2]), res.x[3:].copy(), rec, cal, len(pairs), n,
                             {"focal_px": round(float(f0), 2), "cx": round(float(K[0, 2]), 2), "cy": round(float(K[1, 2]), 2)})


__all__ = ["PairMatches", "ColourCalibration", "keyframe_pair_matches", "epipolar_residuals", "matching_pair_share",
           "calibrate_colour_camera"]
