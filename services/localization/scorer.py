"""The ray / image cross-attention scorer (6DGS architecture, paper §3.4), in torch.

* Ray encoder: positional encoding (the raw value, then sin/cos at ``2^k pi``) of the ray's colour and --
  with ``cfg.ray_origin`` / ``cfg.ray_direction`` (6DGS; off by default, see below) -- of its origin
  (normalised by the map's centre and scale) and direction, plus (``cfg.ray_features``) its Gaussian's
  lifted token feature, then an MLP with a skip connection (the input is concatenated again half way)
  -> ``dim``-D keys.
* Image side: patch tokens of a frozen backbone (the encoder interface's ``patch_features``; for
  EfficientNet-Lite its mid-level blocks, :mod:`.backbone`), projected by a fixed PCA to
  ``feature_dim`` and L2-normalised, then a linear map to ``dim`` plus an encoding of the patch's mean
  colour and -- with ``cfg.query_bearing`` (6DGS) -- an MLP of a 2-D positional encoding of its
  *bearing* ``((u - cx) / fx, (v - cy) / fy)`` -> queries.
* Single-head attention, softmax over the rays of ``q k^T / sqrt(dim)``: each patch distributes one
  unit of attention over the rays; a ray's score is the sum over patches (so scores sum to the number
  of patches, the scale of the 6DGS target).
* Beyond the reference (``cfg.ray_features``): a learnable multiple of the cosine between a patch's
  and a ray's token features is added to the attention logits -- a matching prior that holds from
  the first step and across viewpoints, which the 6DGS inputs alone have to learn per map. The learned
  term starts near zero, so an untrained scorer is (almost) that prior.
* Up head: from the mean of the queries, the world's up direction in the camera frame (unit
  3-vector; an upright camera sees ``(0, -1, 0)``): image-predictable and the same in every map.

Why the 6DGS positional inputs are off by default: with them the learned term can memorise "at this
bearing of this keyframe I see that place", i.e. regress the keyframes' poses, which fails on goal
viewpoints no keyframe took (measured: see ``ScorerConfig.ray_origin``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from services.localization.config import ScorerConfig


def positional_encoding(x: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """``[..., D] -> [..., D * (2 n_freqs + 1)]``: the raw value, then sin and cos at ``2^k pi x``."""
    if n_freqs <= 0:
        return x
    freqs = (2.0 ** torch.arange(n_freqs, dtype=x.dtype, device=x.device)) * math.pi
    xf = x[..., None] * freqs  # [..., D, F]
    enc = torch.cat([torch.sin(xf), torch.cos(xf)], dim=-1).flatten(-2)
    return torch.cat([x, enc], dim=-1)


def pe_dim(d: int, n_freqs: int) -> int:
    return d * (2 * n_freqs + 1) if n_freqs > 0 else d


class Keys(NamedTuple):
    k: torch.Tensor  # [R, dim]
    f: torch.Tensor | None  # [R, feature_dim] unit token features (or None)
    # [R, dim + feature_dim]: k and f side by side when the producer holds them so (pose.GaussianKeys);
    # inference then takes both logit terms in one product
    kf: torch.Tensor | None = None


class Queries(NamedTuple):
    q: torch.Tensor  # [B, P, dim]
    f: torch.Tensor  # [B, P, feature_dim] unit PCA'd tokens


class RayEncoder(nn.Module):
    def __init__(self, cfg: ScorerConfig):
        super().__init__()
        self.cfg = cfg
        din = pe_dim(3, cfg.colour_freqs)
        if cfg.ray_origin:
            din += pe_dim(3, cfg.origin_freqs)
        if cfg.ray_direction:
            din += pe_dim(3, cfg.direction_freqs)
        if cfg.ray_features:
            din += cfg.feature_dim
        h = cfg.hidden
        self.l1 = nn.Linear(din, h)
        self.l2 = nn.Linear(h, h)
        self.l3 = nn.Linear(h + din, h)
        self.l4 = nn.Linear(h, cfg.dim)
        self.in_dim = din

    def forward(self, origins_n, dirs, colours, feats=None) -> torch.Tensor:
        return self.l4(self.hidden(origins_n, dirs, colours, feats))

    def hidden(self, origins_n, dirs, colours, feats=None) -> torch.Tensor:
        """The MLP's last hidden layer (``forward`` = ``l4`` of it)."""
        parts = [positional_encoding(colours * 2.0 - 1.0, self.cfg.colour_freqs)]
        if self.cfg.ray_origin:
            parts.append(positional_encoding(origins_n, self.cfg.origin_freqs))
        if self.cfg.ray_direction:
            parts.append(positional_encoding(dirs, self.cfg.direction_freqs))
        if self.cfg.ray_features:
            if feats is None:
                raise ValueError("this scorer reads ray token features; pass feats[R, feature_dim]")
            parts.append(feats)
        x = torch.cat(parts, dim=-1)
        h = F.relu(self.l1(x))
        h = F.relu(self.l2(h))
        return F.relu(self.l3(torch.cat([h, x], dim=-1)))


