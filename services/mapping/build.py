"""Offline build: a recording or a real RGB-D dataset -> a map directory (``gsm map build``).

Every ``holdout_every``-th frame is kept out of the map and used to measure held-out PSNR and
depth L1 of the finished map. The result lands in the map directory: ``gaussians.ply``,
``keyframes/``, ``meta.json`` (status ``mapping: done``), ``artifacts/mapping/report.json`` and
``artifacts/mapping/preview.png`` (held-out frames: truth | render | depth truth | depth render).
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from shared.mapdir import MapDir, MapDirError
from shared.render import render_numpy

from .config import MappingConfig
from .frames import MapFrame
from .mapper import Mapper
from .optimize import psnr


@dataclass
class BuildReport:
    map_dir: str
    frames_total: int
    frames_fused: int
    frames_held_out: int
    keyframes: int
    submaps: int
    gaussians: int
    rejected: dict
    build_s: float
    frames_per_s: float
    peak_rss_mb: float
    heldout_psnr_db: float | None = None
    heldout_depth_l1_m: float | None = None
    heldout_frames: list[int] = field(default_factory=list)
    optim_steps: int = 0
    budget: dict = field(default_factory=dict)
    phase_s: dict = field(default_factory=dict)  # wall seconds per phase
    phase_cpu_s: dict = field(default_factory=dict)  # process CPU seconds per phase (all threads)
    cpu_s: float = 0.0  # CPU seconds of this process during the build (all threads)
    load_avg: list = field(default_factory=list)  # 1-minute load average at the start and the end

    def lines(self) -> list[str]:
        out = [f"map: {self.map_dir}",
               f"frames: {self.frames_fused} fused, {self.frames_held_out} held out, "
               f"{self.rejected.get('total', 0)} rejected {self.rejected.get('by_reason', {})}",
               f"keyframes {self.keyframes}, submaps {self.submaps}, Gaussians {self.gaussians}, "
               f"optimisation steps {self.optim_steps} (keyframes cut by a cap: "
               f"{self.budget.get('capped_keyframes', {})})",
               f"build {self.build_s:.1f} s wall, {self.cpu_s:.1f} s CPU ({self.frames_per_s:.2f} frames/s), "
               f"peak RSS {self.peak_rss_mb:.0f} MB, load average {self.load_avg}"]
        if self.phase_s:
            out.append("time: " + ", ".join(f"{k} {v:.1f} s" for k, v in self.phase_s.items()))
        if self.phase_cpu_s:
            out.append("CPU: " + ", ".join(f"{k} {v:.1f} s" for k, v in self.phase_cpu_s.items()))
        if self.heldout_psnr_db is not None:
            out.append(f"held-out PSNR {self.heldout_psnr_db:.2f} dB, depth L1 {100 * self.heldout_depth_l1_m:.2f} cm "
                       f"over {len(self.heldout_frames)} frames")
        return out


def _load1() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def to_map_frame(fr) -> MapFrame:
    """A :class:`shared.datasets.Frame` (or anything with the same fields) as a MapFrame."""
    return MapFrame(fr.rgb, fr.depth, getattr(fr, "K", None), fr.world_from_camera, int(fr.stamp_ns),
                    int(getattr(fr, "seq", -1)))


def evaluate(gmap, frames: Sequence, max_frames: int = 40) -> tuple[float | None, float | None, list]:
    """Mean PSNR (dB) and mean depth L1 (m, over pixels with valid sensor depth and rendered
    alpha > 0.5) of ``gmap`` rendered at the given frames' poses."""
    ps, dl, shown = [], [], []
    for fr in list(frames)[:max_frames]:
        rgb, d, a = render_numpy(gmap, fr.world_from_camera, fr.K, fr.rgb.shape[1], fr.rgb.shape[0])
        ps.append(psnr(rgb, fr.rgb.astype(np.float32) / 255.0))
        v = (fr.depth > 0) & np.isfinite(fr.depth) & (a > 0.5)
        if v.any():
            dl.append(float(np.abs(d[v] - fr.depth[v]).mean()))
        shown.append((fr, rgb, d))
    if not ps:
        return None, None, shown
    return float(np.mean(ps)), (float(np.mean(dl)) if dl else None), shown


def preview_png(shown, path: Path, max_rows: int = 4) -> None:
    import cv2

    from shared.fsutil import atomic_write_bytes

    rows = []
    for fr, rgb, d in shown[:max_rows]:
        dmax = max(float(np.nanmax(fr.depth)) if fr.depth.size else 1.0, 1e-3)

        def dcol(x):
            g = np.clip(np.nan_to_num(x) / dmax * 255, 0, 255).astype(np.uint8)
            return cv2.applyColorMap(g, cv2.COLORMAP_VIRIDIS)[:, :, ::-1]

        rows.append(np.concatenate([fr.rgb, (rgb * 255 + 0.5).astype(np.uint8), dcol(fr.depth), dcol(d)], axis=1))
    if not rows:
        return
    w = max(r.shape[1] for r in rows)
    img = np.concatenate([np.pad(r, ((0, 0), (0, w - r.shape[1]), (0, 0))) for r in rows], axis=0)
    ok, buf = cv2.imencode(".png", img[:, :, ::-1])
    if ok:
        atomic_write_bytes(path, buf.tobytes())


