"""What localization keeps per map: the loaded map, its lifted field, its kNN graph, the trained scorer,
and the per-map fine-tuning that produces that scorer.

Artifacts written under ``MAPDIR/artifacts/`` (atomically, through ``shared.mapdir``):

=====================================  ===========================================================
``localization/scorer.pt``             torch dict: ``format``, ``scorer_config``, ``token_dim``, the
                                       fine-tuned ``finetuned`` and the initial ``pretrained`` state
                                       dicts (the ``no_finetune`` ablation reads the latter), the
                                       backbone identity, the map version and the training stats
``localization/rays.npz``              ``normals[N,3]``, ``valid[N]`` (Gaussians that cast rays) and
                                       ``gaussian_features[N,F]`` (lifted token features, float16),
                                       made with the same keyframes and PCA as the scorer
``localization/training.json``         the training report (steps, seconds, losses)
=====================================  ===========================================================

The map's ``meta.json`` status ``training`` says ``running`` (with pid / host) while it trains and
``done`` with the map version it was trained for afterwards; a newer map version makes it stale
(``MapDir.save_gaussians`` does that), and the service retrains once mapping and lifting are done
again.
"""

from __future__ import annotations

import copy
import os
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from services.localization.backbone import ImagePatches, image_patches
from services.localization.config import LocalizationSettings, ScorerConfig
from services.localization.errors import (
    InvalidInputError, NoMapError, NotLiftedError, NotTrainedError,
)
from services.localization.rays import CameraView, RaySource
from shared.mapdir import MapDir, MapDirError, atomic_output

SCORER_ARTIFACT = "localization/scorer.pt"
RAYS_ARTIFACT = "localization/rays.npz"
TRAINING_ARTIFACT = "localization/training.json"
SCORER_FORMAT = "gauscoremap-scorer"
SCORER_FORMAT_VERSION = 1
#: weights the project may ship (``pretrained="builtin"``): a file in the same format as
#: ``scorer.pt`` (its ``finetuned`` or ``state`` entry is read) or ``{"state": ..., "token_dim": ...}``
BUILTIN_WEIGHTS = Path(__file__).resolve().parent / "weights" / "scorer_pretrained.pt"


# --------------------------------------------------------------------------------------------- backbone
class Backbone:
    """The frozen image backbone of the scorer (the ``patch`` role of ``shared.encoders``), read through
    :func:`services.localization.backbone.make_patch_backbone` (EfficientNet-Lite at its mid-level
    blocks, any other encoder through its own ``patch_features``). ``identity`` is stored with the
    trained scorer: a scorer trained on another backbone is refused."""

    def __init__(self, reader, identity: dict):
        self.reader = reader
        self.identity = dict(identity)
        self._lock = threading.Lock()

    def patches(self, rgb: np.ndarray, K: np.ndarray, long_side: int) -> ImagePatches:
        """Patch tokens of ``rgb`` resized to ``long_side`` (bearings from ``K`` of the original)."""
        with self._lock:  # torch modules are not re-entrant across our worker threads
            return image_patches(self.reader, rgb, K, long_side=int(long_side))


def load_backbone(encoder_settings=None, blocks: tuple[int, ...] | None = None) -> Backbone:
    from services.localization.backbone import make_patch_backbone
    from shared.encoders import load_encoder

    enc = load_encoder(encoder_settings, role="patch")
    reader, ident = make_patch_backbone(enc, tuple(blocks if blocks is not None else ScorerConfig().patch_blocks))
    return Backbone(reader, ident)


def load_text_encoder(encoder_settings=None):
    """The encoder whose category queries score the lifted field (the ``dense`` role)."""
    from shared.encoders import load_encoder

    return load_encoder(encoder_settings, role="dense")


