"""The map's trained ray/image scorer as the stages use it: the goal image's queries, rays drawn from
sets of Gaussians, their encoded keys (cached per map version where they do not depend on the goal),
the generators that make a region's pose depend on the region alone."""

from __future__ import annotations

import json
import zlib

import numpy as np
import torch

from services.localization.config import LocalizationSettings
from services.localization.errors import NotTrainedError
from services.localization.interface import Timer
from services.localization.pose import GaussianKeys, encode_keys, patch_points, region_ray_sets
from services.localization.rays import RaySet, sample_rays


class RayScoring:
    """The scorer of map ``ctx`` (:class:`~services.localization.mapstate.MapContext`) with its
    fine-tuned weights (``finetuned``) or those before the fine-tuning (the ``no_finetune`` ablation)."""

    def __init__(self, ctx, backbone, settings: LocalizationSettings, finetuned: bool = True):
        self.ctx, self.backbone, self.settings, self.finetuned = ctx, backbone, settings, bool(finetuned)

    def net(self):
        """The scorer network; :class:`NotTrainedError` when it was trained with another backbone."""
        trained = self.ctx.trained
        if self.backbone.identity != trained.backbone and trained.backbone:
            raise NotTrainedError(f"the map's scorer was trained with backbone {trained.backbone}, this service "
                                  f"runs {self.backbone.identity}: retrain (gsm map train)")
        return trained.net(finetuned=self.finetuned)

    @property
    def gaussian_features(self):
        return self.ctx.trained.gaussian_features

    def goal_patches(self, timer: Timer, net, rgb: np.ndarray, K: np.ndarray, compute: dict):
        """The goal image's patch tokens (``backbone.Patches``) and the scorer's queries of them."""
        with timer.stage("patches"):
            patches = self.backbone.patches(rgb, K, self.settings.scorer.goal_long_side)
            feats = net.project_tokens_np(patches.tokens)
            q = net.encode_image(torch.from_numpy(feats[None]), torch.from_numpy(patches.bearings[None]),
                                 torch.from_numpy(np.asarray(patches.colours, np.float32)[None]))
        compute["patches"] = int(patches.num_patches)
        return patches, q

    def rays_per_gaussian(self) -> int:
        """Rays per Gaussian at inference (``RayConfig.infer_rays_per_gaussian``; None: 1 for PnP, 4 for rays)."""
        rc = self.settings.rays
        if rc.infer_rays_per_gaussian is not None:
            return int(rc.infer_rays_per_gaussian)
        return 1 if rc.pose_solver == "pnp" else 4

    def sample(self, ids: np.ndarray, n_rays: int, rng: np.random.Generator) -> RaySet:
        """About ``n_rays`` rays from the valid Gaussians among ``ids`` (drawn with replacement when fewer)."""
        src = self.ctx.ray_source()
        ids = np.asarray(ids, np.int64)
        ids = ids[src.valid[ids]]
        if ids.size == 0:
            return RaySet.empty()
        rpg = self.rays_per_gaussian()
        n_g = max(1, n_rays // rpg)
        pick = rng.choice(ids, size=n_g, replace=ids.size < n_g)
        return sample_rays(src, pick, rpg, rng, max_offset=self.settings.rays.max_offset)

    def gaussian_keys(self, net=None):
        """The map's per-Gaussian key store of this scorer (``pose.GaussianKeys``, kept per map version),
        or None when ``RayConfig.cache_gaussian_keys`` is off or the keys depend on more than the ray's
        Gaussian."""
        net = self.net() if net is None else net
        src = self.ctx.ray_source()
        if not (self.settings.rays.cache_gaussian_keys and GaussianKeys.applies(net, src)):
            return None
        return self.ctx.cached(f"gaussian_keys:{self.finetuned}",
                               lambda: GaussianKeys(net, src, self.gaussian_features))

    def keys(self, net, rays: RaySet):
        """Encoded keys of ``rays``: gathered from :meth:`gaussian_keys` where it applies, else encoded."""
        gk = self.gaussian_keys(net)
        return encode_keys(net, rays, self.gaussian_features) if gk is None else gk.keys(rays.gaussian_ids)

    def draw_region_rays(self, net, id_lists, n_rays: int, rng: np.random.Generator):
        """The selection pass's rays of the regions ``id_lists`` (``n_rays`` each, ``pose.region_ray_sets``),
        their concatenation and encoded keys, and the generator's state after drawing: what
        :meth:`rng_cached` keeps."""
        sets = region_ray_sets(self.ctx.ray_source(), id_lists, n_rays, rng, rays_per_gaussian=self.rays_per_gaussian(),
                               max_offset=self.settings.rays.max_offset)
        allr = RaySet.concat(sets)
        return sets, allr, self.keys(net, allr), rng.bit_generator.state

    def rng_cached(self, name: str, rng: np.random.Generator, sample):
        """``sample()`` -- rays drawn from ``rng`` and their encoded keys, a tuple whose last item is
        the generator's state after drawing, or None -- kept per map version under ``name`` and the
        generator's state before (``RayConfig.cache_sparse_keys``); on a hit the generator is moved to
        where drawing left it, so a cached pass gives what a fresh one would."""
        if not self.settings.rays.cache_sparse_keys:
            return sample()
        got = self.ctx.cached(f"{name}:{json.dumps(rng.bit_generator.state, sort_keys=True)}", sample)
        if got is not None:
            rng.bit_generator.state = got[-1]
        return got

    def dense_rng(self, pool: np.ndarray) -> np.random.Generator:
        """The dense pass's generator, seeded by ``LocalizerConfig.seed`` and the pool's Gaussian ids: a
        region's pose depends on the region alone, not on how many candidates the selection drew
        rays for before it."""
        ids = np.ascontiguousarray(np.asarray(pool, dtype=np.int64))
        return np.random.default_rng([int(self.settings.localizer.seed), zlib.crc32(ids.tobytes())])

    def dense_pool(self, region) -> np.ndarray:
        """Sorted ids of the Gaussians in the region's box grown by ``RayConfig.dense_margin`` (m), and the region's own."""
        m = self.settings.rays.dense_margin
        P = self.ctx.means
        lo, hi = np.asarray(region.bbox_min, np.float64) - m, np.asarray(region.bbox_max, np.float64) + m
        # the box test over the x slab only (x-sorted ids kept per map version): ~4 ms less a goal at
        # 240k Gaussians; the slab is widened by 1 mm against float32 rounding, the test stays exact
        order = self.ctx.cached("means_x_order", lambda: np.argsort(P[:, 0], kind="stable"))
        xs = self.ctx.cached("means_x_sorted", lambda: P[order, 0])
        c = order[np.searchsorted(xs, lo[0] - 1e-3, "left"):np.searchsorted(xs, hi[0] + 1e-3, "right")]
        Q = P[c]
        pool = c[np.all((Q >= lo) & (Q <= hi), axis=1)]
        return np.union1d(pool, region.gaussian_ids)

    def cached_pool(self, cache_key: str, region) -> np.ndarray:
        """:meth:`dense_pool`, kept per map version (it depends on the map and the region only)."""
        return self.ctx.cached(f"pool:{cache_key}:{region.id}:{self.settings.rays.dense_margin}",
                               lambda: self.dense_pool(region))

    def correspondences(self, sr, patches):
        """(goal pixels [P, 2], attended world points [P, 3], attention mass [P]) of the pose's pass, as
        its PnP reads them (``pose.patch_points`` with ``RayConfig.pnp_top_m``)."""
        X, conf = patch_points(sr, top_m=self.settings.rays.pnp_top_m)
        return np.asarray(patches.pixels, np.float64), X, np.asarray(conf, np.float64)

    def per_gaussian(self, *srs) -> np.ndarray:
        """Summed ray scores [N] per Gaussian of the scored passes ``srs`` (None skipped)."""
        g = np.zeros(len(self.ctx.means))
        for sr in srs:
            if sr is not None:
                np.add.at(g, sr.rays.gaussian_ids, sr.scores)
        return g
