"""Training data and the training loop of the scorer, on a tiny synthetic room.

The backbone here is a stand-in (per-cell colour statistics): these tests check the data plumbing and
that optimisation lowers the loss, not the quality of a real backbone (see test_scorer_home.py).
"""


import numpy as np
import pytest
import torch

from services.localization.backbone import image_patches
from services.localization.config import RayConfig, ScorerConfig, TrainConfig
from services.localization.mapdata import ray_source_from_map
from services.localization.rays import CameraView
from services.localization.scorer import build_scorer
from services.localization.train import (
    batch_loss, build_training_data, make_batch, train_scorer, zoom_crop,
)
from shared.encoders.base import PatchFeatures


class ColourCells:
    """Stand-in backbone: 8x8-pixel cells, tokens = mean and std of RGB and of its gradients."""

    def patch_features(self, rgb):
        H, W = rgb.shape[:2]
        c = 8
        h, w = H // c, W // c
        x = rgb[: h * c, : w * c].astype(np.float32) / 255.0
        gx = np.abs(np.diff(x, axis=1, append=x[:, -1:]))
        cells = np.concatenate([x, gx], axis=2).reshape(h, c, w, c, 6)
        tok = np.concatenate([cells.mean(axis=(1, 3)), cells.std(axis=(1, 3))], axis=2).reshape(h * w, 12)
        xs = np.arange(w) * c + (c - 1) / 2.0
        ys = np.arange(h) * c + (c - 1) / 2.0
        return PatchFeatures(tokens=tok + 1e-3, grid_hw=(h, w), xs=xs, ys=ys, image_hw=(H, W))


@pytest.fixture(scope="module")
def tiny(sr):
    room = sr.make_room(seed=0, step=0.1)
    frames = []
    for i, T in enumerate(sr.keyframe_poses(6)):
        rgb, depth, K = sr.render_view(room.gmap, T, 96, 72, 75.0)
        frames.append((rgb, depth, K, T, f"kf{i}"))
    cams = [CameraView(T, K, 96, 72, d) for _, d, K, T, _ in frames]
    src = ray_source_from_map(room.gmap, cams, RayConfig())
    return room, frames, src


def test_zoom_crop_keeps_the_camera_and_shifts_the_principal_point():
    rng = np.random.default_rng(0)
    rgb = np.zeros((60, 80, 3), np.uint8)
    depth = np.ones((60, 80), np.float32)
    K = np.array([[50.0, 0, 39.5], [0, 50.0, 29.5], [0, 0, 1]])
    T = np.eye(4)
    c_rgb, c_d, K2, T2, name = zoom_crop(rgb, depth, K, T, "kf/crop0", rng, (0.5, 0.5))
    assert c_rgb.shape == (30, 40, 3) and c_d.shape == (30, 40)
    assert K2[0, 0] == K[0, 0] and np.array_equal(T2, T)
    # the world point on the optical axis lands where the crop's principal point says
    assert 0 <= K2[0, 2] <= 39.5 and 0 <= K2[1, 2] <= 29.5


def test_training_data_has_crops_folds_and_lifted_features(tiny):
    room, frames, src = tiny
    cfg = TrainConfig(crops_per_keyframe=1)
    data, pca = build_training_data(src, frames, lambda rgb, K: image_patches(ColourCells(), rgb, K, 96), cfg,
                                    feature_dim=8)
    assert len(data.views) == 12 and sum("/crop" in v.name for v in data.views) == 6
    assert pca[1].shape == (8, 12)
    seen = np.unique(np.concatenate([v.visible for v in data.views]))
    gf = data.gaussian_features
    assert gf.shape == (len(src), 8)
    assert np.allclose(np.linalg.norm(gf[seen], axis=1), 1.0, atol=1e-4)
    # held-out lifting: two folds, each view of a keyframe in the same fold as its crop
    assert data.fold_features is not None and len(data.fold_features) == 2
    fold = {v.name: f for v, f in zip(data.views, data.view_fold)}
    assert all(fold[f"kf{i}"] == fold[f"kf{i}/crop0"] for i in range(6))


def test_optimisation_lowers_the_loss_on_a_fixed_batch(tiny):
    room, frames, src = tiny
    torch.manual_seed(0)
    cfg = TrainConfig(crops_per_keyframe=0, rays_per_step=1024, images_per_step=2, iterations=200, time_budget_s=1e4,
                      holdout_lifting=False, patches_per_view=None, lr=3e-3)
    data, pca = build_training_data(src, frames, lambda rgb, K: image_patches(ColourCells(), rgb, K, 96), cfg,
                                    feature_dim=8)
    # the 6DGS inputs (origin, direction, bearing): with them the network can fit its training views
    scfg = ScorerConfig(feature_dim=8, hidden=32, dim=32, ray_origin=True, ray_direction=True, query_bearing=True)
    net = build_scorer(scfg, 12)
    net.set_token_pca(*pca)
    net.set_scene(data.centre, data.scale)
    batch = make_batch(data, [0, 3], np.random.default_rng(1), cfg, RayConfig())
    with torch.no_grad():
        _, before = batch_loss(net, batch, data, cfg)
    stats = train_scorer(net, [data], cfg, RayConfig(), progress=False)
    with torch.no_grad():
        _, after = batch_loss(net, batch, data, cfg)
    assert stats.steps == 200 and stats.stopped_by == "iterations"
    # the learnable part of the patch cross-entropy (its excess over the targets' entropy) and the
    # 6DGS MSE both go down
    assert after["patch_kl"] < 0.9 * before["patch_kl"]
    assert after["mse"] < before["mse"]


def test_a_stop_request_ends_encoding_and_training_at_the_next_image_or_step(tiny):
    from services.localization.errors import TrainingStopped

    room, frames, src = tiny
    cfg = TrainConfig(crops_per_keyframe=0, rays_per_step=256, images_per_step=2, iterations=50, time_budget_s=1e4,
                      holdout_lifting=False, patches_per_view=None)
    encoded = []

    def patch_fn(rgb, K):
        encoded.append(1)
        return image_patches(ColourCells(), rgb, K, 96)

    with pytest.raises(TrainingStopped, match="encoding image 2"):
        build_training_data(src, frames, patch_fn, cfg, feature_dim=8, should_stop=lambda: len(encoded) >= 2)
    assert len(encoded) == 2  # not every keyframe: the stop came before the third
    data, pca = build_training_data(src, frames, patch_fn, cfg, feature_dim=8)
    net = build_scorer(ScorerConfig(feature_dim=8, hidden=16, dim=16), 12)
    net.set_token_pca(*pca)
    net.set_scene(data.centre, data.scale)
    steps = []
    with pytest.raises(TrainingStopped, match="step 3"):
        train_scorer(net, [data], cfg, RayConfig(), progress=False, callback=None,
                     should_stop=lambda: (steps.append(1), len(steps) > 3)[1])
    assert not net.training  # left in eval mode as after a normal end