# ---------------------------------------------------------------------------------------------- status
@dataclass
class Readiness:
    """A map's state as localization sees it (from its ``meta.json``)."""

    exists: bool
    version: int = -1
    mapping: str = "absent"
    lifting: str = "absent"
    lifted_version: int | None = None
    training: str = "absent"
    trained_version: int | None = None
    training_elsewhere: bool = False  # another live process is training it
    failed_version: int | None = None  # training failed for this map version (not retried automatically)

    @property
    def lifted(self) -> bool:
        return self.lifting == "done" and (self.lifted_version is None or self.lifted_version == self.version)

    @property
    def trained(self) -> bool:
        return self.training == "done" and self.trained_version == self.version

    @property
    def should_train(self) -> bool:
        """Mapping done, lifting done for the current version, not trained for it, nobody training."""
        return (self.exists and self.mapping == "done" and self.lifted and not self.trained
                and self.failed_version != self.version and not self.training_elsewhere)

    def to_dict(self) -> dict:
        return {"exists": self.exists, "version": self.version, "mapping": self.mapping, "lifting": self.lifting,
                "lifted_version": self.lifted_version, "training": self.training,
                "trained_version": self.trained_version, "training_elsewhere": self.training_elsewhere,
                "failed_version": self.failed_version}


def readiness(path: str | os.PathLike) -> Readiness:
    p = Path(path)
    if not (p / MapDir.META).is_file():
        return Readiness(False)
    try:
        md = MapDir.open(p)
    except MapDirError:
        return Readiness(False)
    st = md.meta.get("status", {})
    lift = st.get("lifting", {})
    tr = st.get("training", {})
    tstate = str(tr.get("state", "absent"))
    elsewhere = False
    if tstate == "running":  # (a trainer that is gone reads "interrupted": shared.mapdir.effective_status)
        elsewhere = not (tr.get("pid") == os.getpid() and tr.get("host") in (None, socket.gethostname()))
    tver = None if tr.get("map_version") is None else int(tr["map_version"])
    return Readiness(True, md.version, str(st.get("mapping", {}).get("state", "absent")), str(lift.get("state", "absent")),
                     None if lift.get("map_version") is None else int(lift["map_version"]), tstate, tver, elsewhere,
                     tver if tstate == "failed" else None)


# -------------------------------------------------------------------------------------- trained scorer
@dataclass
class TrainedScorer:
    finetuned: Any  # RayImageScorer
    pretrained: Any  # RayImageScorer (the weights before fine-tuning)
    normals: np.ndarray
    valid: np.ndarray
    gaussian_features: np.ndarray | None
    map_version: int
    backbone: dict
    stats: dict = field(default_factory=dict)

    def net(self, finetuned: bool = True):
        return self.finetuned if finetuned else self.pretrained


def resolve_pretrained(spec: str | None) -> tuple[dict | None, str]:
    """(checkpoint dict or None, description) for ``TrainConfig.pretrained``."""
    import torch

    if spec is None:
        return None, "random"
    path = BUILTIN_WEIGHTS if spec == "builtin" else Path(spec)
    if not path.is_file():
        if spec == "builtin":
            return None, "random (no builtin weights shipped)"
        raise InvalidInputError(f"pretrained weights {path} do not exist")
    ck = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ck, dict):
        raise InvalidInputError(f"{path} is not a scorer checkpoint")
    return ck, str(path)


def _fitting_checkpoint(ck: dict, desc: str, backbone_identity: dict, scorer_cfg: ScorerConfig, *,
                        builtin: bool) -> tuple[dict | None, str]:
    """(``ck``, ``desc``) where the start weights ``ck`` were made for this backbone -- and, for the
    builtin weights, for this scorer configuration (a checkpoint named by path brings its own). Builtin
    weights that do not fit give a random start, the reason in the description: ``builtin`` is the
    default, so a user who configures DINOv2 or another scorer must still be able to train. A
    checkpoint named by path that does not fit is an error."""
    made_with = ck.get("backbone")
    if made_with and dict(made_with) != dict(backbone_identity):
        if not builtin:
            raise InvalidInputError(f"pretrained weights {desc} were made with the backbone {made_with}; "
                                    f"this service runs {backbone_identity}")
        return None, f"random (the builtin weights are for the backbone {made_with.get('encoder', {}).get('name', made_with)})"
    made_cfg = ck.get("scorer_config")
    if builtin and made_cfg is not None and ScorerConfig(**made_cfg).model_dump() != scorer_cfg.model_dump():
        return None, "random (the builtin weights are for another scorer configuration)"
    return ck, desc


