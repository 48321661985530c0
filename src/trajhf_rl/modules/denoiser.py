"""The Multi-Conditional Denoiser (MCD): eps prediction for noisy action sequences.

Plain tensors in, tensors out. Shapes: noisy actions ``x_t`` [B, K, L, 2] (K samples per scene,
K = 1 in training), steps ``t`` [B, K] (integers in 1..T), condition tokens [B, M, D] with mask
[B, M], ego embedding [B, D]. The condition is per *scene*: the K samples of a scene attend to
the same tokens without copying them (cross-attention runs on the K*L action tokens of a scene
at once; self-attention runs within each sample's L tokens).

Structure: a residual MLP embeds each waypoint's action (one token per waypoint, plus a
learned waypoint position); adaptive LayerNorm (shift, scale, gate; DiT-style, zero-initialised
gates) conditions every block on the diffusion-time embedding plus the ego embedding; each of
``depth`` blocks is self-attention over waypoints, cross-attention to the condition tokens, and
an MLP; a final modulated LayerNorm and a linear layer give eps.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass
class DenoiserConfig:
    """Denoiser sizes (defaults: ~0.2 M parameters with the default encoders)."""

    dim: int = 64
    depth: int = 3
    heads: int = 4
    mlp_ratio: float = 2.0
    horizon: int = 8
    action_dim: int = 2

    def to_dict(self) -> dict:
        return asdict(self)


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 100.0) -> torch.Tensor:
    """Sinusoidal embedding of (integer or real) diffusion steps: [...] -> [..., dim]."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float().unsqueeze(-1) * freqs
    emb = torch.cat([torch.cos(args), torch.sin(args)], -1)
    return torch.nn.functional.pad(emb, (0, dim % 2))


class ResidualMLP(nn.Module):
    def __init__(self, i: int, d: int):
        super().__init__()
        self.inp = nn.Linear(i, d)
        self.block = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, d), nn.GELU(), nn.Linear(d, d))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.inp(x)
        return h + self.block(h)


class MCDBlock(nn.Module):
    """Self-attention over waypoints, cross-attention to conditions, MLP; each AdaLN-modulated."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.n1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.n2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.n3 = nn.LayerNorm(dim, elementwise_affine=False)
        self.self_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(dim, int(dim * mlp_ratio)), nn.GELU(), nn.Linear(int(dim * mlp_ratio), dim))
        self.ada = nn.Linear(dim, 9 * dim)
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor, cond: torch.Tensor, cond_pad: torch.Tensor) -> torch.Tensor:
        # x [B, K, L, D]; c [B, K, D]; cond [B, M, D]; cond_pad [B, M] True where padded
        b, k, l_, d = x.shape
        mods = self.ada(torch.nn.functional.silu(c)).unsqueeze(2).chunk(9, dim=-1)
        s1, sc1, g1, s2, sc2, g2, s3, sc3, g3 = mods
        h = self.n1(x) * (1 + sc1) + s1
        h = h.reshape(b * k, l_, d)
        h = self.self_attn(h, h, h, need_weights=False)[0].reshape(b, k, l_, d)
        x = x + (1 + g1) * h
        h = self.n2(x) * (1 + sc2) + s2
        h = self.cross_attn(h.reshape(b, k * l_, d), cond, cond, key_padding_mask=cond_pad, need_weights=False)[0]
        x = x + (1 + g2) * h.reshape(b, k, l_, d)
        h = self.n3(x) * (1 + sc3) + s3
        return x + (1 + g3) * self.mlp(h)


class MultiConditionalDenoiser(nn.Module):
    """eps_theta(x_t, t, conditions).

    Examples:
        >>> net = MultiConditionalDenoiser(DenoiserConfig(dim=32, depth=1))
        >>> eps = net(torch.randn(2, 3, 8, 2), torch.ones(2, 3, dtype=torch.long),
        ...           torch.randn(2, 5, 32), torch.zeros(2, 5, dtype=torch.bool), torch.randn(2, 32))
        >>> eps.shape
        torch.Size([2, 3, 8, 2])
    """

    def __init__(self, cfg: DenoiserConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.dim
        self.embed = ResidualMLP(cfg.action_dim, d)
        self.wp_pos = nn.Parameter(torch.randn(cfg.horizon, d) * 0.02)
        self.t_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.ego_mlp = nn.Linear(d, d)
        self.blocks = nn.ModuleList([MCDBlock(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth)])
        self.n_out = nn.LayerNorm(d, elementwise_affine=False)
        self.ada_out = nn.Linear(d, 2 * d)
        nn.init.zeros_(self.ada_out.weight)
        nn.init.zeros_(self.ada_out.bias)
        self.out = nn.Linear(d, cfg.action_dim)

    def forward(
        self, x_t: torch.Tensor, t: torch.Tensor, tokens: torch.Tensor, mask: torch.Tensor, ego: torch.Tensor
    ) -> torch.Tensor:
        if x_t.ndim != 4 or x_t.shape[-2:] != (self.cfg.horizon, self.cfg.action_dim):
            raise ValueError(
                f"noisy actions must be [B, K, {self.cfg.horizon}, {self.cfg.action_dim}], got {tuple(x_t.shape)}"
            )
        if t.shape != x_t.shape[:2]:
            raise ValueError(f"steps must be [B, K] = {tuple(x_t.shape[:2])}, got {tuple(t.shape)}")
        c = self.t_mlp(timestep_embedding(t, self.cfg.dim)) + self.ego_mlp(ego).unsqueeze(1)  # [B, K, D]
        x = self.embed(x_t) + self.wp_pos
        pad = ~mask
        for blk in self.blocks:
            x = blk(x, c, tokens, pad)
        sh, sc = self.ada_out(torch.nn.functional.silu(c)).unsqueeze(2).chunk(2, dim=-1)
        return self.out(self.n_out(x) * (1 + sc) + sh)
