"""Training of the ray / image scorer with the 6DGS target (paper §3.4; method digest §1).

Per step: a few training views (keyframes of the map and random zoomed crops of them, with their poses,
intrinsics and depth) share one freshly sampled ray set (most rays from Gaussians those cameras see, the
rest from anywhere in the map, as at inference where rays come from candidate regions only some of
which the goal shows). The per-ray target of each view is
:func:`~services.localization.rays.sixdgs_target` (field-of-view and depth limited, scale
``cfg.target_scale``), rescaled to sum to the number of patches used.

Loss = ``mse_weight`` x MSE(score, target) (6DGS), scaled by R / P so that it does not vanish with many
  rays
+ ``patch_loss_weight`` x the cross-entropy of each patch's attention against the rays whose origin it
  sees (beyond the reference; ``patch_target="origin"``: visibility alone, ``"sixdgs"``: weighted by the
  6DGS target). It teaches every patch *which* rays are its own, which the pose step reads back as 2D-3D
  correspondences (PnP); the sum-over-patches target alone leaves that free
+ ``up_loss_weight`` x (1 - cos) of the predicted world-up direction in the camera frame.

Generalisation to goal viewpoints no keyframe took is what matters, so two things guard against
memorising the keyframes: zoomed crops (goal images are taken closer to objects than the survey), and
held-out lifting (``holdout_lifting``: a view is matched against token features lifted from the other
half of the keyframes, as a goal image is matched against features lifted without it).

Fine-tuning runs once per map on its own keyframes with a time budget and a progress bar; the same loop
runs over several maps for pre-training.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

import numpy as np
import torch

from services.localization.backbone import ImagePatches
from services.localization.config import RayConfig, TrainConfig
from services.localization.errors import InvalidInputError, TrainingStopped
from services.localization.rays import CameraView, RaySet, RaySource, sample_rays, sixdgs_target, visible_mask
from services.localization.scorer import RayImageScorer
from shared.encoders.base import cell_bilinear


@dataclass
class TrainView:
    """One posed training image: its patches, pose, intrinsics, size, depth and what it sees."""

    patches: ImagePatches
    world_from_camera: np.ndarray
    K: np.ndarray
    width: int
    height: int
    depth: np.ndarray | None
    visible: np.ndarray  # int64 ids of the ray-casting Gaussians the camera sees
    name: str = ""
    feats: np.ndarray | None = None  # [P, feature_dim] unit PCA'd tokens

    @property
    def up_cam(self) -> np.ndarray:
        """The world's up direction (z) in this camera's frame."""
        return self.world_from_camera[:3, :3].T @ np.array([0.0, 0.0, 1.0])


@dataclass
class MapTrainingData:
    source: RaySource
    views: list[TrainView]
    centre: np.ndarray
    scale: float
    name: str = ""
    gaussian_features: np.ndarray | None = None  # [N, feature_dim] lifted token features (0 = never seen)
    # held-out lifting: features lifted from the views of the *other* fold, used while training on a fold
    fold_features: list[np.ndarray] | None = None
    view_fold: np.ndarray | None = None  # [n_views] fold of each view


# -------------------------------------------------------------------------------------- token features
def fit_token_pca(token_sets: Sequence[np.ndarray], dim: int, seed: int = 0, max_rows: int = 20000
                  ) -> tuple[np.ndarray, np.ndarray]:
    """PCA (mean [C], components [dim, C]) of backbone tokens (rows L2-normalised first)."""
    T = np.concatenate([np.asarray(t, np.float32) for t in token_sets])
    T = T / np.maximum(np.linalg.norm(T, axis=1, keepdims=True), 1e-8)
    rng = np.random.default_rng(seed)
    if len(T) > max_rows:
        T = T[rng.choice(len(T), max_rows, replace=False)]
    mu = T.mean(0)
    _, _, Vt = np.linalg.svd(T - mu, full_matrices=False)
    d = min(dim, Vt.shape[0])
    comps = np.zeros((dim, T.shape[1]), np.float32)
    comps[:d] = Vt[:d]
    return mu.astype(np.float32), comps


def project_tokens(tokens: np.ndarray, mean: np.ndarray, comps: np.ndarray) -> np.ndarray:
    t = np.asarray(tokens, np.float32)
    t = t / np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-8)
    f = (t - mean) @ comps.T
    return (f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-8)).astype(np.float32)


def lift_token_features(source: RaySource, views: Sequence[TrainView]) -> np.ndarray:
    """Per-Gaussian token feature ``[N, F]``: the mean of the (bilinearly sampled) patch features of
    every view at the pixel the Gaussian's centre projects to, over the views that see it (depth
    tested); L2-normalised; zeros for Gaussians no view sees."""
    n = len(source)
    if not views:
        return np.zeros((n, 0), np.float32)
    Fdim = views[0].feats.shape[1]
    acc = np.zeros((n, Fdim), np.float64)
    cnt = np.zeros(n, np.int64)
    for v in views:
        ids = v.visible
        if ids.size == 0:
            continue
        T = v.world_from_camera
        pc = (source.means[ids] - T[:3, 3]) @ T[:3, :3]
        u = v.K[0, 0] * pc[:, 0] / pc[:, 2] + v.K[0, 2]
        w = v.K[1, 1] * pc[:, 1] / pc[:, 2] + v.K[1, 2]
        idx, wt = cell_bilinear(v.patches.xs, v.patches.ys, u, w)
        acc[ids] += np.einsum("nk,nkc->nc", wt, v.feats[idx])
        cnt[ids] += 1
    out = acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-12)
    out[cnt == 0] = 0.0
    return out.astype(np.float32)


def scene_normalisation(means: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre (box centre) and scale (half the largest box side, at least 1 m) of a map's centres."""
    lo, hi = np.min(means, axis=0), np.max(means, axis=0)
    return 0.5 * (lo + hi), float(max(0.5 * np.max(hi - lo), 1.0))


