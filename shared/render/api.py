"""Public rendering API (see ``shared.render`` for the overview)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from shared.settings import render_settings

from ._project import ALPHA_MAX, ALPHA_MIN, T_MIN, Projected, project
from ._torch_ref import rasterize_torch

Backend = Literal["auto", "numba", "torch", "gsplat"]


class RenderError(ValueError):
    """Bad arguments to the renderer (the message says which and why)."""


# ----------------------------------------------------------------------------------------------
# argument checks


def _check(means, quats, scales, opacities, colors, viewmat, K, width, height):
    if not all(isinstance(t, torch.Tensor) for t in (means, quats, scales, opacities, colors, viewmat, K)):
        raise RenderError("means, quats, scales, opacities, colors, viewmat and K must be torch tensors")
    n = means.shape[0] if means.ndim == 2 else -1
    if means.ndim != 2 or means.shape[1] != 3:
        raise RenderError(f"means must be [N, 3], got {tuple(means.shape)}")
    if quats.shape != (n, 4):
        raise RenderError(f"quats must be [N, 4] (w x y z), got {tuple(quats.shape)}")
    if scales.shape != (n, 3):
        raise RenderError(f"scales must be [N, 3] (activated, metres), got {tuple(scales.shape)}")
    if opacities.shape != (n,):
        raise RenderError(f"opacities must be [N] (activated), got {tuple(opacities.shape)}")
    if colors.ndim != 2 or colors.shape[0] != n or colors.shape[1] < 1:
        raise RenderError(f"colors must be [N, D], got {tuple(colors.shape)}")
    if viewmat.shape == (1, 4, 4):
        viewmat = viewmat[0]
    if K.shape == (1, 3, 3):
        K = K[0]
    if viewmat.shape != (4, 4):
        raise RenderError(f"viewmat must be [4, 4] camera_from_world, got {tuple(viewmat.shape)}")
    if K.shape != (3, 3):
        raise RenderError(f"K must be [3, 3], got {tuple(K.shape)}")
    if not (isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer)) and width > 0 and height > 0):
        raise RenderError(f"width and height must be positive ints, got {width!r}, {height!r}")
    if not bool(torch.isfinite(viewmat).all()) or not bool(torch.isfinite(K).all()):
        raise RenderError("viewmat and K must be finite")
    if float(K[0, 0]) <= 0 or float(K[1, 1]) <= 0:
        raise RenderError("K must have positive focal lengths")
    return viewmat, K


# ----------------------------------------------------------------------------------------------
# numba autograd function


class _NumbaRaster(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opac, feats, dgrad, depths, extent, bg, width, height, tile_size):
        from . import _numba_kernels as nk

        f32 = lambda t: np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float32)  # noqa: E731
        m2, cn, op, ft, dg = f32(means2d), f32(conics), f32(opac), f32(feats), f32(dgrad)
        ext, bgn = f32(extent), f32(bg)
        order = np.argsort(depths.detach().cpu().numpy(), kind="stable").astype(np.int64)
        tile_off, tile_g, prect = nk.build_tiles(m2, ext, order, width, height, tile_size)
        C = ft.shape[1]
        out = np.empty((height, width, C), np.float32)
        alpha = np.empty((height, width), np.float32)
        t_final = np.empty((height, width), np.float64)
        last = np.empty((height, width), np.int64)
        with nk.KERNEL_LOCK:
            nk.forward(tile_off, tile_g, prect, m2, cn, op, ft, dg, bgn, width, height, tile_size, out, alpha, t_final,
                       last)
        ctx.saved = (tile_off, tile_g, prect, m2, cn, op, ft, dg, bgn, width, height, tile_size, t_final, last)
        ctx.dtypes = (means2d.dtype, means2d.device)
        ctx.n_isect = int(tile_g.shape[0])
        dt, dev = means2d.dtype, means2d.device
        return torch.from_numpy(out).to(device=dev, dtype=dt), torch.from_numpy(alpha).to(device=dev, dtype=dt)

    @staticmethod
    def backward(ctx, g_out, g_alpha):
        from . import _numba_kernels as nk

        tile_off, tile_g, prect, m2, cn, op, ft, dg, bgn, width, height, ts, t_final, last = ctx.saved
        go = np.ascontiguousarray(g_out.detach().cpu().numpy(), dtype=np.float32) if g_out is not None \
            else np.zeros((height, width, ft.shape[1]), np.float32)
        ga = np.ascontiguousarray(g_alpha.detach().cpu().numpy(), dtype=np.float32) if g_alpha is not None \
            else np.zeros((height, width), np.float32)
        g_isect = np.empty((tile_g.shape[0], 8 + ft.shape[1]), np.float32)
        with nk.KERNEL_LOCK:
            nk.backward(tile_off, tile_g, prect, m2, cn, op, ft, dg, bgn, width, height, ts, t_final, last, go, ga,
                        g_isect)
        red = torch.from_numpy(nk.reduce_isect(tile_g, g_isect, m2.shape[0]))
        dt, dev = ctx.dtypes
        red = red.to(device=dev, dtype=dt)
        return red[:, 0:2], red[:, 2:5], red[:, 5], red[:, 8:], red[:, 6:8], None, None, None, None, None, None


# ----------------------------------------------------------------------------------------------
# the rendering function


@dataclass
class Render:
    """Output of :func:`rasterize` (torch tensors on the input device).

    colors (H, W, D): sum_i w_i c_i + T_final * background; depth (H, W) or None: *accumulated*
    camera-z depth sum_i w_i z_i (metres, background 0; divide by alpha for the expected depth,
    :meth:`expected_depth`); alpha (H, W) = 1 - T_final = sum_i w_i; w_i = alpha_i T_i.
    ``visible`` (M,) int64: rows of the input that were projected into the image (in front of
    the near plane, footprint inside the image)."""

    colors: torch.Tensor
    depth: torch.Tensor | None
    alpha: torch.Tensor
    backend: str
    visible: torch.Tensor | None = None
    info: dict = field(default_factory=dict)

    def expected_depth(self, min_alpha: float = 1e-3) -> torch.Tensor:
        """depth / alpha where alpha >= min_alpha, else 0 (metres)."""
        if self.depth is None:
            raise RenderError("rendered without depth")
        ok = self.alpha >= min_alpha
        return torch.where(ok, self.depth / self.alpha.clamp_min(min_alpha), torch.zeros_like(self.depth))


def resolve_backend(backend: Backend, device: torch.device) -> str:
    if backend not in ("auto", "numba", "torch", "gsplat"):
        raise RenderError(f"unknown backend {backend!r} (auto, numba, torch, gsplat)")
    if backend != "auto":
        if backend == "gsplat" and device.type != "cuda":
            raise RenderError("the gsplat backend needs CUDA tensors")
        return backend
    if device.type == "cuda":
        from ._gsplat import gsplat_available

        # without gsplat: numba through host copies (the dense torch reference would not fit)
        return "gsplat" if gsplat_available() else "numba"
    return "numba"


def _project_fn(backend: str, device: torch.device):
    """The projection the numba rasteriser uses: the numba kernels on CPU tensors (unless
    ``GSM_RENDER_PROJECTION=torch``), else the torch one (also the reference backend's)."""
    if backend == "numba" and device.type == "cpu" and render_settings().projection == "numba":
        from .numba_project import project_numba

        return project_numba
    return project


def rasterize(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    viewmat: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    *,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    background: torch.Tensor | None = None,
    with_depth: bool = True,
    depth_mode: Literal["plane", "center"] = "plane",
    backend: Backend = "auto",
    tile_size: int = 16,
) -> Render:
    """Differentiable splatting of N 3-D Gaussians into one pinhole camera.

    Args:
        means: [N, 3] centres in the world frame (metres).
        quats: [N, 4] rotations, **w x y z** (gsplat / 3DGS PLY order), need not be unit.
        scales: [N, 3] activated standard deviations along the local axes (metres), i.e.
            ``exp(log_scales)``.
        opacities: [N] activated opacities in (0, 1), i.e. ``sigmoid(logits)``.
        colors: [N, D] per-Gaussian values to composite: RGB (D = 3, e.g.
            ``0.5 + SH_C0 * sh_dc``) or any feature vector (lifting renders D = 64..1280).
        viewmat: [4, 4] **camera_from_world** (= inv(world_from_camera)); the camera frame is
            optical / OpenCV (x right, y down, z forward), as gsplat's ``viewmats``.
        K: [3, 3] pinhole intrinsics, row-major; pixel (u, v) has its centre at (u, v)
            (OpenCV; ``cx = (width - 1) / 2`` is the image centre).
        width, height: image size in pixels.
        near_plane, far_plane: Gaussians with camera z outside (near, far) are dropped.
        eps2d: added to the diagonal of every 2-D covariance (pixels^2; gsplat's default 0.3).
        background: [D] value behind the Gaussians (default zeros).
        with_depth: also composite camera z (returned as accumulated depth).
        depth_mode: ``"plane"`` (numba / torch): each Gaussian's depth varies over its footprint
            like the plane through its centre normal to its shortest axis (flat splats render
            oblique surfaces without the near-bias of constant depth); ``"center"``: constant
            camera z of the centre, which is what the gsplat path always renders.
        backend: ``"auto"`` (numba on CPU tensors; gsplat on CUDA tensors when gsplat imports,
            else numba through host copies), ``"numba"``, ``"torch"`` (the dense pure-torch
            reference: the test oracle, memory ~ pixels x Gaussians, small cases only), or
            ``"gsplat"`` (CUDA only).
        tile_size: tile edge in pixels (numba / gsplat).

    Compositing rule (all backends): alpha_i = min(0.99, o_i exp(-0.5 d^T Sigma_i^-1 d));
    Gaussians with alpha_i < 1/255 are skipped; front to back by camera depth; a pixel stops
    before the Gaussian that would bring its transmittance T to <= 1e-4; weight w_i = alpha_i T_i.

    Returns:
        :class:`Render` with colors [H, W, D], depth [H, W] (accumulated) or None, alpha [H, W].
        Gradients flow to means, quats, scales, opacities and colors.
    """
    viewmat, K = _check(means, quats, scales, opacities, colors, viewmat, K, width, height)
    width, height = int(width), int(height)
    dev, dt = means.device, means.dtype
    viewmat = viewmat.to(device=dev, dtype=dt)
    K = K.to(device=dev, dtype=dt)
    D = colors.shape[1]
    bg = torch.zeros(D, device=dev, dtype=dt) if background is None else \
        torch.as_tensor(background, device=dev, dtype=dt).reshape(-1)
    if bg.shape[0] != D:
        raise RenderError(f"background must have {D} values, got {bg.shape[0]}")
    be = resolve_backend(backend, dev)
    if be == "gsplat":
        from ._gsplat import rasterize_gsplat

        c, d, a, nvis = rasterize_gsplat(means, quats, scales, opacities, colors, viewmat, K, width, height,
                                         near_plane, far_plane, eps2d, bg, with_depth, tile_size)
        return Render(c, d, a, "gsplat", None, {"num_visible": nvis})
    proj = _project_fn(be, dev)
    pr = proj(means, quats, scales, opacities, viewmat, K, width, height, near_plane, far_plane, eps2d,
              depth_mode=depth_mode if with_depth else "center")
    op = opacities.index_select(0, pr.index)
    ft = colors.index_select(0, pr.index)
    if with_depth:
        ft = torch.cat([ft, pr.depths[:, None]], dim=1)
        bgf = torch.cat([bg, torch.zeros(1, device=dev, dtype=dt)])
    else:
        bgf = bg
    if pr.index.numel() == 0:
        out = bgf.expand(height, width, -1).clone() + 0.0 * ft.sum()
        alpha = torch.zeros(height, width, device=dev, dtype=dt)
    elif be == "torch":
        out, alpha = rasterize_torch(pr.means2d, pr.conics, op, ft, pr.depths, width, height, bgf,
                                     dgrad=pr.depth_grad if with_depth else None)
    else:
        dg = pr.depth_grad if with_depth else torch.zeros(ft.shape[0], 2, dtype=dt, device=dev)
        out, alpha = _NumbaRaster.apply(pr.means2d, pr.conics, op, ft, dg, pr.depths.detach(), pr.extent, bgf,
                                        width, height, int(tile_size))
    if with_depth:
        return Render(out[..., :D], out[..., D], alpha, be, pr.index, {"num_visible": int(pr.index.numel())})
    return Render(out, None, alpha, be, pr.index, {"num_visible": int(pr.index.numel())})


# ----------------------------------------------------------------------------------------------
# conveniences on GaussianMap


def _gmap_tensors(gmap, device="cpu", dtype=torch.float32):
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a), device=device, dtype=dtype)  # noqa: E731
    means = t(gmap.means)
    quats = t(gmap.quats_wxyz)
    scales = torch.exp(t(gmap.log_scales))
    opac = torch.sigmoid(t(gmap.opacity_logits))
    return means, quats, scales, opac


