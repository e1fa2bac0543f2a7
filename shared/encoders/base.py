"""The image-encoder interface and the small value types it returns.

An :class:`ImageEncoder` turns an RGB image (``uint8`` H x W x 3, RGB order) into

* dense features on a grid of cells (:class:`DenseFeatures`): ``features[h, w, C]`` plus the
  *pixel coordinates* of every cell centre (``xs[w]``, ``ys[h]``, pixel centres at integer
  coordinates, i.e. pixel ``(u, v)`` covers ``[u-0.5, u+0.5]``), so that a feature can be read at any
  pixel by bilinear interpolation between the cells around it (:meth:`DenseFeatures.sample`,
  :func:`cell_bilinear`);
* a :class:`Query` for a category name, in the same space as the dense features: a unit embedding
  for plain cosine scoring (paper eq. S_g) and a :class:`Readout`, the linear read-out that scores a
  feature against the query *and* its negatives (relevancy);
* a category for a whole image (:class:`Classification`) over a configured vocabulary;
* patch tokens for the localization's cross-attention (:class:`PatchFeatures`).

Every encoder has an :class:`EncoderIdentity` (name, version, the settings that change its
features, feature dimension); features and queries of different identities must never be compared
(:meth:`EncoderIdentity.require_same` raises :class:`~shared.encoders.errors.EncoderMismatchError`).
"""

from __future__ import annotations

import abc
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping, Sequence

import numpy as np

from shared.encoders.errors import (
    EncoderCapabilityError,
    EncoderInputError,
    EncoderMismatchError,
    UnknownCategoryError,
)

__all__ = [
    "EncoderIdentity",
    "DenseFeatures",
    "PatchFeatures",
    "Readout",
    "Query",
    "Classification",
    "ImageEncoder",
    "check_rgb",
    "check_semantic",
    "cell_bilinear",
    "interp_matrix",
    "group_logsumexp",
    "relevancy_from_logits",
    "normalize_rows",
]


# ----------------------------------------------------------------------------------------- inputs
def check_rgb(rgb: Any, name: str = "rgb") -> np.ndarray:
    """Validate an RGB image: ``uint8`` array H x W x 3 with H, W >= 8 (returned C-contiguous)."""
    if not isinstance(rgb, np.ndarray):
        raise EncoderInputError(f"{name} must be a numpy array, got {type(rgb).__name__}")
    if rgb.dtype != np.uint8:
        raise EncoderInputError(f"{name} must be uint8 (0-255, RGB order), got dtype {rgb.dtype}")
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise EncoderInputError(f"{name} must be H x W x 3, got shape {rgb.shape}")
    if rgb.shape[0] < 8 or rgb.shape[1] < 8:
        raise EncoderInputError(f"{name} is too small ({rgb.shape[0]}x{rgb.shape[1]}); need >= 8x8")
    return np.ascontiguousarray(rgb)


def check_semantic(semantic: Any, hw: tuple[int, int] | None = None) -> np.ndarray:
    """Validate a semantic-id image: integer array H x W (ids >= 0; negative = unlabelled)."""
    if not isinstance(semantic, np.ndarray):
        raise EncoderInputError(f"semantic must be a numpy array, got {type(semantic).__name__}")
    if semantic.ndim != 2 or not np.issubdtype(semantic.dtype, np.integer):
        raise EncoderInputError(
            f"semantic must be an integer H x W image of instance/object ids, got {semantic.dtype} "
            f"{semantic.shape}"
        )
    if hw is not None and semantic.shape != tuple(hw):
        raise EncoderInputError(f"semantic is {semantic.shape}, the rgb image is {tuple(hw)}")
    return semantic


