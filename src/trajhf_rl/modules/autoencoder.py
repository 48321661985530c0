"""The trajectory reconstruction autoencoder f_eta (docs/method.md section 5).

Symmetric 1D convolutions over the L waypoints (channels = x, y): two conv layers with ReLU in
the encoder, two transposed-role conv layers in the decoder. Trained with
``(1 - delta) ||x_i - x_raw||^2 + delta (||mean(v_i) - mean(v_c)||^2 + ||std(v_i) - std(v_c)||^2)``,
delta = 0.3, v the waypoint velocities (deltas / 0.5 s): it keeps a planner sample's shape while
moving its velocity statistics toward those of the human trajectory, removing the statistical
tells of generated trajectories that a reward model could otherwise exploit.
"""

from __future__ import annotations

import torch
from torch import nn

from trajhf_rl.diffusion.actions import trajectory_to_actions

POS_SCALE = 50.0


class TrajectoryAutoencoder(nn.Module):
    """f_eta: trajectories [B, L, 2] (metres) -> reconstructed trajectories [B, L, 2].

    Examples:
        >>> ae = TrajectoryAutoencoder()
        >>> ae(torch.zeros(4, 8, 2)).shape
        torch.Size([4, 8, 2])
    """

    def __init__(self, hidden: int = 32, kernel: int = 3):
        super().__init__()
        p = kernel // 2
        self.encoder = nn.Sequential(
            nn.Conv1d(2, hidden, kernel, padding=p), nn.ReLU(), nn.Conv1d(hidden, hidden, kernel, padding=p), nn.ReLU()
        )
        self.decoder = nn.Sequential(
            nn.Conv1d(hidden, hidden, kernel, padding=p), nn.ReLU(), nn.Conv1d(hidden, 2, kernel, padding=p)
        )

    def forward(self, traj: torch.Tensor) -> torch.Tensor:
        x = traj[..., :2].transpose(-1, -2) / POS_SCALE  # [B, 2, L]
        return traj[..., :2] + self.decoder(self.encoder(x)).transpose(-1, -2) * POS_SCALE * 0.1


def velocities(traj: torch.Tensor, dt: float = 0.5) -> torch.Tensor:
    """Waypoint velocities [B, L, 2] (m/s)."""
    return trajectory_to_actions(traj) / dt


def autoencoder_loss(
    x_i: torch.Tensor, x_raw: torch.Tensor, x_c: torch.Tensor, delta: float = 0.3, smooth_weight: float = 0.0
) -> torch.Tensor:
    """(1 - delta) reconstruction + delta velocity-statistics matching, per trajectory [B].

    ``smooth_weight`` > 0 adds ``smooth_weight * mean_k ||second difference of (x_i - x_raw)||^2``
    (the correction starts from 0 at t = 0): the autoencoder may shift a sample but not make it
    rougher. Not in the paper's loss; the ablation of docs/reward_model.md.
    """
    recon = (x_i - x_raw[..., :2]).pow(2).sum(-1).mean(-1)
    v_i, v_c = velocities(x_i), velocities(x_c[..., :2])
    style = (v_i.mean(-2) - v_c.mean(-2)).pow(2).sum(-1) + (v_i.std(-2) - v_c.std(-2)).pow(2).sum(-1)
    loss = (1 - delta) * recon + delta * style
    if smooth_weight:
        corr = x_i[..., :2] - x_raw[..., :2]
        corr = torch.cat([torch.zeros_like(corr[..., :1, :]), corr], -2)
        loss = loss + smooth_weight * torch.diff(corr, n=2, dim=-2).pow(2).sum(-1).mean(-1)
    return loss
