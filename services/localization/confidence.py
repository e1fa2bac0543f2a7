"""A confidence that means something (beyond the paper): the estimated probability that the goal camera
is within 0.5 m and the target on the right instance.

Features of one estimate (:func:`confidence_features`, all from what the pipeline already computed, plus
one small render):

================  =========================================================================================
``inliers``       log(1 + goal patches whose attended point reprojects within one patch cell at the final pose)
``inlier_share``  that count over the goal patches
``reproj_cells``  their median reprojection error (patch cells)
``view_agree``    log(0.05 + camera move, m, of the last view pass): a pose the view pass confirms moves little
``margin``        the winner's selection score minus the runner-up's, over the winner's (0 with one candidate)
``semantic``      the winning region's mean semantic score (clipped to [0, 1])
``render_ncc``    how much the map rendered at the estimated camera looks like the goal image (NCC in [-1, 1],
                  ``refine.render_similarity``): a goal that is not in this map looks like nothing there
================  =========================================================================================

Model: logistic regression on the standardised features (:class:`ConfidenceModel`), fitted by
``gsm localize calibrate`` on generated homes' goals, in-map and out-of-map (goal images of another
home: label 0), shipped as ``confidence_model.json`` beside this module with the commit it was fitted
at; :func:`reliability` / :func:`expected_calibration_error` report how well it is calibrated.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from services.localization.errors import InvalidInputError

FEATURES = ("inliers", "inlier_share", "reproj_cells", "view_agree", "margin", "semantic", "render_ncc")
#: the shipped model
MODEL_PATH = Path(__file__).with_name("confidence_model.json")
#: below this probability ``details["confidence"]["reason"]`` says to keep exploring
LOW_CONFIDENCE = 0.25
#: what the confidence estimates
LABEL = "goal camera within 0.5 m and the target on the goal instance (generated homes; on real data: the camera)"


# ------------------------------------------------------------------------------------------- features
def confidence_features(est, K: np.ndarray, width: int, height: int, gmap=None, goal_rgb=None,
                        render_long_side: int = 160) -> dict[str, float] | None:
    """The features of ``est`` (an ``Estimate`` with ``correspondences``; see the module docstring) for a
    goal image of ``width`` x ``height`` pixels and intrinsics ``K``; ``render_ncc`` needs the map
    ``gmap`` and ``goal_rgb`` (-1 without). None when the estimate has no correspondences (the peer
    methods)."""
    from services.localization.rays import project_to_camera

    if est.correspondences is None:
        return None
    px, X, _ = est.correspondences
    T = np.asarray(est.world_from_camera, np.float64)
    xs = np.unique(np.round(px[:, 0], 3))
    cell = float(np.median(np.diff(xs))) if xs.size > 1 else 16.0
    uv, z, _ = project_to_camera(np.asarray(X, np.float64), T, np.asarray(K, np.float64), 1 << 30, 1 << 30)
    err = np.where(z > 0, np.linalg.norm(uv - px, axis=1), np.inf) / cell
    inl = err < 1.0
    n_in = int(inl.sum())
    vp = est.details.get("view_passes") or []
    moved = next((float(r["moved_m"]) for r in reversed(vp) if "moved_m" in r), None)
    scores = sorted((float(c.geometric_score) for c in est.candidates if c.geometric_score is not None), reverse=True)
    margin = 0.0 if len(scores) < 2 else (scores[0] - scores[1]) / max(scores[0], 1e-12)
    win = next((c for c in est.candidates if c.region_id == est.region_id), None)
    ncc = -1.0
    if gmap is not None and goal_rgb is not None:
        from services.localization.refine import render_similarity

        ncc = render_similarity(gmap, goal_rgb, K, T, render_long_side)
    return {"inliers": math.log1p(n_in), "inlier_share": n_in / max(len(px), 1),
            "reproj_cells": float(np.median(err[inl])) if n_in else 1.0,
            "view_agree": math.log(0.05 + (moved if moved is not None else 1.0)),
            "margin": float(np.clip(margin, 0.0, 1.0)) if scores else 0.0,
            "semantic": float(np.clip(win.semantic_score, 0.0, 1.0)) if win is not None else 0.0,
            "render_ncc": float(ncc)}


# --------------------------------------------------------------------------------------------- model
@dataclass
class ConfidenceModel:
    """p = sigmoid(intercept + coef . (x - mean) / scale) over :data:`FEATURES` (or ``features``)."""

    coef: np.ndarray
    intercept: float
    mean: np.ndarray
    scale: np.ndarray
    features: tuple[str, ...] = FEATURES
    meta: dict = field(default_factory=dict)

    def matrix(self, rows: Sequence[dict]) -> np.ndarray:
        return np.array([[float(r[f]) for f in self.features] for r in rows], np.float64).reshape(-1, len(self.features))

    def logits(self, Xf: np.ndarray) -> np.ndarray:
        return self.intercept + ((np.asarray(Xf, np.float64) - self.mean) / self.scale) @ self.coef

    def predict(self, Xf: np.ndarray) -> np.ndarray:
        """``[N]`` probabilities of the feature rows ``Xf [N, F]``."""
        return _sigmoid(self.logits(Xf))

    def contributions(self, row: dict) -> dict[str, float]:
        """Each feature's term in the logit of ``row`` (negative: it lowers the confidence)."""
        x = self.matrix([row])[0]
        return {f: float(c * (v - m) / s) for f, c, v, m, s in zip(self.features, self.coef, x, self.mean, self.scale)}

    def to_dict(self) -> dict:
        return {"features": list(self.features), "coef": self.coef.tolist(), "intercept": float(self.intercept),
                "mean": self.mean.tolist(), "scale": self.scale.tolist(), **self.meta}

    @classmethod
    def from_dict(cls, d: dict) -> "ConfidenceModel":
        feats = tuple(d["features"])
        meta = {k: v for k, v in d.items() if k not in ("features", "coef", "intercept", "mean", "scale")}
        m = cls(np.asarray(d["coef"], np.float64), float(d["intercept"]), np.asarray(d["mean"], np.float64),
                np.asarray(d["scale"], np.float64), feats, meta)
        if not (len(m.coef) == len(m.mean) == len(m.scale) == len(feats)) or np.any(m.scale <= 0):
            raise InvalidInputError("confidence model: features, coef, mean and scale differ in length or scale <= 0")
        return m

    def save(self, path: Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def load(cls, path: Path) -> "ConfidenceModel":
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise InvalidInputError(f"cannot read a confidence model from {path}: {exc}") from None

    @classmethod
    def shipped(cls) -> "ConfidenceModel | None":
        """The model shipped with the package (:data:`MODEL_PATH`), None before one was fitted."""
        return cls.load(MODEL_PATH) if MODEL_PATH.is_file() else None


def _sigmoid(z):
    return 1.0 / (1.0 + np.exp(-np.clip(z, -40, 40)))


def fit_logistic(Xf: np.ndarray, y: np.ndarray, l2: float = 1.0, features: Sequence[str] = FEATURES) -> ConfidenceModel:
    """Logistic regression of labels ``y [N]`` (0/1) on feature rows ``Xf [N, F]``, standardised, with an L2
    penalty ``l2`` on the coefficients (not the intercept): the mean log loss + l2 / (2 N) |w|^2,
    minimised by L-BFGS (convex: one optimum)."""
    from scipy.optimize import minimize

    Xf = np.asarray(Xf, np.float64)
    y = np.asarray(y, np.float64).reshape(-1)
    if Xf.ndim != 2 or Xf.shape[0] != y.size or Xf.shape[1] != len(features):
        raise InvalidInputError(f"features {Xf.shape} do not fit labels {y.shape} and {len(features)} feature names")
    if y.size < 2 or np.all(y == y[0]):
        raise InvalidInputError("calibration needs both right and wrong estimates")
    mean = Xf.mean(0)
    scale = Xf.std(0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    Z = (Xf - mean) / scale
    n = y.size

    def loss(w):
        z = w[0] + Z @ w[1:]
        # log(1 + e^z) - y z, stable
        ll = np.logaddexp(0.0, z) - y * z
        p = _sigmoid(z)
        g = np.concatenate([[np.sum(p - y)], Z.T @ (p - y)]) / n
        g[1:] += l2 / n * w[1:]
        return float(ll.mean() + 0.5 * l2 / n * w[1:] @ w[1:]), g

    r = minimize(loss, np.zeros(Z.shape[1] + 1), jac=True, method="L-BFGS-B")
    return ConfidenceModel(r.x[1:], float(r.x[0]), mean, scale, tuple(features))


# --------------------------------------------------------------------------------------- calibration
def reliability(p: np.ndarray, y: np.ndarray, bins: int = 5) -> list[dict]:
    """The reliability table of predictions ``p [N]`` against outcomes ``y [N]``: ``bins`` equal-width
    bins of [0, 1] (the last closed), each with its count, mean prediction and observed rate (empty
    bins left out)."""
    p = np.asarray(p, np.float64).reshape(-1)
    y = np.asarray(y, np.float64).reshape(-1)
    if p.shape != y.shape:
        raise InvalidInputError(f"{p.size} predictions for {y.size} outcomes")
    idx = np.minimum((p * bins).astype(int), bins - 1)
    out = []
    for b in range(bins):
        m = idx == b
        if m.any():
            out.append({"bin": [b / bins, (b + 1) / bins], "n": int(m.sum()), "mean_confidence": float(p[m].mean()),
                        "observed": float(y[m].mean())})
    return out


def expected_calibration_error(p: np.ndarray, y: np.ndarray, bins: int = 5) -> float:
    """ECE: the count-weighted mean |mean prediction - observed rate| over the :func:`reliability` bins."""
    rows = reliability(p, y, bins)
    n = sum(r["n"] for r in rows)
    return float(sum(r["n"] * abs(r["mean_confidence"] - r["observed"]) for r in rows) / max(n, 1))


# ---------------------------------------------------------------------------------------- application
_NAMES = {"inliers": "few goal patches agree with the pose", "inlier_share": "a small share of the goal patches "
          "agrees with the pose", "reproj_cells": "the agreeing patches reproject loosely",
          "view_agree": "the view pass moved the camera far", "margin": "other candidate places score about as high",
          "semantic": "the winning region barely matches the goal's category",
          "render_ncc": "the map seen from the estimated camera does not look like the goal image"}


def apply_confidence(est, K: np.ndarray, goal_rgb, gmap, model: ConfidenceModel | None,
                     render_long_side: int = 160) -> None:
    """Set ``est.confidence`` to the model's probability (:data:`LABEL`) and ``est.details["confidence"]``
    (the features, the model's commit, the earlier heuristic as ``heuristic`` and, below
    :data:`LOW_CONFIDENCE`, a ``reason`` naming the features that lowered it most). Without a model or
    features (the peer methods) the estimate keeps its heuristic value and the details say so."""
    H, W = goal_rgb.shape[:2]
    info: dict = {"heuristic": float(est.confidence)}
    feats = confidence_features(est, K, W, H, gmap, goal_rgb, render_long_side) if model is not None else None
    if feats is None:
        info["model"] = None
        info["why"] = ("no confidence model" if model is None else
                       f"method {est.method} reports no correspondences: the heuristic stands")
        est.details["confidence"] = info
        return
    p = float(model.predict(model.matrix([feats]))[0])
    info.update({"model": model.meta.get("fitted_at_commit"), "probability_of": LABEL,
                 "features": {k: round(v, 4) for k, v in feats.items()}})
    if p < LOW_CONFIDENCE:
        worst = sorted(model.contributions(feats).items(), key=lambda kv: kv[1])[:2]
        why = "; ".join(_NAMES[k] for k, v in worst if v < 0) or "the features are weak together"
        info["reason"] = (f"low confidence ({p:.2f}): {why}. The goal may not be in this map (or not in its mapped "
                          "part): keep exploring")
    est.confidence = p
    est.details["confidence"] = info


__all__ = ["FEATURES", "LABEL", "LOW_CONFIDENCE", "MODEL_PATH", "ConfidenceModel", "apply_confidence",
           "confidence_features", "expected_calibration_error", "fit_logistic", "reliability"]
