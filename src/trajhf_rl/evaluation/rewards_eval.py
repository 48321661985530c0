"""Mean reward of a planner's samples on a scene split (for before/after comparisons)."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from trajhf_rl.envs.rewards import TRAJECTORY_KEY


@torch.no_grad()
def mean_reward_of_samples(scenes: TensorDict, samples: torch.Tensor, reward) -> float:
    """Average reward of given samples [B, K, L, 3] of scenes [B]."""
    b, k = samples.shape[:2]
    rep = scenes[torch.arange(b).repeat_interleave(k)].clone()
    rep.set(TRAJECTORY_KEY, samples.reshape(b * k, *samples.shape[2:]))
    params = list(reward.parameters()) if isinstance(reward, torch.nn.Module) else []
    if params:  # a learned reward scores on its own device
        rep = rep.to(params[0].device)
    return float(reward(rep).float().mean())
