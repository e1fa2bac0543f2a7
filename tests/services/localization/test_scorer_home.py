"""On a small generated home, the trained scorer picks the right one of two same-class objects, and its
attention gives a usable goal pose (PnP on the patch correspondences).

The home (simulator seed 6, 2 rooms, 30 m^2) holds three chairs in one room: a lounge armchair and two
dining chairs; the test takes the armchair and the better observed dining chair (same class, different
shape and colour, 2.5 m apart). Region selection weighs the patches toward the image centre
(``RayConfig.region_centre_sigma``; plain sums over patches picked right 4 of 6 such goals in a probe). Goal images are the simulator's
IIN goal views of each chair (0.5-2 m away, HFOV 60-120 deg): viewpoints no survey frame took.
Training is capped at 150 steps (about a minute on 2 free cores).
"""

from __future__ import annotations


import numpy as np
import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def trained_home(simhome):
    import torch

    from services.localization.backbone import image_patches, make_patch_backbone
    from services.localization.config import RayConfig, ScorerConfig, TrainConfig
    from services.localization.mapdata import ray_source_from_map
    from services.localization.rays import CameraView
    from services.localization.scorer import build_scorer
    from services.localization.train import build_training_data, train_scorer
    from shared.encoders.config import EncoderSettings
    from shared.encoders.factory import load_encoder

    torch.set_num_threads(2)
    home = simhome.build_sim_home(seed=int(__import__("os").environ.get("GSM_TEST_HOME_SEED", "6")), every=3)
    pair = simhome.same_class_pair(home, "chair")
    assert len(pair) == 2, pair
    scfg = ScorerConfig()
    bb, _ = make_patch_backbone(load_encoder(EncoderSettings(), "patch"), scfg.patch_blocks)
    cams = [CameraView(T, K, rgb.shape[1], rgb.shape[0], d) for rgb, d, K, T, _ in home.keyframes]
    src = ray_source_from_map(home.gmap, cams, RayConfig())
    tcfg = TrainConfig(iterations=150, time_budget_s=90.0, pretrained=None)
    data, pca = build_training_data(src, home.keyframes, lambda rgb, K: image_patches(bb, rgb, K, scfg.keyframe_long_side),
                                    tcfg, feature_dim=scfg.feature_dim)
    net = build_scorer(scfg, pca[0].shape[0])
    net.set_token_pca(*pca)
    net.set_scene(data.centre, data.scale)
    stats = train_scorer(net, [data], tcfg, RayConfig(), progress=False)
    return home, pair, src, data, net, bb, stats


def _queries(net, bb, rgb, K, long_side):
    import torch

    from services.localization.backbone import image_patches

    p = image_patches(bb, rgb, K, long_side)
    f = torch.from_numpy(net.project_tokens_np(p.tokens))[None]
    return p, net.encode_image(f, torch.from_numpy(p.bearings)[None], torch.from_numpy(p.colours)[None])


def test_trained_scorer_picks_the_right_chair_and_poses_the_goal(simhome, trained_home):
    from services.localization import pose as P
    from services.localization.config import RayConfig, ScorerConfig
    from services.localization.rays import sample_rays

    home, pair, src, data, net, bb, stats = trained_home
    assert stats.steps >= 20
    regions = [np.flatnonzero(home.instance == i) for i in pair]
    side = ScorerConfig().goal_long_side
    rng = np.random.default_rng(0)
    picks, pos_err = [], []
    for k, oid in enumerate(pair):
        for rgb, K, T in simhome.goal_images(home, oid, 4, seed=k, size=512):
            p, q = _queries(net, bb, rgb, K, side)
            w = P.centre_weights(p.bearings, RayConfig().region_centre_sigma)
            scores, shares = P.region_scores(net, q, src, regions, RayConfig().sparse_rays_per_region, rng,
                                             data.gaussian_features, patch_weights=w)
            picks.append(int(np.argmax(scores)) == k)
            # fine pose from the winner's surroundings
            r = regions[int(np.argmax(scores))]
            lo, hi = home.gmap.means[r].min(0) - 0.75, home.gmap.means[r].max(0) + 0.75
            pool = np.flatnonzero(np.all((home.gmap.means >= lo) & (home.gmap.means <= hi), axis=1) & src.valid)
            dense = sample_rays(src, rng.choice(pool, 8192), 1, rng)
            sd = P.score_rays(net, q, dense, data.gaussian_features, keep_attention=True)
            try:
                Te, _ = P.pnp_from_attention(sd, p.pixels, K, cell_px=float(np.median(np.diff(p.xs))))
                pos_err.append(float(np.linalg.norm(Te[:3, 3] - T[:3, 3])))
            except Exception:  # noqa: BLE001 - a failed solve counts as a large error
                pos_err.append(np.inf)
    print(f"picks {picks}, goal camera position errors (m) {np.round(pos_err, 2).tolist()}, {stats.steps} steps "
          f"in {stats.seconds:.1f} s")
    assert len(picks) == 8
    # 7 of 8 right (chance would do that 3.5 % of the time)
    assert sum(picks) >= 7, picks
    # the goal camera is found to well under the 1 m success radius for most goals
    assert np.median(pos_err) < 0.6, pos_err
