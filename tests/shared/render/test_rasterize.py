import numpy as np
import pytest
import torch

from shared.gaussians import GaussianMap
from shared.render import RenderError, contributions, rasterize, render_numpy

K_SMALL = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])
W, H = 32, 24


def scene(n=120, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * torch.tensor([0.6, 0.45, 0.3]) + torch.tensor([0, 0, 2.5])
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.08 + 0.02
    op = torch.rand(n, generator=g) * 0.9 + 0.05
    col = torch.rand(n, 3, generator=g)
    return [t.to(dtype) for t in (means, quats, scales, op, col)]


def loss_of(r, seed=1):
    g = torch.Generator().manual_seed(seed)
    wc = torch.rand(r.colors.shape, generator=g).to(r.colors)
    wd = torch.rand(r.alpha.shape, generator=g).to(r.colors)
    wa = torch.rand(r.alpha.shape, generator=g).to(r.colors)
    return (r.colors * wc).sum() + (r.depth * wd).sum() + (r.alpha * wa).sum()


def render(params, backend, dtype=torch.float32, bg=(0.1, 0.2, 0.3), **kw):
    return rasterize(*params, torch.eye(4, dtype=dtype), K_SMALL.to(dtype), W, H, backend=backend,
                     background=torch.tensor(bg, dtype=dtype), **kw)


def test_numba_matches_torch_reference_forward_and_backward():
    ref = [p.clone().requires_grad_() for p in scene()]
    nb = [p.clone().requires_grad_() for p in scene()]
    rt, rn = render(ref, "torch"), render(nb, "numba")
    assert rn.backend == "numba" and rt.backend == "torch"
    assert 0.2 < float(rt.alpha.mean()) < 0.95  # a non-trivial image
    torch.testing.assert_close(rn.colors, rt.colors, atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(rn.depth, rt.depth, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(rn.alpha, rt.alpha, atol=2e-5, rtol=1e-4)
    loss_of(rt).backward()
    loss_of(rn).backward()
    for name, a, b in zip(["means", "quats", "scales", "opacities", "colors"], nb, ref):
        scale = b.grad.abs().max()
        assert scale > 0, name
        assert (a.grad - b.grad).abs().max() <= 1e-4 * scale, name


def test_reference_gradients_match_finite_differences():
    params = [p.detach().clone() for p in scene(n=6, seed=3, dtype=torch.float64)]
    params[2] = params[2] * 3  # larger splats on the tiny image
    leaf = [p.clone().requires_grad_() for p in params]
    loss_of(render(leaf, "torch", torch.float64)).backward()
    rng = np.random.default_rng(0)
    eps = 1e-6
    for pi, p in enumerate(params):
        for _ in range(4):
            idx = tuple(int(rng.integers(0, s)) for s in p.shape)
            plus = [q.clone() for q in params]
            minus = [q.clone() for q in params]
            plus[pi][idx] += eps
            minus[pi][idx] -= eps
            fd = (loss_of(render(plus, "torch", torch.float64)) - loss_of(render(minus, "torch", torch.float64))) / (2 * eps)
            an = leaf[pi].grad[idx]
            assert abs(float(fd) - float(an)) <= 1e-4 * max(1.0, abs(float(fd))), (pi, idx, float(fd), float(an))


def test_numba_gradients_match_finite_differences():
    # The loss is piecewise smooth: it jumps where a pixel crosses the alpha >= 1/255 cut-off, the
    # T <= 1e-4 stop or a depth reordering (analytic gradients ignore the jumps, as in every
    # splatting renderer). float32 needs steps large enough to cross some, so this case avoids
    # them: distinct depths, splats whose cut-off ellipse covers the image, opacity <= 0.6.
    params = [p.detach().clone() for p in scene(n=8, seed=5)]
    params[0][:, 2] = torch.linspace(2.0, 3.4, 8)
    params[0][:, :2] *= 0.3
    params[2] = params[2] * 2 + 0.4
    params[3] = params[3] * 0.6
    leaf = [p.clone().requires_grad_() for p in params]

    def loss64(ps):
        r = render(ps, "numba")
        g = torch.Generator().manual_seed(1)
        wc = torch.rand(r.colors.shape, generator=g).double()
        wd = torch.rand(r.alpha.shape, generator=g).double()
        wa = torch.rand(r.alpha.shape, generator=g).double()
        return (r.colors.double() * wc).sum() + (r.depth.double() * wd).sum() + (r.alpha.double() * wa).sum()

    r = render(leaf, "numba")
    g = torch.Generator().manual_seed(1)
    wc = torch.rand(r.colors.shape, generator=g)
    wd = torch.rand(r.alpha.shape, generator=g)
    wa = torch.rand(r.alpha.shape, generator=g)
    ((r.colors * wc).sum() + (r.depth * wd).sum() + (r.alpha * wa).sum()).backward()
    eps = {0: 2e-4, 1: 2e-4, 2: 5e-5, 3: 2e-4, 4: 2e-4}
    checked = 0
    for pi, p in enumerate(params):
        grad = leaf[pi].grad.reshape(-1)
        for j in torch.argsort(grad.abs(), descending=True)[:3].tolist():
            idx = np.unravel_index(j, p.shape)
            plus = [q.clone() for q in params]
            minus = [q.clone() for q in params]
            plus[pi][idx] += eps[pi]
            minus[pi][idx] -= eps[pi]
            fd = (loss64(plus) - loss64(minus)) / (2 * eps[pi])
            assert abs(float(fd) - float(grad[j])) <= 0.03 * abs(float(grad[j])) + 0.05, (pi, idx, float(fd), float(grad[j]))
            checked += 1
    assert checked == 15


def test_plane_depth_and_feature_channels():
    # a fronto-parallel plane of overlapping opaque splats at z = 2 renders depth 2 and its colour
    u, v = np.meshgrid(np.linspace(-1.2, 1.2, 40), np.linspace(-1.0, 1.0, 34))
    n = u.size
    means = torch.tensor(np.c_[u.ravel(), v.ravel(), np.full(n, 2.0)], dtype=torch.float32)
    quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1)
    scales = torch.full((n, 3), 0.05)
    op = torch.full((n,), 0.95)
    feats = torch.tensor([[0.2, 0.4, 0.6, 5.0, -1.0]]).repeat(n, 1)
    r = rasterize(means, quats, scales, op, feats, torch.eye(4), K_SMALL, W, H)
    assert r.colors.shape == (H, W, 5)
    assert float(r.alpha.min()) > 0.99
    torch.testing.assert_close(r.expected_depth(), torch.full((H, W), 2.0), atol=1e-4, rtol=0)
    torch.testing.assert_close(r.colors / r.alpha[..., None], feats[:1].expand(H, W, 5).reshape(H, W, 5),
                               atol=1e-4, rtol=1e-4)


def test_behind_camera_empty_and_bad_args():
    p = scene(n=10)
    p[0] = p[0] * torch.tensor([1, 1, -1.0])  # all behind the camera
    r = render([q.clone().requires_grad_() for q in p], "numba")
    assert float(r.alpha.max()) == 0.0
    torch.testing.assert_close(r.colors, torch.tensor([0.1, 0.2, 0.3]).expand(H, W, 3))
    with pytest.raises(RenderError, match="quats"):
        rasterize(p[0], p[1][:, :3], p[2], p[3], p[4], torch.eye(4), K_SMALL, W, H)
    with pytest.raises(RenderError, match="viewmat"):
        rasterize(*p, torch.eye(3), K_SMALL, W, H)
    with pytest.raises(RenderError, match="backend"):
        rasterize(*p, torch.eye(4), K_SMALL, W, H, backend="vulkan")


def gmap_from(params):
    means, quats, scales, op, col = [t.detach().numpy() for t in params]
    return GaussianMap.from_activated(means, col, scales, op, quats_wxyz=quats)


def test_contributions_recomposite_the_render():
    params = scene(n=150, seed=2)
    g = gmap_from(params)
    T = np.eye(4)
    rgb, depth, alpha = render_numpy(g, T, K_SMALL.numpy(), W, H, background=(0, 0, 0))
    c = contributions(g, T, K_SMALL.numpy(), W, H)
    assert c.pixel_index.dtype == np.int64 and c.gaussian_id.dtype == np.int32 and c.weight.dtype == np.float32
    assert np.all(np.diff(c.pixel_index) >= 0)
    assert np.all(c.weight >= 1 / 255 * 1e-4 * 0.99) and np.all(c.weight <= 0.99)
    np.testing.assert_allclose(c.alpha(), alpha, atol=1e-5)
    cols = g.colors()
    swf, sw = c.accumulate(np.ones((H, W, 1), np.float32))
    np.testing.assert_allclose(sw, np.bincount(c.gaussian_id, weights=c.weight, minlength=len(g)), rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(swf[:, 0], sw, rtol=1e-6)
    img = np.zeros((H * W, 3))
    np.add.at(img, c.pixel_index, c.weight[:, None] * cols[c.gaussian_id])
    np.testing.assert_allclose(img.reshape(H, W, 3), rgb, atol=2e-5)
    capped = contributions(g, T, K_SMALL.numpy(), W, H, max_per_pixel=2)
    per_pixel = np.bincount(capped.pixel_index, minlength=W * H)
    full_pp = np.bincount(c.pixel_index, minlength=W * H)
    assert per_pixel.max() <= 2 and np.array_equal(per_pixel, np.minimum(full_pp, 2))
    # the cap keeps each pixel's largest weights
    p = int(np.argmax(full_pp))
    top = np.sort(c.weight[c.pixel_index == p])[-2:]
    np.testing.assert_allclose(np.sort(capped.weight[capped.pixel_index == p]), top)


def test_render_numpy_ids_unaffected_by_culling():
    params = scene(n=60, seed=4)
    params[0][:30, 2] = -1.0  # half behind the camera
    g = gmap_from(params)
    c = contributions(g, np.eye(4), K_SMALL.numpy(), W, H)
    assert c.gaussian_id.min() >= 30


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_gsplat_agrees_with_numba():
    pytest.importorskip("gsplat")
    params = scene(n=400, seed=6)
    rn = render(params, "numba", depth_mode="center")  # gsplat composites the centre depth
    rg = render([p.cuda() for p in params], "auto")
    assert rg.backend == "gsplat"
    diff = (rg.colors.cpu() - rn.colors).abs()
    mse = float((diff ** 2).mean())
    assert 10 * np.log10(1.0 / max(mse, 1e-12)) > 35.0, mse
    assert float((rg.alpha.cpu() - rn.alpha).abs().mean()) < 0.01
    ok = rn.alpha > 0.5
    ed_n = rn.depth[ok] / rn.alpha[ok]
    ed_g = rg.depth.cpu()[ok] / rg.alpha.cpu()[ok]
    assert float((ed_n - ed_g).abs().median()) < 0.01
    # gradients flow on the CUDA path
    leaf = [p.cuda().requires_grad_() for p in params]
    loss_of(render(leaf, "gsplat")).backward()
    assert all(torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0 for p in leaf)


def test_plane_depth_mode_removes_the_oblique_bias():
    # flat splats on a plane tilted 60 degrees away from the camera
    u, v = np.meshgrid(np.linspace(-1.5, 1.5, 60), np.linspace(-1.5, 1.5, 60))
    tilt = np.radians(60)
    pts = np.c_[u.ravel(), v.ravel() * np.cos(tilt), 3.0 + v.ravel() * np.sin(tilt)]
    n = len(pts)
    # local z axis -> plane normal (0, -sin, cos): a rotation about x by the tilt
    a = tilt
    q = np.tile([np.cos(a / 2), np.sin(a / 2), 0, 0], (n, 1))
    from shared.gaussians import quat_wxyz_to_rotmat
    nrm = quat_wxyz_to_rotmat(q[0])[:, 2]
    np.testing.assert_allclose(nrm, [0, -np.sin(tilt), np.cos(tilt)], atol=1e-9)
    args = [torch.tensor(pts, dtype=torch.float32), torch.tensor(q, dtype=torch.float32),
            torch.tensor([[0.04, 0.04, 0.004]]).repeat(n, 1), torch.full((n,), 0.8), torch.rand(n, 3)]
    K = torch.tensor([[40.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]])
    uu, vv = np.meshgrid(np.arange(64), np.arange(48))
    ray = np.stack([(uu - 31.5) / 40, (vv - 23.5) / 40, np.ones_like(uu, float)], -1)
    n_true = np.array([0, -np.sin(tilt), np.cos(tilt)])
    true = 3.0 * n_true[2] / (ray @ n_true)
    errs = {}
    for be in ("numba", "torch"):
        for mode in ("plane", "center"):
            r = rasterize(*args, torch.eye(4), K, 64, 48, depth_mode=mode, backend=be)
            ok = (r.alpha > 0.9).numpy()
            errs[be, mode] = float(np.abs(r.expected_depth().numpy() - true)[ok].mean())
    # what remains is the affine (first-order) approximation of the plane over each splat
    assert errs["numba", "plane"] < 0.006 and errs["torch", "plane"] < 0.006
    assert errs["numba", "center"] > 3 * errs["numba", "plane"]
