"""What the lifting node does, without the bus: lift maps when they change, answer score requests.

:class:`LiftingWorker` is driven by the node (``services/lifting/node.py``) and by tests directly:

* :meth:`LiftingWorker.map_updated` lifts the map incrementally (only new keyframes); updates that
  arrive while a map is being lifted are coalesced into one more pass afterwards;
* :meth:`LiftingWorker.score` scores a map's Gaussians (all, or given stable ids) against a category
  with the map's own encoder identity (a field lifted with another encoder is refused);
* progress goes to the ``progress`` callback ``(map_id, fraction, message)``.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Callable

import numpy as np

from services.lifting.config import LiftingSettings
from services.lifting.errors import FieldNotFoundError, LiftInputError
from shared.field import FIELD_ARTIFACT, FeatureField, load_field, score_gaussians
from services.lifting.pipeline import FeatureCache, LiftReport, encode_ahead, lift_map
from shared.encoders import EncoderSettings, ImageEncoder, load_encoder

log = logging.getLogger("gsm.lifting")

__all__ = ["LiftingWorker"]

ProgressCb = Callable[[str, float, str], None]


class LiftingWorker:
    def __init__(self, maps_dir: str | Path, encoder: ImageEncoder | None = None,
                 encoder_settings: EncoderSettings | None = None, settings: LiftingSettings | None = None,
                 progress: ProgressCb | None = None, contributions_fn=None):
        self.maps_dir = Path(maps_dir)
        self._encoder = encoder
        self._encoder_settings = encoder_settings
        self.settings = settings or LiftingSettings()
        self.progress = progress
        self.contributions_fn = contributions_fn
        self._locks: dict[str, threading.Lock] = {}
        self._pending: set[str] = set()
        self._guard = threading.Lock()
        self._fields: dict[str, tuple[float, FeatureField]] = {}
        self.lifts = 0
        self.last_reports: dict[str, LiftReport] = {}
        mb = self.settings.feature_cache_mb
        self.feature_cache = FeatureCache(int(mb * 1e6)) if mb > 0 else None

    @property
    def encoder(self) -> ImageEncoder:
        if self._encoder is None:
            self._encoder = load_encoder(self._encoder_settings)
        return self._encoder

    def map_path(self, map_id: str) -> Path:
        if not map_id or "/" in map_id or map_id.startswith("."):
            raise LiftInputError(f"bad map id {map_id!r}")
        return self.maps_dir / map_id

    def map_lock(self, map_id: str) -> threading.Lock:
        """The lock a lift of ``map_id`` holds (one lift of a map at a time)."""
        with self._guard:
            return self._locks.setdefault(map_id, threading.Lock())

    def lift_pending(self, map_id: str) -> bool:
        """Whether an update of ``map_id`` came while it was being lifted (one more pass follows)."""
        with self._guard:
            return map_id in self._pending

    # ------------------------------------------------------------------ lifting
    def map_final(self, map_id: str) -> bool:
        """Whether the mapping of ``map_id`` is done (its next lift is the final, full one)."""
        from shared.mapdir import MapDir, MapDirError

        try:
            return MapDir.open(self.map_path(map_id)).status("mapping") == "done"
        except (MapDirError, OSError, ValueError):
            return False

    def encode_ahead(self, map_id: str) -> int:
        """Encode the keyframes of ``map_id`` that the feature cache lacks, without lifting (a live map
        whose final lift will read them); returns how many. Nothing without a feature cache."""
        if self.feature_cache is None:
            return 0
        n = encode_ahead(self.map_path(map_id), self.encoder, self.feature_cache)
        if n:
            log.info("encoded ahead", extra={"map_id": map_id, "keyframes": n})
        return n

    def maps_needing_lift(self) -> list[str]:
        """Ids of the maps in ``maps_dir`` that have Gaussians and keyframes but no up-to-date field
        (lifting ``absent``, ``stale``, ``failed`` or left ``running`` by a process that died): the
        catch-up at start, since ``map.updated`` events sent while this service was down are gone."""
        from shared.mapdir import MapDir, MapDirError

        out = []
        if not self.maps_dir.is_dir():
            return out
        for d in sorted(p for p in self.maps_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
            try:
                md = MapDir.open(d)
            except (MapDirError, OSError, ValueError):
                continue  # not a map directory (or one being created): nothing to lift
            if md.has_gaussians() and md.keyframe_ids() and md.status("lifting") != "done":
                out.append(d.name)
        return out

    def map_updated(self, map_id: str) -> LiftReport | None:
        """Lift ``map_id`` (incrementally). Returns the last report, or None if another thread was
        already lifting it (that thread then runs one more pass)."""
        lock = self.map_lock(map_id)
        if not lock.acquire(blocking=False):
            with self._guard:
                self._pending.add(map_id)
            return None
        try:
            report = None
            while True:
                with self._guard:
                    self._pending.discard(map_id)
                report = self._lift_once(map_id)
                with self._guard:
                    if map_id not in self._pending:
                        break
            return report
        finally:
            lock.release()

    def _lift_once(self, map_id: str) -> LiftReport:
        def prog(done: int, total: int, msg: str) -> None:
            if self.progress:
                # 1.0 is sent once the field is written
                self.progress(map_id, 0.99 * (done / total) if total else 0.99, msg)

        report = lift_map(self.map_path(map_id), self.encoder, self.settings,
                          contributions_fn=self.contributions_fn, progress=prog, feature_cache=self.feature_cache)
        self.lifts += 1
        self.last_reports[map_id] = report
        if self.progress:
            self.progress(map_id, 1.0, report.summary())
        log.info("lifted", extra={"map_id": map_id, "keyframes": report.keyframes_lifted})
        return report

    # ------------------------------------------------------------------ scoring
    def field(self, map_id: str) -> FeatureField:
        """The map's lifted field (cached; re-read when the artifact changes)."""
        p = self.map_path(map_id) / "artifacts" / FIELD_ARTIFACT
        if not p.is_file():
            raise FieldNotFoundError(f"map {map_id!r} has no lifted features yet")
        mt = p.stat().st_mtime_ns
        cached = self._fields.get(map_id)
        if cached is None or cached[0] != mt:
            cached = (mt, load_field(p))
            self._fields[map_id] = cached
        return cached[1]

    def score(self, map_id: str, query: str, gaussian_ids: np.ndarray | None = None,
              method: str = "relevancy") -> tuple[np.ndarray, str]:
        """Scores ``float32[n]`` of the map's Gaussians (all rows, or those stable ids) and the encoder."""
        f = self.field(map_id)
        q = self.encoder.text_query(query)
        idx = None if gaussian_ids is None else f.index_of_ids(np.asarray(gaussian_ids, dtype=np.int64))
        return score_gaussians(f, q, method, index=idx), f.encoder.describe()
