"""The numba projection against the torch one (the reference): same visible set, same outputs,
same gradients w.r.t. means, raw quats and scales."""

import numpy as np
import pytest
import torch

from shared.render import project
from shared.render.numba_project import project_numba

K = torch.tensor([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]], dtype=torch.float64)
W, H = 64, 48


def gaussians(n=400, seed=0, flat=True):
    g = torch.Generator().manual_seed(seed)
    # a wide spread: many inside the image, some beyond the 1.3x field-of-view clamp, some behind
    means = torch.randn(n, 3, generator=g, dtype=torch.float64) * torch.tensor([1.5, 1.0, 1.2], dtype=torch.float64)
    means[:, 2] += 2.0
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64) * 2.0  # not unit
    scales = torch.rand(n, 3, generator=g, dtype=torch.float64) * 0.15 + 0.01
    if flat:
        scales[: n // 2, 2] *= 0.1  # flat splats: the plane depth slope is active
    op = torch.rand(n, generator=g, dtype=torch.float64) * 0.95 + 0.004
    return means, quats, scales, op


def _view(seed):
    a = 0.3 * seed
    c, s = np.cos(a), np.sin(a)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = [0.1 * seed, -0.05, 0.2]
    return torch.tensor(T)


@pytest.mark.parametrize("depth_mode", ["plane", "center"])
@pytest.mark.parametrize("seed", [0, 1])
def test_numba_projection_matches_torch(depth_mode, seed):
    vm = _view(seed)
    rng = torch.Generator().manual_seed(10 + seed)
    outs = []
    for fn in (project, project_numba):
        params = [t.clone().requires_grad_(i < 3) for i, t in enumerate(gaussians(seed=seed))]
        pr = fn(*params, vm, K, W, H, depth_mode=depth_mode)
        outs.append((pr, params))
    (pa, qa), (pb, qb) = outs
    assert torch.equal(pa.index, pb.index)
    n_vis = pa.index.numel()
    assert 50 < n_vis < 400  # some culled, many kept
    for k in ("means2d", "conics", "depths", "depth_grad", "cov2d", "extent"):
        torch.testing.assert_close(getattr(pb, k).detach(), getattr(pa, k).detach(), atol=1e-7, rtol=1e-7, msg=k)
    if depth_mode == "plane":
        assert float(pa.depth_grad.detach().abs().max()) > 1e-3  # the slope is exercised
    ws = [torch.randn(n_vis, *s, generator=rng, dtype=torch.float64) for s in ((2,), (3,), (), (2,))]
    for pr, params in outs:
        loss = sum((getattr(pr, k) * w).sum() for k, w in zip(("means2d", "conics", "depths", "depth_grad"), ws))
        loss.backward()
    for name, a, b in zip(("means", "quats", "scales"), qb[:3], qa[:3]):
        assert float(b.grad.abs().max()) > 0, name
        torch.testing.assert_close(a.grad, b.grad, atol=1e-8 * float(b.grad.abs().max()), rtol=1e-6, msg=name)


def test_numba_projection_float32_and_no_grad():
    means, quats, scales, op = [t.float() for t in gaussians(seed=2)]
    vm, Kf = _view(2).float(), K.float()
    with torch.no_grad():
        a = project(means, quats, scales, op, vm, Kf, W, H)
        b = project_numba(means, quats, scales, op, vm, Kf, W, H)
    assert b.means2d.dtype == torch.float32 and not b.means2d.requires_grad
    # float64 inside vs torch's float32: a borderline Gaussian may flip; the rest agree closely
    common, ia, ib = np.intersect1d(a.index.numpy(), b.index.numpy(), return_indices=True)
    assert len(common) >= 0.99 * max(a.index.numel(), b.index.numel())
    torch.testing.assert_close(b.means2d[ib], a.means2d[ia], atol=1e-3, rtol=1e-4)
    torch.testing.assert_close(b.conics[ib], a.conics[ia], atol=1e-4, rtol=1e-3)
    with pytest.raises(ValueError, match="depth_mode"):
        project_numba(means, quats, scales, op, vm, Kf, W, H, depth_mode="bogus")
