"""Optimisation of one submap's Gaussians against its keyframes (torch + the shared renderer).

Loss per step on one keyframe (downscaled to at most ``max_opt_width``):
  lambda_color * ((1 - lambda_ssim) * L1(rgb) + lambda_ssim * (1 - SSIM(rgb)))
  + lambda_depth * L1(accumulated depth, sensor depth) over pixels with valid sensor depth
  + lambda_scale * mean(relu(scale - max_scale))
Adam with one learning rate per parameter group; after each step scales are clamped to
``OptimConfig.max_scale_m`` (the mean penalty above is too weak per Gaussian to stop a few splats
from growing into 0.4 m floaters over a long submap); Gaussians can be appended (densification) and
removed (pruning) between steps with their Adam moments kept.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from shared.gaussians import SH_C0, GaussianMap
from shared.render import rasterize

from .config import OptimConfig, SeedingConfig

_PARAMS = ("means", "quats", "log_scales", "opacity_logits", "sh_dc")


@dataclass
class Target:
    """A keyframe prepared for optimisation (downscaled)."""

    kf_id: int
    rgb: torch.Tensor  # (h, w, 3) float [0, 1]
    depth: torch.Tensor  # (h, w) metres, 0 invalid
    valid: torch.Tensor  # (h, w) bool
    K: torch.Tensor  # (3, 3)
    viewmat: torch.Tensor  # (4, 4) camera_from_world
    width: int
    height: int
    own: torch.Tensor | None = None  # (h, w) bool: pixels this submap must explain (None: all)
    rgb_half: torch.Tensor | None = None  # cached half-resolution copies for SSIM
    own_half: torch.Tensor | None = None
    last_loss: float | None = None  # the loss of this keyframe's latest step (None: not yet stepped)


def downscale_factor(width: int, max_width: int) -> int:
    return max(1, int(math.ceil(width / max_width)))


def prepare_target(kf_id: int, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, world_from_camera: np.ndarray,
                   max_width: int, device: str = "cpu", own: np.ndarray | None = None) -> Target:
    """Downscale a keyframe for optimisation. ``own`` (HxW bool): the pixels the submap must
    explain (the rest is already explained by closed submaps and left out of the loss)."""
    h, w = depth.shape
    f = downscale_factor(w, max_width)
    K2 = np.asarray(K, dtype=np.float64).copy()
    if f > 1:
        w2, h2 = w // f, h // f
        rgb = cv2.resize(rgb[: h2 * f, : w2 * f], (w2, h2), interpolation=cv2.INTER_AREA)
        # depth: mean of the valid pixels of each block (invalid if none)
        d = depth[: h2 * f, : w2 * f].reshape(h2, f, w2, f)
        cnt = (d > 0).sum(axis=(1, 3))
        depth = np.where(cnt > 0, d.sum(axis=(1, 3)) / np.maximum(cnt, 1), 0).astype(np.float32)
        if own is not None:
            own = own[: h2 * f, : w2 * f].reshape(h2, f, w2, f).mean(axis=(1, 3)) >= 0.5
        K2[0, 0] /= f
        K2[1, 1] /= f
        K2[0, 2] = (K2[0, 2] + 0.5) / f - 0.5
        K2[1, 2] = (K2[1, 2] + 0.5) / f - 0.5
        w, h = w2, h2
    d = torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32)).to(device)
    return Target(
        kf_id=int(kf_id),
        rgb=torch.from_numpy(np.ascontiguousarray(rgb)).to(device).float() / 255.0,
        depth=d,
        valid=d > 0,
        K=torch.tensor(K2, dtype=torch.float32, device=device),
        viewmat=torch.tensor(np.linalg.inv(world_from_camera), dtype=torch.float32, device=device),
        width=int(w),
        height=int(h),
        own=None if own is None else torch.from_numpy(np.ascontiguousarray(own, dtype=bool)).to(device),
    )


def _box1d(x: torch.Tensor, window: int, dim: int) -> torch.Tensor:
    """Mean over a sliding ``window`` along ``dim`` (valid part only)."""
    c = torch.cumsum(x, dim=dim)
    zero = torch.zeros_like(c.narrow(dim, 0, 1))
    c = torch.cat([zero, c], dim=dim)
    n = x.shape[dim] - window + 1
    return (c.narrow(dim, window, n) - c.narrow(dim, 0, n)) / window


def ssim(a: torch.Tensor, b: torch.Tensor, window: int = 7, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean SSIM of two (H, W, C) images in [0, 1] with a uniform ``window`` x ``window`` window
    (one batched box filter: depthwise Gaussian convolutions are ~10x slower on these CPUs)."""
    x = a.permute(2, 0, 1)[None]
    y = b.permute(2, 0, 1)[None]
    c = x.shape[1]
    p = window // 2
    stack = torch.cat([x, y, x * x, y * y, x * y], dim=1)
    # separable box filter by running sums (torch's CPU avg_pool2d is ~10x slower here)
    m = _box1d(_box1d(F.pad(stack, (p, p, p, p), mode="reflect"), window, 3), window, 2)
    mx, my, exx, eyy, exy = m.split(c, dim=1)
    sxx = exx - mx * mx
    syy = eyy - my * my
    sxy = exy - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    if mask is not None:
        return s[0].permute(1, 2, 0)[mask].mean()
    return s.mean()


