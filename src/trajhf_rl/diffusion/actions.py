"""Action space: waypoint deltas a_l = s_l - s_{l-1} (s_0 = origin) and their normalisation.

Shapes: trajectories ``[..., L, D]`` (D >= 2, x and y in metres), actions ``[..., L, 2]``.
"""

from __future__ import annotations

import torch


def trajectory_to_actions(traj: torch.Tensor) -> torch.Tensor:
    """Waypoints [..., L, >=2] -> deltas [..., L, 2] (the first delta is from the origin).

    Examples:
        >>> t = torch.tensor([[1.0, 0.0], [3.0, 1.0]])
        >>> trajectory_to_actions(t).tolist()
        [[1.0, 0.0], [2.0, 1.0]]
    """
    xy = traj[..., :2]
    prev = torch.cat([torch.zeros_like(xy[..., :1, :]), xy[..., :-1, :]], dim=-2)
    return xy - prev


def actions_to_trajectory(actions: torch.Tensor) -> torch.Tensor:
    """Deltas [..., L, 2] -> waypoints [..., L, 2] (cumulative sum); exact inverse of the above."""
    return torch.cumsum(actions, dim=-2)


def with_heading(xy: torch.Tensor, min_step: float = 0.05) -> torch.Tensor:
    """Append the path heading: [..., L, 2] -> [..., L, 3].

    The heading of waypoint l is the direction of the segment that reaches it; where the ego
    barely moves (segment shorter than ``min_step`` m) the previous heading is kept (0 at start).
    """
    d = trajectory_to_actions(xy)
    h = torch.atan2(d[..., 1], d[..., 0])
    moving = d.norm(dim=-1) >= min_step
    out = torch.zeros_like(h)
    prev = torch.zeros_like(h[..., 0])
    for i in range(h.shape[-1]):
        prev = torch.where(moving[..., i], h[..., i], prev)
        out[..., i] = prev
    return torch.cat([xy, out.unsqueeze(-1)], dim=-1)


class ActionNormalizer(torch.nn.Module):
    """Per-waypoint, per-coordinate standardisation of actions, fitted on the training split.

    ``normalize(a) = (a - mean) / std`` with mean and std of shape [L, 2]. The statistics are
    buffers, so they are saved with the checkpoint and travel with the model.

    Examples:
        >>> a = torch.randn(100, 8, 2) * 3 + 1
        >>> n = ActionNormalizer.fit(a)
        >>> torch.allclose(n.denormalize(n.normalize(a)), a, atol=1e-5)
        True
    """

    def __init__(self, mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        if mean.shape != std.shape or mean.ndim != 2 or mean.shape[-1] != 2:
            raise ValueError(
                f"normaliser statistics must both be [L, 2], got {tuple(mean.shape)} and {tuple(std.shape)}"
            )
        self.register_buffer("mean", mean.float().clone())
        self.register_buffer("std", std.float().clone())

    @classmethod
    def fit(cls, actions: torch.Tensor, min_std: float = 0.05) -> ActionNormalizer:
        """Fit on actions [N, L, 2] (std floored at ``min_std`` m)."""
        if actions.ndim != 3 or actions.shape[-1] != 2:
            raise ValueError(f"expected actions [N, L, 2], got {tuple(actions.shape)}")
        return cls(actions.mean(0), actions.std(0).clamp_min(min_std))

    @property
    def horizon(self) -> int:
        return int(self.mean.shape[0])

    def _check(self, a: torch.Tensor) -> None:
        if tuple(a.shape[-2:]) != tuple(self.mean.shape):
            raise ValueError(
                f"actions of shape {tuple(a.shape)} do not match the normaliser fitted for [L={self.horizon}, 2]"
            )

    def normalize(self, a: torch.Tensor) -> torch.Tensor:
        self._check(a)
        return (a - self.mean) / self.std

    def denormalize(self, a: torch.Tensor) -> torch.Tensor:
        self._check(a)
        return a * self.std + self.mean

    def to_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> ActionNormalizer:
        return cls(torch.tensor(d["mean"]), torch.tensor(d["std"]))