def gaussian_colors(gmap, camera_center: np.ndarray | None = None, device="cpu", dtype=torch.float32) -> torch.Tensor:
    """RGB per Gaussian [N, 3] (clamped >= 0, as gsplat/3DGS): degree 0 only, or the full SH
    bands of ``gmap.sh_rest`` seen from ``camera_center`` (world, metres) when given."""
    from .sh import eval_sh

    dc = torch.as_tensor(gmap.sh_dc, device=device, dtype=dtype)
    if gmap.sh_rest is None or camera_center is None:
        return (0.5 + 0.28209479177387814 * dc).clamp_min(0.0)
    rest = torch.as_tensor(gmap.sh_rest, device=device, dtype=dtype)
    dirs = torch.as_tensor(gmap.means, device=device, dtype=dtype) - torch.as_tensor(
        np.asarray(camera_center, dtype=np.float64), device=device, dtype=dtype)
    return (0.5 + eval_sh(torch.cat([dc[:, None], rest], 1), dirs)).clamp_min(0.0)


def render_gaussians(gmap, world_from_camera: np.ndarray, K: np.ndarray, width: int, height: int, *,
                     colors: torch.Tensor | np.ndarray | None = None, background=None, backend: Backend = "auto",
                     device="cpu", **kw) -> Render:
    """:func:`rasterize` of a :class:`~shared.gaussians.GaussianMap` seen by a camera with pose
    ``world_from_camera`` (4x4, optical). ``colors`` [N, D] overrides the SH colours (features)."""
    T = np.asarray(world_from_camera, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise RenderError("world_from_camera must be a finite 4x4 matrix")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise RenderError(f"K must be 3x3, got {K.shape}")
    means, quats, scales, opac = _gmap_tensors(gmap, device)
    if colors is None:
        col = gaussian_colors(gmap, T[:3, 3], device)
    else:
        col = torch.as_tensor(np.asarray(colors) if not isinstance(colors, torch.Tensor) else colors,
                              device=device, dtype=torch.float32)
        if col.ndim == 1:
            col = col[:, None]
    viewmat = torch.as_tensor(np.linalg.inv(T), device=device, dtype=torch.float32)
    Kt = torch.as_tensor(K, device=device, dtype=torch.float32)
    bg = None if background is None else torch.as_tensor(np.asarray(background, np.float32).reshape(-1), device=device)
    return rasterize(means, quats, scales, opac, col, viewmat, Kt, int(width), int(height),
                     background=bg, backend=backend, **kw)


def render_numpy(gmap, world_from_camera: np.ndarray, K: np.ndarray, width: int, height: int, *,
                 background=(0.0, 0.0, 0.0), min_alpha: float = 0.01, backend: Backend = "auto",
                 **kw) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Non-differentiable render of a GaussianMap for services.

    Returns ``(rgb, depth, alpha)``: rgb float32 (H, W, 3) in [0, 1] (composited over
    ``background``); depth float32 (H, W) expected camera-z depth in metres (accumulated / alpha),
    0 where alpha < ``min_alpha``; alpha float32 (H, W) in [0, 1]."""
    if len(gmap) == 0:
        bgc = np.broadcast_to(np.asarray(background, np.float32), (int(height), int(width), 3)).copy()
        z = np.zeros((int(height), int(width)), np.float32)
        return bgc, z, z.copy()
    with torch.no_grad():
        r = render_gaussians(gmap, world_from_camera, K, width, height, background=background, backend=backend, **kw)
        rgb = r.colors.clamp(0.0, 1.0).cpu().numpy().astype(np.float32)
        depth = r.expected_depth(min_alpha).cpu().numpy().astype(np.float32)
        alpha = r.alpha.cpu().numpy().astype(np.float32)
    return rgb, depth, alpha


# ----------------------------------------------------------------------------------------------
# per-pixel contributions (feature lifting)


@dataclass
class Contributions:
    """Which Gaussians contributed to which pixel with which compositing weight.

    Flat arrays of length M, sorted by pixel, front to back within a pixel:
      pixel_index int64[M]  = v * width + u
      gaussian_id int32[M]  = row of the GaussianMap (not ``gmap.ids``)
      weight      float32[M] = alpha_i * T_i, the same weights and cut-offs as the forward
                              (alpha >= 1/255, stop before T <= 1e-4); without a cap the
                              weights of a pixel sum to its rendered alpha.
    """

    pixel_index: np.ndarray
    gaussian_id: np.ndarray
    weight: np.ndarray
    width: int
    height: int
    num_gaussians: int

    def __len__(self) -> int:
        return int(self.weight.shape[0])

    def alpha(self) -> np.ndarray:
        """Sum of weights per pixel (H, W) float32."""
        a = np.bincount(self.pixel_index, weights=self.weight, minlength=self.width * self.height)
        return a.reshape(self.height, self.width).astype(np.float32)

    def accumulate(self, pixel_features: np.ndarray, nthreads: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """For features F (H, W, D) or (H*W, D) of this view: returns ``sum_wf`` (N, D) float64 =
        sum over pixels of weight * F(pixel) and ``sum_w`` (N,) float64 per Gaussian. Add these
        over views and divide (``sum_wf / (sum_w[:, None] + eps)``) for LUDVIG uplifting."""
        from . import _numba_kernels as nk
        from numba import get_num_threads

        F = np.asarray(pixel_features)
        if F.ndim == 3:
            if F.shape[:2] != (self.height, self.width):
                raise RenderError(f"features are {F.shape[:2]}, the contributions are for {(self.height, self.width)}")
            F = F.reshape(-1, F.shape[2])
        if F.ndim == 2 and F.shape[0] != self.width * self.height:
            raise RenderError(f"features have {F.shape[0]} rows, expected {self.width * self.height}")
        if F.ndim == 1:
            F = F.reshape(-1, 1)
        F = np.ascontiguousarray(F, dtype=np.float32)
        nt = int(nthreads or get_num_threads())
        with nk.KERNEL_LOCK:
            sw, swf = nk.accumulate_features(self.pixel_index, self.gaussian_id, self.weight, F,
                                             int(self.num_gaussians), max(1, nt))
        return swf, sw


def contributions(gmap, world_from_camera: np.ndarray, K: np.ndarray, width: int, height: int, *,
                  max_per_pixel: int = 0, near_plane: float = 0.01, far_plane: float = 1e10, eps2d: float = 0.3,
                  tile_size: int = 16) -> Contributions:
    """Per-pixel contribution lists of ``gmap`` seen from ``world_from_camera`` (4x4, optical)
    with intrinsics ``K`` (3x3) at ``width`` x ``height``. ``max_per_pixel`` > 0 keeps only the
    that many largest weights of each pixel (still front to back). numba on the CPU."""
    from . import _numba_kernels as nk

    T = np.asarray(world_from_camera, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise RenderError("world_from_camera must be a finite 4x4 matrix")
    width, height = int(width), int(height)
    n = len(gmap)
    empty = Contributions(np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros(0, np.float32), width, height, n)
    if n == 0:
        return empty
    with torch.no_grad():
        means, quats, scales, opac = _gmap_tensors(gmap)
        viewmat = torch.as_tensor(np.linalg.inv(T), dtype=torch.float32)
        Kt = torch.as_tensor(np.asarray(K, dtype=np.float64), dtype=torch.float32)
        _check(means, quats, scales, opac, means, viewmat, Kt, width, height)
        pr = _project_fn("numba", means.device)(means, quats, scales, opac, viewmat, Kt, width, height, near_plane,
                                                far_plane, eps2d)
        if pr.index.numel() == 0:
            return empty
        m2 = np.ascontiguousarray(pr.means2d.numpy(), np.float32)
        cn = np.ascontiguousarray(pr.conics.numpy(), np.float32)
        op = np.ascontiguousarray(opac.index_select(0, pr.index).numpy(), np.float32)
        ext = np.ascontiguousarray(pr.extent.numpy(), np.float32)
        order = np.argsort(pr.depths.numpy(), kind="stable").astype(np.int64)
        index = pr.index.numpy()
    tile_off, tile_g, prect = nk.build_tiles(m2, ext, order, width, height, tile_size)
    cap = int(max_per_pixel)
    with nk.KERNEL_LOCK:
        walk = (tile_off, tile_g, prect, m2, cn, op, width, height, tile_size, cap)
        counts = nk.contributions(*walk, np.empty(0, np.int64), np.empty(0, np.int32), np.empty(0, np.float32))
        offsets = np.zeros(width * height + 1, np.int64)
        np.cumsum(counts, out=offsets[1:])
        M = int(offsets[-1])
        gids = np.empty(M, np.int32)
        weights = np.empty(M, np.float32)
        nk.contributions(*walk, offsets, gids, weights)
    pix = np.repeat(np.arange(width * height, dtype=np.int64), counts)
    return Contributions(pix, index[gids].astype(np.int32), weights, width, height, n)


def limit_torch_threads(n: int = 1) -> None:
    """Use ``n`` torch threads (numba runs the heavy kernels; two busy-waiting thread pools on
    2 cores collapse, see the environment notes)."""
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