def psnr(a: np.ndarray | torch.Tensor, b: np.ndarray | torch.Tensor, mask=None) -> float:
    """PSNR in dB of two images in [0, 1] (optionally over a pixel mask)."""
    a = torch.as_tensor(a, dtype=torch.float64)
    b = torch.as_tensor(b, dtype=torch.float64)
    e = (a - b) ** 2
    if mask is not None:
        e = e[torch.as_tensor(mask)]
    mse = float(e.mean()) if e.numel() else 0.0
    return float(10 * np.log10(1.0 / max(mse, 1e-12)))


class SubmapModel:
    """Trainable Gaussians of one submap plus its keyframe targets."""

    def __init__(self, cfg: OptimConfig, seeding: SeedingConfig):
        self.cfg = cfg
        self.seeding = seeding
        self.targets: list[Target] = []
        self.ids = np.zeros(0, np.int64)
        self.source = np.zeros(0, np.int32)
        self.device = torch.device(cfg.device)
        self.params = {k: torch.zeros((0,) + s, dtype=torch.float32, device=self.device, requires_grad=True)
                       for k, s in zip(_PARAMS, [(3,), (4,), (3,), (), (3,)])}
        lrs = [cfg.lr_means, cfg.lr_quats, cfg.lr_log_scales, cfg.lr_opacity, cfg.lr_colors]
        self.opt = torch.optim.Adam([{"params": [self.params[k]], "lr": lr, "name": k} for k, lr in zip(_PARAMS, lrs)],
                                    eps=1e-15)
        self.rng = np.random.default_rng(cfg.seed)
        self.steps = 0
        self.last_loss: dict[str, float] = {}
        self.last_capped: str | None = None

    def __len__(self) -> int:
        return int(self.params["means"].shape[0])

    # ---- Gaussians in / out -------------------------------------------------------------------
    def _replace(self, new: dict[str, torch.Tensor], keep: torch.Tensor | None, n_add: int) -> None:
        """Swap every parameter for ``new[k]``; Adam moments are indexed by ``keep`` (rows kept)
        and padded with zeros for ``n_add`` appended rows."""
        for group in self.opt.param_groups:
            k = group["name"]
            old = group["params"][0]
            p = new[k].detach().clone().requires_grad_(True)
            st = self.opt.state.pop(old, None)
            if st:
                for key in ("exp_avg", "exp_avg_sq"):
                    v = st[key] if keep is None else st[key][keep]
                    st[key] = torch.cat([v, torch.zeros((n_add,) + v.shape[1:], dtype=v.dtype, device=v.device)])
                self.opt.state[p] = st
            group["params"][0] = p
            self.params[k] = p

    def add(self, g: GaussianMap) -> None:
        if len(g) == 0:
            return
        add = {"means": g.means, "quats": g.quats_wxyz, "log_scales": g.log_scales,
               "opacity_logits": g.opacity_logits, "sh_dc": g.sh_dc}
        new = {k: torch.cat([self.params[k].detach(), torch.from_numpy(np.ascontiguousarray(add[k])).to(self.device)])
               for k in _PARAMS}
        self._replace(new, None, len(g))
        self.ids = np.concatenate([self.ids, g.ids if g.ids is not None else np.full(len(g), -1, np.int64)])
        src = g.extra.get("source", np.full(len(g), -1, np.int32))
        self.source = np.concatenate([self.source, src.astype(np.int32)])

    def keep(self, mask: np.ndarray) -> int:
        """Keep only the rows where ``mask``; returns how many were removed."""
        mask = np.asarray(mask, bool)
        if mask.all():
            return 0
        idx = torch.from_numpy(np.nonzero(mask)[0]).to(self.device)
        new = {k: self.params[k].detach()[idx] for k in _PARAMS}
        self._replace(new, idx, 0)
        self.ids = self.ids[mask]
        self.source = self.source[mask]
        return int((~mask).sum())

    def prune(self) -> int:
        if len(self) == 0:
            return 0
        with torch.no_grad():
            op = torch.sigmoid(self.params["opacity_logits"]).cpu().numpy()
            smax = torch.exp(self.params["log_scales"]).max(dim=1).values.cpu().numpy()
            fin = torch.isfinite(torch.cat([self.params[k].reshape(len(self), -1) for k in _PARAMS], 1)).all(1).cpu().numpy()
        return self.keep((op >= self.cfg.prune_opacity) & (smax <= self.cfg.prune_scale_m) & fin)

    def to_gaussian_map(self) -> GaussianMap:
        p = {k: v.detach().cpu().numpy().copy() for k, v in self.params.items()}
        return GaussianMap(p["means"], p["quats"], p["log_scales"], p["opacity_logits"], p["sh_dc"],
                           ids=self.ids.copy(), extra={"source": self.source.copy()})

    # ---- optimisation -------------------------------------------------------------------------
    def render(self, t: Target, with_grad: bool = True):
        p = self.params
        ctx = torch.enable_grad() if with_grad else torch.no_grad()
        with ctx:
            colors = 0.5 + SH_C0 * p["sh_dc"]
            return rasterize(p["means"], p["quats"], torch.exp(p["log_scales"]), torch.sigmoid(p["opacity_logits"]),
                             colors, t.viewmat, t.K, t.width, t.height, backend="auto")

    def loss(self, t: Target) -> tuple[torch.Tensor, dict[str, float]]:
        c = self.cfg
        r = self.render(t)
        own = t.own
        if own is not None and not bool(own.any()):
            own = None
        err = (r.colors - t.rgb).abs()
        l1 = err[own].mean() if own is not None else err.mean()
        lc = (1 - c.lambda_ssim) * l1
        if c.lambda_ssim > 0:
            lc = lc + c.lambda_ssim * (1 - self._ssim(r.colors, t, own))
        dmask = t.valid if own is None else (t.valid & own)
        if bool(dmask.any()):
            ld = (r.depth - t.depth).abs()[dmask].mean()
        else:
            ld = torch.zeros((), device=self.device)
        excess = F.relu(torch.exp(self.params["log_scales"]) - self.seeding.max_scale_m)
        ls = excess.mean() if len(self) else torch.zeros((), device=self.device)
        total = c.lambda_color * lc + c.lambda_depth * ld + c.lambda_scale * ls
        return total, {"loss": float(total.detach()), "l1": float(l1.detach()), "depth_l1": float(ld.detach()),
                       "scale": float(ls.detach())}

    def _ssim(self, img: torch.Tensor, t: Target, own: torch.Tensor | None) -> torch.Tensor:
        """SSIM at half resolution above ``ssim_full_res_max_width`` (torch's elementwise work on
        15 full-size channels costs more than the rasteriser on these CPUs)."""
        if t.width <= self.cfg.ssim_full_res_max_width:
            return ssim(img, t.rgb, mask=own)
        a = F.avg_pool2d(img.permute(2, 0, 1)[None], 2)[0].permute(1, 2, 0)
        if t.rgb_half is None:
            t.rgb_half = F.avg_pool2d(t.rgb.permute(2, 0, 1)[None], 2)[0].permute(1, 2, 0)
            if own is not None:
                t.own_half = F.avg_pool2d(own.float()[None, None], 2)[0, 0] >= 0.5
        m = t.own_half if own is not None else None
        if m is not None and not bool(m.any()):
            m = None
        return ssim(a, t.rgb_half, mask=m)

    def step(self, t: Target) -> dict[str, float]:
        if len(self) == 0:
            return {}
        self.opt.zero_grad(set_to_none=False)
        total, info = self.loss(t)
        t.last_loss = info["loss"]
        total.backward()
        self.opt.step()
        if self.cfg.max_scale_m is not None:
            with torch.no_grad():
                self.params["log_scales"].clamp_(max=math.log(self.cfg.max_scale_m))
        self.steps += 1
        self.last_loss = info
        return info

    def pick(self, newest: Target | None) -> Target:
        """The keyframe of the next step: the newest with probability ``current_keyframe_prob``,
        else one of the submap's keyframes drawn in proportion to its latest loss (keyframes not
        stepped yet count as the worst), so the steps go where the submap renders worst."""
        if newest is not None and self.rng.random() < self.cfg.current_keyframe_prob:
            return newest
        n = len(self.targets)
        if not self.cfg.loss_weighted or n == 1:
            return self.targets[int(self.rng.integers(0, n))]
        seen = [t.last_loss for t in self.targets if t.last_loss is not None]
        worst = max(seen) if seen else 1.0
        w = np.array([worst if t.last_loss is None else t.last_loss for t in self.targets], np.float64)
        w = np.maximum(w, 1e-6)
        return self.targets[int(self.rng.choice(n, p=w / w.sum()))]

    def optimise(self, iters: int, newest: Target | None = None, cpu_budget_s: float | None = None,
                 wall_budget_s: float | None = None, halt: threading.Event | None = None) -> int:
        """``iters`` steps on keyframes chosen by :meth:`pick`; returns the steps done.

        The step count is the budget: the same input gives the same steps and the same map on a
        busy or an idle machine. Two optional safety caps stop early (after at least one step):
        ``cpu_budget_s`` on the CPU seconds of this process spent in these steps
        (:func:`time.process_time`: every thread, so numba's rasteriser workers and torch's count;
        time this process waits for a busy machine's cores does not; in the live node the other
        threads' work, e.g. render queries, counts too, which errs toward fewer steps), and ``wall_budget_s`` on
        wall-clock seconds (the live node's catch-up limit); ``halt`` ends the steps once set (the
        node is stopping). ``last_capped`` says which cap ended the last call ("cpu", "wall", "halt"
        or None)."""
        self.last_capped = None
        if not self.targets or len(self) == 0:
            return 0
        w0 = time.perf_counter()
        c0 = cpu_seconds()
        done = 0
        for _ in range(iters):
            if done:
                if cpu_budget_s is not None and cpu_seconds() - c0 > cpu_budget_s:
                    self.last_capped = "cpu"
                    break
                if wall_budget_s is not None and time.perf_counter() - w0 > wall_budget_s:
                    self.last_capped = "wall"
                    break
                if halt is not None and halt.is_set():
                    self.last_capped = "halt"
                    break
            self.step(self.pick(newest))
            done += 1
        return done


def cpu_seconds() -> float:
    """CPU seconds of this process, all threads (user + system)."""
    return time.process_time()
