"""Condition encoders: BEV raster, neighbour agents, lane polylines, ego history and state.

Each encoder maps part of a scene batch to a set of ``D``-dimensional tokens with a validity
mask; :class:`SceneEncoder` concatenates them into one token set ``[B, M, D]`` plus an ego
embedding ``[B, D]`` used to modulate the denoiser (adaptive LayerNorm). Conditions are encoded
once per scene and reused for every denoising step and every sample.

Inputs are scaled to order one: positions by 1/50 m, speeds by 1/30 m/s, sizes by 1/5 m.
Neighbours' *futures* are never an input (they are ground truth).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDict
from torch import nn

from trajhf_rl.data.schema import RASTER_CHANNELS, SceneSchema
from trajhf_rl.keys import SCENE

POS_SCALE = 50.0
SPEED_SCALE = 30.0
SIZE_SCALE = 5.0


@dataclass
class EncoderConfig:
    """Sizes of the condition encoders (defaults train on a 2-core CPU).

    Paper scale is reached by raising ``dim`` (256), ``bev_channels`` and ``bev_downsample``
    depth (a ResNet-like trunk), and the raster size in the scene schema.
    """

    dim: int = 64
    bev_channels: tuple[int, ...] = (16, 32, 64)  # one stride-2 conv stage each
    mlp_hidden: int = 64
    use_bev: bool = True
    use_agents: bool = True
    use_lanes: bool = True

    def to_dict(self) -> dict:
        d = asdict(self)
        d["bev_channels"] = list(self.bev_channels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> EncoderConfig:
        d = dict(d)
        d["bev_channels"] = tuple(d.get("bev_channels", cls.bev_channels))
        return cls(**d)


def mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.GELU(), nn.Linear(h, o))


class BEVEncoder(nn.Module):
    """CNN over the raster -> a grid of tokens [B, h*w, D] with learned positions."""

    def __init__(self, schema: SceneSchema, cfg: EncoderConfig):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = len(RASTER_CHANNELS)
        for c in cfg.bev_channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.GroupNorm(4 if c % 4 == 0 else 1, c), nn.GELU()]
            c_in = c
        self.trunk = nn.Sequential(*layers)
        self.proj = nn.Linear(c_in, cfg.dim)
        with torch.no_grad():
            h, w = self.trunk(torch.zeros(1, len(RASTER_CHANNELS), schema.raster.rows, schema.raster.cols)).shape[-2:]
        self.grid = (int(h), int(w))
        self.pos = nn.Parameter(torch.randn(1, h * w, cfg.dim) * 0.02)

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        x = self.trunk(bev.float() / 255.0)  # [B, C, h, w]
        x = x.flatten(2).transpose(1, 2)  # [B, h*w, C]
        return self.proj(x) + self.pos


class AgentEncoder(nn.Module):
    """Per-agent MLP on (x, y, cos h, sin h, vx, vy, length, width) -> tokens [B, N, D]."""

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        self.net = mlp(8, cfg.mlp_hidden, cfg.dim)

    def forward(self, pose: torch.Tensor, vel: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
        feat = torch.cat(
            [
                pose[..., :2] / POS_SCALE,
                torch.cos(pose[..., 2:3]),
                torch.sin(pose[..., 2:3]),
                vel / SPEED_SCALE,
                size / SIZE_SCALE,
            ],
            dim=-1,
        )
        return self.net(feat)


class LaneEncoder(nn.Module):
    """PointNet over each polyline (points and segment directions), max-pooled -> [B, P, D]."""

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        self.point = mlp(5, cfg.mlp_hidden, cfg.dim)
        self.out = nn.Linear(cfg.dim, cfg.dim)

    def forward(self, lanes: torch.Tensor, mask: torch.Tensor, width: torch.Tensor) -> torch.Tensor:
        d = torch.diff(lanes, dim=-2, prepend=lanes[..., :1, :])
        feat = torch.cat(
            [lanes / POS_SCALE, d / 5.0, width[..., None, None].expand(*lanes.shape[:-1], 1) / SIZE_SCALE], -1
        )
        h = self.point(feat)
        h = h.masked_fill(~mask[..., None], -1e4).max(dim=-2).values
        h = torch.where(mask.any(-1, keepdim=True), h, torch.zeros_like(h))
        return self.out(h)


class EgoEncoder(nn.Module):
    """Ego history (with mask) and state -> one token and the modulation embedding [B, D]."""

    def __init__(self, schema: SceneSchema, cfg: EncoderConfig):
        super().__init__()
        n_in = schema.history * 5 + 3 + 2
        self.net = mlp(n_in, cfg.mlp_hidden, cfg.dim)

    def forward(self, hist: torch.Tensor, hmask: torch.Tensor, state: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
        m = hmask.float().unsqueeze(-1)
        h = (
            torch.cat(
                [hist[..., :2] / POS_SCALE, torch.cos(hist[..., 2:3]), torch.sin(hist[..., 2:3]), torch.ones_like(m)],
                -1,
            )
            * m
        )
        s = torch.stack([state[..., 0] / SPEED_SCALE, state[..., 1] / 3.0, state[..., 2]], -1)
        return self.net(torch.cat([h.flatten(-2), s, size / SIZE_SCALE], -1))


class SceneEncoder(nn.Module):
    """All condition encoders: scenes [B] -> TensorDict(tokens [B, M, D], mask [B, M], ego [B, D]).

    Examples:
        >>> from trajhf_rl.data.schema import empty_scenes
        >>> enc = SceneEncoder(SceneSchema(), EncoderConfig(dim=32))
        >>> cond = enc(empty_scenes(2))
        >>> cond["tokens"].shape[0], cond["tokens"].shape[-1], cond["ego"].shape
        (2, 32, torch.Size([2, 32]))
    """

    def __init__(self, schema: SceneSchema, cfg: EncoderConfig):
        super().__init__()
        self.schema, self.cfg = schema, cfg
        self.bev = BEVEncoder(schema, cfg) if cfg.use_bev else None
        self.agents = AgentEncoder(cfg) if cfg.use_agents else None
        self.lanes = LaneEncoder(cfg) if cfg.use_lanes else None
        self.ego = EgoEncoder(schema, cfg)
        n_types = 4
        self.type_emb = nn.Parameter(torch.randn(n_types, cfg.dim) * 0.02)
        self.norm = nn.LayerNorm(cfg.dim)

    def forward(self, scenes: TensorDict) -> TensorDict:
        b = scenes.batch_size[0]
        ego = self.ego(
            scenes.get(SCENE.ego_history),
            scenes.get(SCENE.ego_history_mask),
            scenes.get(SCENE.ego_state),
            scenes.get(SCENE.ego_size),
        )
        toks = [ego.unsqueeze(1) + self.type_emb[0]]
        masks = [torch.ones(b, 1, dtype=torch.bool, device=ego.device)]
        if self.bev is not None:
            t = self.bev(scenes.get(SCENE.bev)) + self.type_emb[1]
            toks.append(t)
            masks.append(torch.ones(b, t.shape[1], dtype=torch.bool, device=ego.device))
        if self.agents is not None:
            toks.append(
                self.agents(
                    scenes.get(SCENE.agents_pose), scenes.get(SCENE.agents_velocity), scenes.get(SCENE.agents_size)
                )
                + self.type_emb[2]
            )
            masks.append(scenes.get(SCENE.agents_mask))
        if self.lanes is not None:
            lm = scenes.get(SCENE.lanes_mask)
            toks.append(self.lanes(scenes.get(SCENE.lanes), lm, scenes.get(SCENE.lane_width)) + self.type_emb[3])
            masks.append(lm.any(-1))
        tokens = self.norm(torch.cat(toks, 1))
        return TensorDict({"tokens": tokens, "mask": torch.cat(masks, 1), "ego": ego}, batch_size=[b])
