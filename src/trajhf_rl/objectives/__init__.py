"""Objectives (TorchRL LossModule conventions): DPGRPO (``grpo``), PPO (``ppo``), Diffusion-DPO (``dpo``),
the DDPM eps-MSE (``ddpm``), the reward model's Bradley-Terry loss, and ``factory.make_objective``."""
