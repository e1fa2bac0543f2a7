"""Lift a map directory: keyframes -> encoder features -> per-pixel contributions -> feature field.

:func:`lift_map` is what ``gsm map lift`` and the lifting node run. It is incremental: the running
sums are kept in ``artifacts/lifting/state.npz``; a later call lifts only keyframes not lifted yet,
after carrying the sums over to the map's current Gaussians by their stable ids. It re-lifts from
scratch when it cannot carry them over (the map has no stable ids and its Gaussians changed) or
when asked (``rebuild=True``); a state made by another encoder is an error unless ``rebuild``.

Approximation of incremental lifting (as in any one-pass uplifting run while the map grows):
contributions of old keyframes were computed with the Gaussians of their time; Gaussians added
later collect only from the keyframes lifted after them. ``rebuild`` gives the exact batch result.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import cv2
import numpy as np

from services.lifting.config import LiftingSettings
from services.lifting.errors import FieldMismatchError, LiftInputError, RendererUnavailableError
from shared.field import FIELD_ARTIFACT, FeatureField, Projection, save_field
from services.lifting.lift import LiftAccumulator, PixelContributions, pixel_cell_weights
from shared.encoders.base import DenseFeatures, ImageEncoder
from shared.encoders.errors import EncoderMismatchError
from shared.geometry import scaled_K

__all__ = ["STATE_ARTIFACT", "LiftReport", "lift_map", "encode_ahead", "render_size", "default_contributions_fn"]

log = logging.getLogger(__name__)

STATE_ARTIFACT = "lifting/state.npz"

ProgressFn = Callable[[int, int, str], None]
ContributionsFn = Callable[..., object]


@dataclass
class LiftReport:
    map_id: str
    encoder: str
    map_version: int
    gaussians: int
    valid_gaussians: int
    keyframes_total: int
    keyframes_lifted: int
    full_lift: bool
    reason: str
    field_bytes: int
    projection_dim: int
    explained_variance: float | None
    seconds_encoder: float = 0.0
    seconds_render: float = 0.0
    seconds_accumulate: float = 0.0
    seconds_total: float = 0.0
    contributions: int = 0
    field_artifact: str = FIELD_ARTIFACT

    def to_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        return (
            f"lifted {self.keyframes_lifted}/{self.keyframes_total} keyframes onto {self.gaussians} Gaussians "
            f"({self.valid_gaussians} valid) with {self.encoder}; field {self.field_bytes / 1e6:.2f} MB "
            f"(dim {self.projection_dim}); encoder {self.seconds_encoder:.1f} s, render {self.seconds_render:.1f} s, "
            f"accumulate {self.seconds_accumulate:.1f} s"
            + ("" if not self.reason else f"; {self.reason}")
        )


def render_size(width: int, height: int, long_side: int) -> tuple[int, int]:
    """(w, h) of a render whose longer side is at most ``long_side`` (never upscaled)."""
    s = min(1.0, float(long_side) / max(width, height))
    return max(1, int(round(width * s))), max(1, int(round(height * s)))


def default_contributions_fn(max_per_pixel: int = 0) -> ContributionsFn:
    """``shared.render.contributions`` (numba CPU), or :class:`RendererUnavailableError`."""
    try:
        from shared.render import contributions
    except ImportError as exc:  # pragma: no cover - the renderer is part of the project
        raise RendererUnavailableError(f"shared.render.contributions is not importable: {exc}") from exc

    def fn(gmap, world_from_camera, K, width, height):
        return contributions(gmap, world_from_camera, K, width, height, max_per_pixel=max_per_pixel)

    return fn


def keyframe_semantic(md, info) -> np.ndarray | None:
    """The semantic-id image of a keyframe when the map stored one: ``extra["semantic"]`` names a
    16-bit PNG in the keyframes folder (written by the simulator's recordings)."""
    name = (info.extra or {}).get("semantic")
    if not name:
        return None
    p = Path(md.path) / md.KEYFRAMES / str(name)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise LiftInputError(f"keyframe {info.id}: cannot read its semantic image {p}")
    if img.ndim != 2:
        raise LiftInputError(f"keyframe {info.id}: semantic image {p} is not single-channel")
    return img.astype(np.int64)


def _open(mapdir):
    from shared.mapdir import MapDir

    return mapdir if isinstance(mapdir, MapDir) else MapDir.open(mapdir)


class FeatureCache:
    """Encoder features of keyframes (fp16), by map directory and keyframe, within a byte budget:
    a map is lifted incrementally while it grows and once more in full when it is final, and the
    keyframes' features do not change in between."""

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self.nbytes = 0
        self._maps: dict[str, dict[tuple, DenseFeatures]] = {}
        self._guard = threading.Lock()

    def get(self, map_key: str, kf_key: tuple, encoder_id: str) -> DenseFeatures | None:
        d = self._maps.get(map_key, {}).get((kf_key, encoder_id))
        if d is None:
            return None
        return DenseFeatures(d.features.astype(np.float32), d.xs, d.ys, d.image_hw)

    def has(self, map_key: str, kf_key: tuple, encoder_id: str) -> bool:
        return (kf_key, encoder_id) in self._maps.get(map_key, {})

    def put(self, map_key: str, kf_key: tuple, encoder_id: str, d: DenseFeatures) -> None:
        f16 = d.features.astype(np.float16)
        with self._guard:
            if self.nbytes + f16.nbytes > self.max_bytes:
                return
            self._maps.setdefault(map_key, {})[(kf_key, encoder_id)] = DenseFeatures(f16, d.xs, d.ys, d.image_hw)
            self.nbytes += f16.nbytes

    def drop(self, map_key: str) -> None:
        with self._guard:
            for d in self._maps.pop(map_key, {}).values():
                self.nbytes -= d.features.nbytes


def _dense(encoder: ImageEncoder, md, info, cache: FeatureCache | None = None) -> DenseFeatures:
    """The encoder's features of keyframe ``info`` (from ``cache`` when it holds them)."""
    # a keyframe is its id and stamp (a map re-created under the same path has new stamps)
    key, kf_key, enc_id = str(md.path), (info.id, info.stamp_ns), encoder.identity.describe()
    if cache is not None:
        hit = cache.get(key, kf_key, enc_id)
        if hit is not None:
            return hit
    d = _encode(encoder, md, info)
    if cache is not None:
        cache.put(key, kf_key, enc_id, d)
        # the cache holds fp16: a keyframe gives the same numbers whether or not it was cached, so the
        # field does not depend on which keyframes the live passes happened to see
        d = DenseFeatures(d.features.astype(np.float16).astype(np.float32), d.xs, d.ys, d.image_hw)
    return d


def encode_ahead(mapdir, encoder: ImageEncoder, feature_cache: FeatureCache) -> int:
    """Encode the keyframes of the map at ``mapdir`` that ``feature_cache`` does not hold yet (the
    final lift then reads them from there); returns how many were encoded. No field is written."""
    md = _open(mapdir)
    key, enc_id, n = str(md.path), encoder.identity.describe(), 0
    for k in md.keyframe_ids():
        info = md.keyframe_info(k)
        if feature_cache.has(key, (info.id, info.stamp_ns), enc_id):
            continue
        _dense(encoder, md, info, feature_cache)
        n += 1
        if not feature_cache.has(key, (info.id, info.stamp_ns), enc_id):
            break  # the cache is full: the final lift encodes the rest
    return n


def _encode(encoder: ImageEncoder, md, info) -> DenseFeatures:
    kf = info.load()
    semantic = keyframe_semantic(md, info) if getattr(encoder, "needs_semantic", False) else None
    if getattr(encoder, "needs_semantic", False) and semantic is None:
        raise LiftInputError(
            f"encoder {encoder.name} needs the semantic channel, keyframe {info.id} has none "
            "(record the map in the simulator with semantic images)"
        )
    return encoder.dense_features(kf.rgb, semantic=semantic)


def lift_map(
    mapdir,
    encoder: ImageEncoder,
    settings: LiftingSettings | None = None,
    *,
    contributions_fn: ContributionsFn | None = None,
    rebuild: bool = False,
    progress: ProgressFn | None = None,
    keyframe_ids: Iterable[int] | None = None,
    feature_cache: FeatureCache | None = None,
) -> LiftReport:
    """Lift (incrementally) the map at ``mapdir`` with ``encoder``; writes the field and the state.

    ``contributions_fn(gmap, world_from_camera, K, width, height)`` returns an object with
    ``pixel_index``, ``gaussian_id``, ``weight`` (default: :func:`shared.render.contributions`).
    ``keyframe_ids`` restricts the keyframes considered (default: all of the map). ``feature_cache``
    keeps the keyframes' encoder features between calls (the final full lift of a map then encodes
    nothing again; the cache forgets the map after that lift)."""
    cfg = settings or LiftingSettings()
    t_start = time.perf_counter()
    md = _open(mapdir)
    if not md.has_gaussians():
        raise LiftInputError(f"map {md.path} has no Gaussians yet (build it first: gsm map build)")
    version = md.version  # the field is of these Gaussians, whatever the map commits meanwhile
    from shared.mapdir import MapDirError

    try:
        gmap = md.load_gaussians(version)
    except MapDirError as exc:  # a file that does not match the version's manifest
        raise LiftInputError(str(exc)) from None
    G = len(gmap)
    if G == 0:
        raise LiftInputError(f"map {md.path} has 0 Gaussians")
    ids = None if gmap.ids is None else np.asarray(gmap.ids, dtype=np.int64)
    ident = encoder.identity
    contrib_fn = contributions_fn or default_contributions_fn(cfg.max_per_pixel)

    try:
        import torch

        torch.set_num_threads(cfg.torch_threads)
    except ImportError:  # pragma: no cover
        pass
    if cfg.numba_threads:
        try:
            import numba

            numba.set_num_threads(min(cfg.numba_threads, numba.config.NUMBA_NUM_THREADS))
        except ImportError:  # pragma: no cover
            pass

    # ---- carry over the running sums, or start afresh
    acc: LiftAccumulator | None = None
    reason = ""
    final = md.status("mapping") == "done"
    final_version = -1  # the map version whose every keyframe the state lifted from scratch
    if not rebuild and md.has_artifact(STATE_ARTIFACT):
        state = md.read_artifact_npz(STATE_ARTIFACT)
        prev = LiftAccumulator.from_state(state)
        prev_version = int(state["map_version"]) if "map_version" in state else -1
        final_version = int(state["final_version"]) if "final_version" in state else -1
        try:
            prev.encoder.require_same(ident, what=f"the lifting state of map {md.map_id}")
        except EncoderMismatchError as exc:
            raise FieldMismatchError(f"{exc}. Re-lift with --rebuild to switch encoders.") from None
        if final and final_version != version:
            # Incremental sums are a live preview: keyframes were lifted against earlier Gaussians, and
            # Gaussians seeded later never saw them. A finished map gets one pass over every keyframe
            # with its final Gaussians (eq. f_g over all views), which also makes the field independent
            # of when the live passes ran.
            reason = "full lift: the map is final (every keyframe against the final Gaussians)"
        elif ids is not None and np.all(prev.ids >= 0):
            acc, kept = prev.remap(ids)
            reason = f"incremental: kept the sums of {kept}/{G} Gaussians"
        elif ids is None and np.all(prev.ids < 0) and len(prev) == G and prev_version == version:
            acc = prev
            reason = "incremental: same Gaussians"
        else:
            reason = "full lift: the Gaussians changed and the map has no stable ids to carry the sums over"
    elif rebuild:
        reason = "full lift (rebuild)"
    all_ids = md.keyframe_ids() if keyframe_ids is None else sorted(int(k) for k in keyframe_ids)
    done = set(acc.keyframes) if acc is not None else set()
    todo = [k for k in all_ids if k not in done]
    full = acc is None
    total = len(todo)
    t_enc = t_ren = t_acc = 0.0
    n_contrib = 0
    explained = None

    if progress:
        progress(0, total, f"lifting {total} keyframes of {md.map_id}")
    md.set_status("lifting", "running", encoder=ident.describe())
    try:
        buffered: dict[int, DenseFeatures] = {}
        if acc is None:
            if not todo:
                raise LiftInputError(f"map {md.path} has no keyframes to lift")
            # fit the projection on the cells of the first keyframes (kept for their lifting)
            rng = np.random.default_rng(cfg.seed)
            samples = []
            fit_ids = todo[: cfg.pca_keyframes]
            per = max(1, cfg.pca_samples // len(fit_ids))
            for k in fit_ids:
                t0 = time.perf_counter()
                d = _dense(encoder, md, md.keyframe_info(k), feature_cache)
                t_enc += time.perf_counter() - t0
                buffered[k] = d
                flat = d.flat()
                pick = rng.choice(flat.shape[0], size=min(per, flat.shape[0]), replace=False)
                samples.append(flat[pick])
            S = np.concatenate(samples, axis=0)
            proj = Projection.fit_pca(S, cfg.projection_dim) if cfg.projection_dim > 0 else Projection.identity(S.shape[1])
            explained = None if proj.is_identity else proj.explained(S)
            acc = LiftAccumulator(G, proj, ident, ids=ids)
        cw_cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        for n, k in enumerate(todo):
            info = md.keyframe_info(k)
            if k in buffered:
                dense = buffered.pop(k)
            else:
                t0 = time.perf_counter()
                dense = _dense(encoder, md, info, feature_cache)
                t_enc += time.perf_counter() - t0
            w, h = render_size(info.width, info.height, cfg.render_long_side)
            K = scaled_K(info.K, info.width, info.height, w, h)
            t0 = time.perf_counter()
            c = contrib_fn(gmap, info.world_from_camera, K, w, h)
            t_ren += time.perf_counter() - t0
            t0 = time.perf_counter()
            pc = PixelContributions.from_render(c, w, h)
            key = (w, h, dense.image_hw, dense.xs.tobytes(), dense.ys.tobytes())
            if key not in cw_cache:
                cw_cache[key] = pixel_cell_weights(dense, w, h)
            st = acc.add_view(pc, dense, keyframe_id=k, cell_weights=cw_cache[key])
            t_acc += time.perf_counter() - t0
            n_contrib += st["contributions"]
            if progress:
                progress(n + 1, total, f"keyframe {k}: {st['gaussians']} Gaussians")
        field_ = acc.to_field(cfg.min_weight, version)
        if cfg.keep_state:
            fv = version if (final and full and keyframe_ids is None) else (-1 if full else final_version)
            md.write_artifact_npz(STATE_ARTIFACT, **acc.state_arrays(), map_version=np.array(version),
                                  final_version=np.array(fv))
        save_field(md, field_)
        report = LiftReport(
            map_id=md.map_id,
            encoder=ident.describe(),
            map_version=version,
            gaussians=G,
            valid_gaussians=int(field_.valid.sum()),
            keyframes_total=len(set(acc.keyframes)),
            keyframes_lifted=total,
            full_lift=full,
            reason=reason,
            field_bytes=field_.nbytes,
            projection_dim=field_.dim,
            explained_variance=explained,
            seconds_encoder=t_enc,
            seconds_render=t_ren,
            seconds_accumulate=t_acc,
            seconds_total=time.perf_counter() - t_start,
            contributions=n_contrib,
        )
        md.set_status(
            "lifting", "done", encoder=ident.describe(), encoder_identity=ident.to_dict(),
            features=FIELD_ARTIFACT, map_version=version, keyframes=len(set(acc.keyframes)),
            valid_gaussians=report.valid_gaussians,
        )
    except BaseException as exc:
        md.set_status("lifting", "failed", reason=f"{type(exc).__name__}: {exc}")
        raise
    if feature_cache is not None and final:
        feature_cache.drop(str(md.path))  # a final map is lifted in full once; later passes add nothing
    return report
