"""The "oracle" encoder: ground-truth semantics from the simulator's semantic channel.

For the ground-truth rows of the ablation table only (the settings refuse to build it unless
``GSM_ENCODER_ORACLE_ALLOWED=true``); it never runs on a real robot, which has no semantic channel.

Features are class histograms: the semantic-id image (class ids, ``class_names[id]``) is cut into
``stride x stride`` blocks and each block's feature is the fraction of its pixels of every class
(one-hot for uniform blocks). A category query is the one-hot vector of its class; relevancy is the
softmax (temperature 10) of the cosine of the feature with every class's one-hot vector.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from shared.encoders.base import (Classification, DenseFeatures, ImageEncoder, PatchFeatures, Query, Readout,
                                  check_rgb, check_semantic)
from shared.encoders.errors import EncoderInputError, UnknownCategoryError
from shared.encoders.imagenet_vocab import canonical_category

__all__ = ["OracleEncoder"]


class OracleEncoder(ImageEncoder):
    name = "oracle"
    version = "semantic-histogram-1"
    needs_semantic = True

    def __init__(self, class_names: Sequence[str], *, vocabulary: Sequence[str] | None = None,
                 stride: int = 4, temperature: float = 10.0, ignore: Sequence[str] = ("void",)):
        if len(class_names) < 2:
            raise ValueError("the oracle needs at least two semantic classes")
        self.class_names = tuple(str(c) for c in class_names)
        self.stride = int(stride)
        if self.stride < 1:
            raise ValueError("stride must be >= 1")
        self.temperature = float(temperature)
        self.ignore = tuple(ignore)
        self.feature_dim = len(self.class_names)
        self._index = {c: i for i, c in enumerate(self.class_names)}
        queryable = self.queryable_categories()
        self.vocabulary = tuple(self._class_of(c) for c in (vocabulary or queryable))

    @property
    def settings(self) -> dict[str, Any]:
        return {"stride": self.stride, "classes": list(self.class_names)}

    def queryable_categories(self) -> tuple[str, ...]:
        return tuple(c for c in self.class_names if c not in self.ignore)

    def _class_of(self, category: str) -> str:
        if category in self._index:
            return category
        key = canonical_category(category)
        if key in self._index:
            return key
        raise UnknownCategoryError(category, self.queryable_categories())

    # -- features
    def _histograms(self, semantic: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        H, W = semantic.shape
        s = self.stride
        gh, gw = -(-H // s), -(-W // s)
        K = self.feature_dim
        ids = np.where((semantic >= 0) & (semantic < K), semantic, -1).astype(np.int64)
        yy, xx = np.mgrid[0:H, 0:W]
        cell = (yy // s) * gw + (xx // s)
        ok = ids >= 0
        hist = np.bincount(cell[ok] * K + ids[ok], minlength=gh * gw * K).astype(np.float32).reshape(gh * gw, K)
        count = np.bincount(cell.ravel(), minlength=gh * gw).astype(np.float32)
        hist /= np.maximum(count, 1.0)[:, None]
        # cell centres: the centre of each block (clipped to the image for the last partial block)
        xs = np.array([(j * s + min((j + 1) * s, W) - 1) / 2.0 for j in range(gw)])
        ys = np.array([(i * s + min((i + 1) * s, H) - 1) / 2.0 for i in range(gh)])
        return hist.reshape(gh, gw, K), xs, ys

    def dense_features(self, rgb: np.ndarray | None, *, semantic: np.ndarray | None = None) -> DenseFeatures:
        if semantic is None:
            raise EncoderInputError("the oracle encoder needs the simulator's semantic image (semantic=...)")
        hw = None if rgb is None else check_rgb(rgb).shape[:2]
        sem = check_semantic(semantic, hw)
        hist, xs, ys = self._histograms(sem)
        return DenseFeatures(hist, xs, ys, sem.shape)

    def patch_features(self, rgb: np.ndarray) -> PatchFeatures:
        raise EncoderInputError("the oracle encoder has no patch tokens of an RGB image")

    # -- queries
    def text_query(self, category: str) -> Query:
        cls = self._class_of(category)
        k = self._index[cls]
        emb = np.zeros(self.feature_dim, np.float32)
        emb[k] = 1.0
        order = [k] + [i for i in range(self.feature_dim) if i != k]
        W = np.eye(self.feature_dim, dtype=np.float32)[order]
        readout = Readout(
            weight=W,
            bias=np.zeros(self.feature_dim, np.float32),
            groups=np.arange(self.feature_dim, dtype=np.int64),
            normalize=True,
            temperature=self.temperature,
            mode="softmax",
            group_names=tuple(self.class_names[i] for i in order),
        )
        return Query(category=cls, embedding=emb, readout=readout, encoder=self.identity)

    def classify(self, rgb: np.ndarray | None, *, semantic: np.ndarray | None = None,
                 vocabulary: Sequence[str] | None = None) -> Classification:
        """The vocabulary class covering most pixels (centre-weighted: a goal image shows its object)."""
        if semantic is None:
            raise EncoderInputError("the oracle encoder needs the simulator's semantic image (semantic=...)")
        hw = None if rgb is None else check_rgb(rgb).shape[:2]
        sem = check_semantic(semantic, hw)
        vocab = self.vocabulary if vocabulary is None else tuple(self._class_of(c) for c in vocabulary)
        H, W = sem.shape
        yy, xx = np.mgrid[0:H, 0:W]
        wgt = np.exp(-0.5 * (((yy - (H - 1) / 2) / (0.35 * H)) ** 2 + ((xx - (W - 1) / 2) / (0.35 * W)) ** 2))
        scores = {}
        for c in vocab:
            scores[c] = float(wgt[sem == self._index[c]].sum())
        tot = sum(scores.values())
        if tot <= 0:
            scores = {c: 1.0 / len(vocab) for c in vocab}
        else:
            scores = {c: v / tot for c, v in scores.items()}
        best = max(vocab, key=lambda c: scores[c])
        return Classification(best, scores, "model", {"oracle": True})
