"""The lifted feature field: one feature per Gaussian, its projection basis and who made it.

Storage (``MAPDIR/artifacts/lifting/features.npz``, written atomically through ``shared.mapdir``):

=============  ===================  =============================================================
array          shape / dtype        meaning
=============  ===================  =============================================================
``coords``     [G, d] float16       each Gaussian's lifted feature (the rendering-weight average
                                    of the 2-D features it contributed to) in the projection
                                    basis: ``f = mean + coords @ components``
``norms``      [G] float32          ``|f|`` (so ``f / |f|`` is the L2-normalised feature)
``weight``     [G] float32          summed rendering weight (alpha*T) the Gaussian collected
``mean``       [C] float32          projection mean (zeros if no projection)
``components`` [d, C] float32       orthonormal projection rows (identity if no projection)
``ids``        [G] int64            the Gaussians' stable ids (``-1`` each when the map has none)
``keyframes``  [K] int64            keyframe ids lifted into it
``meta``       0-d str              JSON: format version, encoder identity, min_weight, map version
=============  ===================  =============================================================

A query (``shared.encoders.base.Query``) goes through the same projection: a read-out row ``w``
scores ``w . f = w . mean + (w @ components.T) . coords``; :func:`score_gaussians` does this for
cosine and relevancy scores without ever expanding the field to C dimensions. A query of another
encoder identity raises :class:`FieldMismatchError`.

The format lives in ``shared/`` because two services read it: lifting writes it, localization scores
its Gaussians with it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from shared.encoders.base import EncoderIdentity, Query, relevancy_from_logits
from shared.encoders.errors import EncoderMismatchError


class FieldError(RuntimeError):
    """Base class of the lifted field's errors (and of the lifting service's)."""


class FieldInputError(FieldError, ValueError):
    """Features, coordinates, Gaussian ids or a query that do not fit the field (the message says how)."""


class FieldNotFoundError(FieldError, FileNotFoundError):
    """The map has no lifted feature field yet (run ``gsm map lift --map MAPDIR``)."""


class FieldFormatError(FieldError, ValueError):
    """A stored feature field that cannot be read (wrong format version, missing arrays)."""


class FieldMismatchError(FieldError, EncoderMismatchError):
    """A field lifted with one encoder queried with another, or a field that no longer fits the map."""

__all__ = [
    "FIELD_ARTIFACT",
    "FIELD_FORMAT_VERSION",
    "Projection",
    "FeatureField",
    "score_gaussians",
    "load_field",
    "save_field",
]

FIELD_ARTIFACT = "lifting/features.npz"
FIELD_FORMAT_VERSION = 1


# ----------------------------------------------------------------------------------------- projection
@dataclass(frozen=True)
class Projection:
    """``z = (f - mean) @ components.T``; back: ``f ~ mean + z @ components`` (rows orthonormal)."""

    mean: np.ndarray  # [C] float32
    components: np.ndarray  # [d, C] float32

    def __post_init__(self) -> None:
        m = np.asarray(self.mean, dtype=np.float32)
        c = np.asarray(self.components, dtype=np.float32)
        if m.ndim != 1 or c.ndim != 2 or c.shape[1] != m.shape[0] or c.shape[0] > c.shape[1]:
            raise FieldInputError(f"projection mean {m.shape} / components {c.shape} do not fit")
        object.__setattr__(self, "mean", m)
        object.__setattr__(self, "components", c)
        ident = c.shape[0] == c.shape[1] and not np.any(m) and np.array_equal(c, np.eye(c.shape[0], dtype=np.float32))
        object.__setattr__(self, "_identity", bool(ident))

    @property
    def in_dim(self) -> int:
        return int(self.components.shape[1])

    @property
    def out_dim(self) -> int:
        return int(self.components.shape[0])

    @property
    def is_identity(self) -> bool:
        return self._identity  # type: ignore[attr-defined]

    @classmethod
    def identity(cls, dim: int) -> "Projection":
        return cls(np.zeros(dim, np.float32), np.eye(dim, dtype=np.float32))

    @classmethod
    def fit_pca(cls, samples: np.ndarray, dim: int) -> "Projection":
        """PCA of ``samples[n, C]`` keeping ``dim`` components (identity if ``dim <= 0`` or ``>= C``)."""
        X = np.asarray(samples, dtype=np.float64)
        if X.ndim != 2 or X.shape[0] < 2:
            raise FieldInputError(f"PCA needs at least 2 samples [n, C], got {X.shape}")
        C = X.shape[1]
        if dim <= 0 or dim >= C:
            return cls.identity(C)
        mean = X.mean(axis=0)
        Xc = X - mean
        cov = Xc.T @ Xc / max(X.shape[0] - 1, 1)
        evals, evecs = np.linalg.eigh(cov)
        order = np.argsort(evals)[::-1][:dim]
        comps = evecs[:, order].T
        # deterministic sign: the largest |entry| of each component positive
        flip = np.sign(comps[np.arange(dim), np.argmax(np.abs(comps), axis=1)])
        comps = comps * np.where(flip == 0, 1.0, flip)[:, None]
        return cls(mean.astype(np.float32), comps.astype(np.float32))

    def apply(self, features: np.ndarray) -> np.ndarray:
        f = np.asarray(features, dtype=np.float32)
        if f.shape[-1] != self.in_dim:
            raise FieldInputError(f"features have dim {f.shape[-1]}, the projection expects {self.in_dim}")
        if self.is_identity:
            return f
        return ((f - self.mean) @ self.components.T).astype(np.float32)

    def reconstruct(self, coords: np.ndarray) -> np.ndarray:
        z = np.asarray(coords, dtype=np.float32)
        if self.is_identity:
            return z.copy()
        return (self.mean + z @ self.components).astype(np.float32)

    def norms(self, coords: np.ndarray) -> np.ndarray:
        """``|mean + z @ components|`` per row, without expanding to C dims (rows are orthonormal)."""
        z = np.asarray(coords, dtype=np.float64)
        if self.is_identity:
            return np.linalg.norm(z, axis=1).astype(np.float32)
        pm = self.components.astype(np.float64) @ self.mean.astype(np.float64)
        sq = float(self.mean.astype(np.float64) @ self.mean) + 2.0 * (z @ pm) + (z * z).sum(axis=1)
        return np.sqrt(np.maximum(sq, 0.0)).astype(np.float32)

    def explained(self, samples: np.ndarray) -> float:
        """Fraction of the (centred) variance of ``samples`` that the projection keeps."""
        X = np.asarray(samples, dtype=np.float64)
        Xc = X - self.mean
        tot = float((Xc * Xc).sum())
        if tot == 0:
            return 1.0
        Z = Xc @ self.components.T.astype(np.float64)
        return float((Z * Z).sum() / tot)


# ----------------------------------------------------------------------------------------- the field
@dataclass
class FeatureField:
    """One feature per Gaussian (see the module docstring); ``valid = weight >= min_weight``."""

    encoder: EncoderIdentity
    projection: Projection
    coords: np.ndarray  # [G, d] float16
    weight: np.ndarray  # [G] float32
    ids: np.ndarray  # [G] int64 (-1 = no stable ids)
    keyframes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    min_weight: float = 0.05
    map_version: int = -1
    norms: np.ndarray | None = None  # [G] float32, computed when missing

    def __post_init__(self) -> None:
        G = self.coords.shape[0]
        if self.coords.ndim != 2 or self.coords.shape[1] != self.projection.out_dim:
            raise FieldInputError(f"coords {self.coords.shape} do not match projection dim {self.projection.out_dim}")
        if self.weight.shape != (G,) or self.ids.shape != (G,):
            raise FieldInputError("coords, weight and ids of a feature field must have the same length")
        if self.encoder.feature_dim != self.projection.in_dim:
            raise FieldInputError(
                f"encoder dim {self.encoder.feature_dim} != projection input dim {self.projection.in_dim}"
            )
        self.coords = np.asarray(self.coords, dtype=np.float16)
        self.weight = np.asarray(self.weight, dtype=np.float32)
        self.ids = np.asarray(self.ids, dtype=np.int64)
        self.keyframes = np.asarray(self.keyframes, dtype=np.int64)
        if self.norms is None:
            self.norms = self.projection.norms(self.coords)

    def __len__(self) -> int:
        return int(self.coords.shape[0])

    @property
    def dim(self) -> int:
        """Stored dimension (after projection)."""
        return int(self.coords.shape[1])

    @property
    def valid(self) -> np.ndarray:
        """Gaussians that collected at least ``min_weight`` (others are flagged: too little evidence)."""
        return (self.weight >= self.min_weight) & (self.norms > 0)

    @property
    def nbytes(self) -> int:
        """Bytes of the stored field (coords + norms + weight + ids + projection)."""
        return int(
            self.coords.nbytes + self.norms.nbytes + self.weight.nbytes + self.ids.nbytes
            + self.projection.mean.nbytes + self.projection.components.nbytes
        )

    def features(self, index: np.ndarray | None = None) -> np.ndarray:
        """Reconstructed C-dim features ``[n, C]`` float32 (of ``index`` or all: mind the memory)."""
        z = self.coords if index is None else self.coords[np.asarray(index)]
        return self.projection.reconstruct(z)

    def unit_features(self, index: np.ndarray | None = None) -> np.ndarray:
        """L2-normalised C-dim features (zero rows for Gaussians without features)."""
        f = self.features(index)
        n = self.norms if index is None else self.norms[np.asarray(index)]
        return np.where(n[:, None] > 0, f / np.maximum(n[:, None], 1e-12), 0.0).astype(np.float32)

    def unit_coords(self, index: np.ndarray | None = None) -> np.ndarray:
        """``coords / |f|`` in float32: coordinates of the L2-normalised features in the basis (plus
        ``mean / |f|``); with an identity projection these are the normalised features themselves."""
        z = self.coords if index is None else self.coords[np.asarray(index)]
        n = self.norms if index is None else self.norms[np.asarray(index)]
        return np.where(n[:, None] > 0, z.astype(np.float32) / np.maximum(n[:, None], 1e-12), 0.0).astype(np.float32)

    def check_query(self, query: Query) -> None:
        try:
            self.encoder.require_same(query.encoder, what="the map's lifted features")
        except EncoderMismatchError as exc:
            raise FieldMismatchError(str(exc)) from None

    def index_of_ids(self, gaussian_ids: np.ndarray) -> np.ndarray:
        """Row indices of stable Gaussian ids (:class:`FieldInputError` for an unknown id)."""
        want = np.asarray(gaussian_ids, dtype=np.int64)
        if np.all(self.ids < 0):
            idx = want
            if np.any((idx < 0) | (idx >= len(self))):
                raise FieldInputError(f"Gaussian indices out of range 0..{len(self) - 1}")
            return idx
        order = np.argsort(self.ids)
        pos = np.searchsorted(self.ids, want, sorter=order)
        pos = np.clip(pos, 0, len(self) - 1)
        found = self.ids[order[pos]] == want
        if not np.all(found):
            raise FieldInputError(f"{int((~found).sum())} Gaussian ids are not in the field, e.g. {want[~found][:3].tolist()}")
        return order[pos]


# ----------------------------------------------------------------------------------------- scoring
def score_gaussians(
    field: FeatureField,
    query: Query,
    method: Literal["relevancy", "cosine"] = "relevancy",
    index: np.ndarray | None = None,
    invalid_score: float = 0.0,
    chunk: int = 16384,
) -> np.ndarray:
    """Score Gaussians (all, or rows ``index``) against ``query``: ``float32[n]``.

    ``cosine``: cosine similarity of the Gaussian's lifted feature with ``query.embedding`` (paper eq.
    S_g), in [-1, 1]. ``relevancy``: the query's read-out against its negatives (closed-vocabulary
    softmax for EfficientNet, LERF pairwise softmax for CLIP/SigLIP), in [0, 1]. Gaussians flagged as
    invalid (too little weight) get ``invalid_score``."""
    field.check_query(query)
    P = field.projection
    rows = np.arange(len(field)) if index is None else np.asarray(index, dtype=np.int64)
    if rows.size and (rows.min() < 0 or rows.max() >= len(field)):
        raise FieldInputError(f"Gaussian rows out of range 0..{len(field) - 1}")
    out = np.empty(rows.shape[0], dtype=np.float32)
    if method == "cosine":
        q = np.asarray(query.embedding, dtype=np.float64)
        qn = np.linalg.norm(q)
        if qn == 0:
            raise FieldInputError("query embedding is zero")
        A = (P.components.astype(np.float64) @ q)[None, :]  # [1, d]
        c = np.array([float(P.mean.astype(np.float64) @ q)])
        normalize, bias, temp = True, None, 1.0
        scale = 1.0 / qn
    elif method == "relevancy":
        r = query.readout
        W = r.weight.astype(np.float64)
        A = W @ P.components.T.astype(np.float64)  # [R, d]
        c = W @ P.mean.astype(np.float64)  # [R]
        normalize, bias, temp = r.normalize, r.bias.astype(np.float64), float(r.temperature)
        scale = 1.0
    else:
        raise FieldInputError(f"unknown scoring method {method!r} (relevancy | cosine)")
    # float32 from here on: the products are over the field's few PCA dimensions, and float64 made a
    # category's first query take ~4 s on a 200k-Gaussian map
    A, c = A.astype(np.float32), c.astype(np.float32)
    for s in range(0, rows.shape[0], chunk):
        ri = rows[s : s + chunk]
        lin = field.coords[ri].astype(np.float32) @ A.T + c  # [n, R]  = W f
        if normalize:
            n = field.norms[ri].astype(np.float32)[:, None]
            lin = np.where(n > 0, lin / np.maximum(n, 1e-12), 0.0)
        if method == "cosine":
            val = lin[:, 0] * scale
        else:
            logits = (temp * (lin + bias)).astype(np.float32)
            val = relevancy_from_logits(logits, query.readout.groups, query.readout.mode)
        out[s : s + chunk] = val
    valid = field.valid[rows]
    out[~valid] = invalid_score
    return out


# ----------------------------------------------------------------------------------------- storage
def _meta_json(field: FeatureField) -> str:
    return json.dumps(
        {
            "format": "gauscoremap-feature-field",
            "format_version": FIELD_FORMAT_VERSION,
            "encoder": field.encoder.to_dict(),
            "min_weight": float(field.min_weight),
            "map_version": int(field.map_version),
        },
        sort_keys=True,
    )


def field_arrays(field: FeatureField) -> dict[str, np.ndarray]:
    return {
        "coords": field.coords.astype(np.float16),
        "norms": field.norms.astype(np.float32),
        "weight": field.weight.astype(np.float32),
        "mean": field.projection.mean.astype(np.float32),
        "components": field.projection.components.astype(np.float32),
        "ids": field.ids.astype(np.int64),
        "keyframes": field.keyframes.astype(np.int64),
        "meta": np.array(_meta_json(field)),
    }


def field_from_arrays(arrs: dict[str, np.ndarray], where: str = "feature field") -> FeatureField:
    need = ("coords", "norms", "weight", "mean", "components", "ids", "keyframes", "meta")
    missing = [k for k in need if k not in arrs]
    if missing:
        raise FieldFormatError(f"{where} lacks arrays {missing}")
    try:
        meta = json.loads(str(arrs["meta"]))
    except json.JSONDecodeError as exc:
        raise FieldFormatError(f"{where}: meta is not JSON: {exc}") from exc
    if meta.get("format") != "gauscoremap-feature-field":
        raise FieldFormatError(f"{where} is not a feature field (format={meta.get('format')!r})")
    if int(meta.get("format_version", -1)) > FIELD_FORMAT_VERSION:
        raise FieldFormatError(
            f"{where} has format_version {meta.get('format_version')}; this code reads <= {FIELD_FORMAT_VERSION}"
        )
    try:
        return FeatureField(
            encoder=EncoderIdentity.from_dict(meta["encoder"]),
            projection=Projection(arrs["mean"].astype(np.float32), arrs["components"].astype(np.float32)),
            coords=arrs["coords"],
            weight=arrs["weight"],
            ids=arrs["ids"],
            keyframes=arrs["keyframes"],
            min_weight=float(meta.get("min_weight", 0.0)),
            map_version=int(meta.get("map_version", -1)),
            norms=arrs["norms"].astype(np.float32),
        )
    except (FieldInputError, EncoderMismatchError, KeyError) as exc:
        raise FieldFormatError(f"{where} is inconsistent: {exc}") from exc


def save_field(target, field: FeatureField, name: str = FIELD_ARTIFACT) -> Path:
    """Write ``field`` atomically: ``target`` is a ``shared.mapdir.MapDir`` (artifact ``name``) or a path."""
    from shared.mapdir import MapDir, atomic_write_npz

    if isinstance(target, MapDir):
        return target.write_artifact_npz(name, **field_arrays(field))
    return atomic_write_npz(Path(target), **field_arrays(field))


def load_field(target, name: str = FIELD_ARTIFACT) -> FeatureField:
    """Read a field from a ``MapDir`` (artifact ``name``) or an ``.npz`` path."""
    from shared.mapdir import MapDir

    if isinstance(target, MapDir):
        p = target.artifact_path(name)
        if not p.is_file():
            raise FieldNotFoundError(f"map {target.path} has no lifted features yet (run: gsm map lift --map {target.path})")
    else:
        p = Path(target)
        if not p.is_file():
            raise FieldNotFoundError(f"no feature field at {p}")
    try:
        with np.load(p, allow_pickle=False) as z:
            arrs = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise FieldFormatError(f"{p} is not a readable .npz: {exc}") from exc
    return field_from_arrays(arrs, str(p))
