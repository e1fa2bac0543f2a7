"""The ray / image cross-attention scorer (6DGS architecture, paper §3.4), in torch.

* Ray encoder: positional encoding (sin/cos at ``2^k pi``, plus the raw value) of the origin
  (normalised by the map's centre and scale), the direction and the colour, then an MLP with a skip
  connection (the input is concatenated again half way) -> ``dim``-D keys.
* Image side: patch tokens of a frozen backbone (the encoder interface's ``patch_features``), each
  projected to ``dim`` and added to an MLP of a 2-D positional encoding of the patch's *bearing*
  ``((u - cx) / fx, (v - cy) / fy)`` (so goal images of another field of view line up) -> queries.
* Single-head attention, softmax over the rays of ``q k^T / sqrt(dim)``: each patch distributes one
  unit of attention over the rays; a ray's score is the sum over patches (so scores sum to the number of
  patches, the scale of the 6DGS target).
* Up head: from the mean of the queries, the world's up direction expressed in the camera frame (unit
  3-vector; for an upright camera it is ``(0, -1, 0)``). It is image-predictable and the same in every
  map, so it pre-trains across homes; with the view direction it fixes the camera roll.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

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


class RayEncoder(nn.Module):
    def __init__(self, cfg: ScorerConfig):
        super().__init__()
        self.cfg = cfg
        din = pe_dim(3, cfg.origin_freqs) + pe_dim(3, cfg.direction_freqs) + pe_dim(3, cfg.colour_freqs)
        h = cfg.hidden
        self.l1 = nn.Linear(din, h)
        self.l2 = nn.Linear(h, h)
        self.l3 = nn.Linear(h + din, h)
        self.l4 = nn.Linear(h, cfg.dim)
        self.act = nn.ReLU()
        self.in_dim = din

    def forward(self, origins_n: torch.Tensor, dirs: torch.Tensor, colours: torch.Tensor) -> torch.Tensor:
        x = torch.cat([positional_encoding(origins_n, self.cfg.origin_freqs),
                       positional_encoding(dirs, self.cfg.direction_freqs),
                       positional_encoding(colours * 2.0 - 1.0, self.cfg.colour_freqs)], dim=-1)
        h = self.act(self.l1(x))
        h = self.act(self.l2(h))
        h = self.act(self.l3(torch.cat([h, x], dim=-1)))
        return self.l4(h)


class PatchEncoder(nn.Module):
    def __init__(self, cfg: ScorerConfig, token_dim: int):
        super().__init__()
        self.cfg = cfg
        self.norm = nn.LayerNorm(token_dim)
        self.proj = nn.Linear(token_dim, cfg.dim)
        pdim = pe_dim(2, cfg.patch_pe_freqs)
        self.pos = nn.Sequential(nn.Linear(pdim, cfg.dim), nn.ReLU(), nn.Linear(cfg.dim, cfg.dim))
        self.col = nn.Linear(pe_dim(3, cfg.colour_freqs), cfg.dim) if cfg.patch_colour else None
        self.mix = nn.Sequential(nn.ReLU(), nn.Linear(cfg.dim, cfg.dim))

    def forward(self, tokens: torch.Tensor, bearings: torch.Tensor, colours: torch.Tensor | None = None) -> torch.Tensor:
        """``tokens[B, P, C]``, ``bearings[B, P, 2]``, ``colours[B, P, 3]`` -> queries ``[B, P, dim]``."""
        h = self.proj(self.norm(tokens)) + self.pos(positional_encoding(bearings, self.cfg.patch_pe_freqs))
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
        self.patches = PatchEncoder(cfg, token_dim)
        self.key = nn.Linear(cfg.dim, cfg.dim)
        self.query = nn.Linear(cfg.dim, cfg.dim)
        self.up_head = nn.Sequential(nn.Linear(cfg.dim, cfg.dim), nn.ReLU(), nn.Linear(cfg.dim, 3))
        # the map normalisation of ray origins (set per map by the fine-tuning)
        self.register_buffer("scene_centre", torch.zeros(3))
        self.register_buffer("scene_scale", torch.ones(()))

    # -- helpers
    def set_scene(self, centre: np.ndarray, scale: float) -> None:
        self.scene_centre.copy_(torch.as_tensor(np.asarray(centre, np.float32)))
        self.scene_scale.fill_(float(scale))

    def encode_rays(self, origins: torch.Tensor, dirs: torch.Tensor, colours: torch.Tensor,
                    centre: torch.Tensor | None = None, scale: torch.Tensor | float | None = None) -> torch.Tensor:
        c = self.scene_centre if centre is None else centre
        s = self.scene_scale if scale is None else scale
        return self.key(self.rays((origins - c) / s, dirs, colours))

    def encode_image(self, tokens: torch.Tensor, bearings: torch.Tensor, colours: torch.Tensor | None = None) -> torch.Tensor:
        return self.query(self.patches(tokens, bearings, colours))

    def logits(self, q: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """``q[B, P, D]``, ``k[R, D]`` (or ``[B, R, D]``) -> ``[B, P, R]``."""
        kt = k.transpose(-1, -2)
        return torch.matmul(q, kt) / math.sqrt(self.cfg.dim)

    def attention(self, q: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.logits(q, k), dim=-1)

    def up(self, q: torch.Tensor) -> torch.Tensor:
        """World up in the camera frame ``[B, 3]`` (unit)."""
        u = self.up_head(q.mean(dim=1))
        return u / u.norm(dim=-1, keepdim=True).clamp_min(1e-6)

    @staticmethod
    def ray_scores(att: torch.Tensor) -> torch.Tensor:
        """``[B, P, R] -> [B, R]``: a ray's score is the attention it gets summed over patches."""
        return att.sum(dim=1)

    def describe(self) -> dict:
        return {"config": self.cfg.model_dump(), "token_dim": self.token_dim,
                "parameters": int(sum(p.numel() for p in self.parameters()))}


def build_scorer(cfg: ScorerConfig, token_dim: int, state: dict | None = None) -> RayImageScorer:
    net = RayImageScorer(cfg, token_dim)
    if state is not None:
        net.load_state_dict(state)
    return net