def make_view(source: RaySource, patches: ImagePatches, world_from_camera: np.ndarray, K: np.ndarray,
              width: int, height: int, depth: np.ndarray | None, *, use_depth: bool = True,
              max_depth: float = 12.0, name: str = "") -> TrainView:
    cam = CameraView(np.asarray(world_from_camera, np.float64), np.asarray(K, np.float64), int(width), int(height),
                     depth if use_depth else None)
    valid = np.flatnonzero(source.valid)
    vis = valid[visible_mask(source.means[valid], cam, max_depth=max_depth)]
    return TrainView(patches, cam.world_from_camera, cam.K, cam.width, cam.height, depth if use_depth else None,
                     vis.astype(np.int64), name)


# ------------------------------------------------------------------------------------------------ batch
@dataclass
class Batch:
    rays: RaySet
    targets: np.ndarray  # [B, R]
    patch_targets: np.ndarray  # [B, P, R] rows sum to 1 (or 0 where the patch sees no positive ray)
    feats: np.ndarray  # [B, P, F] unit PCA'd tokens
    bearings: np.ndarray  # [B, P, 2]
    colours: np.ndarray  # [B, P, 3]
    up: np.ndarray  # [B, 3]


def sample_training_rays(data: MapTrainingData, views: Sequence[TrainView], n_rays: int, rng: np.random.Generator,
                         cfg: TrainConfig, rays_cfg: RayConfig) -> RaySet:
    rpg = rays_cfg.rays_per_gaussian
    n_g = max(1, n_rays // rpg)
    seen = np.unique(np.concatenate([v.visible for v in views])) if views else np.zeros(0, np.int64)
    n_front = int(round(cfg.frustum_fraction * n_g)) if seen.size else 0
    valid = np.flatnonzero(data.source.valid)
    ids = []
    if n_front:
        ids.append(rng.choice(seen, size=n_front, replace=seen.size < n_front))
    if n_g - n_front > 0:
        ids.append(rng.choice(valid, size=n_g - n_front, replace=valid.size < n_g - n_front))
    gid = np.concatenate(ids)
    return sample_rays(data.source, gid, rpg, rng, max_offset=rays_cfg.max_offset)


def patch_target_matrix(view: TrainView, rays: RaySet, t: np.ndarray) -> np.ndarray:
    """``[P, R]``: each patch's share of the rays with a positive target whose origin projects into
    it (bilinear over the 4 patches around the projection), rows normalised to sum 1."""
    P = view.patches.num_patches
    M = np.zeros((P, len(rays)), dtype=np.float32)
    pos = np.flatnonzero(t > 0)
    if pos.size == 0:
        return M
    T = view.world_from_camera
    pc = (rays.origins[pos].astype(np.float64) - T[:3, 3]) @ T[:3, :3]
    u = view.K[0, 0] * pc[:, 0] / pc[:, 2] + view.K[0, 2]
    v = view.K[1, 1] * pc[:, 1] / pc[:, 2] + view.K[1, 2]
    idx, wt = cell_bilinear(view.patches.xs, view.patches.ys, u, v)
    np.add.at(M, (idx.ravel(), np.repeat(pos, 4)), (wt * t[pos, None]).ravel().astype(np.float32))
    s = M.sum(axis=1, keepdims=True)
    return np.where(s > 0, M / np.maximum(s, 1e-12), 0.0).astype(np.float32)


def make_batch(data: MapTrainingData, view_ids: Sequence[int], rng: np.random.Generator, cfg: TrainConfig,
               rays_cfg: RayConfig, rays: RaySet | None = None) -> Batch:
    views = [data.views[i] for i in view_ids]
    P = views[0].patches.num_patches
    if any(v.patches.num_patches != P for v in views):
        raise InvalidInputError("the views of one batch must have the same patch grid")
    if rays is None:
        rays = sample_training_rays(data, views, cfg.rays_per_step, rng, cfg, rays_cfg)
    T = np.stack([sixdgs_target(rays.origins, rays.directions, v.world_from_camera, v.K, v.width, v.height,
                                scale=cfg.target_scale, fov_limited=cfg.fov_limited,
                                depth=v.depth if cfg.occlusion_from_depth else None, n_patches=P)
                  for v in views]).astype(np.float32)
    if cfg.patch_loss_weight > 0:
        if cfg.patch_target == "origin":
            vis = [(sixdgs_target(rays.origins, rays.directions, v.world_from_camera, v.K, v.width, v.height,
                                  scale=1e6, fov_limited=True, depth=v.depth if cfg.occlusion_from_depth else None) > 0)
                   .astype(np.float32) for v in views]
            PT = np.stack([patch_target_matrix(v, rays, t) for v, t in zip(views, vis)])
        else:
            PT = np.stack([patch_target_matrix(v, rays, t) for v, t in zip(views, T)])
    else:
        PT = np.zeros((len(views), P, 0), np.float32)
    feats = np.stack([v.feats for v in views])
    bearings = np.stack([v.patches.bearings for v in views])
    colours = np.stack([v.patches.colours for v in views]).astype(np.float32)
    S = cfg.patches_per_view
    if S and S < P:
        # a random subset of each view's patches (those with a target first): patches are independent
        # given the rays (softmax over rays), so this is an unbiased, cheaper estimate of the patch loss
        sel = []
        for b in range(len(views)):
            has = np.flatnonzero(PT[b].sum(-1) > 0) if PT.shape[-1] else np.zeros(0, np.int64)
            rest = np.setdiff1d(np.arange(P), has)
            a = rng.permutation(has)[:S]
            if a.size < S:
                a = np.concatenate([a, rng.permutation(rest)[: S - a.size]])
            sel.append(np.sort(a))
        sel = np.stack(sel)
        take = lambda X: np.take_along_axis(X, sel.reshape(sel.shape + (1,) * (X.ndim - 2)), axis=1)  # noqa: E731
        feats, bearings, colours = take(feats), take(bearings), take(colours)
        if PT.shape[-1]:
            PT = take(PT)
        T = T * (S / P)
    return Batch(rays, T, PT, feats, bearings, colours, np.stack([v.up_cam for v in views]).astype(np.float32))


# ------------------------------------------------------------------------------------------------- loss
def batch_loss(net: RayImageScorer, batch: Batch, data: MapTrainingData, cfg: TrainConfig,
               fold: int | None = None) -> tuple[torch.Tensor, dict]:
    r = batch.rays
    centre = torch.as_tensor(np.asarray(data.centre, np.float32))
    gf = data.gaussian_features
    if fold is not None and data.fold_features is not None:
        gf = data.fold_features[fold]
    rf = None if gf is None else torch.from_numpy(gf[r.gaussian_ids])
    k = net.encode_rays(torch.from_numpy(r.origins), torch.from_numpy(r.directions), torch.from_numpy(r.colours),
                        rf, centre, float(data.scale))
    q = net.encode_image(torch.from_numpy(batch.feats), torch.from_numpy(batch.bearings),
                         torch.from_numpy(batch.colours))
    logits = net.logits(q, k)  # [B, P, R]
    logA = torch.log_softmax(logits, dim=-1)
    scores = logA.exp().sum(dim=1)  # [B, R]
    B, P, R = logits.shape
    tgt = torch.from_numpy(batch.targets)
    mse = torch.mean(((scores - tgt) * (R / P)) ** 2)
    loss = cfg.mse_weight * mse
    info = {"mse": float(mse.detach())}
    if cfg.patch_loss_weight > 0 and batch.patch_targets.shape[-1] == R:
        PT = torch.from_numpy(batch.patch_targets)
        valid = PT.sum(-1) > 0
        if bool(valid.any()):
            ce = -(PT * logA).sum(-1)[valid].mean()
            # the entropy of the targets is the floor of the cross-entropy: report the excess (KL)
            ent = -(PT * torch.log(PT.clamp_min(1e-12))).sum(-1)[valid].mean()
            loss = loss + cfg.patch_loss_weight * ce
            info["patch_kl"] = float((ce - ent).detach())
    if cfg.up_loss_weight > 0:
        up = net.up(q)
        lu = torch.mean(1.0 - torch.sum(up * torch.from_numpy(batch.up), dim=-1))
        loss = loss + cfg.up_loss_weight * lu
        info["up"] = float(lu.detach())
    info["loss"] = float(loss.detach())
    return loss, info


# ------------------------------------------------------------------------------------------------ loop
@dataclass
class TrainStats:
    steps: int = 0
    seconds: float = 0.0
    stopped_by: str = ""
    history: list[dict] = field(default_factory=list)  # smoothed losses every few steps

    def to_dict(self) -> dict:
        return {"steps": self.steps, "seconds": round(self.seconds, 2), "stopped_by": self.stopped_by,
                "final": self.history[-1] if self.history else {}, "first": self.history[0] if self.history else {}}


def _group_views_by_grid(data: MapTrainingData) -> list[tuple[int | None, list[int]]]:
    """Views that can share a batch: same patch grid (and same fold with held-out lifting)."""
    groups: dict[tuple, list[int]] = {}
    for i, v in enumerate(data.views):
        f = None if data.view_fold is None else int(data.view_fold[i])
        groups.setdefault((v.patches.grid_hw, f), []).append(i)
    return [(k[1], ids) for k, ids in groups.items()]


def train_scorer(net: RayImageScorer, datasets: Sequence[MapTrainingData], cfg: TrainConfig, rays_cfg: RayConfig,
                 *, progress: bool = True, desc: str = "train scorer",
                 callback: Callable[[int, dict], None] | None = None,
                 should_stop: Callable[[], bool] | None = None) -> TrainStats:
    """Optimise ``net`` on ``datasets`` (one map for fine-tuning, many for pre-training) until
    ``cfg.iterations`` steps or ``cfg.time_budget_s`` seconds, whichever comes first. Raises
    :class:`TrainingStopped` at the next step once ``should_stop()`` is true (a stopping service)."""
    datasets = [d for d in datasets if d.views]
    if not datasets:
        raise InvalidInputError("no training views")
    torch.set_num_threads(cfg.torch_threads)
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    groups = [_group_views_by_grid(d) for d in datasets]
    stats = TrainStats()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.iterations, desc=desc, unit="step", leave=False, dynamic_ncols=True)
    ema: dict[str, float] = {}
    t0 = time.monotonic()
    net.train()
    rays_cache: dict[int, RaySet] = {}
    try:
        for step in range(cfg.iterations):
            if should_stop is not None and should_stop():
                raise TrainingStopped(f"stopped at step {step}")
            elapsed = time.monotonic() - t0
            if elapsed > cfg.time_budget_s:
                stats.stopped_by = "time_budget"
                break
            frac = max(step / max(cfg.iterations, 1), elapsed / cfg.time_budget_s)
            lr = cfg.lr * (cfg.lr_final_factor + (1 - cfg.lr_final_factor) * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0))))
            for g in opt.param_groups:
                g["lr"] = lr
            di = int(rng.integers(len(datasets)))
            data = datasets[di]
            fold, grp = groups[di][int(rng.integers(len(groups[di])))]
            vids = rng.choice(grp, size=min(cfg.images_per_step, len(grp)), replace=False)
            rays = None
            if cfg.resample_every > 1 and step % cfg.resample_every != 0 and di in rays_cache:
                rays = rays_cache[di]
            batch = make_batch(data, vids, rng, cfg, rays_cfg, rays=rays)
            rays_cache[di] = batch.rays
            loss, info = batch_loss(net, batch, data, cfg, fold)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            opt.step()
            for k, v in info.items():
                ema[k] = v if k not in ema else 0.95 * ema[k] + 0.05 * v
            stats.steps = step + 1
            if step % 25 == 0 or step == cfg.iterations - 1:
                stats.history.append({"step": step, "t": round(time.monotonic() - t0, 1),
                                      **{k: round(v, 4) for k, v in ema.items()}})
                if callback is not None:
                    callback(step, dict(ema))
            if bar is not None:
                bar.update(1)
                if step % 10 == 0:
                    bar.set_postfix({k: f"{v:.3g}" for k, v in ema.items()})
        else:
            stats.stopped_by = "iterations"
    finally:
        if bar is not None:
            bar.close()
        net.eval()
    stats.seconds = time.monotonic() - t0
    if stats.history and stats.history[-1]["step"] != stats.steps - 1:
        stats.history.append({"step": stats.steps - 1, "t": round(stats.seconds, 1),
                              **{k: round(v, 4) for k, v in ema.items()}})
    return stats


