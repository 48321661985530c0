"""Supervised objective: the DDPM eps-MSE as a TorchRL LossModule (pretraining, SL finetuning, refresh)."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule


class DDPMLoss(LossModule):
    """``loss_eps = mean ||eps - eps_theta(x_t, t, o)||^2`` with t ~ U{1..T}, over a scene batch.

    Example:
        >>> import torch
        >>> from trajhf_rl.data.schema import SceneSchema, empty_scenes
        >>> from trajhf_rl.diffusion.actions import ActionNormalizer
        >>> from trajhf_rl.modules.denoiser import DenoiserConfig
        >>> from trajhf_rl.modules.encoders import EncoderConfig
        >>> from trajhf_rl.modules.planner import DiffusionPlanner, PlannerConfig
        >>> cfg = PlannerConfig(encoder=EncoderConfig(dim=16), denoiser=DenoiserConfig(dim=16, depth=1, heads=2))
        >>> planner = DiffusionPlanner(cfg, SceneSchema(), ActionNormalizer(torch.zeros(8, 2), torch.ones(8, 2)))
        >>> DDPMLoss(planner)(empty_scenes(4))["loss_eps"].requires_grad
        True
    """

    def __init__(self, planner, *, generator: torch.Generator | None = None):
        super().__init__()
        self.planner = planner
        self.generator = generator

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        per_scene = self.planner.eps_loss(tensordict, generator=self.generator)
        return TensorDict({"loss_eps": per_scene.mean(), "eps_mse_std": per_scene.detach().std()}, batch_size=[])
