"""Diffusion building blocks without learned parameters: the DDPM schedule and the action space."""

from trajhf_rl.diffusion.actions import ActionNormalizer, actions_to_trajectory, trajectory_to_actions, with_heading
from trajhf_rl.diffusion.schedule import DDPMSchedule, gaussian_log_prob

__all__ = [
    "ActionNormalizer",
    "DDPMSchedule",
    "actions_to_trajectory",
    "gaussian_log_prob",
    "trajectory_to_actions",
    "with_heading",
]