def normalize_rows(x: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """L2-normalise the last axis (rows of zero length stay zero)."""
    x = np.asarray(x, dtype=np.float32)
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return x / np.maximum(n, eps)


# ----------------------------------------------------------------------------------------- identity
def _canonical(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)


@dataclass(frozen=True)
class EncoderIdentity:
    """Who made a feature: encoder name, version (code + weights), feature-shaping settings, dim."""

    name: str
    version: str
    feature_dim: int
    settings: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "version": self.version,
            "feature_dim": int(self.feature_dim),
            "settings": _canonical(dict(self.settings)),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "EncoderIdentity":
        try:
            return cls(
                name=str(d["name"]),
                version=str(d["version"]),
                feature_dim=int(d["feature_dim"]),
                settings=dict(d.get("settings", {})),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise EncoderMismatchError(f"not an encoder identity record: {exc}") from exc

    @property
    def fingerprint(self) -> str:
        """sha256 (first 16 hex digits) of the canonical JSON of :meth:`to_dict`."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def describe(self) -> str:
        return f"{self.name} {self.version} (dim {self.feature_dim}, id {self.fingerprint})"

    def require_same(self, other: "EncoderIdentity", what: str = "features") -> None:
        """Raise :class:`EncoderMismatchError` unless ``other`` is the same encoder configuration."""
        if self.to_dict() != other.to_dict():
            diffs = []
            a, b = self.to_dict(), other.to_dict()
            for key in ("name", "version", "feature_dim"):
                if a[key] != b[key]:
                    diffs.append(f"{key}: {a[key]!r} != {b[key]!r}")
            for key in sorted(set(a["settings"]) | set(b["settings"])):
                if a["settings"].get(key) != b["settings"].get(key):
                    diffs.append(f"settings.{key}: {a['settings'].get(key)!r} != {b['settings'].get(key)!r}")
            raise EncoderMismatchError(
                f"{what} were made by {self.describe()} but compared with {other.describe()}: "
                + "; ".join(diffs)
            )


# ----------------------------------------------------------------------------------------- dense maps
def interp_matrix(centres: np.ndarray, n_out: int, scale: float = 1.0) -> np.ndarray:
    """Linear-interpolation matrix ``M[n_out, n_cells]`` from cells at pixel ``centres`` to the pixel
    centres ``0..n_out-1`` (times ``scale`` when the output is a resized image), clamped at the edges."""
    i0, i1, f = _lin_weights(centres, n_out, scale)
    M = np.zeros((n_out, len(centres)), dtype=np.float32)
    rows = np.arange(n_out)
    np.add.at(M, (rows, i0), 1.0 - f)
    np.add.at(M, (rows, i1), f)
    return M


def cell_bilinear(
    xs: np.ndarray, ys: np.ndarray, u: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear weights of the 4 cells around pixel positions ``(u, v)``.

    ``xs[w]`` / ``ys[h]`` are increasing cell-centre pixel coordinates. Returns flat cell indices
    ``idx[n, 4]`` (``row * w + col``) and weights ``wt[n, 4]`` (summing to 1; positions outside the
    cell range are clamped to the border cells)."""
    xs = np.asarray(xs, dtype=np.float64)
    ys = np.asarray(ys, dtype=np.float64)
    w, h = xs.shape[0], ys.shape[0]
    tx = np.interp(np.asarray(u, dtype=np.float64), xs, np.arange(w, dtype=np.float64))
    ty = np.interp(np.asarray(v, dtype=np.float64), ys, np.arange(h, dtype=np.float64))
    x0 = np.clip(np.floor(tx).astype(np.int64), 0, w - 1)
    y0 = np.clip(np.floor(ty).astype(np.int64), 0, h - 1)
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    fx = (tx - x0).astype(np.float32)
    fy = (ty - y0).astype(np.float32)
    idx = np.stack([y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1], axis=1)
    wt = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    return idx, wt.astype(np.float32)


@dataclass(frozen=True)
class DenseFeatures:
    """A feature grid over an image.

    ``features[h, w, C]`` float32; the centre of cell ``(i, j)`` sits at pixel ``(xs[j], ys[i])`` of the
    *original* image (``image_hw = (H, W)``), pixel centres at integer coordinates."""

    features: np.ndarray
    xs: np.ndarray
    ys: np.ndarray
    image_hw: tuple[int, int]

    def __post_init__(self) -> None:
        f = self.features
        if f.ndim != 3 or f.shape[0] != len(self.ys) or f.shape[1] != len(self.xs):
            raise EncoderInputError(
                f"features {f.shape} do not match the cell grid ({len(self.ys)} x {len(self.xs)})"
            )

    @property
    def grid_hw(self) -> tuple[int, int]:
        return int(self.features.shape[0]), int(self.features.shape[1])

    @property
    def dim(self) -> int:
        return int(self.features.shape[2])

    def flat(self) -> np.ndarray:
        """Features as ``[h*w, C]`` (row-major cells, the indexing of :func:`cell_bilinear`)."""
        return self.features.reshape(-1, self.features.shape[2])

    def sample(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Bilinearly interpolated features ``[n, C]`` at pixel positions ``(u, v)`` of the image."""
        idx, wt = cell_bilinear(self.xs, self.ys, u, v)
        flat = self.flat()
        return np.einsum("nk,nkc->nc", wt, flat[idx]).astype(np.float32)

    def _axis_weights(self, out_hw: tuple[int, int] | None):
        H, W = self.image_hw
        oh, ow = (H, W) if out_hw is None else (int(out_hw[0]), int(out_hw[1]))
        return _lin_weights(self.ys, oh, H / oh), _lin_weights(self.xs, ow, W / ow)

    def upsample(
        self,
        out_hw: tuple[int, int] | None = None,
        values: np.ndarray | None = None,
        fn=None,
        chunk_pixels: int = 1 << 16,
    ) -> np.ndarray:
        """Interpolate ``values[h, w, K]`` (default: the features) bilinearly to every pixel of the
        image, or of an ``out_hw`` resized version of it; returns ``[H, W, K]`` float32, or
        ``fn(values_at_pixels[n, K]) -> [n, ...]`` evaluated in chunks of pixels (so that wide
        ``values`` never materialise at full resolution)."""
        vals = self.features if values is None else np.asarray(values, dtype=np.float32)
        if vals.shape[:2] != self.grid_hw:
            raise EncoderInputError(f"values {vals.shape} are not on the {self.grid_hw} cell grid")
        squeeze = vals.ndim == 2
        if squeeze:
            vals = vals[..., None]
        (y0, y1, fy), (x0, x1, fx) = self._axis_weights(out_hw)
        oh, ow = len(y0), len(x0)
        # along y first (cheap: h -> oh rows of w cells)
        rows = vals[y0] * (1.0 - fy)[:, None, None] + vals[y1] * fy[:, None, None]  # [oh, w, K]
        rows_per_chunk = max(1, chunk_pixels // max(ow, 1))
        outs = []
        for r in range(0, oh, rows_per_chunk):
            blk = rows[r : r + rows_per_chunk]
            v = blk[:, x0] * (1.0 - fx)[None, :, None] + blk[:, x1] * fx[None, :, None]  # [n, ow, K]
            if fn is None:
                outs.append(v.astype(np.float32))
            else:
                res = np.asarray(fn(v.reshape(-1, v.shape[-1])))
                outs.append(res.reshape((v.shape[0], ow) + res.shape[1:]))
        out = np.concatenate(outs, axis=0)
        if fn is None and squeeze:
            return out[..., 0]
        return out


def _lin_weights(centres: np.ndarray, n_out: int, scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each output pixel ``0..n_out-1``: the two cells ``i0, i1`` around it and the weight ``f``
    (float32) of ``i1`` (see :func:`interp_matrix`)."""
    centres = np.asarray(centres, dtype=np.float64)
    n = centres.shape[0]
    pix = (np.arange(n_out, dtype=np.float64) + 0.5) * scale - 0.5
    t = np.interp(pix, centres, np.arange(n, dtype=np.float64))
    i0 = np.clip(np.floor(t).astype(np.int64), 0, n - 1)
    i1 = np.minimum(i0 + 1, n - 1)
    return i0, i1, (t - i0).astype(np.float32)


@dataclass(frozen=True)
class PatchFeatures:
    """Patch tokens ``tokens[l, C2]`` on a ``grid_hw = (h, w)`` grid (``l = h*w``, row-major), with the
    pixel coordinates of the patch centres in the original image, for cross-attention."""

    tokens: np.ndarray
    grid_hw: tuple[int, int]
    xs: np.ndarray
    ys: np.ndarray
    image_hw: tuple[int, int]

    def __post_init__(self) -> None:
        h, w = self.grid_hw
        if self.tokens.ndim != 2 or self.tokens.shape[0] != h * w:
            raise EncoderInputError(f"tokens {self.tokens.shape} do not match grid {self.grid_hw}")

    @property
    def dim(self) -> int:
        return int(self.tokens.shape[1])


# ----------------------------------------------------------------------------------------- relevancy
def group_logsumexp(logits: np.ndarray, groups: np.ndarray, n_groups: int) -> np.ndarray:
    """Per-group logsumexp of ``logits[..., R]`` by ``groups[R]`` (every int in ``0..n_groups-1``
    must own at least one row): ``float32[..., n_groups]``.

    Why this shape: the sums of ``exp(x - row max)`` per group are one matmul with the groups' one-hot
    matrix (200k Gaussians x 1000 ImageNet rows: ~0.5 s, against ~4 s for a per-group reduce). A
    group lying so far below the row's maximum that its sum underflows (> ~87 nats with float32)
    is recomputed with its own maximum."""
    logits = np.asarray(logits, dtype=np.float32)
    groups = np.asarray(groups)
    counts = np.bincount(groups, minlength=n_groups)
    if groups.size == 0 or counts.size > n_groups or np.any(counts == 0):
        raise ValueError("every group needs at least one row")
    x = logits.reshape(-1, groups.size)
    onehot = np.zeros((groups.size, n_groups), dtype=np.float32)
    onehot[np.arange(groups.size), groups] = 1.0
    m = x.max(axis=1, keepdims=True)
    ssum = np.exp(x - m) @ onehot
    with np.errstate(divide="ignore"):
        out = m + np.log(ssum)
    rows, gs = np.nonzero(ssum <= np.finfo(np.float32).tiny)
    for g in np.unique(gs):
        # exact for the underflowing (row, group) pairs, with the group's own maximum
        r = rows[gs == g]
        xg = x[np.ix_(r, groups == g)]
        mg = xg.max(axis=1)
        out[r, g] = mg + np.log(np.exp(xg - mg[:, None]).sum(axis=1))
    return out.reshape(logits.shape[:-1] + (n_groups,)).astype(np.float32)


def relevancy_from_logits(
    logits: np.ndarray, groups: np.ndarray, mode: Literal["softmax", "pairwise"]
) -> np.ndarray:
    """Relevancy in [0, 1] of group 0 (the query) against the others.

    ``softmax``: probability of group 0 in a softmax over all group scores (closed-vocabulary
    classifier: query vs other categories and negatives). ``pairwise`` (LERF): the minimum over the
    negatives ``i`` of ``softmax([s_0, s_i])[0]``."""
    groups = np.asarray(groups)
    n_groups = int(groups.max()) + 1
    s = group_logsumexp(logits, groups, n_groups)
    if n_groups == 1:
        return 1.0 / (1.0 + np.exp(-s[..., 0]))
    if mode == "softmax":
        m = s.max(axis=-1, keepdims=True)
        e = np.exp(s - m)
        return (e[..., 0] / e.sum(axis=-1)).astype(np.float32)
    if mode == "pairwise":
        d = s[..., :1] - s[..., 1:]
        return (1.0 / (1.0 + np.exp(-d))).min(axis=-1).astype(np.float32)
    raise ValueError(f"unknown relevancy mode {mode!r}")


@dataclass(frozen=True)
class Readout:
    """Linear read-out of a feature against a query and its negatives.

    ``logits = temperature * (f' @ weight.T + bias)`` with ``f' = f / |f|`` when ``normalize`` else
    ``f``; rows are grouped by ``groups[R]`` (0 = the query; the query may own several rows, e.g. the
    ImageNet classes that stand for one category), group scores are per-group logsumexp and the
    relevancy is :func:`relevancy_from_logits` with ``mode``."""

    weight: np.ndarray
    bias: np.ndarray
    groups: np.ndarray
    normalize: bool
    temperature: float
    mode: Literal["softmax", "pairwise"]
    group_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        R = self.weight.shape[0]
        if self.weight.ndim != 2 or self.bias.shape != (R,) or self.groups.shape != (R,):
            raise EncoderInputError("readout weight [R, C], bias [R] and groups [R] disagree")
        if R == 0 or not np.any(self.groups == 0):
            raise EncoderInputError("a readout needs at least one row of group 0 (the query)")

    @property
    def n_groups(self) -> int:
        return int(self.groups.max()) + 1

    def logits(self, features: np.ndarray) -> np.ndarray:
        f = np.asarray(features, dtype=np.float32)
        if f.shape[-1] != self.weight.shape[1]:
            raise EncoderInputError(f"features have dim {f.shape[-1]}, the readout {self.weight.shape[1]}")
        if self.normalize:
            f = normalize_rows(f)
        return (self.temperature * (f @ self.weight.T + self.bias)).astype(np.float32)

    def relevancy_from_logits(self, logits: np.ndarray) -> np.ndarray:
        return relevancy_from_logits(logits, self.groups, self.mode)

    def relevancy(self, features: np.ndarray) -> np.ndarray:
        return self.relevancy_from_logits(self.logits(features))


@dataclass(frozen=True)
class Query:
    """A category as a query in an encoder's feature space."""

    category: str
    embedding: np.ndarray  # [C] float32, unit length
    readout: Readout
    encoder: EncoderIdentity

    def cosine(self, features: np.ndarray) -> np.ndarray:
        """Cosine similarity of ``features[..., C]`` with the query embedding."""
        f = normalize_rows(features)
        return (f @ self.embedding).astype(np.float32)


@dataclass(frozen=True)
class Classification:
    """A whole-image category: ``category`` = argmax of ``scores`` (over the vocabulary), with
    ``scores`` the probabilities of every vocabulary category and ``source`` saying how it was
    decided (``"model"`` or ``"caller"`` when the caller gave the category)."""

    category: str
    scores: Mapping[str, float]
    source: str = "model"
    details: Mapping[str, Any] = field(default_factory=dict)

    @property
    def confidence(self) -> float:
        return float(self.scores.get(self.category, 1.0))


# ----------------------------------------------------------------------------------------- encoder
class ImageEncoder(abc.ABC):
    """Base of every encoder. Subclasses set ``name``, ``version``, ``feature_dim``, ``vocabulary``
    and implement :meth:`dense_features`; the other capabilities raise
    :class:`EncoderCapabilityError` unless implemented."""

    name: str = "abstract"
    version: str = "0"
    feature_dim: int = 0
    vocabulary: tuple[str, ...] = ()

    # -- identity
    @property
    def settings(self) -> dict[str, Any]:
        """The settings that change the features (part of the identity)."""
        return {}

    @property
    def identity(self) -> EncoderIdentity:
        return EncoderIdentity(self.name, self.version, int(self.feature_dim), self.settings)

    def describe(self) -> str:
        return self.identity.describe()

    # -- capabilities
    @abc.abstractmethod
    def dense_features(self, rgb: np.ndarray, *, semantic: np.ndarray | None = None) -> DenseFeatures:
        """Dense features of one image (``semantic``: the simulator's id image, oracle encoder only)."""

    def text_query(self, category: str) -> Query:
        raise EncoderCapabilityError(f"encoder {self.name} cannot embed a text / category query")

    def classify(
        self, rgb: np.ndarray, *, semantic: np.ndarray | None = None, vocabulary: Sequence[str] | None = None
    ) -> Classification:
        raise EncoderCapabilityError(f"encoder {self.name} cannot classify a whole image")

    def patch_features(self, rgb: np.ndarray) -> PatchFeatures:
        raise EncoderCapabilityError(f"encoder {self.name} gives no patch tokens")

    # -- derived
    def goal_category(
        self,
        rgb: np.ndarray,
        category: str | None = None,
        *,
        semantic: np.ndarray | None = None,
        vocabulary: Sequence[str] | None = None,
    ) -> Classification:
        """The category of a goal image; an explicit ``category`` from the caller overrides the
        model (it must still be a category this encoder can query)."""
        if category is not None:
            from shared.encoders.imagenet_vocab import canonical_category

            known = tuple(vocabulary) if vocabulary is not None else self.queryable_categories()
            key = category if category in known else canonical_category(category)
            if known and key not in known:
                raise UnknownCategoryError(category, known)
            return Classification(category=key, scores={key: 1.0}, source="caller")
        return self.classify(rgb, semantic=semantic, vocabulary=vocabulary)

    def queryable_categories(self) -> tuple[str, ...]:
        """Categories :meth:`text_query` accepts (empty = any text)."""
        return ()

    def relevancy_image(
        self,
        rgb: np.ndarray,
        category: str,
        *,
        semantic: np.ndarray | None = None,
        out_hw: tuple[int, int] | None = None,
        dense: DenseFeatures | None = None,
    ) -> np.ndarray:
        """Per-pixel relevancy ``[H, W]`` in [0, 1] of ``category`` (logits interpolated from the cells)."""
        q = self.text_query(category)
        d = dense if dense is not None else self.dense_features(rgb, semantic=semantic)
        logits = q.readout.logits(d.flat()).reshape(d.grid_hw + (-1,))
        return d.upsample(out_hw, values=logits, fn=q.readout.relevancy_from_logits)