class PatchEncoder(nn.Module):
    def __init__(self, cfg: ScorerConfig):
        super().__init__()
        self.cfg = cfg
        self.proj = nn.Linear(cfg.feature_dim, cfg.dim)
        self.pos = nn.Sequential(nn.Linear(pe_dim(2, cfg.patch_pe_freqs), cfg.dim), nn.ReLU(),
                                 nn.Linear(cfg.dim, cfg.dim)) if cfg.query_bearing else None
        self.col = nn.Linear(pe_dim(3, cfg.colour_freqs), cfg.dim) if cfg.patch_colour else None
        self.mix = nn.Sequential(nn.ReLU(), nn.Linear(cfg.dim, cfg.dim))

    def forward(self, feats, bearings, colours=None) -> torch.Tensor:
        h = self.proj(feats)
        if self.pos is not None:
            h = h + self.pos(positional_encoding(bearings, self.cfg.patch_pe_freqs))
        if self.col is not None:
            if colours is None:
                raise ValueError("this scorer reads patch colours; pass colours[B, P, 3]")
            h = h + self.col(positional_encoding(colours * 2.0 - 1.0, self.cfg.colour_freqs))
        return h + self.mix(h)


class RayImageScorer(nn.Module):
    """Scores rays against a goal image; see the module docstring."""

    def __init__(self, cfg: ScorerConfig, token_dim: int):
        super().__init__()
        self.cfg = cfg
        self.token_dim = int(token_dim)
        self.rays = RayEncoder(cfg)
        self.patches = PatchEncoder(cfg)
        self.key = nn.Linear(cfg.dim, cfg.dim)
        self.query = nn.Linear(cfg.dim, cfg.dim)
        if cfg.ray_features:
            # the learned term starts near zero: an untrained scorer is (almost) the token-similarity prior
            # -- random keys of the usual scale add noise to a good prior -- yet every layer gets a gradient
            # from the first step (exact zeros would leave the ray MLP without one)
            nn.init.normal_(self.key.weight, std=1e-2)
            nn.init.zeros_(self.key.bias)
        self.up_head = nn.Sequential(nn.Linear(cfg.dim, cfg.dim), nn.ReLU(), nn.Linear(cfg.dim, 3))
        # softplus(prior_logit) multiplies the token-feature cosine in the logits
        self.prior_logit = nn.Parameter(torch.tensor(float(np.log(np.expm1(cfg.prior_init)))))
        # fixed per model: the PCA of the backbone tokens
        self.register_buffer("token_mean", torch.zeros(self.token_dim))
        self.register_buffer("token_proj", torch.eye(cfg.feature_dim, self.token_dim))
        # the map normalisation of ray origins (set per map by the fine-tuning)
        self.register_buffer("scene_centre", torch.zeros(3))
        self.register_buffer("scene_scale", torch.ones(()))

    # -- fixed parts
    def set_scene(self, centre: np.ndarray, scale: float) -> None:
        self.scene_centre.copy_(torch.as_tensor(np.asarray(centre, np.float32)))
        self.scene_scale.fill_(float(scale))

    def set_token_pca(self, mean: np.ndarray, components: np.ndarray) -> None:
        self.token_mean.copy_(torch.as_tensor(np.asarray(mean, np.float32)))
        self.token_proj.copy_(torch.as_tensor(np.asarray(components, np.float32)))

    def project_tokens_np(self, tokens: np.ndarray) -> np.ndarray:
        """Backbone tokens ``[..., C]`` -> unit PCA features ``[..., feature_dim]`` (numpy)."""
        m = self.token_mean.numpy()
        W = self.token_proj.numpy()
        t = np.asarray(tokens, np.float32)
        t = t / np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-8)
        f = (t - m) @ W.T
        return (f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-8)).astype(np.float32)

    # -- encoders
    def encode_rays(self, origins, dirs, colours, feats=None, centre=None, scale=None) -> Keys:
        c = self.scene_centre if centre is None else centre
        s = self.scene_scale if scale is None else scale
        f = feats if self.cfg.ray_features else None
        if torch.is_grad_enabled():
            k = self.key(self.rays((origins - c) / s, dirs, colours, f))
        else:  # inference: the two last linear maps (ray MLP output, key projection) as one
            h = self.rays.hidden((origins - c) / s, dirs, colours, f)
            W = self.key.weight @ self.rays.l4.weight
            k = F.linear(h, W, self.key.weight @ self.rays.l4.bias + self.key.bias)
        return Keys(k, f)

    def encode_image(self, feats, bearings, colours=None) -> Queries:
        """``feats[B, P, feature_dim]`` (from :meth:`project_tokens_np`), ``bearings[B, P, 2]``,
        ``colours[B, P, 3]`` -> queries."""
        return Queries(self.query(self.patches(feats, bearings, colours)), feats)

    def logits(self, q: Queries, k: Keys) -> torch.Tensor:
        """``[B, P, R]`` attention logits."""
        if not torch.is_grad_enabled():  # inference: scale the small query side, accumulate in place
            if k.kf is not None and k.f is not None:
                # one product of [q / sqrt(dim), prior * q_f] and [k, f]: ~10 ms less a pass of 256 patches
                # x 24k rays than two (one-off timing, one thread)
                qc = torch.cat([q.q * (1.0 / math.sqrt(self.cfg.dim)), q.f * F.softplus(self.prior_logit)], dim=-1)
                return torch.matmul(qc, k.kf.transpose(-1, -2))
            out = torch.matmul(q.q * (1.0 / math.sqrt(self.cfg.dim)), k.k.transpose(-1, -2))
            if k.f is not None:
                qf = q.f * F.softplus(self.prior_logit)
                if out.dim() == 3 and qf.dim() == 3:
                    out.baddbmm_(qf, k.f.transpose(-1, -2).expand(qf.shape[0], -1, -1))
                else:
                    out += torch.matmul(qf, k.f.transpose(-1, -2))
            return out
        out = torch.matmul(q.q, k.k.transpose(-1, -2)) / math.sqrt(self.cfg.dim)
        if k.f is not None:
            out = out + F.softplus(self.prior_logit) * torch.matmul(q.f, k.f.transpose(-1, -2))
        return out

    def attention(self, q: Queries, k: Keys) -> torch.Tensor:
        return torch.softmax(self.logits(q, k), dim=-1)

    def up(self, q: Queries) -> torch.Tensor:
        """World up in the camera frame ``[B, 3]`` (unit)."""
        u = self.up_head(q.q.mean(dim=1))
        return u / u.norm(dim=-1, keepdim=True).clamp_min(1e-6)

    @staticmethod
    def ray_scores(att: torch.Tensor) -> torch.Tensor:
        """``[B, P, R] -> [B, R]``: a ray's score is the attention it gets summed over patches."""
        return att.sum(dim=1)

    def describe(self) -> dict:
        return {"config": self.cfg.model_dump(), "token_dim": self.token_dim,
                "parameters": int(sum(p.numel() for p in self.parameters())),
                "prior_weight": float(F.softplus(self.prior_logit).detach())}


def build_scorer(cfg: ScorerConfig, token_dim: int, state: dict | None = None) -> RayImageScorer:
    net = RayImageScorer(cfg, token_dim)
    if state is not None:
        net.load_state_dict(state)
    return net
