"""Live mapping for the node (no Zenoh here): frames in from any thread, fusion on a worker thread.

``submit`` does the fast half on the caller's thread (validation, keyframe selection, storing the
keyframe in the map directory, ~ms) and queues keyframes for the fusion worker, so a 10 Hz stream
never waits for the optimiser. When the fusion queue is full a frame is dropped *and counted*.
While fusion keeps up, a keyframe gets its configured optimisation steps (as offline); once
``optim.live_backlog_keyframes`` keyframes wait, each keyframe's steps also stop after
``optim.live_wall_budget_per_keyframe_s`` wall seconds so that fusion catches up.
Keyframes are on disk before they are fused, and the mapper re-fuses the unfused ones after a
restart (``Mapper.restore``): a stop or a crash loses nothing that was accepted. Snapshots are
written every ``snapshot_every_keyframes`` fused keyframes and at ``stop``.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from shared.gaussians import GaussianMap
from shared.mapdir import MapDir
from shared.render import render_numpy

from .config import MappingConfig
from .frames import FrameRejected, MapFrame
from .mapper import FrameResult, Mapper

log = logging.getLogger("gsm.mapping")


@dataclass
class LiveEvent:
    kind: str  # "fused" | "snapshot"
    stamp_ns: int
    n_gaussians: int
    n_keyframes: int
    new_keyframes: list[int]
    queued: int
    version: int | None = None


class LiveMapper:
    def __init__(self, map_dir: str | Path, map_id: str, cfg: MappingConfig | None = None,
                 on_event: Callable[[LiveEvent], None] | None = None):
        self.cfg = cfg or MappingConfig()
        self.map_id = map_id
        path = Path(map_dir)
        if (path / MapDir.META).exists():
            self.mapdir = MapDir.open(path)
            self.mapdir.recover()  # what a crashed run left half-written (orphan keyframe files, temp files)
            restored = True
        else:
            self.mapdir = MapDir.create(path, map_id=map_id)
            restored = False
        t0 = time.perf_counter()
        self.mapper = Mapper.restore(self.mapdir, self.cfg) if restored else Mapper(self.cfg, self.mapdir)
        if restored:
            log.info("restored map", extra={"map_id": map_id, "gaussians": self.mapper.num_gaussians(),
                                            "keyframes": self.mapper.num_keyframes,
                                            "restore_s": round(time.perf_counter() - t0, 2)})
        self.on_event = on_event
        self._q: queue.Queue = queue.Queue(maxsize=self.cfg.fusion_queue_size)
        self._sel_lock = threading.Lock()
        self._map_lock = threading.RLock()
        self._view: GaussianMap = self.mapper.global_map()
        self.dropped_busy = 0
        self._new_kf: list[int] = []
        self._stop = threading.Event()
        self._fusing = False
        # A finalized map (the robot is done exploring) is frozen: later frames are counted, not fused.
        self.finalized = self.mapdir.status("mapping") == "done"
        self.final_done = self.finalized  # the final snapshot is on disk
        self.final_error: str | None = None
        self._finisher: threading.Thread | None = None
        # the map's writer record ("running" after each snapshot) beats, as a build's does: from
        # another host a killed node then reads interrupted, not running
        self._beating = contextlib.ExitStack()
        self._beating.enter_context(self.mapdir.beating("mapping", self.cfg.heartbeat_s))
        self._thread = threading.Thread(target=self._work, name="mapping-fusion", daemon=True)
        self._thread.start()

    # ---- input --------------------------------------------------------------------------------
    def submit(self, frame: MapFrame) -> FrameResult:
        """Validate / select / store on the caller's thread; queue keyframes for fusion."""
        with self._sel_lock:
            if self.finalized:
                self.mapper.frames_in += 1
                return FrameResult(False, reason="map finalized: frames are no longer fused")
            if self._q.full():
                self.dropped_busy += 1
                self.mapper.frames_in += 1
                return FrameResult(False, reason="busy: fusion queue full, frame dropped")
            res, f = self.mapper.select(frame)
            if f is None:
                return res
            kf_id = self.mapper.store_keyframe(f)
            self._q.put_nowait((f, kf_id, self.mapper.frames_accepted))
            res.kf_id = kf_id
            return res

    def _work(self) -> None:
        while not self._stop.is_set():
            try:
                f, kf_id, idx = self._q.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self._fusing = True
                with self._map_lock:
                    self.mapper.wall_budget_s = self.wall_budget(self._q.qsize())
                    self.mapper.fuse_keyframe(f, kf_id, idx)
                    self._view = self.mapper.global_map()
                    self._new_kf.append(kf_id)
                    n_g, n_k = len(self._view), self.mapper.num_keyframes
                self._emit(LiveEvent("fused", time.time_ns(), n_g, n_k, [kf_id], self._q.qsize()))
                if self.mapper.kf_since_snapshot >= self.cfg.snapshot_every_keyframes:
                    self.snapshot()
            except Exception:  # noqa: BLE001 - the worker must survive one bad keyframe
                log.exception("fusion failed", extra={"kf_id": kf_id})
            finally:
                self._fusing = False
                self._q.task_done()

    def wall_budget(self, backlog: int) -> float | None:
        """The wall-clock cap on a keyframe's optimisation steps while ``backlog`` keyframes wait
        behind it: none while fusion keeps up (the step counts and the CPU cap decide, as
        offline), ``live_wall_budget_per_keyframe_s`` once ``live_backlog_keyframes`` wait."""
        o = self.cfg.optim
        return o.live_wall_budget_per_keyframe_s if backlog >= o.live_backlog_keyframes else None

    def _emit(self, ev: LiveEvent) -> None:
        if self.on_event is not None:
            try:
                self.on_event(ev)
            except Exception:  # noqa: BLE001
                log.exception("event callback failed")

    # ---- persistence --------------------------------------------------------------------------
    def snapshot(self, status: str = "running") -> int:
        with self._sel_lock, self._map_lock:
            v = self.mapper.snapshot(status=status)
            new, self._new_kf = self._new_kf, []
            ev = LiveEvent("snapshot", time.time_ns(), len(self._view), self.mapper.num_keyframes, new,
                           self._q.qsize(), v)
        self._emit(ev)
        return v

    def finalize(self, drain_timeout_s: float = 3600.0, wait: bool = True) -> None:
        """Freeze the map now (later frames are counted, not fused); then fuse what is queued, close
        the open submap (final refinement, prune, merge) and snapshot with mapping status ``done``
        (``final_done``). Idempotent. ``wait=False`` does the second part on a background thread."""
        with self._sel_lock:
            if self.finalized:
                return
            self.finalized = True

        def finish() -> None:
            try:
                if not self.wait_idle(drain_timeout_s):
                    raise TimeoutError(f"fusion queue did not drain within {drain_timeout_s:.0f} s")
                with self._map_lock:
                    self.mapper.finish()
                    self._view = self.mapper.global_map()
                if self.mapper.halt.is_set():  # cut short by a stop: stop() snapshots it as still running
                    raise RuntimeError("the node stopped during finalize: finalize again after the restart")
                self.snapshot(status="done")
                self.final_done = True
            except Exception as exc:  # noqa: BLE001 - reported through map info, the service keeps serving
                self.final_error = f"{type(exc).__name__}: {exc}"
                log.exception("finalize failed")

        if wait:
            finish()
        else:
            self._finisher = threading.Thread(target=finish, name="mapping-finalize", daemon=True)
            self._finisher.start()

    def wait_idle(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end and not self._stop.is_set():  # a stopped fusion thread drains nothing
            if self._q.empty() and not self._fusing:
                return True
            time.sleep(0.02)
        return False

    def stop(self, drain_s: float = 0.0) -> None:
        """Stop fusing (after ``drain_s`` of draining at most) and write a snapshot, unless the map is
        finalized and its final snapshot is on disk (nothing changed since); keyframes still queued are
        on disk and are fused after the next start."""
        if drain_s > 0:
            self.wait_idle(drain_s)
        self._stop.set()
        self.mapper.halt.set()  # the keyframe (or final merge) in flight ends after its current step
        self._thread.join()
        if self._finisher is not None:
            self._finisher.join()
        try:
            if not self.final_done:
                # (frozen and already on disk: another snapshot would bump the version and mark the
                # lifting and training of this very map stale after every restart)
                self.snapshot(status="running")
        finally:
            self._beating.close()

    # ---- queries ------------------------------------------------------------------------------
    @property
    def view(self) -> GaussianMap:
        return self._view

    def stats(self) -> dict:
        st = self.mapper.stats()
        st.update({"fusion_queue": self._q.qsize(), "dropped_busy": self.dropped_busy, "fusing": self._fusing,
                   "map_dir": str(self.mapdir.path), "version": self.mapdir.version})
        return st

    def render(self, world_from_camera: np.ndarray, K: np.ndarray, width: int, height: int):
        """(rgb uint8 HxWx3, depth float32 m, alpha float32) of the current map."""
        rgb, depth, alpha = render_numpy(self._view, world_from_camera, K, width, height)
        return (rgb * 255.0 + 0.5).astype(np.uint8), depth, alpha

    def gaussians(self, lo=None, hi=None, max_gaussians: int | None = None) -> GaussianMap:
        g = self._view
        if lo is not None or hi is not None:
            big = 1e9
            g = g.crop_box(lo if lo is not None else [-big] * 3, hi if hi is not None else [big] * 3)
        if max_gaussians is not None and len(g) > max_gaussians:
            # keep the most opaque ones (they carry the rendering)
            keep = np.sort(np.argsort(-g.opacity_logits, kind="stable")[:max_gaussians])
            g = g.subset(keep)
        return g
