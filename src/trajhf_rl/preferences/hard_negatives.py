"""Hard negatives for the reward model: perturbations of the style trajectory that it must rank below it.

A Bradley-Terry model trained only on (x_c, f_eta(x_raw)) learns "human vs planner"; a policy can
then push its plan past x_c in the direction that separates them and still gain reward. Three
kinds of rejected trajectory, each built from the preferred x_c itself, put the reward's maximum at
plausible styled driving (docs/reward_model.md, "Hard negatives"):

- ``overstyled``: x_c's deviation from the constant-velocity continuation of the current state,
  exaggerated: ``x_cv + gain * (x_c - x_cv)`` with ``gain`` in [2, 3] (faster than fast, slower
  than slow, harsher acceleration);
- ``offlane``: x_c shifted sideways by 1.5 lane widths, ramped in over the horizon (leaves the road
  or straddles a lane boundary);
- ``overlap``: x_c pulled onto the constant-velocity projection of the leader (the nearest
  neighbour ahead within 1.8 m laterally), ramped in over the horizon: a plan into a car. A scene
  without a leader gets a second ``offlane`` negative, shifted to the other side.

All positions are in the ego frame, metres; the heading channel is recomputed from the positions.
A negative that stays within ``min_change`` (0.5 m) of x_c everywhere (e.g. ``overstyled`` of a
trajectory that already drives at constant velocity) is dropped: it would rank x_c against itself.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from trajhf_rl.data.style_stats import DT, LEADER_LATERAL, LEADER_RANGE, constant_velocity_futures
from trajhf_rl.diffusion.actions import with_heading
from trajhf_rl.keys import PREF, SCENE

KINDS = ("overstyled", "offlane", "overlap")
KIND_KEY = ("pref", "kind")


def _ramp(steps: int, device) -> torch.Tensor:
    return torch.arange(1, steps + 1, dtype=torch.float32, device=device) / steps


def overstyled(scenes: TensorDict, traj: torch.Tensor, gain: torch.Tensor) -> torch.Tensor:
    """``x_cv + gain * (x_c - x_cv)`` [B, L, 2], with x_cv the constant-speed straight continuation."""
    steps = traj.shape[-2]
    v0 = scenes.get(SCENE.ego_state)[..., 0]
    t = torch.arange(1, steps + 1, dtype=traj.dtype, device=traj.device) * DT
    cv = torch.stack([v0[:, None] * t, torch.zeros_like(v0[:, None] * t)], -1)
    return cv + gain.view(-1, 1, 1) * (traj[..., :2] - cv)


def offlane(scenes: TensorDict, traj: torch.Tensor, side: torch.Tensor, widths: float = 1.5) -> torch.Tensor:
    """x_c shifted by ``side * widths`` lane widths laterally, ramped in [B, L, 2]."""
    lw = scenes.get(SCENE.lane_width)
    mask = scenes.get(SCENE.lanes_mask).any(-1)
    w = torch.where(mask, lw, torch.zeros_like(lw)).sum(-1) / mask.sum(-1).clamp_min(1)
    w = torch.where(mask.any(-1), w, torch.full_like(w, 3.7))
    out = traj[..., :2].clone()
    out[..., 1] += (side * widths * w)[:, None] * _ramp(traj.shape[-2], traj.device)
    return out


def leader_projection(scenes: TensorDict, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The leader's constant-velocity positions [B, L, 2] and whether a leader exists [B]."""
    pose = scenes.get(SCENE.agents_pose)[..., :2]
    ahead = scenes.get(SCENE.agents_mask) & (pose[..., 0] > 0) & (pose[..., 0] < LEADER_RANGE)
    ahead &= pose[..., 1].abs() < LEADER_LATERAL
    dist = torch.where(ahead, pose[..., 0], torch.full_like(pose[..., 0], float("inf")))
    idx = dist.argmin(-1)
    fut, _ = constant_velocity_futures(scenes, steps)
    lead = fut[torch.arange(fut.shape[0]), idx]
    return lead, ahead.any(-1)


def overlap(scenes: TensorDict, traj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """x_c ramped onto the leader's projected positions [B, L, 2], and the leader mask [B]."""
    lead, has = leader_projection(scenes, traj.shape[-2])
    r = _ramp(traj.shape[-2], traj.device).view(1, -1, 1)
    return traj[..., :2] + r * (lead - traj[..., :2]), has


@torch.no_grad()
def hard_negative_pairs(scenes: TensorDict, *, seed: int = 0, min_change: float = 0.5) -> TensorDict:
    """Up to three pairs per scene: ``pref.chosen`` = x_c (the scene's future) against each kind of
    hard negative as ``pref.rejected`` (``pref.raw`` is the same negative); ``pref.kind`` int64
    indexes :data:`KINDS`. Rows are ordered by kind.

    Examples:
        >>> from trajhf_rl.data.schema import empty_scenes
        >>> s = empty_scenes(2); s["ego", "state"][:, 0] = 20.0
        >>> s["future"][..., 0] = 24.0 * 0.5 * torch.arange(1, 9.0)  # faster than its current 20 m/s
        >>> pairs = hard_negative_pairs(s)
        >>> pairs.batch_size, pairs["pref", "kind"].tolist()
        (torch.Size([6]), [0, 0, 1, 1, 2, 2])
    """
    g = torch.Generator().manual_seed(seed)
    b = scenes.batch_size[0]
    fut = scenes.get(SCENE.future)
    gain = 2.0 + torch.rand(b, generator=g)
    side = torch.where(torch.rand(b, generator=g) < 0.5, -1.0, 1.0)
    over = overstyled(scenes, fut, gain.to(fut.device))
    off = offlane(scenes, fut, side.to(fut.device))
    ov, has = overlap(scenes, fut)
    ov = torch.where(has.view(-1, 1, 1), ov, offlane(scenes, fut, -side.to(fut.device)))
    rejected = torch.cat([with_heading(x) for x in (over, off, ov)])
    rows = torch.cat([scenes, scenes, scenes]).clone()
    rows.set(PREF.chosen, torch.cat([fut, fut, fut]).clone())
    rows.set(PREF.rejected, rejected)
    rows.set(PREF.raw, rejected.clone())
    rows.set(KIND_KEY, torch.arange(3).repeat_interleave(b))
    change = (rejected[..., :2] - rows.get(PREF.chosen)[..., :2]).norm(dim=-1).amax(-1)
    return rows[change >= min_change]
