"""The conditional velocity network v(x_t, F_a, F_b, f_l, t, mask) of the rectified flow (PSF-style).

Per point k the input is [x_t^k (3) | f^k (64) | f_l (32) | emb(t) (32) | emb(mask^k) (32)] = 163 values, as in the
paper.  Points are laid out [P_a points | P_b points]; mask is 0 on P_a and 1 on P_b.

Every network splits into `prepare(feats, lang, n_a)` - everything that depends only on the encoder features, the
instruction and the mask, computed once per generation - and `forward(x_t, t, ctx)`, run at every Euler step.

- `PVCNNGenerator` (paper config): PVConv blocks over the current points x_t (voxelised at x_t), the 163-d input
  concatenated before every block as in the authors' PSF/PVD generator, plus max-pooled context of each part
  (a and b) after every block; a shared MLP head gives the velocity.  (PSF's set-abstraction / feature-propagation
  levels and ball queries are replaced by PVConv blocks at several voxel resolutions.)
- `PointNetGenerator` (cpu config): per-point residual MLP blocks; each block adds the static per-point input
  (projected once per generation), the x_t / time input and the max-pooled features of each part, and is modulated
  by the time embedding (FiLM).

Both add a linear path with a learned time gain, v = g(t) (A [input]) + network(...): for a single target the ideal
field (P_ab - x_t) / (1 - t) has exactly that form (P_ab being linear in the encoders' canonical coordinates).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .config import ImagineConfig
from .encoders import COORD_SCALE
from .pvcnn import PVConv, group_norm

__all__ = ["sinusoidal_embedding", "TimeEmbedding", "PointNetGenerator", "PVCNNGenerator", "make_generator"]


def sinusoidal_embedding(x: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """(...,) values -> (..., dim) [sin(x w_i), cos(x w_i)], w_i = max_period^(-i / (dim / 2))."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=x.device) / half)
    args = x.float().unsqueeze(-1) * freqs
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)