def build_training_data(source: RaySource, frames: Iterable[tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray, str]],
                        patch_fn: Callable[[np.ndarray, np.ndarray], ImagePatches], cfg: TrainConfig, *,
                        pca: tuple[np.ndarray, np.ndarray] | None = None, feature_dim: int = 64,
                        progress: bool = False, name: str = "",
                        should_stop: Callable[[], bool] | None = None) -> tuple[MapTrainingData, tuple[np.ndarray, np.ndarray]]:
    """Training data of one map from ``frames`` = (rgb, depth or None, K, world_from_camera, name):
    patch tokens of every frame, the token PCA (``pca`` given, e.g. a pre-trained model's, or fitted
    here), what each camera sees, and the lifted per-Gaussian token features. Returns (data, pca).
    Raises :class:`TrainingStopped` before the next image once ``should_stop()`` is true."""
    frames = list(frames)
    rng = np.random.default_rng(cfg.seed + 17)
    jobs = []
    for rgb, depth, K, T, nm in frames:
        jobs.append((rgb, depth, np.asarray(K, np.float64), T, nm))
        for c in range(cfg.crops_per_keyframe):
            jobs.append(zoom_crop(rgb, depth, K, T, f"{nm}/crop{c}", rng, cfg.crop_scale))
    it = jobs
    if progress:
        from tqdm import tqdm

        it = tqdm(jobs, desc="encode keyframes", unit="img", leave=False)
    # one torch thread while encoding: per-image tensors are small, and a second intra-op thread
    # spin-waits on shared cores (measured here: ~0.5 s instead of ~0.05 s per keyframe under load)
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        raw = []
        for rgb, depth, K, T, nm in it:
            if should_stop is not None and should_stop():
                raise TrainingStopped(f"stopped while encoding image {len(raw)}")
            raw.append((patch_fn(rgb, K), rgb, depth, K, T, nm))
    finally:
        torch.set_num_threads(prev_threads)
    if pca is None:
        pca = fit_token_pca([p.tokens for p, *_ in raw], feature_dim, seed=cfg.seed)
    views = []
    for p, rgb, depth, K, T, nm in raw:
        v = make_view(source, p, T, K, rgb.shape[1], rgb.shape[0], depth,
                      use_depth=cfg.occlusion_from_depth and depth is not None, name=nm)
        v.feats = project_tokens(p.tokens, *pca)
        views.append(v)
    centre, scale = scene_normalisation(source.means[source.valid])
    data = MapTrainingData(source, views, centre, scale, name)
    lift_from = views if cfg.lift_crops else [v for v in views if "/crop" not in v.name]
    data.gaussian_features = lift_token_features(source, lift_from)
    if cfg.holdout_lifting:
        add_holdout_features(data, cfg)
    return data, pca


