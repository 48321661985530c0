"""The finetune recipe's building blocks from its config: the denoising environment, the policy,
the regulariser's scene source and the collector (the objective comes from
:func:`trajhf_rl.objectives.factory.make_objective`).

Example:
    >>> cfg = {"grpo": {"num_scenes": 2, "group_size": 4, "shared_noise": True, "std_floor": 0.1,
    ...                 "train_encoder": False}}
    >>> env_kwargs(cfg)["num_scenes"], env_kwargs(cfg)["group_size"]
    (2, 4)
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import Collector

from trajhf_rl.data.source import SceneSource
from trajhf_rl.envs.denoising import DenoisingEnv
from trajhf_rl.envs.scene_cache import SceneCache
from trajhf_rl.modules.policy import make_policy


def env_kwargs(cfg: dict) -> dict:
    """The ``grpo`` section's environment settings as :class:`DenoisingEnv` keywords."""
    gc = cfg["grpo"]
    return {
        "num_scenes": int(gc["num_scenes"]),
        "group_size": int(gc["group_size"]),
        "shared_noise": bool(gc.get("shared_noise", True)),
        "reward_on": str(gc.get("reward_on", "mean")),
    }


def make_env_and_policy(
    cfg: dict,
    planner: nn.Module,
    scenes: TensorDictBase,
    reward,
    *,
    device: torch.device | str = "cpu",
    seed: int = 0,
    amp: str = "none",
) -> tuple[DenoisingEnv, nn.Module]:
    """The denoising environment over ``scenes`` and the planner-step policy sharing its scene cache."""
    gc = cfg["grpo"]
    cache = SceneCache(capacity=4)
    env = DenoisingEnv(planner, scenes, reward, cache=cache, seed=seed, device=device, **env_kwargs(cfg))
    policy = make_policy(
        planner,
        cache,
        std_floor=float(gc["std_floor"]),
        train_encoder=bool(gc.get("train_encoder", False)),
        spec=env.action_spec,
        amp=amp,
    )
    return env, policy


def make_regularizer_source(cfg: dict, schema, *, seed: int = 0, rank: int = 0) -> SceneSource | None:
    """The regulariser's extra scenes (``grpo.regularizer_data``'s train split), or None when unused."""
    from trajhf_rl.data.dataset import SceneDataset

    gc = cfg["grpo"]
    if not gc.get("regularizer_data") or int(gc.get("regularizer_scenes", 0)) <= 0:
        return None
    rds = SceneDataset(gc["regularizer_data"])
    if rds.schema != schema:
        raise ValueError(f"grpo.regularizer_data={gc['regularizer_data']}: scene schema differs from the planner's")
    return SceneSource(rds.split("train"), torch.Generator().manual_seed(seed + 17 + rank))


def make_collector(env: DenoisingEnv, policy: nn.Module, iterations: int) -> Collector:
    """A TorchRL collector yielding ``iterations`` batches of complete chains [N, T]."""
    frames = env.batch_size[0] * env.T
    return Collector(
        env, policy, frames_per_batch=frames, total_frames=frames * iterations, auto_register_policy_transforms=False
    )
