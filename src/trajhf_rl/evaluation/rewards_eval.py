"""Mean reward of a planner's samples on a scene split (for before/after comparisons)."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from trajhf_rl.envs.rewards import TRAJECTORY_KEY


@torch.no_grad()
def mean_reward(planner, scenes: TensorDict, reward, *, k: int = 8, seed: int = 0, batch_size: int = 64) -> float:
    """Average reward over K samples per scene (evaluation sampling, no std floor)."""
    g = torch.Generator().manual_seed(seed)
    total, n = 0.0, 0
    for i in range(0, scenes.batch_size[0], batch_size):
        batch = scenes[i : i + batch_size]
        out = planner.sample(batch, k, generator=g, check=False)
        b = batch.batch_size[0]
        rep = batch[torch.arange(b).repeat_interleave(k)].clone()
        rep.set(TRAJECTORY_KEY, out.get("samples").reshape(b * k, *out.get("samples").shape[-2:]))
        total += reward(rep).sum().item()
        n += b * k
    return total / max(n, 1)
