"""The reward model r_phi(o, x): the planner's condition encoders over the scene, a trajectory
encoder, cross-attention of the trajectory tokens to the scene tokens, and an MLP to a scalar.

With ``style_features=True`` (the recipe's default) the MLP also reads the trajectory's style
statistics (``trajhf_rl.data.style_stats.plan_features``: speed, speed change, acceleration per
step, jerk, time headway with the neighbours at constant velocity, speed relative to traffic,
lateral offset, lane change) through a small projection. On a hundred NGSIM preference scenes
the attention path alone does not find these from the waypoints (docs/reward_model.md).

Checkpoints: ``model.safetensors`` + ``config.json`` (schema and version, sizes, and the
reward normalisation statistics fitted on the training pairs), like the planner's.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import nn

from trajhf_rl.data.schema import SceneSchema
from trajhf_rl.data.style_stats import plan_feature_names, plan_features
from trajhf_rl.modules.checkpoint import CheckpointError, load_weights, read_checkpoint, save_checkpoint
from trajhf_rl.modules.encoders import POS_SCALE, EncoderConfig, SceneEncoder


@dataclass
class RewardModelConfig:
    dim: int = 64
    heads: int = 4
    hidden: int = 128
    horizon: int = 8
    style_features: bool = True  # also read plan_features(scene, trajectory); checkpoints without the key: False

    def to_dict(self) -> dict:
        return asdict(self)


class RewardModel(nn.Module):
    """r_phi: (scenes [B], trajectories [B, L, >=2] metres) -> rewards [B].

    Examples:
        >>> from trajhf_rl.data.schema import SceneSchema, empty_scenes
        >>> rm = RewardModel(SceneSchema(), RewardModelConfig(dim=32, heads=2))
        >>> rm(empty_scenes(3), torch.zeros(3, 8, 3)).shape
        torch.Size([3])
    """

    def __init__(self, schema: SceneSchema, cfg: RewardModelConfig, encoder_cfg: EncoderConfig | None = None):
        super().__init__()
        self.schema, self.cfg = schema, cfg
        self.encoder_cfg = encoder_cfg or EncoderConfig(dim=cfg.dim)
        if self.encoder_cfg.dim != cfg.dim:
            raise ValueError(f"encoder dim {self.encoder_cfg.dim} != reward model dim {cfg.dim}")
        self.encoder = SceneEncoder(schema, self.encoder_cfg)
        d = cfg.dim
        self.traj = nn.Sequential(nn.Linear(6, d), nn.GELU(), nn.Linear(d, d))
        self.wp_pos = nn.Parameter(torch.randn(cfg.horizon, d) * 0.02)
        self.attn = nn.MultiheadAttention(d, cfg.heads, batch_first=True)
        self.norm = nn.LayerNorm(d)
        self.features = (
            nn.Sequential(nn.Linear(len(plan_feature_names(cfg.horizon)), d), nn.GELU(), nn.Linear(d, d))
            if cfg.style_features
            else None
        )
        width = (3 if cfg.style_features else 2) * d
        self.head = nn.Sequential(nn.Linear(width, cfg.hidden), nn.GELU(), nn.Linear(cfg.hidden, 1))
        self.register_buffer("reward_mean", torch.zeros(()))
        self.register_buffer("reward_std", torch.ones(()))

    def init_encoder_from(self, planner) -> None:
        """Start from a pretrained planner's condition encoders (same schema and sizes)."""
        self.encoder.load_state_dict(planner.encoder.state_dict())

    def forward(self, scenes: TensorDict, traj: torch.Tensor, cond: TensorDict | None = None) -> torch.Tensor:
        cond = self.encoder(scenes) if cond is None else cond
        xy = traj[..., :2]
        d = torch.diff(xy, dim=-2, prepend=torch.zeros_like(xy[..., :1, :]))
        t = torch.arange(1, xy.shape[-2] + 1, dtype=xy.dtype, device=xy.device) / xy.shape[-2]
        feat = torch.cat(
            [xy / POS_SCALE, d / 10.0, t.expand(*xy.shape[:-1]).unsqueeze(-1), d.norm(dim=-1, keepdim=True) / 10.0], -1
        )
        h = self.traj(feat) + self.wp_pos  # [B, L, D]
        a = self.attn(
            h, cond.get("tokens"), cond.get("tokens"), key_padding_mask=~cond.get("mask"), need_weights=False
        )[0]
        h = self.norm(h + a)
        parts = [h.mean(-2), cond.get("ego")]
        if self.features is not None:
            parts.append(self.features(plan_features(scenes, traj)))
        pooled = torch.cat(parts, -1)
        return self.head(pooled).squeeze(-1)

    def save_pretrained(self, path: str | Path, extra: dict | None = None) -> Path:
        cfg = {
            "trajhf_rl_model": "RewardModel",
            "schema": self.schema.to_dict(),
            "reward_model": self.cfg.to_dict(),
            "encoder": self.encoder_cfg.to_dict(),
            **(extra or {}),
        }
        return save_checkpoint(path, self.state_dict(), cfg)


def load_reward_model(path: str | Path) -> RewardModel:
    """Load a reward model written by ``save_pretrained``."""
    cfg, state = read_checkpoint(path, "reward-model", expected_model="RewardModel")
    cfg_file = Path(path) / "config.json"
    try:
        model = RewardModel(
            SceneSchema.from_dict(cfg["schema"]),
            RewardModelConfig(**{"style_features": False, **cfg["reward_model"]}),
            EncoderConfig.from_dict(cfg["encoder"]),
        )
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise CheckpointError(f"{cfg_file}: not a reward-model config ({type(e).__name__}: {e})") from None
    load_weights(model, state, Path(path) / "model.safetensors")
    return model