def _checkpoint_state(ck: dict) -> dict:
    for k in ("finetuned", "state", "state_dict"):
        if k in ck:
            return ck[k]
    raise InvalidInputError("checkpoint has no state dict (finetuned / state / state_dict)")


def load_trained(md: MapDir, n_gaussians: int) -> TrainedScorer:
    """The map's trained scorer (:class:`NotTrainedError` when absent, stale or inconsistent)."""
    import torch

    from services.localization.scorer import build_scorer

    if not (md.has_artifact(SCORER_ARTIFACT) and md.has_artifact(RAYS_ARTIFACT)):
        raise NotTrainedError(f"map {md.map_id!r} has no trained scorer yet (run: gsm map train --map {md.path})")
    ck = torch.load(md.artifact_path(SCORER_ARTIFACT), map_location="cpu", weights_only=False)
    if ck.get("format") != SCORER_FORMAT:
        raise NotTrainedError(f"{md.artifact_path(SCORER_ARTIFACT)} is not a {SCORER_FORMAT} file")
    if int(ck.get("map_version", -1)) != md.version:
        raise NotTrainedError(f"the scorer of map {md.map_id!r} was trained for version {ck.get('map_version')}, "
                              f"the map is at version {md.version} (retrain: gsm map train --map {md.path})")
    cfg = ScorerConfig(**ck["scorer_config"])
    ft = build_scorer(cfg, int(ck["token_dim"]), ck["finetuned"]).eval()
    pre = build_scorer(cfg, int(ck["token_dim"]), ck["pretrained"]).eval()
    rays = md.read_artifact_npz(RAYS_ARTIFACT)
    if (int(rays["map_version"]) if "map_version" in rays else -1) != md.version:
        raise NotTrainedError(f"the ray artifact of map {md.map_id!r} is of version {rays.get('map_version')}, "
                              f"the map is at version {md.version}: retrain")
    if rays["normals"].shape[0] != n_gaussians:
        raise NotTrainedError(f"the ray artifact of map {md.map_id!r} has {rays['normals'].shape[0]} Gaussians, "
                              f"the map {n_gaussians}: retrain")
    gf = rays.get("gaussian_features")
    gf = None if gf is None or gf.size == 0 else gf.astype(np.float32)
    return TrainedScorer(ft, pre, rays["normals"].astype(np.float64), rays["valid"].astype(bool), gf,
                         int(ck["map_version"]), dict(ck.get("backbone", {})), dict(ck.get("stats", {})))


