"""LUDVIG-style one-pass uplifting of 2-D features onto Gaussians (paper §3.2.2, eq. f_g).

For every keyframe the renderer reports, for each pixel of its (possibly downscaled) image, which
Gaussians contributed and with which compositing weight ``w = alpha * T`` (the same weights and
cut-offs as its colour rendering). A Gaussian's feature is

    f_g = sum_{(i, p) in S_g} w_g(i, p) F_i(p) / sum_{(i, p) in S_g} w_g(i, p)

with ``F_i(p)`` the 2-D feature of keyframe ``i`` at pixel ``p``. The encoder's features live on a
grid of cells; ``F_i(p)`` is the bilinear interpolation of the 4 cells around ``p``, so each
contribution spreads its weight over 4 cells and a keyframe reduces to one sparse product
``S[G, cells] @ F[cells, d]`` (exact: interpolation is linear). Features are projected (PCA basis,
:class:`~shared.field.Projection`) *before* the product, which is exact too.

The accumulator keeps the running sums (``sums[G, d]`` float64 and ``weight[G]``), so lifting more
keyframes later (incremental lifting) just adds to them; :meth:`LiftAccumulator.remap` carries them
over to a map whose Gaussians changed (by stable ids).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from services.lifting.errors import LiftInputError
from shared.field import FeatureField, Projection
from shared.encoders.base import DenseFeatures, EncoderIdentity, cell_bilinear

__all__ = ["PixelContributions", "LiftAccumulator", "pixel_cell_weights"]


@dataclass(frozen=True)
class PixelContributions:
    """Per-pixel compositing weights of one rendered view.

    ``pixel_index[M]`` int64 flat pixel ``v * width + u`` of a ``height x width`` render,
    ``gaussian_id[M]`` int32 row of the Gaussian in the map, ``weight[M]`` float32 ``alpha * T``.
    ``width``/``height`` are the render's size; the view's image may be larger (same camera, K
    scaled): pixel ``u`` of the render sits at ``(u + 0.5) * W / width - 0.5`` in the image."""

    pixel_index: np.ndarray
    gaussian_id: np.ndarray
    weight: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        M = np.asarray(self.pixel_index).shape
        if (
            np.asarray(self.pixel_index).ndim != 1
            or np.asarray(self.gaussian_id).shape != M
            or np.asarray(self.weight).shape != M
        ):
            raise LiftInputError("pixel_index, gaussian_id and weight must be 1-D of one length")
        if self.width <= 0 or self.height <= 0:
            raise LiftInputError(f"render size must be positive, got {self.width}x{self.height}")

    @classmethod
    def from_render(cls, contrib, width: int, height: int) -> "PixelContributions":
        """Adapt ``shared.render``'s ``Contributions(pixel_index, gaussian_id, weight)`` (any object
        with those attributes) of a ``height x width`` render."""
        return cls(
            np.asarray(contrib.pixel_index, dtype=np.int64),
            np.asarray(contrib.gaussian_id, dtype=np.int64),
            np.asarray(contrib.weight, dtype=np.float32),
            int(width),
            int(height),
        )

    def __len__(self) -> int:
        return int(np.asarray(self.pixel_index).shape[0])


def pixel_cell_weights(
    dense: DenseFeatures, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear cell indices / weights ``[width*height, 4]`` of every pixel of a ``height x width``
    render of the image that ``dense`` was computed on."""
    H, W = dense.image_hw
    u = (np.arange(width, dtype=np.float64) + 0.5) * (W / width) - 0.5
    v = (np.arange(height, dtype=np.float64) + 0.5) * (H / height) - 0.5
    uu, vv = np.meshgrid(u, v)
    return cell_bilinear(dense.xs, dense.ys, uu.ravel(), vv.ravel())


