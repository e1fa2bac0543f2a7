import numpy as np
import torch

from services.mapping.config import OptimConfig, SeedingConfig
from services.mapping.optimize import SubmapModel, prepare_target, psnr, ssim
from services.mapping.seeding import seed_gaussians


def test_short_optimisation_lowers_the_loss(small_frames):
    f = small_frames[0]
    g = seed_gaussians(f.rgb, f.depth, f.K, f.world_from_camera, SeedingConfig())
    # perturb colours and positions: the optimiser must pull them back
    rng = np.random.default_rng(0)
    g.sh_dc += rng.normal(0, 0.5, g.sh_dc.shape).astype(np.float32)
    g.means += rng.normal(0, 0.01, g.means.shape).astype(np.float32)
    m = SubmapModel(OptimConfig(), SeedingConfig())
    m.add(g)
    t = prepare_target(0, f.rgb, f.depth, f.K, f.world_from_camera, 320)
    m.targets.append(t)
    l0, info0 = m.loss(t)
    m.optimise(25, newest=t)
    l1, info1 = m.loss(t)
    assert float(l1) < 0.8 * float(l0), (float(l0), float(l1))
    assert info1["l1"] < info0["l1"] and info1["depth_l1"] < info0["depth_l1"]


def test_add_and_prune_keep_adam_state(small_frames):
    f = small_frames[0]
    g = seed_gaussians(f.rgb, f.depth, f.K, f.world_from_camera, SeedingConfig())
    m = SubmapModel(OptimConfig(), SeedingConfig())
    m.add(g.subset(slice(0, 200)))
    t = prepare_target(0, f.rgb, f.depth, f.K, f.world_from_camera, 320)
    m.step(t)
    st = m.opt.state[m.params["means"]]["exp_avg"].clone()
    m.add(g.subset(slice(200, 300)))
    assert len(m) == 300 and m.opt.state[m.params["means"]]["exp_avg"].shape == (300, 3)
    torch.testing.assert_close(m.opt.state[m.params["means"]]["exp_avg"][:200], st)
    with torch.no_grad():
        m.params["opacity_logits"][:50] = -10.0
    removed = m.prune()
    assert removed >= 50 and len(m) == 300 - removed and len(m.ids) == len(m)
    m.step(t)  # still steps after the swap
    assert np.array_equal(m.to_gaussian_map().ids, m.ids)


def test_ssim_psnr_and_downscale(small_frames):
    x = torch.rand(20, 24, 3)
    assert abs(float(ssim(x, x)) - 1.0) < 1e-5
    assert float(ssim(x, torch.rand(20, 24, 3))) < 0.5
    assert psnr(np.zeros((4, 4)), np.full((4, 4), 0.1)) == 20.0
    f = small_frames[0]
    t = prepare_target(0, f.rgb, f.depth, f.K, f.world_from_camera, 32)
    assert (t.width, t.height) == (32, 24)
    assert abs(float(t.K[0, 2]) - ((f.K[0, 2] + 0.5) / 2 - 0.5)) < 1e-5


def test_empty_submap_is_harmless(small_frames):
    m = SubmapModel(OptimConfig(), SeedingConfig())
    f = small_frames[0]
    m.targets.append(prepare_target(0, f.rgb, f.depth, f.K, f.world_from_camera, 320))
    assert m.prune() == 0 and m.optimise(3) == 0 and len(m.to_gaussian_map()) == 0
    assert m.keep(np.zeros(0, bool)) == 0


def test_steps_go_to_the_keyframes_that_render_worst(small_frames):
    """pick(): keyframes not stepped yet first count as the worst, then the draw follows the
    latest loss (a keyframe with 20x the loss gets ~20x the steps); uniform when switched off."""
    f = small_frames[0]
    m = SubmapModel(OptimConfig(current_keyframe_prob=0.0), SeedingConfig())
    ts = [prepare_target(i, f.rgb, f.depth, f.K, f.world_from_camera, 320) for i in range(3)]
    m.targets.extend(ts)
    ts[0].last_loss, ts[1].last_loss = 0.01, 0.2
    counts = np.zeros(3)
    for _ in range(2000):
        counts[m.pick(None).kf_id] += 1
    # unseen keyframe 2 counts as the worst seen (0.2)
    assert counts[1] > 10 * counts[0] and counts[2] > 10 * counts[0]
    assert 0.7 < counts[1] / counts[2] < 1.4
    m.cfg = OptimConfig(current_keyframe_prob=0.0, loss_weighted=False)
    counts[:] = 0
    for _ in range(3000):
        counts[m.pick(None).kf_id] += 1
    assert counts.min() > 850
    # the newest one with probability current_keyframe_prob
    m.cfg = OptimConfig(current_keyframe_prob=0.5)
    hits = sum(m.pick(ts[0]) is ts[0] for _ in range(2000))
    assert 0.45 * 2000 < hits < 0.6 * 2000  # 0.5 + 0.5 x (0.01 / 0.41)


def test_scales_are_capped_after_every_step(small_frames):
    f = small_frames[0]
    g = seed_gaussians(f.rgb, f.depth, f.K, f.world_from_camera, SeedingConfig())
    g.log_scales[:10] = np.log(0.5)  # grown into floaters
    t = prepare_target(0, f.rgb, f.depth, f.K, f.world_from_camera, 320)
    for cap, expect_max in ((0.15, 0.15), (None, 0.45)):
        m = SubmapModel(OptimConfig(max_scale_m=cap), SeedingConfig())
        m.add(g)
        m.targets.append(t)
        m.optimise(2, newest=t)
        smax = float(torch.exp(m.params["log_scales"]).max())
        assert (smax <= expect_max * (1 + 1e-5)) if cap else (smax > expect_max), (cap, smax)
