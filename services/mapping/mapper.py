"""The mapper: frames in, a Gaussian map out (paper §3.2.1, method digest §5).

Per accepted frame: keyframe selection (motion / overlap with the last keyframe). Per keyframe:
free-space carving (Gaussians, closed or open, whose centre the keyframe's depth sees through are
floaters and are removed); start a new submap when the current one is too long / far / rotated;
otherwise densify it where it renders empty or too deep; then a budgeted optimisation of the
submap against its keyframes (steps drawn toward the keyframes with the highest latest loss). The
budget is a step count per keyframe (``OptimConfig``), the same on a busy and an idle machine, with
a CPU-time safety cap; only the live node adds a wall-clock cap, and only while fusion lags.
A closed submap is pruned and merged into the global map; its Gaussians that fall into voxels the
global map already occupies (seams, revisits) are dropped.

Persistence (``snapshot`` / ``Mapper.restore``) writes into a :class:`~shared.mapdir.MapDir`:
keyframes as they come (``keyframes/``; offline builds write them on a background thread,
:meth:`Mapper.set_async_io`, and every snapshot waits for those writes first), and on each
snapshot a new map version (the global view, one atomic commit: :meth:`MapDir.save_gaussians`) plus
``artifacts/mapping/state.json`` (naming that version) pointing at one
immutable snapshot folder
``artifacts/mapping/snap-<n>/`` (``frozen.npz`` closed submaps, ``current.npz`` the open one).
state.json is written last, so a crash mid-snapshot leaves the previous snapshot valid.
Keyframes stored after the last snapshot are re-fused on restore: nothing acknowledged is lost.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import threading
import time
from collections import defaultdict, deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from shared.gaussians import GaussianMap
from shared.geometry import rotation_angle_deg, scaled_K, se3_inverse, transform_points
from shared.mapdir import MapDir
from shared.render import render_numpy

from .config import CarveConfig, MappingConfig
from .frames import FrameRejected, MapFrame, RejectionStats, validate_frame
from .optimize import SubmapModel, Target, downscale_factor, prepare_target
from .seeding import densify_mask, seed_gaussians

STATE_ARTIFACT = "mapping/state.json"


@dataclass
class FrameResult:
    accepted: bool
    keyframe: bool = False
    new_submap: bool = False
    reason: str | None = None
    kf_id: int | None = None
    added: int = 0
    steps: int = 0


@dataclass
class SubmapState:
    id: int
    first_pose: np.ndarray
    first_frame: int
    kf_ids: list[int] = field(default_factory=list)


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """int64 keys of the voxels of points (N, 3)."""
    q = np.floor(np.asarray(points, np.float64) / voxel).astype(np.int64) + (1 << 20)
    return (q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2]


def merge_into(global_map: GaussianMap, global_keys: np.ndarray, sub: GaussianMap, voxel: float
               ) -> tuple[GaussianMap, np.ndarray, int]:
    """Append ``sub`` to ``global_map``, de-duplicating voxels that both occupy: per shared voxel
    the side with the smaller mean Gaussian size (the closer, finer observation) is kept.
    Returns (merged map, sorted unique voxel keys of the result, number of Gaussians dropped)."""
    if len(sub) == 0:
        return global_map, global_keys, 0
    k_new = voxel_keys(sub.means, voxel)
    if len(global_map) == 0:
        return sub.copy(), np.unique(k_new), 0
    shared = np.intersect1d(np.unique(k_new), global_keys, assume_unique=True)
    if len(shared) == 0:
        merged = GaussianMap.concat([global_map, sub])
        return merged, np.union1d(global_keys, k_new), 0
    k_old = voxel_keys(global_map.means, voxel)
    in_old = np.isin(k_old, shared)
    in_new = np.isin(k_new, shared)
    s_old = global_map.log_scales[in_old].max(axis=1)
    s_new = sub.log_scales[in_new].max(axis=1)
    pos_old = np.searchsorted(shared, k_old[in_old])
    pos_new = np.searchsorted(shared, k_new[in_new])
    m_old = np.bincount(pos_old, weights=s_old, minlength=len(shared)) / np.maximum(np.bincount(pos_old, minlength=len(shared)), 1)
    m_new = np.bincount(pos_new, weights=s_new, minlength=len(shared)) / np.maximum(np.bincount(pos_new, minlength=len(shared)), 1)
    new_wins = m_new < m_old + np.log(0.7)  # clearly finer (30 % smaller)
    drop_old = np.zeros(len(global_map), bool)
    drop_old[np.nonzero(in_old)[0][new_wins[pos_old]]] = True
    drop_new = np.zeros(len(sub), bool)
    drop_new[np.nonzero(in_new)[0][~new_wins[pos_new]]] = True
    merged = GaussianMap.concat([global_map.subset(~drop_old), sub.subset(~drop_new)])
    keys = np.unique(np.concatenate([k_old[~drop_old], k_new[~drop_new]]))
    return merged, keys, int(drop_old.sum() + drop_new.sum())


def _overlap(frame: MapFrame, kf_depth: np.ndarray, kf_K: np.ndarray, kf_pose: np.ndarray, step: int = 8) -> float:
    """Fraction of the frame's valid pixels (subsampled) that reproject into the keyframe with a
    consistent depth."""
    d = frame.depth[::step, ::step]
    v, u = np.nonzero(d > 0)
    if len(v) == 0:
        return 0.0
    z = d[v, u].astype(np.float64)
    K = frame.K
    pc = np.stack([(u * step - K[0, 2]) / K[0, 0] * z, (v * step - K[1, 2]) / K[1, 1] * z, z], 1)
    T = np.linalg.inv(kf_pose) @ frame.world_from_camera
    q = pc @ T[:3, :3].T + T[:3, 3]
    ok = q[:, 2] > 1e-3
    uu = np.full(len(q), -1.0)
    vv = np.full(len(q), -1.0)
    uu[ok] = kf_K[0, 0] * q[ok, 0] / q[ok, 2] + kf_K[0, 2]
    vv[ok] = kf_K[1, 1] * q[ok, 1] / q[ok, 2] + kf_K[1, 2]
    h, w = kf_depth.shape
    ui, vi = np.rint(uu).astype(np.int64), np.rint(vv).astype(np.int64)
    inside = ok & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    if not inside.any():
        return 0.0
    dk = np.zeros(len(q))
    dk[inside] = kf_depth[vi[inside], ui[inside]]
    cons = inside & (dk > 0) & (np.abs(dk - q[:, 2]) < 0.05 + 0.05 * q[:, 2])
    return float(cons.mean())


def free_space(points: np.ndarray, depth: np.ndarray, K: np.ndarray, world_from_camera: np.ndarray,
               cfg: CarveConfig) -> np.ndarray:
    """(N,) bool: the points (world, N x 3) that a keyframe sees through. A point is in free space
    when it projects into the image in front of the camera and the nearest valid sensor depth in a
    ``window`` x ``window`` patch around its pixel lies more than ``margin_abs_m + margin_rel * d``
    behind it; a patch with an invalid pixel (no return: too near or too far) protects it."""
    return _free_space_cam(transform_points(se3_inverse(world_from_camera), points), depth, K, cfg)


def _free_space_cam(pc: np.ndarray, depth: np.ndarray, K: np.ndarray, cfg: CarveConfig) -> np.ndarray:
    n = len(pc)
    if n == 0:
        return np.zeros(0, bool)
    z = pc[:, 2]
    h, w = depth.shape
    front = z > 1e-2
    zs = np.where(front, z, 1.0)
    ui = np.rint(K[0, 0] * pc[:, 0] / zs + K[0, 2])
    vi = np.rint(K[1, 1] * pc[:, 1] / zs + K[1, 2])
    inside = front & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    if not inside.any():
        return np.zeros(n, bool)
    k = int(cfg.window) | 1
    d = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
    dmin = cv2.erode(d, np.ones((k, k), np.uint8)) if k > 1 else d
    idx = np.nonzero(inside)[0]
    dm = dmin[vi[idx].astype(np.int64), ui[idx].astype(np.int64)].astype(np.float64)
    out = np.zeros(n, bool)
    out[idx] = (dm > 0) & (z[idx] < dm - cfg.margin_abs_m - cfg.margin_rel * dm)
    return out


class Mapper:
    """Incremental mapper (see the module docstring). Not thread-safe: call from one thread."""

    def __init__(self, cfg: MappingConfig | None = None, mapdir: MapDir | None = None):
        self.cfg = cfg or MappingConfig()
        self.mapdir = mapdir
        torch.set_num_threads(self.cfg.optim.torch_threads)
        self.rng = np.random.default_rng(self.cfg.optim.seed)
        self.rejections = RejectionStats()
        self.frames_in = 0
        self.frames_accepted = 0
        self.last_stamp_ns: int | None = None
        self.last_accepted_pose: np.ndarray | None = None  # world_from_camera of the last accepted frame
        self.static_frames = 0  # frames skipped as static views
        self.size: tuple[int, int] | None = None
        self.last_kf: dict | None = None  # {"pose", "depth", "K", "frame", "id"}
        self.num_keyframes = 0
        self.next_kf_id = 0
        self.next_gaussian_id = 0
        self.frozen = GaussianMap.empty()
        self.frozen_keys = np.zeros(0, np.int64)
        self.closed_submaps = 0
        self.submap: SubmapState | None = None
        self.model: SubmapModel | None = None
        self.next_submap_id = 0
        self.dropped_at_seams = 0
        self.pruned = 0
        self.carved = 0
        self._keys_stale = False
        self.total_steps = 0
        self.snapshots = 0
        self.t_fusion = 0.0
        self.fused_kf_max = -1
        self.kf_since_snapshot = 0
        self.phase_s: dict[str, float] = defaultdict(float)  # wall seconds per phase (profiling)
        self.phase_cpu_s: dict[str, float] = defaultdict(float)  # process CPU seconds per phase
        # the live node's wall-clock cap on the next keyframe's steps (None: the step counts and the
        # CPU cap alone, as offline); keyframes whose steps a cap cut, by cap
        self.wall_budget_s: float | None = None
        self.capped: dict[str, int] = {"cpu": 0, "wall": 0}  # and "halt" once a stop cut a keyframe short
        self.halt = threading.Event()  # set when the node stops: optimisation steps end early
        self._io: ThreadPoolExecutor | None = None  # keyframe writes off the fusion path (set_async_io)
        self._io_pending: deque[Future] = deque()

    @contextlib.contextmanager
    def _timed(self, phase: str):
        t0 = time.perf_counter()
        c0 = time.process_time()
        try:
            yield
        finally:
            self.phase_s[phase] += time.perf_counter() - t0
            self.phase_cpu_s[phase] += time.process_time() - c0

    # ---- stats --------------------------------------------------------------------------------
    def num_gaussians(self) -> int:
        return len(self.frozen) + (len(self.model) if self.model is not None else 0)

    def stats(self) -> dict:
        return {
            "frames_in": self.frames_in,
            "frames_accepted": self.frames_accepted,
            "static_frames": self.static_frames,
            "rejected": self.rejections.as_dict(),
            "keyframes": self.num_keyframes,
            "submaps": self.closed_submaps + (1 if self.submap is not None else 0),
            "gaussians": self.num_gaussians(),
            "dropped_at_seams": self.dropped_at_seams,
            "pruned": self.pruned,
            "carved": self.carved,
            "optim_steps": self.total_steps,
            "optim_capped": dict(self.capped),
            "fusion_s": round(self.t_fusion, 3),
            "phase_s": {k: round(v, 3) for k, v in sorted(self.phase_s.items())},
            "phase_cpu_s": {k: round(v, 3) for k, v in sorted(self.phase_cpu_s.items())},
            "last_stamp_ns": self.last_stamp_ns,
        }

    # ---- the main entry -----------------------------------------------------------------------
    def add_frame(self, frame: MapFrame, force_keyframe: bool = False) -> FrameResult:
        """Validate and fuse one frame. Bad frames are counted and returned as not accepted
        (``reason``); the map is untouched by them."""
        with self._timed("select"):
            res, f = self.select(frame, force_keyframe)
        if f is None:
            return res
        with self._timed("keyframe_io"):
            kf_id = self.store_keyframe(f)
        return self.fuse_keyframe(f, kf_id)

    def select(self, frame: MapFrame, force_keyframe: bool = False) -> tuple[FrameResult, MapFrame | None]:
        """The fast half of :meth:`add_frame` (validation + keyframe selection, ~ms): returns the
        result and, for a keyframe, the cleaned frame (depth quantised like the stored PNG) to
        pass to :meth:`store_keyframe` / :meth:`fuse_keyframe`, else None."""
        self.frames_in += 1
        try:
            f = validate_frame(frame, self.cfg.input, self.last_stamp_ns, self.size)
        except FrameRejected as e:
            self.rejections.add(e)
            return FrameResult(False, reason=str(e)), None
        if not force_keyframe and self._is_static(f):
            self.static_frames += 1
            return FrameResult(False, reason="static view: the camera has not moved since the last accepted frame"), None
        self.frames_accepted += 1
        self.last_stamp_ns = f.stamp_ns
        self.last_accepted_pose = f.world_from_camera
        self.size = (f.width, f.height)
        if not (force_keyframe or self._is_keyframe(f)):
            return FrameResult(True), None
        depth = self._quantise_depth(f.depth)
        f = MapFrame(f.rgb, depth, f.K, f.world_from_camera, f.stamp_ns, f.seq)
        self.last_kf = {"pose": f.world_from_camera.copy(), "depth": depth, "K": f.K.copy(),
                        "frame": self.frames_accepted, "id": None}
        self._selected_frame_index = self.frames_accepted
        return FrameResult(True, keyframe=True), f

    def set_async_io(self, on: bool = True) -> None:
        """Write keyframes on one background thread (PNG encoding and fsync overlap the fusion;
        offline builds). Snapshots and :meth:`finish` wait for the pending writes first, so a
        snapshot never references a keyframe that is not on disk; a failed write raises there."""
        if on and self._io is None:
            self._io = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mapping-kf-io")
        elif not on and self._io is not None:
            self.flush_io()
            self._io.shutdown(wait=True)
            self._io = None

    def flush_io(self) -> None:
        """Wait for all pending keyframe writes; re-raises the first failure."""
        err = None
        with self._timed("keyframe_io_wait"):
            while self._io_pending:
                e = self._io_pending.popleft().exception()
                err = err or e
        if err is not None:
            raise err

    def store_keyframe(self, f: MapFrame) -> int:
        """Persist a selected keyframe in the map directory (if any); returns its id."""
        kf_id = self.next_kf_id
        if self.mapdir is not None:
            args = (f.rgb, f.depth, f.K, f.world_from_camera, f.stamp_ns)
            kw = {"kf_id": kf_id, "extra": {"seq": int(f.seq), "frame_index": int(self.frames_accepted)}}
            if self._io is not None:
                while len(self._io_pending) >= 8:  # bounded: at most 8 keyframes' images in flight
                    self._io_pending.popleft().result()
                self._io_pending.append(self._io.submit(self.mapdir.add_keyframe, *args, **kw))
            else:
                kf_id = self.mapdir.add_keyframe(*args, **kw)
        self.next_kf_id = kf_id + 1
        if self.last_kf is not None:
            self.last_kf["id"] = kf_id
        return kf_id

    def fuse_keyframe(self, f: MapFrame, kf_id: int, frame_index: int | None = None) -> FrameResult:
        """The slow half: submap decision, seeding / densification, budgeted optimisation."""
        t0 = time.perf_counter()
        res = self._add_keyframe(f, kf_id, frame_index if frame_index is not None else self.frames_accepted)
        self.t_fusion += time.perf_counter() - t0
        return res

    def _is_static(self, f: MapFrame) -> bool:
        """Whether ``f`` sees what the last accepted frame saw (same pose within the static tolerances)."""
        last = self.last_accepted_pose
        if last is None:
            return False
        k = self.cfg.keyframes
        dt = float(np.linalg.norm(f.world_from_camera[:3, 3] - last[:3, 3]))
        return dt < k.static_translation_m and rotation_angle_deg(last[:3, :3], f.world_from_camera[:3, :3]) < k.static_rotation_deg

    def _is_keyframe(self, f: MapFrame) -> bool:
        k = self.cfg.keyframes
        lk = self.last_kf
        if lk is None:
            return True
        dt = float(np.linalg.norm(f.world_from_camera[:3, 3] - lk["pose"][:3, 3]))
        dr = rotation_angle_deg(lk["pose"][:3, :3], f.world_from_camera[:3, :3])
        if dt >= k.min_translation_m or dr >= k.min_rotation_deg:
            return True
        if self.frames_accepted - lk["frame"] >= k.max_gap_frames:
            return True
        return _overlap(f, lk["depth"], lk["K"], lk["pose"]) < k.min_overlap

    def _need_new_submap(self, f: MapFrame, frame_index: int) -> bool:
        if self.submap is None:
            return True
        s = self.cfg.submaps
        if frame_index - self.submap.first_frame >= s.max_frames:
            return True
        dt = float(np.linalg.norm(f.world_from_camera[:3, 3] - self.submap.first_pose[:3, 3]))
        dr = rotation_angle_deg(self.submap.first_pose[:3, :3], f.world_from_camera[:3, :3])
        return dt >= s.max_translation_m or dr >= s.max_rotation_deg

    def _quantise_depth(self, depth: np.ndarray) -> np.ndarray:
        # keyframes are stored as 16-bit mm PNGs: fuse exactly what a restart will read back
        d = np.where(depth > 0, np.rint(depth.astype(np.float64) * 1000.0), 0)
        d = np.where(d < 65535.5, d, 0)
        return (d / 1000.0).astype(np.float32)

    def _add_keyframe(self, f: MapFrame, kf_id: int, frame_index: int) -> FrameResult:
        depth = f.depth
        new_submap = self._need_new_submap(f, frame_index)
        if new_submap:
            self._close_submap()
            self.submap = SubmapState(self.next_submap_id, f.world_from_camera.copy(), frame_index)
            self.next_submap_id += 1
            self.model = SubmapModel(self.cfg.optim, self.cfg.seeding)
            self.model.rng = np.random.default_rng(self.cfg.optim.seed + self.submap.id)
        self.num_keyframes += 1
        self.fused_kf_max = max(self.fused_kf_max, kf_id)
        self.submap.kf_ids.append(kf_id)
        sc = self.cfg.seeding
        # seeding density follows the optimisation resolution (a 640-wide frame seeds like 320)
        ds = downscale_factor(f.width, self.cfg.optim.max_opt_width)
        # what the closed submaps already explain is left to them: no seeds there, no loss there
        with self._timed("own_render"):
            own, own_seed = self.own_pixels(f, carve=self.cfg.carve.enabled)
        with self._timed("seed"):
            if self.cfg.carve.enabled and len(self.model):
                gone = free_space(self.model.params["means"].detach().cpu().numpy(), depth, f.K,
                                  f.world_from_camera, self.cfg.carve)
                if gone.any():
                    self.carved += self.model.keep(~gone)
            if new_submap or len(self.model) == 0:
                seeds = seed_gaussians(f.rgb, depth, f.K, f.world_from_camera, sc, mask=own_seed,
                                       stride=sc.stride * ds, rng=self.rng, first_id=self.next_gaussian_id,
                                       source=self.submap.id)
            else:
                _, rdepth, ralpha = render_numpy(self.model.to_gaussian_map(), f.world_from_camera, f.K, f.width,
                                                 f.height, min_alpha=1e-3, backend="numba")
                mask = densify_mask(depth, ralpha, rdepth, sc)
                if own_seed is not None:
                    mask &= own_seed
                seeds = seed_gaussians(f.rgb, depth, f.K, f.world_from_camera, sc, mask=mask,
                                       stride=sc.densify_stride * ds, rng=self.rng, first_id=self.next_gaussian_id,
                                       source=self.submap.id)
            self.next_gaussian_id += len(seeds)
            self.model.add(seeds)
            target = prepare_target(kf_id, f.rgb, depth, f.K, f.world_from_camera, self.cfg.optim.max_opt_width,
                                    self.cfg.optim.device, own=own)
        self.model.targets.append(target)
        o = self.cfg.optim
        iters = o.iters_new_submap if new_submap else o.iters_per_keyframe
        with self._timed("optimise"):
            steps = self.model.optimise(iters, newest=target, cpu_budget_s=o.cpu_budget_per_keyframe_s,
                                        wall_budget_s=self.wall_budget_s, halt=self.halt)
        if self.model.last_capped:
            self.capped[self.model.last_capped] = self.capped.get(self.model.last_capped, 0) + 1
        self.total_steps += steps
        self.kf_since_snapshot += 1
        return FrameResult(True, keyframe=True, new_submap=new_submap, kf_id=kf_id, added=len(seeds), steps=steps)

    @property
    def io_pending(self) -> int:
        """Keyframe writes still in flight (asynchronous I/O, see :meth:`set_async_io`)."""
        return len(self._io_pending)

    def own_pixels(self, f: MapFrame, carve: bool = False) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(loss mask, seeding mask) of the pixels the closed submaps do not explain yet: rendered
        alpha below ``densify_alpha`` or rendered depth behind the sensor's; None if there are no
        closed submaps. ``carve``: first remove the closed submaps' Gaussians this frame sees
        through (:func:`free_space`)."""
        if len(self.frozen) == 0:
            return None, None
        T = f.world_from_camera
        pc = transform_points(se3_inverse(T), self.frozen.means)
        if carve:
            gone = _free_space_cam(pc, f.depth, f.K, self.cfg.carve)
            if gone.any():
                self.frozen = self.frozen.subset(~gone)
                pc = pc[~gone]
                self.carved += int(gone.sum())
                self._keys_stale = True
            if len(self.frozen) == 0:
                return None, None
        sc = self.cfg.seeding
        g = self.frozen
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = f.K[0, 0] * pc[:, 0] / z + f.K[0, 2]
            v = f.K[1, 1] * pc[:, 1] / z + f.K[1, 2]
        m = max(f.width, f.height) * 0.25
        near = (z > 0.01) & (z < self.cfg.input.max_depth_m + 1.0) & (u > -m) & (u < f.width + m) & (v > -m) \
            & (v < f.height + m)
        if not near.any():
            return np.ones(f.depth.shape, bool), None
        # the closed submaps only decide where to seed: rendered at most own_render_max_width wide
        # and read back per pixel (their raster cost grows with the map: a third of a home's build
        # at full size)
        r = downscale_factor(f.width, sc.own_render_max_width)
        w2, h2 = (max(1, f.width // r), max(1, f.height // r)) if r > 1 else (f.width, f.height)
        K2 = scaled_K(f.K, f.width, f.height, w2, h2) if r > 1 else f.K
        rrgb, rdepth, ralpha = render_numpy(g.subset(near), T, K2, w2, h2, min_alpha=1e-3, backend="numba")
        if r > 1:
            rrgb, rdepth, ralpha = (cv2.resize(x, (f.width, f.height), interpolation=cv2.INTER_NEAREST)
                                    for x in (rrgb, rdepth, ralpha))
        seed = densify_mask(f.depth, ralpha, rdepth, sc)
        if sc.takeover_color_error > 0:
            # where the closed submaps render this view badly (seen from afar, too coarse), the
            # new submap takes over; the merge keeps the finer of the two per voxel
            err = cv2.blur(np.abs(rrgb - f.rgb.astype(np.float32) / 255.0).mean(axis=2), (5, 5))
            seed |= (f.depth > 0) & (err > sc.takeover_color_error)
        own = seed | ((f.depth <= 0) & (ralpha < sc.densify_alpha))
        return own, seed

    def _close_submap(self) -> None:
        if self.model is None or self.submap is None:
            return
        o = self.cfg.optim
        n_final = o.final_iters_per_keyframe * len(self.model.targets)
        if n_final:
            with self._timed("close_optimise"):
                self.total_steps += self.model.optimise(n_final, newest=None, halt=self.halt)
        with self._timed("merge"):
            self.pruned += self.model.prune()
            g = self.model.to_gaussian_map()
            self.frozen, self.frozen_keys, dropped = merge_into(self.frozen, self._frozen_keys(), g,
                                                                self.cfg.merge.voxel_m)
        self.dropped_at_seams += dropped
        self.closed_submaps += 1
        self.submap = None
        self.model = None

    def _frozen_keys(self) -> np.ndarray:
        """The closed submaps' voxel keys (recomputed after carving removed Gaussians)."""
        if self._keys_stale:
            self.frozen_keys = (np.unique(voxel_keys(self.frozen.means, self.cfg.merge.voxel_m))
                                if len(self.frozen) else np.zeros(0, np.int64))
            self._keys_stale = False
        return self.frozen_keys

    # ---- outputs ------------------------------------------------------------------------------
    def global_map(self) -> GaussianMap:
        """The closed submaps plus the open one (its seam duplicates dropped), without closing it."""
        if self.model is None or len(self.model) == 0:
            return self.frozen.copy()
        cur = self.model.to_gaussian_map()
        op = cur.opacities()
        cur = cur.subset(op >= self.cfg.optim.prune_opacity)
        merged, _, _ = merge_into(self.frozen, self._frozen_keys(), cur, self.cfg.merge.voxel_m)
        return merged

    def finish(self) -> GaussianMap:
        """Close the open submap (final refinement, pruning, merge) and return the global map."""
        self.flush_io()
        self._close_submap()
        return self.frozen.copy()

    # ---- persistence --------------------------------------------------------------------------
    def snapshot(self, mapdir: MapDir | None = None, status: str = "running") -> int:
        """Persist the state (see module docstring); returns the map version."""
        self.flush_io()
        with self._timed("snapshot"):
            return self._snapshot(mapdir, status)

    def _snapshot(self, mapdir: MapDir | None, status: str) -> int:
        md = mapdir or self.mapdir
        if md is None:
            raise ValueError("no map directory to snapshot into")
        self.snapshots += 1
        name = f"mapping/snap-{self.snapshots:06d}"
        # snapshot folders are immutable; the numbering continues after a restore
        while md.artifact_path(name + "/frozen.npz").exists():
            self.snapshots += 1
            name = f"mapping/snap-{self.snapshots:06d}"
        _save_map_npz(md, name + "/frozen.npz", self.frozen)
        if self.model is not None:
            _save_map_npz(md, name + "/current.npz", self.model.to_gaussian_map())
        gview = self.global_map()
        version = md.save_gaussians(gview, meta_update={"mapping": self.stats()})
        state = {
            "snapshot": name,
            "version": version,
            "frames_in": self.frames_in,
            "frames_accepted": self.frames_accepted,
            "rejections": {"counts": dict(self.rejections.counts), "last": self.rejections.last},
            "last_stamp_ns": self.last_stamp_ns,
            "size": list(self.size) if self.size else None,
            "last_kf": None if self.last_kf is None else {
                "pose": self.last_kf["pose"].tolist(), "frame": self.last_kf["frame"], "id": self.last_kf["id"]},
            "num_keyframes": self.num_keyframes,
            "next_kf_id": self.next_kf_id,
            "fused_kf_max": self.fused_kf_max,
            "next_gaussian_id": self.next_gaussian_id,
            "closed_submaps": self.closed_submaps,
            "next_submap_id": self.next_submap_id,
            "dropped_at_seams": self.dropped_at_seams,
            "pruned": self.pruned,
            "carved": self.carved,
            "total_steps": self.total_steps,
            "submap": None if self.submap is None else {
                "id": self.submap.id, "first_pose": self.submap.first_pose.tolist(),
                "first_frame": self.submap.first_frame, "kf_ids": list(self.submap.kf_ids),
                "model_steps": self.model.steps if self.model else 0},
            "rng": self.rng.bit_generator.state,
            "model_rng": None if self.model is None else self.model.rng.bit_generator.state,
            "config": json.loads(self.cfg.model_dump_json()),
        }
        md.write_artifact_json(STATE_ARTIFACT, state)
        md.set_status("mapping", status, version=version, gaussians=len(gview), keyframes=self.num_keyframes)
        # older snapshot folders are no longer referenced
        root = md.artifact_path("mapping/x").parent
        for p in root.glob("snap-*"):
            if p.name != name.split("/")[-1]:
                shutil.rmtree(p, ignore_errors=True)
        self.kf_since_snapshot = 0
        return version

    @classmethod
    def restore(cls, mapdir: MapDir, cfg: MappingConfig | None = None, refuse: bool = True) -> "Mapper":
        """A mapper continuing from the last snapshot in ``mapdir`` (fresh if it has none).
        Keyframes stored after that snapshot are fused again when ``refuse``."""
        m = cls(cfg, mapdir)
        if not mapdir.has_artifact(STATE_ARTIFACT):
            for kid in mapdir.keyframe_ids() if refuse else []:
                m._refuse(kid)
            return m
        st = mapdir.read_artifact_json(STATE_ARTIFACT)
        name = st["snapshot"]
        m.snapshots = int(name.rsplit("-", 1)[1])
        m.frozen = _load_map_npz(mapdir, name + "/frozen.npz")
        m.frozen_keys = np.unique(voxel_keys(m.frozen.means, m.cfg.merge.voxel_m)) if len(m.frozen) else np.zeros(0, np.int64)
        m.frames_in = int(st["frames_in"])
        m.frames_accepted = int(st["frames_accepted"])
        m.rejections = RejectionStats()
        m.rejections.counts.update(st["rejections"]["counts"])
        m.rejections.last = st["rejections"]["last"]
        m.last_stamp_ns = st["last_stamp_ns"]
        m.size = tuple(st["size"]) if st["size"] else None
        m.num_keyframes = int(st["num_keyframes"])
        m.next_kf_id = int(st["next_kf_id"])
        m.fused_kf_max = int(st.get("fused_kf_max", m.next_kf_id - 1))
        m.next_gaussian_id = int(st["next_gaussian_id"])
        m.closed_submaps = int(st["closed_submaps"])
        m.next_submap_id = int(st["next_submap_id"])
        m.dropped_at_seams = int(st["dropped_at_seams"])
        m.pruned = int(st["pruned"])
        m.carved = int(st.get("carved", 0))
        m.total_steps = int(st["total_steps"])
        m.rng.bit_generator.state = st["rng"]
        if st["last_kf"] is not None:
            lk = st["last_kf"]
            if lk["id"] is not None and lk["id"] in set(mapdir.keyframe_ids()):
                kf = mapdir.keyframe(lk["id"])
                m.last_kf = {"pose": np.array(lk["pose"]), "depth": kf.depth, "K": kf.K, "frame": lk["frame"],
                             "id": lk["id"]}
        if st["submap"] is not None:
            s = st["submap"]
            m.submap = SubmapState(int(s["id"]), np.array(s["first_pose"]), int(s["first_frame"]), list(s["kf_ids"]))
            m.model = SubmapModel(m.cfg.optim, m.cfg.seeding)
            if st.get("model_rng"):
                m.model.rng.bit_generator.state = st["model_rng"]
            m.model.steps = int(s.get("model_steps", 0))
            cur = _load_map_npz(mapdir, name + "/current.npz")
            m.model.add(cur)
            for kid in m.submap.kf_ids:
                kf = mapdir.keyframe(kid)
                own, _ = m.own_pixels(MapFrame(kf.rgb, kf.depth, kf.K, kf.world_from_camera, kf.stamp_ns))
                m.model.targets.append(prepare_target(kid, kf.rgb, kf.depth, kf.K, kf.world_from_camera,
                                                      m.cfg.optim.max_opt_width, m.cfg.optim.device, own=own))
        if refuse:
            for kid in mapdir.keyframe_ids():
                if kid > m.fused_kf_max:
                    m._refuse(kid)
        return m

    def _refuse(self, kf_id: int) -> None:
        """Fuse a keyframe that was stored but not fused before a restart."""
        kf = self.mapdir.keyframe(kf_id)
        extra = kf.extra if isinstance(kf.extra, dict) else {}
        f = MapFrame(kf.rgb, kf.depth, kf.K, kf.world_from_camera, kf.stamp_ns, int(extra.get("seq", -1)))
        try:
            f = validate_frame(f, self.cfg.input, None, None)
        except FrameRejected as e:
            self.rejections.add(e)
            return
        self.frames_accepted = max(self.frames_accepted, int(extra.get("frame_index", self.frames_accepted)))
        if self.last_stamp_ns is None or f.stamp_ns > self.last_stamp_ns:
            self.last_stamp_ns = f.stamp_ns
        self.size = (f.width, f.height)
        self.last_kf = {"pose": f.world_from_camera.copy(), "depth": f.depth, "K": f.K.copy(),
                        "frame": self.frames_accepted, "id": kf_id}
        self.next_kf_id = max(self.next_kf_id, kf_id + 1)
        self.fuse_keyframe(f, kf_id, self.frames_accepted)


def _save_map_npz(md: MapDir, name: str, g: GaussianMap) -> None:
    arrays = {"means": g.means, "quats_wxyz": g.quats_wxyz, "log_scales": g.log_scales,
              "opacity_logits": g.opacity_logits, "sh_dc": g.sh_dc,
              "ids": g.ids if g.ids is not None else np.zeros(0, np.int64)}
    for k, v in g.extra.items():
        arrays["extra." + k] = v
    md.write_artifact_npz(name, **arrays)


def _load_map_npz(md: MapDir, name: str) -> GaussianMap:
    z = md.read_artifact_npz(name)
    ids = z["ids"] if len(z["ids"]) == len(z["means"]) else None
    extra = {k[6:]: v for k, v in z.items() if k.startswith("extra.")}
    return GaussianMap(z["means"], z["quats_wxyz"], z["log_scales"], z["opacity_logits"], z["sh_dc"], ids=ids, extra=extra)