# ----------------------------------------------------------------------------------------- map context
class MapContext:
    """Everything localization reads of one map version, loaded lazily and cached (thread-safe)."""

    def __init__(self, path: str | os.PathLike, settings: LocalizationSettings | None = None):
        p = Path(path)
        if not (p / MapDir.META).is_file():
            raise NoMapError(f"no map at {p}")
        try:
            self.md = MapDir.open(p)
        except MapDirError as exc:
            raise NoMapError(str(exc)) from None
        self.settings = settings or LocalizationSettings()
        self.version = self.md.version
        if not self.md.has_gaussians() or int(self.md.meta.get("num_gaussians", 0)) == 0:
            raise NoMapError(f"map {self.md.map_id!r} has no Gaussians yet")
        self._lock = threading.RLock()
        self._cache: dict[str, Any] = {}

    @property
    def map_id(self) -> str:
        return self.md.map_id

    def cached_names(self) -> list[str]:
        """The names of what this map version keeps computed (the ``x:...`` entries among them)."""
        with self._lock:
            return list(self._cache)

    def _get(self, name: str, make: Callable[[], Any]) -> Any:
        with self._lock:
            if name not in self._cache:
                self._cache[name] = make()
            return self._cache[name]

    def stamp(self) -> tuple:
        """Changes whenever the map version or one of the artifacts we read changes."""
        def mt(rel):
            q = self.md.path / MapDir.ARTIFACTS / rel
            return q.stat().st_mtime_ns if q.is_file() else 0

        return (MapDir.open(self.md.path).version, mt("lifting/features.npz"), mt(SCORER_ARTIFACT), mt(RAYS_ARTIFACT))

    # -- map
    @property
    def gmap(self):
        def make():
            try:
                return self.md.load_gaussians(self.version)  # the handle's version, not a newer commit
            except MapDirError as exc:
                raise NoMapError(f"map {self.map_id!r} cannot be read: {exc}") from None

        return self._get("gmap", make)

    @property
    def means(self) -> np.ndarray:
        return self._get("means", lambda: self.gmap.means.astype(np.float64))

    @property
    def opacities(self) -> np.ndarray:
        return self._get("opac", lambda: self.gmap.opacities().astype(np.float64))

    @property
    def keyframe_infos(self) -> list:
        return self._get("kfinfos", self.md.keyframe_infos)

    def cameras(self) -> list[CameraView]:
        return self._get("cameras", lambda: [CameraView(i.world_from_camera, i.K, i.width, i.height)
                                              for i in self.keyframe_infos])

    @property
    def floor_z(self) -> float | None:
        """The map's floor height (world z, m): the lowest strong mode of the flat Gaussians' heights
        below the lowest keyframe camera (:func:`shared.floor.estimate_floor_from_gaussians`); None
        when nothing below the cameras looks like a floor."""
        def make():
            from shared.floor import FloorError, estimate_floor_from_gaussians

            cams = self.cameras()
            below = min(c.centre[2] for c in cams) - 0.3 if cams else None
            try:
                return float(estimate_floor_from_gaussians(self.means, self.gmap.covariances(), self.opacities, below))
            except FloorError:
                return None

        return self._get("floor_z", make)

    # -- lifting
    @property
    def field(self):
        def make():
            from shared.field import load_field
            from shared.field import FieldFormatError, FieldNotFoundError

            try:
                f = load_field(self.md)
            except FieldNotFoundError as exc:
                raise NotLiftedError(str(exc)) from None
            except FieldFormatError as exc:
                raise NotLiftedError(f"the lifted field of map {self.map_id!r} is unreadable: {exc}") from None
            if f.map_version != self.version:
                raise NotLiftedError(f"the lifted field of map {self.map_id!r} is of version {f.map_version}, the "
                                     f"map is at version {self.version}: lifting is behind the map (wait, or gsm map lift)")
            if len(f) != len(self.gmap):
                raise NotLiftedError(f"the lifted field of map {self.map_id!r} has {len(f)} Gaussians, the map "
                                     f"{len(self.gmap)}: lifting is behind the map (wait, or gsm map lift)")
            return f

        return self._get("field", make)

    def graph(self):
        """The kNN graph of the global scoring (query independent, built once per map version)."""
        def make():
            from services.localization.global_scoring import appearance_vectors, build_knn_graph

            gs = self.settings.global_scoring
            f = self.field
            feats = f.unit_coords()
            app = appearance_vectors(feats, self.gmap.colors(), pca_dims=gs.appearance_pca_dims,
                                     colour_weight=gs.colour_weight, seed=self.settings.localizer.seed)
            return build_knn_graph(self.means, app, gs)

        return self._get("graph", make)

    # -- trained scorer
    @property
    def trained(self) -> TrainedScorer:
        return self._get("trained", lambda: load_trained(self.md, len(self.gmap)))

    def ray_source(self) -> RaySource:
        def make():
            t = self.trained
            g = self.gmap
            return RaySource(self.means, g.rotations(), g.scales().astype(np.float64), t.normals,
                             g.sh_dc.astype(np.float64), None if g.sh_rest is None else g.sh_rest.astype(np.float64),
                             t.valid)

        return self._get("raysource", make)

    def cached(self, name: str, make: Callable[[], Any]) -> Any:
        """A per-map-version cache (keyframe features, descriptors, per-category regions). ``make``
        returning None caches nothing."""
        with self._lock:
            k = "x:" + name
            if k not in self._cache:
                v = make()
                if v is None:
                    return None
                self._cache[k] = v
            return self._cache[k]