class LiftAccumulator:
    """Running sums of the weighted features of ``n_gaussians`` Gaussians in a projection basis."""

    def __init__(self, n_gaussians: int, projection: Projection, encoder: EncoderIdentity,
                 ids: np.ndarray | None = None):
        if n_gaussians < 0:
            raise LiftInputError("n_gaussians must be >= 0")
        if encoder.feature_dim != projection.in_dim:
            raise LiftInputError(f"encoder dim {encoder.feature_dim} != projection input {projection.in_dim}")
        self.projection = projection
        self.encoder = encoder
        self.sums = np.zeros((n_gaussians, projection.out_dim), dtype=np.float64)
        self.weight = np.zeros(n_gaussians, dtype=np.float64)
        self.ids = (
            np.full(n_gaussians, -1, np.int64) if ids is None else np.asarray(ids, dtype=np.int64).copy()
        )
        if self.ids.shape != (n_gaussians,):
            raise LiftInputError(f"ids has shape {self.ids.shape}, expected ({n_gaussians},)")
        self.keyframes: list[int] = []

    def __len__(self) -> int:
        return int(self.weight.shape[0])

    # ------------------------------------------------------------------ accumulate
    def add_view(self, contrib: PixelContributions, dense: DenseFeatures, keyframe_id: int | None = None,
                 cell_weights: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
        """Add one keyframe: its contributions and its dense features (C-dim, the encoder's).

        Returns stats ``{contributions, gaussians, weight}``."""
        if dense.dim != self.projection.in_dim:
            raise LiftInputError(f"dense features have dim {dense.dim}, expected {self.projection.in_dim}")
        z = self.projection.apply(dense.flat())  # [cells, d]
        return self.add_projected(contrib, z, dense, keyframe_id, cell_weights)

    def add_projected(self, contrib: PixelContributions, cell_coords: np.ndarray, dense: DenseFeatures,
                      keyframe_id: int | None = None,
                      cell_weights: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
        n_cells = dense.grid_hw[0] * dense.grid_hw[1]
        if cell_coords.shape != (n_cells, self.projection.out_dim):
            raise LiftInputError(f"cell coords {cell_coords.shape} != ({n_cells}, {self.projection.out_dim})")
        pix = np.asarray(contrib.pixel_index, dtype=np.int64)
        gid = np.asarray(contrib.gaussian_id, dtype=np.int64)
        w = np.asarray(contrib.weight, dtype=np.float64)
        n_pix = contrib.width * contrib.height
        if pix.size:
            if pix.min() < 0 or pix.max() >= n_pix:
                raise LiftInputError(f"pixel_index outside the {contrib.width}x{contrib.height} render")
            if gid.min() < 0 or gid.max() >= len(self):
                raise LiftInputError(f"gaussian_id outside 0..{len(self) - 1}")
            if not np.all(np.isfinite(w)) or w.min() < 0:
                raise LiftInputError("contribution weights must be finite and >= 0")
        keep = w > 0
        pix, gid, w = pix[keep], gid[keep], w[keep]
        if pix.size == 0:
            if keyframe_id is not None:
                self.keyframes.append(int(keyframe_id))
            return {"contributions": 0, "gaussians": 0, "weight": 0.0}
        idx_all, wt_all = cell_weights if cell_weights is not None else pixel_cell_weights(
            dense, contrib.width, contrib.height)
        if idx_all.shape[0] != n_pix:
            raise LiftInputError("cell_weights were made for another render size")
        uniq, row = np.unique(gid, return_inverse=True)
        # features at the render's pixels (bilinear from the cells), then one sparse product over
        # the contributions: sums[g] += sum_{(p, w) of g} w * F(p)
        B = sp.csr_matrix((wt_all.ravel().astype(np.float64), (np.repeat(np.arange(n_pix), 4), idx_all.ravel())),
                          shape=(n_pix, n_cells))
        Fp = B @ cell_coords.astype(np.float64)  # [n_pix, d]
        S = sp.csr_matrix((w, (row, pix)), shape=(uniq.shape[0], n_pix))
        self.sums[uniq] += S @ Fp
        self.weight[uniq] += np.bincount(row, weights=w, minlength=uniq.shape[0])
        if keyframe_id is not None:
            self.keyframes.append(int(keyframe_id))
        return {"contributions": int(pix.size), "gaussians": int(uniq.size), "weight": float(w.sum())}

    # ------------------------------------------------------------------ results
    def mean_coords(self) -> np.ndarray:
        """``sums / weight`` (zeros where nothing was collected) as float32 ``[G, d]``."""
        wt = self.weight[:, None]
        return np.where(wt > 0, self.sums / np.maximum(wt, 1e-300), 0.0).astype(np.float32)

    def to_field(self, min_weight: float, map_version: int = -1) -> FeatureField:
        z = self.mean_coords()
        norms = self.projection.norms(z.astype(np.float16))
        norms = np.where(self.weight > 0, norms, 0.0).astype(np.float32)
        return FeatureField(
            encoder=self.encoder,
            projection=self.projection,
            coords=z.astype(np.float16),
            weight=self.weight.astype(np.float32),
            ids=self.ids,
            keyframes=np.asarray(sorted(set(self.keyframes)), dtype=np.int64),
            min_weight=float(min_weight),
            map_version=int(map_version),
            norms=norms,
        )

    # ------------------------------------------------------------------ persistence / remap
    def state_arrays(self) -> dict[str, np.ndarray]:
        import json

        return {
            "sums": self.sums.astype(np.float32),
            "weight": self.weight.astype(np.float64),
            "ids": self.ids,
            "keyframes": np.asarray(self.keyframes, dtype=np.int64),
            "mean": self.projection.mean,
            "components": self.projection.components,
            "encoder": np.array(json.dumps(self.encoder.to_dict(), sort_keys=True)),
        }

    @classmethod
    def from_state(cls, arrs: dict[str, np.ndarray]) -> "LiftAccumulator":
        import json

        try:
            enc = EncoderIdentity.from_dict(json.loads(str(arrs["encoder"])))
            proj = Projection(arrs["mean"], arrs["components"])
            acc = cls(int(arrs["weight"].shape[0]), proj, enc, ids=arrs["ids"])
            acc.sums[:] = arrs["sums"]
            acc.weight[:] = arrs["weight"]
            acc.keyframes = [int(k) for k in arrs["keyframes"]]
        except (KeyError, ValueError) as exc:
            raise LiftInputError(f"not a lifting state: {exc}") from exc
        return acc

    def remap(self, new_ids: np.ndarray) -> tuple["LiftAccumulator", int]:
        """The same sums for a map whose Gaussians now have stable ids ``new_ids``: rows of ids seen
        before keep their sums, new ids start empty. Returns (accumulator, number of rows kept)."""
        new_ids = np.asarray(new_ids, dtype=np.int64)
        if np.any(self.ids < 0) or np.any(new_ids < 0):
            raise LiftInputError("remapping needs stable Gaussian ids (the map has none)")
        out = LiftAccumulator(new_ids.shape[0], self.projection, self.encoder, ids=new_ids)
        out.keyframes = list(self.keyframes)
        order = np.argsort(self.ids)
        pos = np.clip(np.searchsorted(self.ids, new_ids, sorter=order), 0, max(len(self) - 1, 0))
        if len(self) == 0:
            return out, 0
        src = order[pos]
        hit = self.ids[src] == new_ids
        out.sums[hit] = self.sums[src[hit]]
        out.weight[hit] = self.weight[src[hit]]
        return out, int(hit.sum())
