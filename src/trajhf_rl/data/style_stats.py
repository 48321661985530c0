"""Style statistics of trajectories: speed, longitudinal acceleration, jerk, time headway, lane changes.

Computed from the 8 future poses at 0.5 s (so they apply equally to dataset trajectories and to
planner samples) plus the scene's current ego speed and the neighbours' futures:

- ``speed`` [m/s]: mean of the segment speeds |p_k - p_{k-1}| / 0.5 s (p_0 = origin).
- ``acc`` [m/s^2]: mean longitudinal acceleration, differences of the speed sequence
  (v_0 = current speed, then the segment speeds) over 0.5 s; ``acc_abs`` its mean magnitude.
- ``jerk`` [m/s^3]: root mean square of the differences of that acceleration sequence.
- ``headway`` [s]: median over t = 0 and the 8 future steps of the time headway to the leader,
  gap / speed, where the leader is the nearest neighbour ahead (0 < dx < 100 m) within 1.8 m
  laterally in the ego's frame at that step, and gap subtracts half of both lengths. NaN when
  no leader was seen.
- ``lane_change`` {0, 1}: the final lateral offset exceeds 2.5 m while the final heading stays
  within 0.35 rad (so a turn is not counted).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from trajhf_rl.keys import SCENE

DT = 0.5
LEADER_LATERAL = 1.8
LEADER_RANGE = 100.0


def _segment_speeds(traj: torch.Tensor) -> torch.Tensor:
    xy = traj[..., :2]
    prev = torch.cat([torch.zeros_like(xy[..., :1, :]), xy[..., :-1, :]], dim=-2)
    return (xy - prev).norm(dim=-1) / DT


def style_statistics(scenes: TensorDict, trajectories: torch.Tensor | None = None) -> TensorDict:
    """Per-trajectory style statistics.

    ``trajectories``: [B, L, 2|3] or [B, K, L, 2|3] in the ego frame (default: the scenes'
    ground-truth future). Returns a TensorDict of [B] (or [B, K]) tensors.

    Example:
        >>> from trajhf_rl.data.schema import empty_scenes
        >>> td = empty_scenes(1)
        >>> td["future"][0, :, 0] = torch.arange(1, 9) * 10.0  # 20 m/s straight ahead
        >>> td["ego", "state"][0, 0] = 20.0
        >>> round(style_statistics(td)["speed"].item(), 3)
        20.0
    """
    traj = scenes.get(SCENE.future) if trajectories is None else trajectories
    grouped = traj.ndim == 4
    b = traj.shape[0]
    if not grouped:
        traj = traj.unsqueeze(1)
    k = traj.shape[1]
    v0 = scenes.get(SCENE.ego_state)[:, 0].view(b, 1, 1).expand(b, k, 1)
    seg = _segment_speeds(traj)  # [B, K, L]
    vseq = torch.cat([v0, seg], dim=-1)
    acc = torch.diff(vseq, dim=-1) / DT
    jerk = torch.diff(acc, dim=-1) / DT
    xy = traj[..., :2]
    if traj.shape[-1] >= 3:
        heading = traj[..., 2]
    else:
        d = torch.diff(torch.cat([torch.zeros_like(xy[..., :1, :]), xy], dim=-2), dim=-2)
        heading = torch.atan2(d[..., 1], d[..., 0])
    lane_change = ((xy[..., -1, 1].abs() > 2.5) & (heading[..., -1].abs() < 0.35)).float()
    # headway at t = 0 and the future steps
    ego_pos = torch.cat([torch.zeros_like(xy[..., :1, :]), xy], dim=-2)  # [B, K, L+1, 2]
    ego_h = torch.cat([torch.zeros_like(heading[..., :1]), heading], dim=-1)
    ego_v = vseq
    a_now = scenes.get(SCENE.agents_pose)[..., :2].unsqueeze(-2)  # [B, N, 1, 2]
    a_fut = scenes.get(SCENE.agents_future)  # [B, N, L, 2]
    a_pos = torch.cat([a_now, a_fut], dim=-2)  # [B, N, L+1, 2]
    a_ok = torch.cat([scenes.get(SCENE.agents_mask).unsqueeze(-1), scenes.get(SCENE.agents_future_mask)], dim=-1)
    a_len = scenes.get(SCENE.agents_size)[..., 0]  # [B, N]
    e_len = scenes.get(SCENE.ego_size)[:, 0]
    rel = a_pos.unsqueeze(1) - ego_pos.unsqueeze(2)  # [B, K, N, L+1, 2]
    c, s = torch.cos(ego_h).unsqueeze(2), torch.sin(ego_h).unsqueeze(2)
    dx = rel[..., 0] * c + rel[..., 1] * s
    dy = -rel[..., 0] * s + rel[..., 1] * c
    lead = a_ok.unsqueeze(1) & (dx > 0) & (dx < LEADER_RANGE) & (dy.abs() < LEADER_LATERAL)
    gap = dx - 0.5 * (a_len.view(b, 1, -1, 1) + e_len.view(b, 1, 1, 1))
    gap = torch.where(lead, gap.clamp_min(0.0), torch.full_like(gap, math.inf))
    min_gap = gap.min(dim=2).values  # [B, K, L+1]
    thw = min_gap / ego_v.clamp_min(1.0)
    thw = torch.where(torch.isfinite(thw), thw, torch.full_like(thw, math.nan))
    headway = torch.nanmedian(thw, dim=-1).values
    out = TensorDict(
        {
            "speed": seg.mean(-1),
            "acc": acc.mean(-1),
            "acc_abs": acc.abs().mean(-1),
            "jerk": jerk.pow(2).mean(-1).sqrt(),
            "headway": headway,
            "lane_change": lane_change,
        },
        batch_size=[b, k],
    )
    return out if grouped else out.squeeze(1)


def summarize(stats: TensorDict) -> dict:
    """Median, interquartile range, mean and count per statistic (NaNs skipped)."""
    out = {}
    for key, v in stats.items():
        v = v.flatten().float()
        v = v[torch.isfinite(v)]
        if v.numel() == 0:
            out[key] = {"n": 0}
            continue
        q = torch.quantile(v, torch.tensor([0.25, 0.5, 0.75]))
        out[key] = {
            "n": int(v.numel()),
            "mean": v.mean().item(),
            "median": q[1].item(),
            "q25": q[0].item(),
            "q75": q[2].item(),
        }
    return out
