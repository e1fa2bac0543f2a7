"""The localization service without the bus: maps, readiness, typed errors, background training, score pictures.

:class:`LocalizationService` holds the maps of ``<maps_dir>/<map_id>`` (``shared.mapdir.MapDir``), one
cached :class:`~services.localization.mapstate.MapContext` per map version, and:

* :meth:`localize` answers a goal image with an :class:`~services.localization.interface.Estimate` or a
  typed error (:func:`error_code` names it for the wire): no map -> ``not_found``; not lifted /
  not trained (for the methods that need it) -> ``not_ready``; unknown category ->
  ``unknown_category``; undecodable image -> ``unreadable_image``; unknown method or bad argument ->
  ``bad_request``;
* :meth:`on_map_event` (called by the node on ``map.updated`` / ``map.progress``, and by
  :meth:`scan` at start) starts the per-map fine-tuning ONCE, on a background thread, when the map's
  mapping is done and its lifting is done for the current map version and no scorer is trained for
  it; the map's ``training`` status says ``running`` / ``done`` / ``failed`` (``map.info`` shows it);
  progress goes to the ``progress(map_id, fraction, message)`` callback;
* :meth:`scores_png` / :meth:`write_score_files`: the last goal's per-Gaussian semantic and geometric
  scores as a top-down PNG and as coloured 3DGS PLYs.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from services.localization.backbone import decode_image
from services.localization.config import LocalizationSettings
from services.localization.errors import (
    DegenerateRaysError, InvalidInputError, LocalizationError, NoCandidatesError, NoMapError, NotLiftedError,
    NotTrainedError, TrainingStopped, UnknownCategoryError, UnreadableImageError,
)
from services.localization.candidates import goal_categories, prepare_regions
from services.localization.interface import Estimate, UnknownMethodError
from services.localization.methods import make_localizer, method_of, methods_needing, scoring_of, split_method
from services.localization.mapstate import (
    Backbone, MapContext, Readiness, TrainReport, load_backbone, load_text_encoder, readiness, train_map,
)

log = logging.getLogger("gsm.localization")

ProgressCb = Callable[[str, float, str], None]

#: typed error -> ``shared.messages.ErrorCode`` value
ERROR_CODES: list[tuple[type, str]] = [
    (NoMapError, "not_found"),
    (NotLiftedError, "not_ready"),
    (NotTrainedError, "not_ready"),
    (UnknownCategoryError, "unknown_category"),
    (UnreadableImageError, "unreadable_image"),
    (UnknownMethodError, "bad_request"),
    (InvalidInputError, "bad_request"),
    (NoCandidatesError, "not_found"),
    (DegenerateRaysError, "internal"),
]


def error_code(exc: BaseException) -> str:
    """The wire error code of a localization error (``internal`` for anything unexpected)."""
    for cls, code in ERROR_CODES:
        if isinstance(exc, cls):
            return code
    return "internal"


_BLAS_POOLS = None


def inference_threads(n: int = 1):
    """One torch thread for a goal, and a context manager that holds the BLAS libraries (numpy's,
    scipy's, OpenCV's OpenBLAS) at ``n`` threads while it is entered.

    Why: the per-goal arrays are small, and a second thread mostly spin-waits. For torch, measured on
    the 2-core VM: the goal's backbone pass 0.04 s with one thread, 0.8-1.6 s with two while other
    processes ran. For OpenBLAS, whose idle threads spin after each call (the PnP's and the upright
    refinement's small solves): a one-off script over bench home 0's 12 goals, CPU per goal 0.37 -> 0.24 s, wall 0.21 ->
    0.24 s; the GaussNav-style peer's CPU did not change (1.04 s)."""
    import torch
    from threadpoolctl import ThreadpoolController

    global _BLAS_POOLS
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    if _BLAS_POOLS is None:  # a snapshot of the loaded libraries; 0.02 ms a goal after that
        import scipy.linalg  # noqa: F401 - scipy's OpenBLAS (the PnP's least squares) loaded before it

        _BLAS_POOLS = ThreadpoolController()
    return _BLAS_POOLS.limit(limits=n, user_api="blas")


class TrainingCancelled(TrainingStopped):
    """Raised from the training callback when the service shuts down."""


class LocalizationService:
    def __init__(self, maps_dir: str | Path, settings: LocalizationSettings | None = None, *,
                 encoder_settings=None, text_encoder=None, backbone: Backbone | None = None,
                 progress: ProgressCb | None = None, auto_train: bool = True, train_progress_bar: bool = False):
        self.maps_dir = Path(maps_dir)
        self.settings = settings or LocalizationSettings()
        self._encoder_settings = encoder_settings
        self._text_encoder = text_encoder
        self._backbone = backbone
        self.progress = progress
        self.auto_train = auto_train
        self.train_progress_bar = train_progress_bar
        self._guard = threading.RLock()
        self._contexts: dict[str, tuple[tuple, MapContext]] = {}
        self._training: dict[str, threading.Thread] = {}
        self._preparing: dict[str, threading.Thread] = {}
        self._prepared: dict[str, tuple] = {}  # map id -> the context stamp its regions were prepared for
        self._last: dict[str, Estimate] = {}
        self._stop = threading.Event()
        self.trainings = 0
        self.localizations = 0
        self.last_train_reports: dict[str, TrainReport] = {}
        self.train_errors: dict[str, str] = {}
        self._paths: dict[str, Path] = {}
        self._conf_model: tuple | None = None  # (the confidence model or None,), loaded on the first goal

    @classmethod
    def for_map_dir(cls, path: str | Path, settings: LocalizationSettings | None = None, **kw) -> tuple["LocalizationService", str]:
        """A service over the one map directory ``path`` (any folder name); returns (service, map id)."""
        p = Path(path)
        svc = cls(p.parent, settings, **kw)
        svc._paths[p.name] = p
        return svc, p.name

    # ------------------------------------------------------------------------------------ encoders
    @property
    def text_encoder(self):
        with self._guard:
            if self._text_encoder is None:
                self._text_encoder = load_text_encoder(self._encoder_settings)
            return self._text_encoder

    @property
    def backbone(self) -> Backbone:
        with self._guard:
            if self._backbone is None:
                self._backbone = load_backbone(self._encoder_settings, self.settings.scorer.patch_blocks)
            return self._backbone

    # ---------------------------------------------------------------------------------------- maps
    def map_path(self, map_id: str) -> Path:
        from shared.keys import check_chunk

        if map_id in self._paths:
            return self._paths[map_id]
        try:
            check_chunk(str(map_id), "map_id")
        except ValueError as exc:
            raise InvalidInputError(str(exc)) from None
        return self.maps_dir / map_id

    def status(self, map_id: str) -> Readiness:
        return readiness(self.map_path(map_id))

    def map_ids(self) -> list[str]:
        if not self.maps_dir.is_dir():
            return []
        return sorted(p.name for p in self.maps_dir.iterdir() if (p / "meta.json").is_file())

    def context(self, map_id: str) -> MapContext:
        """The map's cached context, rebuilt when its version or artifacts changed."""
        path = self.map_path(map_id)
        with self._guard:
            hit = self._contexts.get(map_id)
            if hit is not None:
                try:
                    if hit[1].stamp() == hit[0]:
                        return hit[1]
                except Exception:  # noqa: BLE001 - the map vanished or is being rewritten: reload
                    pass
            ctx = MapContext(path, self.settings)
            self._contexts[map_id] = (ctx.stamp(), ctx)
            return ctx

    def _check_ready(self, map_id: str, method: str) -> Readiness:
        need = methods_needing(method)
        r = self.status(map_id)
        if not r.exists:
            raise NoMapError(f"no map {map_id!r} in {self.maps_dir}")
        if "lifted" in need and not r.lifted:
            if r.lifting in ("done", "stale"):
                why = (f"lifting is stale: lifted for version {r.lifted_version}, the map is at version {r.version} "
                       f"(the lifting service catches up, or: gsm map lift)")
            else:
                why = f"lifting is {r.lifting}"
            raise NotLiftedError(f"map {map_id!r} is not lifted yet: {why}")
        if "trained" in need and not r.trained:
            if map_id in self._training and self._training[map_id].is_alive() or r.training == "running":
                why = "training is running"
            elif r.failed_version == r.version:
                why = f"training failed: {self.train_errors.get(map_id, 'see map.info')}"
            elif r.training == "done":
                why = f"trained for version {r.trained_version}, the map is at {r.version}"
            elif r.mapping != "done":
                why = f"training starts once mapping is done (mapping is {r.mapping})"
            else:
                why = f"training is {r.training}"
            raise NotTrainedError(f"map {map_id!r} has no trained scorer yet: {why}")
        return r

    # ------------------------------------------------------------------------------------ localize
    def localize(self, map_id: str, image, category: str | None = None, robot_pose=None, hfov_deg: float | None = None,
                 method: str | None = None, oracle_position=None, hfov_source: str | None = None) -> Estimate:
        """Localize a goal image (RGB uint8 array or encoded PNG/JPEG bytes) in map ``map_id``. Its field
        of view: ``hfov_deg`` (``hfov_source`` says whose: ``caller`` by default, ``exif``), else the
        EXIF focal length of encoded bytes, else estimated with the pose
        (:func:`services.localization.focal_search.localize_with_fov`)."""
        from services.localization.focal_search import localize_with_fov

        method = method or self.settings.localizer.method
        methods_needing(method)  # unknown method -> typed error before any work
        if isinstance(image, (bytes, bytearray, memoryview)):
            data = bytes(image)
            image = decode_image(data)
            if hfov_deg is None:
                from shared.exif import exif_hfov_deg

                ex = exif_hfov_deg(data, image.shape[1], image.shape[0])
                hfov_deg, hfov_source = (None, None) if ex is None else (ex.hfov_deg, "exif")
        self._check_ready(map_id, method)
        ctx = self.context(map_id)
        needs_backbone = method_of(split_method(method)[0]).backbone
        loc = make_localizer(method, ctx, self.text_encoder, self.backbone if needs_backbone else None, self.settings)
        with inference_threads():
            est = localize_with_fov(loc, image, category, robot_pose, hfov_deg, hfov_source, self.settings.focal,
                                    oracle_position=oracle_position, gmap=ctx.gmap)
            self._confidence(est, image, ctx)
        with self._guard:
            self._last[map_id] = est
            self.localizations += 1
        return est

    def _confidence(self, est: Estimate, rgb, ctx) -> None:
        """The calibrated confidence of ``est`` (``ConfidenceConfig``; ``confidence.apply_confidence``)."""
        from services.localization.confidence import ConfidenceModel, apply_confidence
        from shared.geometry import intrinsics_from_hfov

        cc = self.settings.confidence
        if not cc.enabled:
            return
        with self._guard:
            if self._conf_model is None:
                self._conf_model = (ConfidenceModel.load(Path(cc.model_path)) if cc.model_path else
                                    ConfidenceModel.shipped(),)
        rgb = np.asarray(rgb)
        H, W = rgb.shape[:2]
        K = intrinsics_from_hfov(W, H, float(est.details["focal"]["hfov_deg"]))
        apply_confidence(est, K, rgb, ctx.gmap, self._conf_model[0], cc.render_long_side)

    def localize_query(self, req) -> Estimate:
        """Localize a :class:`~shared.messages.GoalQuery` as it arrives over the bus: its robot pose (a
        ``Pose``) becomes a world_from_base matrix, its ``hfov_deg`` the goal's field of view, and its
        ``oracle_position`` is read by ``gt_region`` only (evaluation ground truth)."""
        robot = None if req.robot_pose is None else req.robot_pose.matrix()
        oracle = req.oracle_position if req.method == "gt_region" else None
        return self.localize(req.map_id, req.image, req.category, robot, req.hfov_deg, req.method,
                             oracle_position=oracle, hfov_source=req.hfov_source)

    def last_estimate(self, map_id: str) -> Estimate | None:
        return self._last.get(map_id)

    # ----------------------------------------------------------------------------- preparation
    def prepare(self, map_id: str) -> dict[str, float]:
        """Compute every goal category's global regions on the map now (blocking; kept in the map's
        context until its version changes, :func:`~services.localization.candidates.prepare_regions`)
        and, once the map is trained, the configured scorer method's per-Gaussian ray keys
        (``RayScoring.gaussian_keys``); returns the seconds per category and, for the keys,
        under ``"gaussian_keys"``."""
        from services.localization.peers import peer_global_scoring

        r = self._check_ready(map_id, "no_local")  # the regions need the lifted field only
        ctx = self.context(map_id)
        cats = goal_categories(self.text_encoder, self.settings.open_category)
        secs = prepare_regions(ctx, self.text_encoder, cats, self.settings.global_scoring)
        peer = peer_global_scoring(self.settings)
        if peer != self.settings.global_scoring:  # the GaussNav-style peer's candidates: the same work for it
            for c, t in prepare_regions(ctx, self.text_encoder, cats, peer).items():
                secs[c] += t
        scoring = scoring_of(self.settings.localizer.method, ctx, self.backbone, self.settings) if r.trained else None
        if scoring is not None:
            t = time.perf_counter()
            gk = scoring.gaussian_keys()
            if gk is not None:
                gk.fill()
                secs["gaussian_keys"] = time.perf_counter() - t
        if self.settings.keyframe_pose.enabled and scoring is not None:
            from services.localization.keyframe_pose import KeyframePoser

            t = time.perf_counter()
            KeyframePoser(ctx, self.settings.keyframe_pose).prepare()  # the keyframes' lifted SIFT
            secs["keyframe_features"] = time.perf_counter() - t
        with self._guard:
            self._prepared[map_id] = ctx.stamp()
        return secs

    def _prepare_quietly(self, map_id: str) -> None:
        try:
            secs = self.prepare(map_id)
            log.info("regions prepared", extra={"map_id": map_id, "seconds": round(sum(secs.values()), 2)})
        except Exception:  # noqa: BLE001 - the first goal of each category computes them instead
            log.exception("preparing the regions failed", extra={"map_id": map_id})

    def _prepare_due(self, map_id: str, r: Readiness) -> bool:
        if not (self.settings.localizer.prepare_regions and r.trained):
            return False
        with self._guard:
            t = self._preparing.get(map_id)
            if t is not None and t.is_alive():
                return False
            hit = self._contexts.get(map_id)
            return hit is None or self._prepared.get(map_id) != hit[0]

    # ------------------------------------------------------------------------------------ training
    def on_map_event(self, map_id: str) -> bool:
        """Start the map's fine-tuning in the background if it is due (True if it started); a trained map
        whose regions are not prepared gets them prepared in the background."""
        if not self.auto_train or self._stop.is_set():
            return False
        try:
            r = self.status(map_id)
        except InvalidInputError:
            return False
        if not r.should_train:
            if self._prepare_due(map_id, r):
                with self._guard:
                    t = threading.Thread(target=self._prepare_quietly, args=(map_id,),
                                         name=f"localization-prepare-{map_id}", daemon=True)
                    self._preparing[map_id] = t
                    t.start()
            return False
        with self._guard:
            t = self._training.get(map_id)
            if t is not None and t.is_alive():
                return False
            t = threading.Thread(target=self._train_bg, args=(map_id,), name=f"localization-train-{map_id}", daemon=True)
            self._training[map_id] = t
            t.start()
        return True

    def scan(self) -> list[str]:
        """:meth:`on_map_event` for every map in ``maps_dir``; returns the maps whose training started."""
        return [m for m in self.map_ids() if self.on_map_event(m)]

    def _train_bg(self, map_id: str) -> None:
        try:
            rep = self.train(map_id)
            log.info("trained", extra={"map_id": map_id, "steps": rep.steps, "seconds": rep.seconds_train})
            if self.settings.localizer.prepare_regions and not self._stop.is_set():
                self._prepare_quietly(map_id)
        except TrainingStopped:
            log.info("training cancelled", extra={"map_id": map_id})
        except Exception as exc:  # noqa: BLE001 - a failed training is recorded in the map's status
            self.train_errors[map_id] = f"{type(exc).__name__}: {exc}"
            log.exception("training failed", extra={"map_id": map_id})
            if self.progress:
                self.progress(map_id, 0.0, f"training failed: {exc}")

    def train(self, map_id: str, *, time_budget_s: float | None = None, iterations: int | None = None,
              progress_bar: bool | None = None) -> TrainReport:
        """Fine-tune the map's scorer now (blocking)."""
        path = self.map_path(map_id)

        def cb(frac: float, msg: str) -> None:
            if self._stop.is_set():
                raise TrainingCancelled("the localization service is stopping")
            if self.progress:
                self.progress(map_id, float(frac), msg)

        try:
            rep = train_map(path, self.settings, self.backbone, time_budget_s=time_budget_s, iterations=iterations,
                            progress=self.train_progress_bar if progress_bar is None else progress_bar, callback=cb,
                            should_stop=self._stop.is_set)
        except TrainingStopped:
            from shared.mapdir import MapDir

            MapDir.open(path).set_status("training", "absent", reason="cancelled: the service stopped")
            raise
        with self._guard:
            self.trainings += 1
            self.last_train_reports[map_id] = rep
            self.train_errors.pop(map_id, None)
        return rep

    def training_active(self) -> list[str]:
        with self._guard:
            return [m for m, t in self._training.items() if t.is_alive()]

    def wait_training(self, timeout: float | None = None) -> bool:
        """Wait for background trainings to end; False on timeout."""
        end = None if timeout is None else time.monotonic() + timeout
        for t in list(self._training.values()):
            t.join(None if end is None else max(0.0, end - time.monotonic()))
        return not self.training_active()

    def preparing(self, map_id: str) -> bool:
        """Whether the regions of ``map_id`` are being prepared in the background."""
        with self._guard:
            t = self._preparing.get(map_id)
        return t is not None and t.is_alive()

    def wait_background(self, timeout: float = 10.0) -> None:
        """Wait up to ``timeout`` s in all for the background trainings, then the region preparations."""
        end = time.monotonic() + timeout
        self.wait_training(timeout)
        for t in list(self._preparing.values()):
            t.join(max(0.0, end - time.monotonic()))

    def close(self, timeout: float = 10.0) -> None:
        self._stop.set()
        self.wait_background(timeout)

    # ------------------------------------------------------------------------------------ pictures
    def _last_or_error(self, map_id: str) -> tuple[Estimate, MapContext]:
        est = self._last.get(map_id)
        if est is None:
            if not self.status(map_id).exists:
                raise NoMapError(f"no map {map_id!r} in {self.maps_dir}")
            raise NotTrainedError(f"no goal has been localized on map {map_id!r} yet: the score picture shows the "
                                  f"last goal's scores")
        return est, self.context(map_id)

    def scores_png(self, map_id: str, max_px: int = 640) -> bytes:
        est, ctx = self._last_or_error(map_id)
        img = scores_topdown(ctx.means, ctx.gmap.colors(), est, max_px=max_px)
        ok, buf = cv2.imencode(".png", img[:, :, ::-1])
        if not ok:
            raise InvalidInputError("PNG encoding failed")
        return buf.tobytes()

    def write_score_files(self, map_id: str, out_dir: str | Path) -> dict[str, str]:
        """``scores_semantic.ply``, ``scores_geometric.ply`` (when the method scored rays) and
        ``scores.png`` of the last goal into ``out_dir``."""
        est, ctx = self._last_or_error(map_id)
        return write_score_files(ctx.gmap, est, out_dir)


# ------------------------------------------------------------------------------------------ score pictures
def _colormap(values: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """RGB uint8 [N, 3] of values min-max normalised (turbo colour map)."""
    v = np.asarray(values, np.float64)
    ok = np.isfinite(v) if valid is None else (valid & np.isfinite(v))
    lo, hi = (float(v[ok].min()), float(v[ok].max())) if np.any(ok) else (0.0, 1.0)
    n = np.clip((v - lo) / max(hi - lo, 1e-12), 0, 1)
    n[~ok] = 0
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]
    return lut[(n * 255).astype(np.uint8)]


def scores_topdown(means: np.ndarray, colours: np.ndarray, est: Estimate, max_px: int = 640) -> np.ndarray:
    """Two top-down panels (x right, y up) of the map: semantic scores | geometric (ray) scores of the
    last goal, with the candidate regions' boxes (winner thick), the goal camera and the target."""
    P = np.asarray(means, np.float64)
    lo, hi = P[:, :2].min(0) - 0.2, P[:, :2].max(0) + 0.2
    res = float(max(hi - lo) / max(64, max_px // 2))
    w, h = int(np.ceil((hi[0] - lo[0]) / res)) + 1, int(np.ceil((hi[1] - lo[1]) / res)) + 1

    def px(xy):
        xy = np.asarray(xy, float).reshape(-1, 2)
        return np.stack([(xy[:, 0] - lo[0]) / res, (hi[1] - xy[:, 1]) / res], 1).round().astype(int)

    uv = px(P[:, :2])
    order = np.argsort(P[:, 2])  # higher Gaussians drawn last (on top)

    def panel(values, title):
        img = np.full((h, w, 3), 30, np.uint8)
        base = (np.clip(colours, 0, 1) * 255 * 0.35).astype(np.uint8)
        img[uv[order, 1], uv[order, 0]] = base[order]
        if values is not None:
            v = np.asarray(values, float)
            has = np.isfinite(v) & (v > (np.nanmin(v) if np.any(np.isfinite(v)) else 0))
            col = _colormap(v, has)
            o = np.argsort(np.where(has, v, -np.inf))  # high scores on top
            o = o[has[o]]
            img[uv[o, 1], uv[o, 0]] = col[o]
        for c in est.candidates:
            a = px(np.asarray(c.centroid[:2]) - np.asarray(c.extent[:2]) / 2)[0]
            b = px(np.asarray(c.centroid[:2]) + np.asarray(c.extent[:2]) / 2)[0]
            win = est.region_id is not None and c.region_id == est.region_id
            cv2.rectangle(img, (int(a[0]), int(b[1])), (int(b[0]), int(a[1])), (255, 255, 255) if win else (160, 160, 160),
                          2 if win else 1)
        T = np.asarray(est.world_from_camera, float)
        cam = px(T[:2, 3])[0]
        fwd = T[:3, 2][:2]
        fwd = fwd / max(np.linalg.norm(fwd), 1e-9)
        tip = px(T[:2, 3] + 0.5 * fwd)[0]
        cv2.arrowedLine(img, tuple(int(v) for v in cam), tuple(int(v) for v in tip), (0, 255, 255), 2, tipLength=0.35)
        tg = px(np.asarray(est.target_position)[:2])[0]
        cv2.drawMarker(img, tuple(int(v) for v in tg), (255, 0, 255), cv2.MARKER_CROSS, 12, 2)
        cv2.putText(img, title, (5, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        return img

    left = panel(est.semantic_scores, f"semantic: {est.category}")
    right = panel(est.geometric_scores, f"geometric ({est.method})")
    sep = np.full((h, 3, 3), 255, np.uint8)
    return np.concatenate([left, sep, right], axis=1)


def write_score_files(gmap, est: Estimate, out_dir: str | Path) -> dict[str, str]:
    from shared.gaussians import rgb_to_sh_dc, save_ply
    from shared.mapdir import atomic_write_bytes

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, str] = {}
    for name, vals in (("semantic", est.semantic_scores), ("geometric", est.geometric_scores)):
        if vals is None:
            continue
        v = np.asarray(vals, float)
        g = gmap.copy()
        g.sh_dc = rgb_to_sh_dc(_colormap(v, np.isfinite(v) & (v > v.min())).astype(np.float64) / 255.0).astype(np.float32)
        g.sh_rest = None
        g.extra = {}
        p = out / f"scores_{name}.ply"
        save_ply(p, g)
        paths[name] = str(p)
    img = scores_topdown(gmap.means, gmap.colors(), est)
    ok, buf = cv2.imencode(".png", img[:, :, ::-1])
    if ok:
        atomic_write_bytes(out / "scores.png", buf.tobytes())
        paths["png"] = str(out / "scores.png")
    return paths


__all__ = ["LocalizationService", "error_code", "ERROR_CODES", "TrainingCancelled", "scores_topdown",
           "write_score_files", "LocalizationError"]