# -------------------------------------------------------------------------------------------- training
@dataclass
class TrainReport:
    map_id: str
    map_version: int
    keyframes: int
    gaussians: int
    ray_gaussians: int
    steps: int
    seconds_prepare: float
    seconds_train: float
    stopped_by: str
    pretrained: str
    first: dict
    final: dict

    def to_dict(self) -> dict:
        return dict(self.__dict__)

    def summary(self) -> str:
        fl = ", ".join(f"{k} {v:.3g}" for k, v in self.final.items() if isinstance(v, float))
        return (f"trained the scorer of {self.map_id} (v{self.map_version}) on {self.keyframes} keyframes: "
                f"{self.steps} steps in {self.seconds_train:.1f} s ({self.stopped_by}), prepare "
                f"{self.seconds_prepare:.1f} s, from {self.pretrained}; final {fl}")


def evenly_spaced(ids: list[int], n: int) -> list[int]:
    """At most ``n`` of ``ids``, evenly spread over the list (first and last kept); all of them when fewer."""
    if len(ids) <= n:
        return list(ids)
    pick = np.linspace(0, len(ids) - 1, n).round().astype(int)
    return [ids[i] for i in pick]


def train_map(path: str | os.PathLike, settings: LocalizationSettings | None = None, backbone: Backbone | None = None,
              *, time_budget_s: float | None = None, iterations: int | None = None, progress: bool = True,
              callback: Callable[[float, str], None] | None = None,
              should_stop: Callable[[], bool] | None = None) -> TrainReport:
    """Fine-tune the scorer on the map's own keyframes (once per map version) and persist it.
    ``should_stop()`` true ends it at the next keyframe or step with ``TrainingStopped``.

    ``callback(fraction, message)`` gets the progress (for the node's ``map.progress``). The map's
    ``training`` status is ``running`` meanwhile, then ``done`` (or ``failed`` with the reason)."""
    import torch

    from services.localization.mapdata import ray_source_from_map
    from services.localization.scorer import build_scorer
    from services.localization.train import build_training_data, train_scorer

    cfg = (settings or LocalizationSettings()).model_copy(deep=True)
    if time_budget_s is not None:
        cfg.train.time_budget_s = float(time_budget_s)
    if iterations is not None:
        cfg.train.iterations = int(iterations)
    p = Path(path)
    try:
        md = MapDir.open(p)
    except MapDirError as exc:
        raise NoMapError(str(exc)) from None
    if not md.has_gaussians():
        raise NoMapError(f"map {md.map_id!r} has no Gaussians yet")
    kf_ids = md.keyframe_ids()
    if not kf_ids:
        raise NotTrainedError(f"map {md.map_id!r} has no keyframes to train on")
    backbone = backbone or load_backbone(blocks=cfg.scorer.patch_blocks)
    version = md.version
    md.set_status("training", "running", map_version=version, pid=os.getpid(), host=socket.gethostname(),
                  started_ns=time.time_ns())
    t0 = time.perf_counter()
    try:
        # (encoding runs on one torch thread inside build_training_data; train_scorer sets
        # cfg.train.torch_threads for the optimisation itself)
        if callback:
            callback(0.0, "loading keyframes")
        gmap = md.load_gaussians(version)  # (set_status re-read meta.json: md.version may be newer now)
        kfs = [md.keyframe(i) for i in evenly_spaced(kf_ids, cfg.train.max_keyframes)]
        cams = [CameraView(k.world_from_camera, k.K, k.width, k.height, k.depth) for k in kfs]
        src = ray_source_from_map(gmap, cams, cfg.rays)
        ck, pre_desc = resolve_pretrained(cfg.train.pretrained)
        if ck is not None:
            ck, pre_desc = _fitting_checkpoint(ck, pre_desc, backbone.identity, cfg.scorer,
                                               builtin=cfg.train.pretrained == "builtin")
        pca = None
        scorer_cfg = cfg.scorer
        if ck is not None:
            if "scorer_config" in ck:
                scorer_cfg = ScorerConfig(**ck["scorer_config"])
            st = _checkpoint_state(ck)
            pca = (st["token_mean"].numpy(), st["token_proj"].numpy())
        frames = [(k.rgb, k.depth, k.K, k.world_from_camera, f"kf{k.id}") for k in kfs]
        if callback:
            callback(0.02, f"encoding {len(frames)} keyframes")
        kf_side = scorer_cfg.keyframe_long_side

        def patch_fn(rgb, K):
            return backbone.patches(rgb, K, kf_side)

        data, pca = build_training_data(src, frames, patch_fn, cfg.train, pca=pca,
                                        feature_dim=scorer_cfg.feature_dim, progress=progress, name=md.map_id,
                                        should_stop=should_stop)
        token_dim = int(pca[0].shape[0])
        torch.manual_seed(cfg.train.seed)
        net = build_scorer(scorer_cfg, token_dim, None if ck is None else _checkpoint_state(ck))
        if ck is None:
            net.set_token_pca(*pca)
        net.set_scene(data.centre, data.scale)
        init_state = copy.deepcopy(net.state_dict())
        t_prep = time.perf_counter() - t0
        budget = cfg.train.time_budget_s
        its = cfg.train.iterations

        def cb(step: int, info: dict) -> None:
            if callback:
                frac = max((step + 1) / max(its, 1), (time.perf_counter() - t0 - t_prep) / budget)
                callback(0.05 + 0.9 * min(frac, 1.0), f"step {step + 1}: loss {info.get('loss', float('nan')):.4g}")

        stats = train_scorer(net, [data], cfg.train, cfg.rays, progress=progress, desc=f"train {md.map_id}", callback=cb,
                             should_stop=should_stop)
        ckpt = {"format": SCORER_FORMAT, "format_version": SCORER_FORMAT_VERSION,
                "scorer_config": scorer_cfg.model_dump(), "token_dim": token_dim,
                "finetuned": net.state_dict(), "pretrained": init_state, "pretrained_source": pre_desc,
                "backbone": backbone.identity, "keyframe_long_side": kf_side, "map_version": version, "stats": stats.to_dict(),
                "train_config": cfg.train.model_dump(), "rays_config": cfg.rays.model_dump()}
        with atomic_output(md.artifact_path(SCORER_ARTIFACT)) as tmp:
            torch.save(ckpt, tmp)
        gf = data.gaussian_features
        md.write_artifact_npz(RAYS_ARTIFACT, normals=src.normals.astype(np.float32), valid=src.valid,
                              gaussian_features=(np.zeros((0, 0), np.float16) if gf is None else gf.astype(np.float16)),
                              map_version=np.array(version))
        rep = TrainReport(md.map_id, version, len(kfs), len(gmap), int(src.valid.sum()), stats.steps, round(t_prep, 2),
                          round(stats.seconds, 2), stats.stopped_by, pre_desc,
                          stats.history[0] if stats.history else {}, stats.history[-1] if stats.history else {})
        md.write_artifact_json(TRAINING_ARTIFACT, rep.to_dict())
        from services.localization.retrieval import write_retrieval_artifact

        by_name = {v.name: v for v in data.views}  # the views also hold crops of the keyframes ("kfN/cropM")
        own = [(k.id, by_name[f"kf{k.id}"]) for k in kfs if f"kf{k.id}" in by_name]
        write_retrieval_artifact(md, [i for i, _ in own], [v.patches.descriptor() for _, v in own],
                                 backbone.identity, version)
        cur = MapDir.open(p)
        if cur.version != version:
            md.set_status("training", "stale", map_version=version, reason="the map changed while training")
        else:
            md.set_status("training", "done", map_version=version, scorer=SCORER_ARTIFACT, steps=stats.steps,
                          seconds=round(stats.seconds, 1), stopped_by=stats.stopped_by, pretrained=pre_desc)
        if callback:
            callback(1.0, rep.summary())
        return rep
    except BaseException as exc:
        md.set_status("training", "failed", map_version=version, reason=f"{type(exc).__name__}: {exc}"[:2000])
        raise