class TimeEmbedding(nn.Module):
    """t in [0, 1] -> sinusoid(999 t) -> MLP -> (B, dim)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(sinusoidal_embedding(t * 999.0, self.dim))


def mask_embedding(n_a: int, n_b: int, dim: int, device) -> torch.Tensor:
    """(n_a + n_b, dim): the sinusoidal embedding of mask 0 (P_a) / 1 (P_b)."""
    mask = torch.cat([torch.zeros(n_a, device=device), torch.ones(n_b, device=device)])
    return sinusoidal_embedding(mask, dim, max_period=100.0)


class PointNetGenerator(nn.Module):
    """Residual per-point MLP with per-part global context (see the module docstring)."""

    def __init__(self, cfg: ImagineConfig) -> None:
        super().__init__()
        self.cfg = cfg
        static_dim = cfg.feat_dim + cfg.lang_dim + cfg.mask_dim
        dyn_dim = 3 + cfg.time_dim
        self.time = TimeEmbedding(cfg.time_dim)
        widths = cfg.gen_channels
        self.static_in = nn.ModuleList([nn.Linear(static_dim, w) for w in widths])
        self.dyn_in = nn.ModuleList([nn.Linear(dyn_dim, w, bias=False) for w in widths])
        self.h_in = nn.ModuleList([nn.Linear(widths[i - 1], w) for i, w in enumerate(widths) if i > 0])
        self.ctx_in = nn.ModuleList([nn.Linear(2 * widths[i - 1], w, bias=False) for i, w in enumerate(widths) if i > 0])
        self.h_out = nn.ModuleList([nn.Linear(w, w) for w in widths[1:]])
        self.skip = nn.ModuleList([nn.Identity() if widths[i - 1] == w else nn.Linear(widths[i - 1], w, bias=False)
                                   for i, w in enumerate(widths) if i > 0])
        self.dropout = nn.Dropout(cfg.dropout) if cfg.dropout > 0 else nn.Identity()
        self.head = nn.Sequential(nn.SiLU(), nn.Linear(widths[-1], 3))
        # Time modulation (FiLM: scale and shift of every block's pre-activation) ...
        self.film = nn.ModuleList([nn.Linear(cfg.time_dim, 2 * w) for w in widths[1:]])
        for f in self.film:
            nn.init.zeros_(f.weight), nn.init.zeros_(f.bias)
        # ... and a linear path with a learned time gain: v = g(t) (A s + B x_t) + MLP.  For one target the ideal
        # field (P_ab - x_t) / (1 - t) has exactly this form, with P_ab linear in the canonical input coordinates.
        self.static_out = nn.Linear(static_dim, 3)
        self.x_out = nn.Linear(3, 3, bias=False)
        self.gain = nn.Linear(cfg.time_dim, 1)
        nn.init.zeros_(self.gain.weight), nn.init.ones_(self.gain.bias)

    def prepare(self, feats: torch.Tensor, lang: torch.Tensor, n_a: int) -> dict:
        B, M, _ = feats.shape
        m = mask_embedding(n_a, M - n_a, self.cfg.mask_dim, feats.device).expand(B, M, -1)
        static = torch.cat([feats, lang[:, None, :].expand(B, M, -1), m], dim=-1)
        return {"static": [lin(static) for lin in self.static_in], "static_out": self.static_out(static), "n_a": n_a}

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, ctx: dict) -> torch.Tensor:
        B, M, _ = x_t.shape
        n_a = ctx["n_a"]
        temb = self.time(t)
        te = temb[:, None, :].expand(B, M, -1)
        x = x_t * COORD_SCALE
        dyn = torch.cat([x, te], dim=-1)
        h = torch.nn.functional.silu(ctx["static"][0] + self.dyn_in[0](dyn))
        for i in range(1, len(self.static_in)):
            g = torch.cat([h[:, :n_a].amax(dim=1), h[:, n_a:].amax(dim=1)], dim=-1)
            pre = self.h_in[i - 1](h) + ctx["static"][i] + self.dyn_in[i](dyn) + self.ctx_in[i - 1](g)[:, None, :]
            scale, shift = self.film[i - 1](temb)[:, None, :].chunk(2, dim=-1)
            pre = pre * (1 + scale) + shift
            h = self.skip[i - 1](h) + self.h_out[i - 1](self.dropout(torch.nn.functional.silu(pre)))
        lin = self.gain(temb)[:, None, :] * (ctx["static_out"] + self.x_out(x))
        return (self.head(h) + lin) / COORD_SCALE


class PVCNNGenerator(nn.Module):
    """PVConv blocks over x_t with the 163-d input concatenated before every block (see the module docstring)."""

    def __init__(self, cfg: ImagineConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.time = TimeEmbedding(cfg.time_dim)
        in_dim = 3 + cfg.feat_dim + cfg.lang_dim + cfg.time_dim + cfg.mask_dim  # 163 with the paper's sizes
        self.blocks = nn.ModuleList()
        self.ctx = nn.ModuleList()
        prev = 0
        for c, r in zip(cfg.gen_channels, cfg.gen_resolutions):
            self.blocks.append(PVConv(prev + in_dim, c, r, dropout=cfg.dropout))
            self.ctx.append(nn.Linear(2 * c, c))
            prev = c
        self.head = nn.Sequential(nn.Conv1d(prev + in_dim, 128, 1), group_norm(128), nn.SiLU(), nn.Conv1d(128, 3, 1))
        # a linear path from the 163-d input to the velocity with a learned time gain (see PointNetGenerator)
        self.linear_out = nn.Conv1d(in_dim, 3, 1)
        self.gain = nn.Linear(cfg.time_dim, 1)
        nn.init.zeros_(self.gain.weight), nn.init.ones_(self.gain.bias)

    def prepare(self, feats: torch.Tensor, lang: torch.Tensor, n_a: int) -> dict:
        B, M, _ = feats.shape
        m = mask_embedding(n_a, M - n_a, self.cfg.mask_dim, feats.device).expand(B, M, -1)
        static = torch.cat([feats, lang[:, None, :].expand(B, M, -1), m], dim=-1).transpose(1, 2)
        return {"static": static, "n_a": n_a}

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, ctx: dict) -> torch.Tensor:
        B, M, _ = x_t.shape
        n_a = ctx["n_a"]
        temb = self.time(t)
        te = temb[:, :, None].expand(B, -1, M)
        inp = torch.cat([x_t.transpose(1, 2) * COORD_SCALE, ctx["static"], te], dim=1)  # (B, 163, M)
        h = None
        for block, ctx_lin in zip(self.blocks, self.ctx):
            h = block(inp if h is None else torch.cat([h, inp], dim=1), x_t)
            g = torch.cat([h[:, :, :n_a].amax(dim=2), h[:, :, n_a:].amax(dim=2)], dim=1)
            h = h + ctx_lin(g)[:, :, None]
        out = self.head(torch.cat([h, inp], dim=1)) + self.gain(temb)[:, :, None] * self.linear_out(inp)
        return out.transpose(1, 2) / COORD_SCALE


def make_generator(cfg: ImagineConfig) -> nn.Module:
    return PVCNNGenerator(cfg) if cfg.generator == "pvcnn" else PointNetGenerator(cfg)