def build_map(dataset: Sequence, out: str | Path, cfg: MappingConfig | None = None, *, holdout_every: int = 0,
              frame_step: int = 1, max_frames: int | None = None, map_id: str | None = None, resume: bool = False,
              progress: bool = True, source: str = "", snapshot_min_interval_s: float = 60.0) -> BuildReport:
    """Fuse ``dataset`` (random-access frames) into the map directory ``out``. Snapshots (for
    ``resume``) follow ``cfg.snapshot_every_keyframes`` but at most one per
    ``snapshot_min_interval_s``: each rewrites the whole map, and keyframes after the last one are
    on disk and re-fused on resume anyway. ``resume`` continues a build that was interrupted (or
    failed); it refuses a map whose build is still running elsewhere (:class:`MapDirError`)."""
    cfg = cfg or MappingConfig()
    out = Path(out)
    writing = contextlib.ExitStack()
    t0 = time.perf_counter()
    c0 = time.process_time()
    load0 = _load1()
    if resume and (out / MapDir.META).exists():
        md = MapDir.open(out)
        st = md.stage_status("mapping")
        if st["state"] == "running":  # a dead writer reads "interrupted"
            w = st.get("writer", {})
            raise MapDirError(f"map {out} is being built by pid {w.get('pid')} on {w.get('host')}: not resuming it")
        md.recover()  # what the interrupted build left half-written
        mapper = Mapper.restore(md, cfg)
    else:
        md = MapDir.create(out, map_id=map_id, settings={"mapping": json.loads(cfg.model_dump_json()), "source": source})
        mapper = Mapper(cfg, md)
    # pid, host and a heartbeat: a build killed now reads "interrupted", and --resume finishes it
    writing.enter_context(md.running("mapping", heartbeat_s=cfg.heartbeat_s))
    mapper.set_async_io(True)
    n = len(dataset)
    idx = list(range(0, n, max(1, frame_step)))
    if max_frames is not None:
        idx = idx[:max_frames]
    held = [i for k, i in enumerate(idx) if holdout_every > 0 and k % holdout_every == holdout_every // 2]
    held_set = set(held)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(idx), desc="map build", unit="frame", file=sys.stderr)
    fused = 0
    t_snap = time.perf_counter()
    try:
        for i in idx:
            if i in held_set:
                if bar:
                    bar.update(1)
                continue
            t_read = time.perf_counter()
            fr = dataset[i]
            mapper.phase_s["read"] += time.perf_counter() - t_read
            if mapper.last_stamp_ns is not None and fr.stamp_ns <= mapper.last_stamp_ns and resume:
                if bar:
                    bar.update(1)
                continue  # already fused before the restart
            r = mapper.add_frame(to_map_frame(fr))
            fused += int(r.accepted)
            if r.keyframe and mapper.kf_since_snapshot >= cfg.snapshot_every_keyframes \
                    and time.perf_counter() - t_snap >= snapshot_min_interval_s:
                mapper.snapshot()
                t_snap = time.perf_counter()
            if bar:
                bar.update(1)
                bar.set_postfix(kf=mapper.num_keyframes, g=mapper.num_gaussians(), rej=mapper.rejections.total)
        g = mapper.finish()
        mapper.snapshot(status="done")
    except BaseException:
        with contextlib.suppress(Exception):
            mapper.flush_io()  # the keyframes fused so far are on disk for a --resume
        md.set_status("mapping", "failed", stats=mapper.stats())
        raise
    finally:
        with contextlib.suppress(Exception):
            mapper.set_async_io(False)
        writing.close()
        if bar:
            bar.close()
    build_s = time.perf_counter() - t0
    cpu_s = time.process_time() - c0
    load1 = _load1()
    t_eval = time.perf_counter()
    psnr_db, dl1, shown = evaluate(g, [dataset[i] for i in held[:40]])
    if shown:
        preview_png(shown, md.artifact_path("mapping/preview.png"))
    st = mapper.stats()
    phases = dict(st["phase_s"])
    phases["other"] = round(build_s - sum(phases.values()), 3)
    phases["evaluation (not in build)"] = round(time.perf_counter() - t_eval, 3)
    rep = BuildReport(
        map_dir=str(out), frames_total=len(idx), frames_fused=fused, frames_held_out=len(held), keyframes=st["keyframes"],
        submaps=st["submaps"], gaussians=len(g), rejected=st["rejected"], build_s=build_s,
        frames_per_s=(len(idx) - len(held)) / max(build_s, 1e-9), peak_rss_mb=peak_rss_mb(), heldout_psnr_db=psnr_db,
        heldout_depth_l1_m=dl1, heldout_frames=held[:40], optim_steps=st["optim_steps"],
        budget={"iters_new_submap": cfg.optim.iters_new_submap, "iters_per_keyframe": cfg.optim.iters_per_keyframe,
                "final_iters_per_keyframe": cfg.optim.final_iters_per_keyframe,
                "cpu_budget_per_keyframe_s": cfg.optim.cpu_budget_per_keyframe_s,
                "capped_keyframes": st["optim_capped"],
                "max_opt_width": cfg.optim.max_opt_width},
        phase_s=phases, phase_cpu_s=dict(st["phase_cpu_s"]), cpu_s=round(cpu_s, 1), load_avg=[load0, load1],
    )
    md.write_artifact_json("mapping/report.json", asdict(rep))
    md.update_meta(lambda m: m.setdefault("extra", {}).update({"mapping_report": "mapping/report.json"}))
    return rep
