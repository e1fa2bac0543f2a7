"""Pre-training of the ray / image scorer across several maps (``gsm localize pretrain``).

The per-map fine-tuning (:func:`services.localization.mapstate.train_map`) starts from
``TrainConfig.pretrained``; this module makes those weights: ONE scorer trained on the keyframes of
several maps -- generated homes by default (made by the evaluation,
:func:`services.eval.localization_pretrain.prepare_homes`), or existing map directories.

What is per map and what is shared:

* the token PCA (``token_mean`` / ``token_proj`` buffers) is fitted ONCE over the patch tokens of all
  the maps' training views and stored in the checkpoint; fine-tuning reads it from there
  (``train_map`` projects a new map's tokens with the checkpoint's PCA), so the per-Gaussian lifted
  token features of every map live in the same space as the pre-trained weights expect;
* the lifted per-Gaussian token features, the ray source and the scene normalisation (centre /
  scale) are per map: every map's :class:`~services.localization.train.MapTrainingData` carries its
  own, and ``batch_loss`` passes the map's centre and scale explicitly; the ``scene_*`` buffers of the
  checkpoint are left at their defaults (fine-tuning sets them for its map);
* :func:`~services.localization.train.train_scorer` interleaves the maps (each step draws one map,
  then views of it).

The checkpoint is what ``mapstate.resolve_pretrained`` loads: a torch dict with ``format``
(``gauscoremap-scorer``), ``scorer_config``, ``token_dim``, ``state`` (the state dict), the backbone
identity and the provenance (maps, seed, steps, losses), written atomically.

Determinism: given ``seed`` and ``iterations`` (when the time budget does not stop training first)
the weights are the same run to run on the same maps (torch on CPU, 1-2 threads). The generated
homes, surveys and maps are deterministic given the home seed except where the mapping's own
CPU-time safety cap cuts an optimisation short on a loaded machine.
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from services.localization.config import LocalizationSettings
from services.localization.errors import InvalidInputError, NoMapError, NotTrainedError
from services.localization.mapstate import (
    BUILTIN_WEIGHTS, SCORER_FORMAT, SCORER_FORMAT_VERSION, Backbone, evenly_spaced, load_backbone,
)
from shared.fsutil import atomic_output

PRETRAIN_KIND = "pretrained"


@dataclass
class PretrainReport:
    out: str
    maps: list[dict]
    views: int
    steps: int
    seconds_prepare: float
    seconds_train: float
    stopped_by: str
    seed: int
    first: dict = field(default_factory=dict)
    final: dict = field(default_factory=dict)
    bytes: int = 0

    def to_dict(self) -> dict:
        return dict(self.__dict__)

    def summary(self) -> str:
        fl = ", ".join(f"{k} {v:.3g}" for k, v in self.final.items() if isinstance(v, float))
        f0 = ", ".join(f"{k} {v:.3g}" for k, v in self.first.items() if isinstance(v, float))
        return (f"pre-trained the scorer on {len(self.maps)} maps ({self.views} views): {self.steps} steps in "
                f"{self.seconds_train:.1f} s ({self.stopped_by}), prepare {self.seconds_prepare:.1f} s, seed "
                f"{self.seed}; first {f0}; final {fl}; wrote {self.out} ({self.bytes / 1e6:.2f} MB)")


class _PatchCache:
    """Backbone patches by image content and intrinsics: the maps are encoded once, while the token
    PCA shared by all of them is fitted between a first and a second pass of
    :func:`~services.localization.train.build_training_data` (whose crops are deterministic)."""

    def __init__(self, backbone: Backbone, long_side: int):
        self.backbone = backbone
        self.long_side = int(long_side)
        self._d: dict[bytes, object] = {}
        self.misses = 0

    def __call__(self, rgb: np.ndarray, K: np.ndarray):
        h = hashlib.blake2b(np.ascontiguousarray(rgb).tobytes(), digest_size=16)
        h.update(np.asarray(K, np.float64).tobytes())
        h.update(str(rgb.shape).encode())
        key = h.digest()
        p = self._d.get(key)
        if p is None:
            p = self.backbone.patches(rgb, K, self.long_side)
            self._d[key] = p
            self.misses += 1
        return p


def _map_frames(path: Path, settings: LocalizationSettings):
    """(ray source, training frames, description) of one map directory."""
    from services.localization.mapdata import ray_source_from_map
    from services.localization.rays import CameraView
    from shared.mapdir import MapDir, MapDirError

    try:
        md = MapDir.open(path)
    except MapDirError as exc:
        raise NoMapError(f"{path}: {exc}") from None
    if not md.has_gaussians():
        raise NoMapError(f"map {md.map_id!r} at {path} has no Gaussians yet")
    kf_ids = md.keyframe_ids()
    if not kf_ids:
        raise NotTrainedError(f"map {md.map_id!r} at {path} has no keyframes to train on")
    kfs = [md.keyframe(i) for i in evenly_spaced(kf_ids, settings.train.max_keyframes)]
    cams = [CameraView(k.world_from_camera, k.K, k.width, k.height, k.depth) for k in kfs]
    src = ray_source_from_map(md.load_gaussians(), cams, settings.rays)
    frames = [(k.rgb, k.depth, k.K, k.world_from_camera, f"kf{k.id}") for k in kfs]
    desc = {"path": str(path), "map_id": md.map_id, "version": md.version, "keyframes": len(kfs),
            "gaussians": len(src), "ray_gaussians": int(src.valid.sum())}
    return src, frames, desc


def pretrain_on_maps(map_dirs: Sequence[str | os.PathLike], out: str | os.PathLike | None = None,
                     settings: LocalizationSettings | None = None, backbone: Backbone | None = None, *,
                     seed: int | None = None, time_budget_s: float | None = None, iterations: int | None = None,
                     progress: bool = True, extra: dict | None = None,
                     callback: Callable[[int, dict], None] | None = None) -> PretrainReport:
    """Train one scorer on the keyframes of every map in ``map_dirs`` (``settings.train``: the loss,
    rays, crops, held-out lifting; ``seed`` / ``time_budget_s`` / ``iterations`` override it) and
    write the checkpoint to ``out`` (default: the builtin weights path). ``extra`` goes into the
    checkpoint's provenance (e.g. the home seeds)."""
    import torch

    from services.localization.scorer import build_scorer
    from services.localization.train import build_training_data, fit_token_pca, train_scorer

    if not map_dirs:
        raise InvalidInputError("pre-training needs at least one map")
    cfg = (settings or LocalizationSettings()).model_copy(deep=True)
    if seed is not None:
        cfg.train.seed = int(seed)
    if time_budget_s is not None:
        cfg.train.time_budget_s = float(time_budget_s)
    if iterations is not None:
        cfg.train.iterations = int(iterations)
    out = Path(out) if out is not None else BUILTIN_WEIGHTS
    t0 = time.perf_counter()
    backbone = backbone or load_backbone(blocks=cfg.scorer.patch_blocks)
    scorer_cfg = cfg.scorer
    patch_fn = _PatchCache(backbone, scorer_cfg.keyframe_long_side)
    maps = [_map_frames(Path(p), cfg) for p in map_dirs]
    # pass 1: encode every map's views (keyframes and their crops); the token PCA over all of them
    token_sets = []
    first = cfg.train.model_copy(update={"holdout_lifting": False})  # its lifted features are discarded
    for src, frames, desc in maps:
        data, _ = build_training_data(src, frames, patch_fn, first, feature_dim=scorer_cfg.feature_dim,
                                      progress=progress, name=desc["map_id"])
        token_sets.extend(v.patches.tokens for v in data.views)
        del data
    pca = fit_token_pca(token_sets, scorer_cfg.feature_dim, seed=cfg.train.seed)
    del token_sets
    # pass 2 (cached patches): every map's views and lifted features in the shared PCA space
    datasets = []
    for src, frames, desc in maps:
        data, _ = build_training_data(src, frames, patch_fn, cfg.train, pca=pca, feature_dim=scorer_cfg.feature_dim,
                                      progress=False, name=desc["map_id"])
        desc["views"] = len(data.views)
        datasets.append(data)
    token_dim = int(pca[0].shape[0])
    torch.manual_seed(cfg.train.seed)
    net = build_scorer(scorer_cfg, token_dim)
    net.set_token_pca(*pca)
    t_prep = time.perf_counter() - t0
    stats = train_scorer(net, datasets, cfg.train, cfg.rays, progress=progress,
                         desc=f"pre-train on {len(datasets)} maps", callback=callback)
    state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    ckpt = {"format": SCORER_FORMAT, "format_version": SCORER_FORMAT_VERSION, "kind": PRETRAIN_KIND,
            "scorer_config": scorer_cfg.model_dump(), "token_dim": token_dim, "state": state,
            "backbone": backbone.identity, "keyframe_long_side": scorer_cfg.keyframe_long_side,
            "maps": [d for _, _, d in maps], "seed": cfg.train.seed, "stats": stats.to_dict(),
            "train_config": cfg.train.model_dump(), "rays_config": cfg.rays.model_dump(), **(extra or {})}
    with atomic_output(out) as tmp:
        torch.save(ckpt, tmp)
    hist = stats.history
    return PretrainReport(str(out), [d for _, _, d in maps], sum(len(d.views) for d in datasets), stats.steps,
                          round(t_prep, 2), round(stats.seconds, 2), stats.stopped_by, cfg.train.seed,
                          hist[0] if hist else {}, hist[-1] if hist else {}, out.stat().st_size)