def add_holdout_features(data: MapTrainingData, cfg: TrainConfig) -> None:
    """Two folds of keyframes (a keyframe and its crops share a fold): each view is trained against the
    token features lifted from the *other* fold, as a goal image is matched against features lifted
    from views that never included it."""
    views = data.views
    kf_index: dict[str, int] = {}
    fold = np.array([kf_index.setdefault(v.name.split("/crop")[0], len(kf_index)) % 2 for v in views])
    data.view_fold = fold
    folds = [lift_token_features(data.source, [v for v, f in zip(views, fold) if f != k
                                               and (cfg.lift_crops or "/crop" not in v.name)]) for k in (0, 1)]
    if any(f.shape[1] == 0 for f in folds):  # a single keyframe: nothing to hold out
        data.view_fold, data.fold_features = None, None
        return
    data.fold_features = folds


def zoom_crop(rgb: np.ndarray, depth: np.ndarray | None, K: np.ndarray, T: np.ndarray, name: str,
              rng: np.random.Generator, scale: tuple[float, float]):
    """A random crop of a keyframe (same aspect, ``scale`` of its size, anywhere in it) with its
    intrinsics: the same camera with a narrower field of view, i.e. the scene seen larger, as goal
    images taken closer to objects than the survey see it. The backbone resizes it to the keyframes'
    long side, so its patches see the scene at a larger scale."""
    H, W = rgb.shape[:2]
    s = float(rng.uniform(*scale))
    w, h = max(16, int(round(W * s))), max(16, int(round(H * s)))
    x0 = int(rng.integers(0, W - w + 1))
    y0 = int(rng.integers(0, H - h + 1))
    K2 = np.asarray(K, np.float64).copy()
    K2[0, 2] -= x0
    K2[1, 2] -= y0
    d = None if depth is None else np.ascontiguousarray(depth[y0:y0 + h, x0:x0 + w])
    return np.ascontiguousarray(rgb[y0:y0 + h, x0:x0 + w]), d, K2, T, name
