"""Differentiable Gaussian splatting renderer of colour, depth and alpha.

One call, chosen by device (:func:`rasterize`, gsplat-style arguments, every shape documented
there): numba CPU kernels (tile-parallel forward, analytic backward, a torch.autograd.Function)
on CPU tensors; gsplat's CUDA rasteriser on CUDA tensors when gsplat is installed; a pure-torch
reference (``backend="torch"``, the test oracle) anywhere. The EWA projection in front of the
numba rasteriser is numba too on CPU tensors (``numba_project``: forward and analytic backward,
tested against the torch ``project``; ``GSM_RENDER_PROJECTION=torch`` selects the torch one).

Conventions: world REP-103 metres; ``viewmat`` = camera_from_world, optical (OpenCV) camera;
K 3x3 with pixel (u, v) centred at (u, v); quaternions w x y z; scales/opacities activated.

Also:
  * :func:`render_gaussians` / :func:`render_numpy`: a :class:`~shared.gaussians.GaussianMap` from
    a ``world_from_camera`` pose (numpy in, numpy out for services);
  * :func:`contributions`: per-pixel (pixel_index, gaussian_id, weight = alpha*T) flat arrays with
    the forward's own cut-offs, and :meth:`Contributions.accumulate` for LUDVIG feature lifting.

Threads: the numba kernels use numba's pool (``NUMBA_NUM_THREADS``); call
:func:`limit_torch_threads` (1) in processes that run many small torch ops beside them, or set
``OMP_WAIT_POLICY=PASSIVE``. Compiled kernels are cached in ``$NUMBA_CACHE_DIR`` (default
``~/.cache/gauscoremap/numba``).
"""

from .api import (
    Contributions,
    Render,
    RenderError,
    contributions,
    gaussian_colors,
    limit_torch_threads,
    rasterize,
    render_gaussians,
    render_numpy,
    resolve_backend,
)
from ._project import ALPHA_MAX, ALPHA_MIN, T_MIN, project
from .sh import eval_sh

__all__ = [
    "ALPHA_MAX", "ALPHA_MIN", "T_MIN", "Contributions", "Render", "RenderError", "contributions", "eval_sh",
    "gaussian_colors", "limit_torch_threads", "project", "rasterize", "render_gaussians", "render_numpy",
    "resolve_backend",
]
